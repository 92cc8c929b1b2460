"""The screen of a draw (:func:`screen`): a draw of glucorl.cohort.fitting is rejected when

- it has no basal state: EGPb <= Fsnc + Et (no insulin-dependent uptake) or Gtb <= 0;
- it is out of shape (counted as out of range): renal excretion at fasting (Gpb > ke2),
  kmin >= kmax or d >= b (every one of the 30 has kmin < kmax and d < b);
- its fasting BG Gb, basal rate u2ss·BW/6000 or body weight lie outside the range of the
  group's 10 patients, widened by :data:`GB_MARGIN` mg/dL for Gb and by the factor
  :data:`RANGE_FACTOR` either way for the basal rate and the weight;
- its BG (true Gsub, every minute) leaves [:data:`BG_LOW`, :data:`BG_HIGH`] mg/dL on the
  day after a simulated warm-up day (the day from the steady state at midnight: the day a
  rollout of the simulated start would score first) under ideal BB with its own CR and
  CF (the 500/1800 rules of :func:`glucorl.patients.clinical_rule`), the paper's meals and
  sensor (protocol ``paper``), all the round's candidates in one simulator batch.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from glucorl import patients as patient_table
from glucorl.cohort.fitting import complete, fit
from glucorl.cohort.table import CohortError, basal_rate, patient_row, patients_csv

#: fasting BG range: the group's range of Gb widened by this much either way (mg/dL)
GB_MARGIN = 10.0
#: basal rate and body weight range: the group's range, min / RANGE_FACTOR to max · RANGE_FACTOR
RANGE_FACTOR = 1.2
#: a draw whose BG leaves [BG_LOW, BG_HIGH] mg/dL on its checked day is rejected
BG_LOW, BG_HIGH = 40.0, 400.0
SCREEN_DAYS = 2      #: the simulated days of the screen: the warm-up day, then the day checked


def limits(group: str) -> dict[str, tuple[float, float]]:
    """The accepted ranges of a draw of ``group``: Gb (mg/dL), basal (U/min), BW (kg)."""
    r = fit(group).ranges
    return {"Gb": (r["Gb"][0] - GB_MARGIN, r["Gb"][1] + GB_MARGIN),
            "basal": (r["basal"][0] / RANGE_FACTOR, r["basal"][1] * RANGE_FACTOR),
            "BW": (r["BW"][0] / RANGE_FACTOR, r["BW"][1] * RANGE_FACTOR)}


def range_reasons(p: dict[str, float], group: str) -> list[str]:
    """Why a completed draw ``p`` is out of the physiological ranges of ``group`` ([]: it is
    not): the structural checks and the Gb, basal-rate and BW ranges (:func:`limits`)."""
    out = []
    if p["Gpb"] > p["ke2"]:
        out.append(f"renal excretion at fasting (Gpb {p['Gpb']:.4g} > ke2 {p['ke2']:.4g})")
    if not p["kmin"] < p["kmax"]:
        out.append(f"kmin {p['kmin']:.4g} >= kmax {p['kmax']:.4g}")
    if not p["d"] < p["b"]:
        out.append(f"d {p['d']:.4g} >= b {p['b']:.4g}")
    lim = limits(group)
    for key, value, unit in (("Gb", p["Gb"], "mg/dL"), ("basal", basal_rate(p) , "U/min"),
                             ("BW", p["BW"], "kg")):
        lo, hi = lim[key]
        if not lo <= value <= hi:
            out.append(f"{key} {value:.4g} {unit} outside [{lo:.4g}, {hi:.4g}]")
    return out


def simulate_screen(rows: list[dict[str, object]], seeds: Sequence[int],
                    days: int = SCREEN_DAYS) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) of BG (Gsub, every minute, mg/dL) of each patient row (:func:`patient_row`
    cells) on each of ``days`` days [rows, days] under ideal BB from the steady state at
    midnight, protocol ``paper`` (its meals and sensor), one simulator batch, one BB
    controller over the days (day 0 is what a simulated warm-up day is). The patients file in
    use of the process is restored afterwards."""
    from glucorl.controllers import make_controller
    from glucorl.evaluation import PROTOCOLS
    from glucorl.simulation.simulator import Simulator

    text = patients_csv(rows)
    before = (patient_table.cohort_text(), patient_table.cohort_source())
    try:
        cfg = dataclasses.replace(PROTOCOLS["paper"].sim, cohort=text)
        names = [str(r["Name"]) for r in rows]
        sim = Simulator(names, list(seeds), cfg, days=days + 1)
        bb = make_controller("bb", sim)
        bb.reset(sim)
        lo = np.full((len(rows), days), np.inf)
        hi = np.full((len(rows), days), -np.inf)
        per_day = 1440 // cfg.control_minutes
        for step in range(days * per_day):
            bg = sim.step(bb.act(sim)).bg_minutes
            day = step // per_day
            lo[:, day] = np.minimum(lo[:, day], bg.min(1).values.cpu().numpy())
            hi[:, day] = np.maximum(hi[:, day], bg.max(1).values.cpu().numpy())
    finally:
        patient_table.use_cohort(*before)
    return lo, hi


def screen(candidates: list[dict[str, float]], group: str, seeds: Sequence[int],
           clinical: list[dict[str, float]] | None = None) -> list[str]:
    """Why each candidate (fundamental parameters, as :func:`draw` gives) is rejected, ""
    where it is accepted: no basal state, out of range (:func:`range_reasons`), or BG out of
    [BG_LOW, BG_HIGH] on the day after a simulated warm-up day (:func:`simulate_screen`,
    with the candidate's ``seeds``; ``clinical``: CR/CF to use instead of the 500/1800
    rules, per candidate)."""
    reasons: list[str] = [""] * len(candidates)
    rows, where = [], []
    for j, c in enumerate(candidates):
        try:
            p = complete(c)
        except CohortError as exc:
            reasons[j] = str(exc)
            continue
        bad = range_reasons(p, group)
        if bad:
            reasons[j] = "; ".join(bad)
            continue
        row = patient_row(f"{group}#screen{j:05d}", p, group, j + 1)
        if clinical is not None:
            row |= clinical[j]
        rows.append(row)
        where.append(j)
    if rows:
        lo, hi = simulate_screen(rows, [seeds[j] for j in where])
        for j, a, b in zip(where, lo[:, -1], hi[:, -1]):
            if not (a >= BG_LOW and b <= BG_HIGH):
                reasons[j] = (f"BG min {a + 0.0:.1f}, max {b + 0.0:.1f} mg/dL under BB on the day "
                              f"after a simulated warm-up day (outside [{BG_LOW:g}, {BG_HIGH:g}])")
    return reasons
