"""The screen of a draw (:func:`screen`) by a rule written as data (:class:`ScreenBounds`;
the named rules :data:`SCREENS`, docs/patients.md "Rejection"). A draw of
glucorl.cohort.fitting is rejected, in this order (a draw failing one check is not taken to
the next), when

- **steady state**: it has no fasting steady state at its basal rate: EGPb <= Fsnc + Et (no
  insulin-dependent uptake) or Gtb <= 0 (glucorl.cohort.steady), or the solved x0 is not a
  fixed point of the model at u2ss (|dx/dt| above ``steady_tolerance``);
- **range**: it is out of shape (renal excretion at fasting: Gpb > ke2; kmin >= kmax;
  d >= b: every one of the 30 has kmin < kmax and d < b), or its fasting BG Gb, basal rate
  u2ss·BW/6000 or body weight lie outside the range of the group's 10 patients, widened by
  ``gb_margin`` mg/dL for Gb and by the factor ``range_factor`` either way for the basal rate
  and the weight (:func:`limits`);
- **basal-only day** (rule ``basal``, the default): its BG (true Gsub, every minute) leaves
  [``bg_floor``, ``bg_ceiling``] mg/dL on ``days`` simulated days from the steady state at
  midnight with its own steady-state basal rate and no bolus (no controller under test), on
  the paper's meals (protocol ``paper``), all the round's candidates in one simulator batch;
- **ideal-BB day** (rule ``ideal-bb``, the screen before issue 37, kept only to regenerate
  the committed cohort of docs/results/population/cohort2026): its BG leaves [40, 400] mg/dL
  on the day after a simulated warm-up day under ideal BB with its own CR and CF (the
  500/1800 rules of :func:`glucorl.patients.clinical_rule`). It keeps only patients BB
  already controls, so it favours BB in a comparison on the cohort.

Each rejected draw gets its failures (:class:`Failure`: the check, the quantity, its figure
and the bound it broke).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from glucorl import patients as patient_table
from glucorl.cohort.fitting import complete, fit
from glucorl.cohort.steady import NoSteadyState
from glucorl.cohort.table import X0, CohortError, basal_rate, patient_row, patients_csv

#: the simulated day's insulin of a rule (:attr:`ScreenBounds.day`) and its check's name
DAY_CHECKS = {"basal": "basal-only day", "ideal-bb": "ideal-BB day"}


@dataclass(frozen=True)
class ScreenBounds:
    """The rule of the screen (module docstring): its ranges, the steady-state tolerance and
    the simulated days' BG bounds. The default is the controller-free rule ``basal``."""

    #: fasting BG range: the group's range of Gb widened by this much either way (mg/dL)
    gb_margin: float = 10.0
    #: basal rate and body weight range: the group's range, min / range_factor to max · range_factor
    range_factor: float = 1.2
    #: the largest |dx/dt| (per minute, relative to max(|x0_i|, 1)) of the solved x0 at the
    #: basal rate with no carbohydrate: the patients-file check's tolerance, so that every
    #: kept draw passes it (glucorl.patients.STEADY_TOLERANCE)
    steady_tolerance: float = patient_table.STEADY_TOLERANCE
    #: the insulin of the simulated days: "basal" (the draw's own steady-state basal rate
    #: u2ss·BW/6000 U/min, no bolus: no controller under test) or "ideal-bb" (ideal BB with
    #: the draw's CR and CF: the screen before issue 37; it favours BB)
    day: str = "basal"
    #: BG (true Gsub, every minute) below this on a checked day rejects the draw (mg/dL): the
    #: basal rate alone must not make the patient hypoglycaemic (the 30 stay above 133 mg/dL
    #: on 2 basal-only days, seeds 1-5)
    bg_floor: float = 40.0
    #: BG above this on a checked day rejects the draw (mg/dL): the environment's
    #: termination bound (protocol §3, glucorl.evaluation.TERMINATION_HIGH); unbolused
    #: meals make any T1D patient hyperglycaemic (on 2 basal-only days, seeds 1-5, the 30
    #: peak at 265-784 mg/dL), but none of them to a BG that ends an episode
    bg_ceiling: float = 1000.0
    #: simulated days, from the steady state at midnight, with the paper's meals and sensor
    days: int = 2
    #: the first checked day (0: every simulated day; 1: the day after a warm-up day)
    checked_from: int = 0

    def __post_init__(self) -> None:
        if self.day not in DAY_CHECKS:
            raise CohortError(f"screen day {self.day!r}: valid: {', '.join(DAY_CHECKS)}")
        if not (
            isinstance(self.days, int)
            and self.days >= 1
            and isinstance(self.checked_from, int)
            and 0 <= self.checked_from < self.days
        ):
            raise CohortError(
                f"screen days {self.days!r}, checked_from {self.checked_from!r}: "
                "need days >= 1 and 0 <= checked_from < days"
            )
        if not (
            0 <= self.bg_floor < self.bg_ceiling
            and self.gb_margin >= 0
            and self.range_factor >= 1
            and self.steady_tolerance > 0
        ):
            raise CohortError(f"screen bounds out of order: {self}")


#: the named rules (``cohort sample --screen``): ``basal`` (the default, controller-free) and
#: ``ideal-bb`` (the screen before issue 37, for docs/results/population/cohort2026)
SCREENS = {
    "basal": ScreenBounds(),
    "ideal-bb": ScreenBounds(day="ideal-bb", bg_floor=40.0, bg_ceiling=400.0, days=2, checked_from=1),
}


@dataclass(frozen=True)
class Failure:
    """One failed check of a draw."""

    check: str  #: "steady state", "range", "basal-only day" or "ideal-BB day"
    #: what failed: Gb, basal, BW, renal, kmin, d, EGPb, Gtb, residual, BG min or BG max
    quantity: str
    value: float  #: its figure (mg/dL, U/min, kg, mg/kg, 1/min or mg/kg/min as the quantity)
    bound: str  #: the bound it broke, e.g. "[123.4, 161.3] mg/dL" or ">= 40 mg/dL"
    text: str  #: the sentence (what the generator's record writes as the reason)

    def __str__(self) -> str:
        return self.text


def limits(group: str, bounds: ScreenBounds = SCREENS["basal"]) -> dict[str, tuple[float, float]]:
    """The accepted ranges of a draw of ``group``: Gb (mg/dL), basal (U/min), BW (kg)."""
    r = fit(group).ranges
    m, f = bounds.gb_margin, bounds.range_factor
    return {
        "Gb": (r["Gb"][0] - m, r["Gb"][1] + m),
        "basal": (r["basal"][0] / f, r["basal"][1] * f),
        "BW": (r["BW"][0] / f, r["BW"][1] * f),
    }


def range_failures(p: dict[str, float], group: str, bounds: ScreenBounds = SCREENS["basal"]) -> list[Failure]:
    """The range failures of a completed draw ``p`` of ``group`` ([]: none): the structural
    checks and the Gb, basal-rate and BW ranges (:func:`limits`)."""
    out = []
    if p["Gpb"] > p["ke2"]:
        out.append(
            Failure(
                "range",
                "renal",
                p["Gpb"],
                f"Gpb <= ke2 {p['ke2']:.4g} mg/kg",
                f"renal excretion at fasting (Gpb {p['Gpb']:.4g} > ke2 {p['ke2']:.4g})",
            )
        )
    if not p["kmin"] < p["kmax"]:
        out.append(
            Failure(
                "range",
                "kmin",
                p["kmin"],
                f"< kmax {p['kmax']:.4g} 1/min",
                f"kmin {p['kmin']:.4g} >= kmax {p['kmax']:.4g}",
            )
        )
    if not p["d"] < p["b"]:
        out.append(Failure("range", "d", p["d"], f"< b {p['b']:.4g}", f"d {p['d']:.4g} >= b {p['b']:.4g}"))
    lim = limits(group, bounds)
    for key, value, unit in (
        ("Gb", p["Gb"], "mg/dL"),
        ("basal", basal_rate(p), "U/min"),
        ("BW", p["BW"], "kg"),
    ):
        lo, hi = lim[key]
        if not lo <= value <= hi:
            out.append(
                Failure(
                    "range",
                    key,
                    value,
                    f"[{lo:.4g}, {hi:.4g}] {unit}",
                    f"{key} {value:.4g} {unit} outside [{lo:.4g}, {hi:.4g}]",
                )
            )
    return out


def range_reasons(p: dict[str, float], group: str, bounds: ScreenBounds = SCREENS["basal"]) -> list[str]:
    """Why a completed draw ``p`` is out of the physiological ranges of ``group`` ([]: it is
    not), one sentence per :func:`range_failures`."""
    return [f.text for f in range_failures(p, group, bounds)]


def steady_failures(
    c: dict[str, float], bounds: ScreenBounds = SCREENS["basal"]
) -> tuple[dict[str, float] | None, list[Failure]]:
    """(the completed draw, []) where the draw ``c`` (fundamental parameters) has a fasting
    steady state at its basal rate, else (None or the completed draw, its failure): no basal
    state (:func:`glucorl.cohort.steady.steady_state`), or x0 not a fixed point of the model
    at u2ss within ``bounds.steady_tolerance``."""
    try:
        p = complete(c)
    except NoSteadyState as exc:
        return None, [Failure("steady state", exc.quantity, exc.value, exc.bound, str(exc))]
    worst = float(patient_table.steady_state_residual(p, tuple(p[k] for k in X0)).max())
    if not worst <= bounds.steady_tolerance:
        return p, [
            Failure(
                "steady state",
                "residual",
                worst,
                f"<= {bounds.steady_tolerance:g}",
                f"x0 is not a steady state at the basal rate (|dx/dt| {worst:.3g} "
                f"relative > {bounds.steady_tolerance:g})",
            )
        ]
    return p, []


def simulate_days(
    rows: list[dict[str, object]], seeds: Sequence[int], days: int, day: str = "basal"
) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) of BG (Gsub, every minute, mg/dL) of each patient row (:func:`patient_row`
    cells) on each of ``days`` days [rows, days] from the steady state at midnight, protocol
    ``paper`` (its meals and sensor), one simulator batch, with ``day``'s insulin: "basal"
    (each row's own basal rate, no bolus) or "ideal-bb" (one ideal BB controller over the
    days, with each row's CR and CF). The rows become the simulator's patient rows by a
    :class:`~glucorl.patients.PatientTable` of their own (nothing process-wide is touched)."""
    from glucorl.evaluation import PROTOCOLS
    from glucorl.simulation.simulator import Simulator

    if day not in DAY_CHECKS:
        raise CohortError(f"screen day {day!r}: valid: {', '.join(DAY_CHECKS)}")
    text = patients_csv(rows)
    cfg = dataclasses.replace(PROTOCOLS["paper"].sim, cohort=text)
    names = [str(r["Name"]) for r in rows]
    table = patient_table.PatientTable(text, "the screen's candidates")
    sim = Simulator(table.rows(names), list(seeds), cfg, days=days + 1)
    bb = None
    if day == "ideal-bb":
        from glucorl.controllers import make_controller

        bb = make_controller("bb", sim)
        bb.reset(sim)
    lo = np.full((len(rows), days), np.inf)
    hi = np.full((len(rows), days), -np.inf)
    per_day = 1440 // cfg.control_minutes
    for step in range(days * per_day):
        bg = sim.step(sim.basal if bb is None else bb.act(sim)).bg_minutes
        d = step // per_day
        lo[:, d] = np.minimum(lo[:, d], bg.min(1).values.cpu().numpy())
        hi[:, d] = np.maximum(hi[:, d], bg.max(1).values.cpu().numpy())
    return lo, hi


def _day_failures(lo: float, hi: float, bounds: ScreenBounds) -> list[Failure]:
    check = DAY_CHECKS[bounds.day]
    days = (
        f"{bounds.days} simulated day{'s' if bounds.days > 1 else ''}"
        if bounds.checked_from == 0
        else f"simulated days {bounds.checked_from + 1}–{bounds.days}"
    )
    if bounds.day == "basal":
        where = f"with its basal rate only on {days}"
    elif (bounds.checked_from, bounds.days) == (1, 2):
        where = "under BB on the day after a simulated warm-up day"
    else:
        where = f"under BB on {days}"
    span = f"BG min {lo + 0.0:.1f}, max {hi + 0.0:.1f} mg/dL {where}"
    out = []
    if not lo >= bounds.bg_floor:
        out.append(
            Failure(
                check, "BG min", lo, f">= {bounds.bg_floor:g} mg/dL", f"{span} (below {bounds.bg_floor:g})"
            )
        )
    if not hi <= bounds.bg_ceiling:
        out.append(
            Failure(
                check,
                "BG max",
                hi,
                f"<= {bounds.bg_ceiling:g} mg/dL",
                f"{span} (above {bounds.bg_ceiling:g})",
            )
        )
    return out


def screen(
    candidates: list[dict[str, float]],
    group: str,
    seeds: Sequence[int],
    bounds: ScreenBounds = SCREENS["basal"],
) -> list[list[Failure]]:
    """The failures of each candidate (fundamental parameters, as
    :func:`glucorl.cohort.fitting.draw` gives) under the rule ``bounds``, [] where it is
    accepted: steady state (:func:`steady_failures`), range (:func:`range_failures`), then
    the simulated days (:func:`simulate_days`, with the candidate's ``seeds``: its meals and
    CGM noise) for the candidates that passed the first two."""
    failures: list[list[Failure]] = [[] for _ in candidates]
    rows, where = [], []
    for j, c in enumerate(candidates):
        p, bad = steady_failures(c, bounds)
        if not bad:
            bad = range_failures(p, group, bounds)
        if bad:
            failures[j] = bad
            continue
        rows.append(patient_row(f"{group}#screen{j:05d}", p, group, j + 1))
        where.append(j)
    if rows:
        lo, hi = simulate_days(rows, [seeds[j] for j in where], bounds.days, bounds.day)
        lo, hi = lo[:, bounds.checked_from :].min(1), hi[:, bounds.checked_from :].max(1)
        for j, a, b in zip(where, lo, hi):
            failures[j] = _day_failures(float(a), float(b), bounds)
    return failures
