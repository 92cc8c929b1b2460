"""New virtual patients: the cohort generator and the steady-state solver (docs/patients.md).

The steady state (UVA/Padova 2008, Dalla Man et al. 2007, as simglucose's table holds it).
At the basal state, with no meal, X = 0 and every derivative of protocol §2 zero:

    Gpb = Gb·Vg                          Ipb = Ib·Vi
    Et  = ke1·(Gpb − ke2) if Gpb > ke2 else 0   (0 for every row of the 30)
    Gtb = (Fsnc + Et − EGPb + k1·Gpb)/k2          (dGp = 0 with EGP = EGPb)
    Vm0 = (EGPb − Fsnc − Et)·(Km0 + Gtb)/Gtb      (dGt = 0: Uid = k1·Gpb − k2·Gtb)
    kp1 = EGPb + kp2·Gpb + kp3·Ib                 (EGP = EGPb at XL = Ib)
    Ilb = m2·Ipb/(m1 + m30)                       (dIl = 0)
    u2ss = (m2 + m4)·Ipb − m1·Ilb                 (dIp = 0: insulin from the s.c. depot
                                                   = the basal infusion, pmol/kg/min)
    isc1ss = u2ss/(kd + ka1)   isc2ss = kd·isc1ss/ka2
    Rdb = EGPb                 PCRb = Rdb/Gb
    x0 = (0, 0, 0, Gpb, Gtb, Ipb, 0, Ib, Ib, Ilb, isc1ss, isc2ss, Gpb)

and the insulin kinetics from the clearance and the basal hepatic extraction
(:func:`insulin_rates`): m2 = 3/5·CL/(HEb·Vi·BW), m4 = 2/5·CL/(Vi·BW), m30 = HEb·m1/(1 − HEb).
:func:`steady_state` reproduces all 30 rows of simglucose's table to ~1e-11 relative;
:func:`insulin_rates` 29 of them (adult#004's m2 and m4 are 5.4 % below what its CL, Vi and
BW = 63 kg give: they match a BW of 66.6 kg; the table's rates are what the model runs).
Where a patients file has no Gb and EGPb columns, :func:`steady_state_kept` keeps kp1 and Vm0
and solves the fasting glucose instead (a one-dimensional root).

The generator (:func:`sample`). Per age group, a multivariate normal is fitted to the
transformed fundamental parameters of the group's 10 patients in simglucose's table (logs of
the positive ones, logits of the fractions b and d, and the log of the paper's real age):
the mean and SDs of the 10, and their correlation matrix shrunk toward the identity with the
analytic shrinkage intensity of Schäfer & Strimmer (2005, Stat. Appl. Genet. Mol. Biol. 4:32,
"target D": the variances are kept, the correlations scaled by 1 − λ), since 10 patients
cannot estimate the 27 × 27 correlations. Parameters equal across the group (HEb, f, ke1,
ke2, Fsnc, dosekempt) stay at their value. A draw is rounded to 6 significant digits, its
derived values solved from the rounded ones, and it is rejected (:func:`screen`) when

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

Draws go on, in rounds from one generator seeded by ``seed``, until ``n`` are accepted;
the result is a function of (group, n, seed) alone, and its CSV text is byte-identical
for the same call. The age is rounded to whole years and clipped to the group's range of
real ages in the paper's table (it is used only by the ``paper-real-age`` meals).
"""
from __future__ import annotations

import csv
import dataclasses
import io
import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Iterable, Sequence

import numpy as np

from glucorl import patients as patient_table
from glucorl.simulation.model import N_STATES, PARAM_NAMES

X0 = patient_table.X0_COLUMNS
#: the columns of simglucose's vpatient_params.csv, in its order
SIMGLUCOSE_COLUMNS = ("Name", "i", *X0, "BW", "EGPb", "Gb", "Ib", "kabs", "kmax", "kmin", "b", "d",
                      "Vg", "Vi", "Ipb", "Vmx", "Km0", "k2", "k1", "p2u", "m1", "m5", "CL", "HEb",
                      "m2", "m4", "m30", "Ilb", "ki", "kp2", "kp3", "f", "Gpb", "ke1", "ke2",
                      "Fsnc", "Gtb", "Vm0", "Rdb", "PCRb", "kd", "ksc", "ka1", "ka2", "dosekempt",
                      "u2ss", "isc1ss", "isc2ss", "kp1", "patient_history")
#: the columns a sampled patients file has: simglucose's, then the clinical ones
SAMPLE_COLUMNS = (*SIMGLUCOSE_COLUMNS, "CR", "CF", "age", "TDI", "group")
#: what the basal steady state determines (:func:`steady_state`), besides x0
DERIVED = ("Gpb", "Gtb", "Vm0", "kp1", "Ipb", "Ilb", "u2ss", "isc1ss", "isc2ss", "Rdb", "PCRb")
#: the insulin rates that follow from CL and HEb (:func:`insulin_rates`)
RATES = ("m2", "m4", "m30")
#: the fundamental parameters of a draw (the derived ones, the rates and x0 follow from them)
FUNDAMENTAL = ("BW", "EGPb", "Gb", "Ib", "kabs", "kmax", "kmin", "b", "d", "Vg", "Vi", "Vmx",
               "Km0", "k2", "k1", "p2u", "m1", "m5", "CL", "HEb", "ki", "kp2", "kp3", "f", "ke1",
               "ke2", "Fsnc", "kd", "ksc", "ka1", "ka2", "dosekempt")
#: fundamental parameters in (0, 1): drawn as logits
FRACTIONS = ("b", "d")
#: fasting BG range: the group's range of Gb widened by this much either way (mg/dL)
GB_MARGIN = 10.0
#: basal rate and body weight range: the group's range, min / RANGE_FACTOR to max · RANGE_FACTOR
RANGE_FACTOR = 1.2
#: a draw whose BG leaves [BG_LOW, BG_HIGH] mg/dL on its checked day is rejected
BG_LOW, BG_HIGH = 40.0, 400.0
SCREEN_DAYS = 2      #: the simulated days of the screen: the warm-up day, then the day checked
SIGNIFICANT = 6      #: significant digits of a drawn fundamental parameter
_DRAW_STREAM, _SIM_STREAM = 0xC0407, 0xC0408


class CohortError(ValueError):
    """Bad input of the generator or the solver (one line)."""


# ------------------------------------------------------------------------------------------
# The steady state

def insulin_rates(p: dict[str, float]) -> dict[str, float]:
    """m2, m4, m30 (1/min) from CL (L/min), HEb, Vi (L/kg), BW (kg) and m1 (Dalla Man 2007's
    basal constraints, as simglucose's table has them)."""
    cl, he, vi, bw = p["CL"], p["HEb"], p["Vi"], p["BW"]
    return {"m2": 0.6 * cl / (he * vi * bw), "m4": 0.4 * cl / (vi * bw),
            "m30": he * p["m1"] / (1.0 - he)}


def _insulin_state(p: dict[str, float]) -> dict[str, float]:
    ipb = p["Ib"] * p["Vi"]
    ilb = p["m2"] * ipb / (p["m1"] + p["m30"])
    u2ss = (p["m2"] + p["m4"]) * ipb - p["m1"] * ilb
    isc1 = u2ss / (p["kd"] + p["ka1"])
    return {"Ipb": ipb, "Ilb": ilb, "u2ss": u2ss, "isc1ss": isc1, "isc2ss": p["kd"] * isc1 / p["ka2"]}


def _with_x0(d: dict[str, float], ib: float) -> dict[str, float]:
    x0 = (0.0, 0.0, 0.0, d["Gpb"], d["Gtb"], d["Ipb"], 0.0, ib, ib, d["Ilb"], d["isc1ss"],
          d["isc2ss"], d["Gpb"])
    return d | dict(zip(X0, x0))


def _renal(p: dict[str, float], gp: float) -> float:
    return p["ke1"] * (gp - p["ke2"]) if gp > p["ke2"] else 0.0


def steady_state(p: dict[str, float]) -> dict[str, float]:
    """The derived values (:data:`DERIVED`) and x0 of the basal steady state at fasting BG Gb
    (mg/dL) and endogenous production EGPb (mg/kg/min), from the model's other parameters
    (m2, m4, m30 as given; :func:`insulin_rates` derives them from CL and HEb). CohortError
    where none is physiological (EGPb <= Fsnc + renal excretion, or Gtb <= 0)."""
    gpb = p["Gb"] * p["Vg"]
    et = _renal(p, gpb)
    uid = p["EGPb"] - p["Fsnc"] - et
    gtb = (p["Fsnc"] + et - p["EGPb"] + p["k1"] * gpb) / p["k2"]
    if not uid > 0:
        raise CohortError(f"no basal state: EGPb = {p['EGPb']:.6g} <= Fsnc + renal excretion = "
                          f"{p['Fsnc'] + et:.6g} mg/kg/min (no insulin-dependent uptake left)")
    if not gtb > 0:
        raise CohortError(f"no basal state: Gtb = (Fsnc − EGPb + k1·Gb·Vg)/k2 = {gtb:.6g} <= 0")
    d = {"Gpb": gpb, "Gtb": gtb, "Vm0": uid * (p["Km0"] + gtb) / gtb,
         "kp1": p["EGPb"] + p["kp2"] * gpb + p["kp3"] * p["Ib"],
         **_insulin_state(p), "Rdb": p["EGPb"], "PCRb": p["EGPb"] / p["Gb"]}
    return _with_x0(d, p["Ib"])


def steady_state_kept(p: dict[str, float]) -> dict[str, float]:
    """The basal steady state keeping kp1 and Vm0 (a patients file without Gb and EGPb): Gp
    solves kp1 − kp2·Gp − kp3·Ib − Fsnc − Et(Gp) = Uid(Gt(Gp)), Gt(Gp) the positive root of
    the tissue balance k1·Gp = k2·Gt + Vm0·Gt/(Km0 + Gt). Returns :data:`DERIVED`, Gb, EGPb
    and x0."""
    from scipy.optimize import brentq

    k1, k2, vm0, km0 = p["k1"], p["k2"], p["Vm0"], p["Km0"]
    base = p["kp1"] - p["kp3"] * p["Ib"] - p["Fsnc"]

    def gt(gp: float) -> float:
        b = k2 * km0 + vm0 - k1 * gp
        c = -k1 * gp * km0
        return (-b + math.sqrt(b * b - 4.0 * k2 * c)) / (2.0 * k2) if gp > 0 else 0.0

    def balance(gp: float) -> float:   # decreasing in gp
        return base - p["kp2"] * gp - _renal(p, gp) - (k1 * gp - k2 * gt(gp))

    if not base > 0:
        raise CohortError(f"no basal state: kp1 − kp3·Ib − Fsnc = {base:.6g} <= 0")
    hi = 1.0
    while balance(hi) > 0:
        hi *= 2.0
        if hi > 1e7:
            raise CohortError("no basal state: the glucose balance has no root below 1e7 mg/kg")
    gpb = brentq(balance, 0.0, hi, xtol=1e-13, rtol=4 * np.finfo(float).eps, maxiter=500)
    gtb = gt(gpb)
    egpb = p["kp1"] - p["kp2"] * gpb - p["kp3"] * p["Ib"]
    gb = gpb / p["Vg"]
    d = {"Gpb": gpb, "Gtb": gtb, "Vm0": vm0, "kp1": p["kp1"], **_insulin_state(p),
         "Rdb": egpb, "PCRb": egpb / gb, "Gb": gb, "EGPb": egpb}
    return _with_x0(d, p["Ib"])


# ------------------------------------------------------------------------------------------
# The distribution of a group

@dataclass(frozen=True)
class GroupFit:
    """The fitted distribution of one age group (see the module docstring)."""

    group: str
    names: tuple[str, ...]           #: the 10 patients it was fitted to
    variables: tuple[str, ...]       #: the drawn parameters (and "age"), in order
    mean: np.ndarray                 #: of the transformed variables
    sd: np.ndarray
    correlation: np.ndarray          #: shrunk
    shrinkage: float                 #: Schäfer-Strimmer λ
    constants: dict[str, float]      #: the parameters equal across the group
    ranges: dict[str, tuple[float, float]]   #: Gb, basal (U/min), BW, age of the 10


def _transform(name: str, v: np.ndarray) -> np.ndarray:
    return np.log(v / (1.0 - v)) if name in FRACTIONS else np.log(v)


def _untransform(name: str, z: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-z)) if name in FRACTIONS else np.exp(z)


def shrunk_correlation(z: np.ndarray) -> tuple[np.ndarray, float]:
    """Schäfer & Strimmer's (2005) shrinkage of the correlation matrix of the rows of ``z``
    [n, p] toward the identity, with its analytic intensity λ (clipped to [0, 1])."""
    n = z.shape[0]
    x = (z - z.mean(0)) / z.std(0, ddof=1)
    w = x[:, :, None] * x[:, None, :]                   # [n, p, p]
    wbar = w.mean(0)
    r = n / (n - 1.0) * wbar
    var_r = n / (n - 1.0) ** 3 * ((w - wbar) ** 2).sum(0)
    off = ~np.eye(z.shape[1], dtype=bool)
    lam = float(np.clip(var_r[off].sum() / (r[off] ** 2).sum(), 0.0, 1.0))
    shrunk = (1.0 - lam) * r
    np.fill_diagonal(shrunk, 1.0)
    return shrunk, lam


@lru_cache(maxsize=None)
def fit(group: str) -> GroupFit:
    """The distribution of ``group`` fitted to its 10 patients of simglucose's table."""
    if group not in patient_table.GROUPS:
        raise CohortError(f"unknown group {group!r}; valid: {', '.join(patient_table.GROUPS)}")
    names = tuple(n for n in patient_table.builtin_names() if n.startswith(group + "#"))
    pats = patient_table.table().rows(names)
    values = {k: np.array([p.params[k] for p in pats]) for k in FUNDAMENTAL}
    values["age"] = np.array([p.age for p in pats])
    constants = {k: float(v[0]) for k, v in values.items() if np.all(v == v[0])}
    variables = tuple(k for k in (*FUNDAMENTAL, "age") if k not in constants)
    z = np.stack([_transform(k, values[k]) for k in variables], axis=1)
    corr, lam = shrunk_correlation(z)
    basal = np.array([p.basal for p in pats])
    ranges = {"Gb": (values["Gb"].min(), values["Gb"].max()), "basal": (basal.min(), basal.max()),
              "BW": (values["BW"].min(), values["BW"].max()),
              "age": (values["age"].min(), values["age"].max())}
    return GroupFit(group, names, variables, z.mean(0), z.std(0, ddof=1), corr, lam, constants,
                    {k: (float(a), float(b)) for k, (a, b) in ranges.items()})


def limits(group: str) -> dict[str, tuple[float, float]]:
    """The accepted ranges of a draw of ``group``: Gb (mg/dL), basal (U/min), BW (kg)."""
    r = fit(group).ranges
    return {"Gb": (r["Gb"][0] - GB_MARGIN, r["Gb"][1] + GB_MARGIN),
            "basal": (r["basal"][0] / RANGE_FACTOR, r["basal"][1] * RANGE_FACTOR),
            "BW": (r["BW"][0] / RANGE_FACTOR, r["BW"][1] * RANGE_FACTOR)}


def _round(v: float, digits: int = SIGNIFICANT) -> float:
    return float(f"{v:.{digits - 1}e}")


def draw(group: str, rng: np.random.Generator, k: int) -> list[dict[str, float]]:
    """``k`` draws of the fundamental parameters (and age) of ``group``, rounded."""
    f = fit(group)
    chol = np.linalg.cholesky(f.correlation)
    z = f.mean + (rng.standard_normal((k, len(f.variables))) @ chol.T) * f.sd
    lo, hi = f.ranges["age"]
    out = []
    for row in z:
        d = dict(f.constants)
        for name, v in zip(f.variables, row):
            d[name] = _round(float(_untransform(name, v)))
        d["age"] = float(min(max(round(d["age"]), lo), hi))
        out.append({k2: d[k2] for k2 in (*FUNDAMENTAL, "age")})
    return out


def complete(fundamental: dict[str, float]) -> dict[str, float]:
    """Every model value of a draw: the rates from CL (:func:`insulin_rates`), the steady state
    (:func:`steady_state`) and x0; CohortError where it has no basal state."""
    p = dict(fundamental)
    p |= insulin_rates(p)
    p |= steady_state(p)
    return p


def basal_rate(p: dict[str, float]) -> float:
    """u2ss·BW/6000 (U/min)."""
    return p["u2ss"] * p["BW"] / 6000.0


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


# ------------------------------------------------------------------------------------------
# Patients files

def _cell(v: object) -> str:
    if isinstance(v, str):
        return v
    f = float(v)
    return repr(int(f)) if f.is_integer() and abs(f) < 1e15 else repr(f)


def patient_row(name: str, p: dict[str, float], group: str, index: int) -> dict[str, object]:
    """The cells (:data:`SAMPLE_COLUMNS`) of a completed draw ``p`` named ``name``: CR, CF
    and TDI from the 500/1800 rules (:func:`glucorl.patients.clinical_rule`)."""
    cr, cf, tdi = patient_table.clinical_rule(basal_rate(p))
    cells = {"Name": name, "i": index, "patient_history": 0, "group": group,
             "CR": cr, "CF": cf, "TDI": tdi}
    return {c: cells[c] if c in cells else p[c] for c in SAMPLE_COLUMNS}


def patients_csv(rows: Iterable[dict[str, object]], columns: Sequence[str] = SAMPLE_COLUMNS) -> str:
    """The CSV text of a patients file of ``rows`` (dicts with every column)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for row in rows:
        w.writerow([_cell(row[c]) for c in columns])
    return buf.getvalue()


# ------------------------------------------------------------------------------------------
# The screen and the generator

def simulate_screen(rows: list[dict[str, object]], seeds: Sequence[int],
                    days: int = SCREEN_DAYS) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) of BG (Gsub, every minute, mg/dL) of each patient row (:func:`patient_row`
    cells) on each of ``days`` days [rows, days] under ideal BB from the steady state at
    midnight, protocol ``paper`` (its meals and sensor), one simulator batch, one BB
    controller over the days (day 0 is what a simulated warm-up day is)."""
    from glucorl.controllers import make_controller
    from glucorl.evaluation import PROTOCOLS
    from glucorl.simulation.simulator import Simulator

    text = patients_csv(rows)
    cfg = dataclasses.replace(PROTOCOLS["paper"].sim, cohort=text)
    names = [str(r["Name"]) for r in rows]
    sim = Simulator(patient_table.table(text).rows(names), list(seeds), cfg, days=days + 1)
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


@dataclass
class Sample:
    """What :func:`sample` drew: the accepted patients' rows and CSV text, and the count of
    draws screened and why those rejected were."""

    group: str
    seed: int
    rows: list[dict[str, object]]
    text: str
    drawn: int                       #: draws screened until ``n`` were accepted
    rejected: list[str] = field(default_factory=list)   #: the reason of each rejected draw

    def reject_counts(self) -> dict[str, int]:
        """Rejected draws by kind: basal state, range, simulated day."""
        kinds = {"basal state": 0, "range": 0, "simulated day": 0}
        for r in self.rejected:
            kinds["basal state" if r.startswith("no basal state") else
                  "simulated day" if r.startswith("BG ") else "range"] += 1
        return kinds


def sample(group: str, n: int, seed: int, max_draws: int | None = None) -> Sample:
    """``n`` new patients of ``group`` (named ``group#s0001`` …), drawn and screened in rounds
    (see the module docstring); the same (group, n, seed) gives the same :class:`Sample`.
    CohortError after ``max_draws`` (default 50·n + 100) draws with fewer accepted."""
    if group not in patient_table.GROUPS:
        raise CohortError(f"unknown group {group!r}; valid: {', '.join(patient_table.GROUPS)}")
    if not (isinstance(n, int) and n >= 1):
        raise CohortError(f"n must be an integer >= 1 (got {n!r})")
    max_draws = 50 * n + 100 if max_draws is None else max_draws
    rng = np.random.default_rng([int(seed), _DRAW_STREAM])
    sim_rng = np.random.default_rng([int(seed), _SIM_STREAM])
    accepted: list[dict[str, float]] = []
    rejected: list[str] = []
    drawn = 0
    while len(accepted) < n:
        if drawn >= max_draws:
            raise CohortError(f"only {len(accepted)} of {n} {group} draws accepted in {drawn} "
                              "draws")
        k = min(max_draws - drawn, math.ceil(1.25 * (n - len(accepted))) + 4)
        cands = draw(group, rng, k)
        seeds = sim_rng.integers(0, 2**31 - 1, size=k)
        for c, why in zip(cands, screen(cands, group, seeds)):
            if len(accepted) == n:
                break
            drawn += 1
            if why:
                rejected.append(why)
            else:
                accepted.append(c)
    rows = [patient_row(f"{group}#s{i + 1:04d}", complete(c), group, i + 1)
            for i, c in enumerate(accepted)]
    return Sample(group, int(seed), rows, patients_csv(rows), drawn, rejected)


# ------------------------------------------------------------------------------------------
# `glucorl cohort steady`: re-solve a user's file

#: the steady-state inputs besides the model's parameters, where a file has them
BASAL_TARGETS = ("Gb", "EGPb")


@dataclass
class Resolved:
    """What :func:`resteady` did: the new CSV text, the mode, and per row the columns whose
    value changed by more than 1e-9 relative (the only cells rewritten)."""

    text: str
    mode: str                      #: "targets" (Gb, EGPb kept) or "kept" (kp1, Vm0 kept)
    changed: dict[str, list[str]]


def resteady(text: str, source: str = "patients file", from_clearance: bool = False) -> Resolved:
    """Re-solve x0 and the derived values of every row of a patients file's CSV ``text``
    from its other parameters: with Gb and EGPb columns, the steady state at that fasting BG
    and production (:func:`steady_state`: kp1, Vm0 and the rest follow); without them, the
    one that keeps kp1 and Vm0 (:func:`steady_state_kept`). ``from_clearance``: m2, m4, m30
    from CL and HEb first (:func:`insulin_rates`). Derived columns the file lacks (x0, u2ss,
    kp1, Vm0) are added; the other cells are kept as written. The result passes
    :func:`glucorl.patients.parse_patients` (else CohortError naming the problem)."""
    rows = list(csv.reader(io.StringIO(text)))
    if not rows or not rows[0] or rows[0][0] != "Name":
        raise CohortError(f"{source}: the first line must be a header starting with Name")
    header = rows[0]
    mode = "targets" if all(c in header for c in BASAL_TARGETS) else "kept"
    rates = RATES if from_clearance else ()
    if mode == "targets":   # kp1 and Vm0 follow from Gb and EGPb
        needs = [c for c in (*PARAM_NAMES, *BASAL_TARGETS) if c not in ("kp1", "Vm0", *rates)]
    else:                   # kp1 and Vm0 kept, Gb and EGPb follow
        needs = [c for c in PARAM_NAMES if c not in rates]
    needs += ["CL", "HEb"] if from_clearance else []
    missing = [c for c in needs if c not in header]
    if missing:
        raise CohortError(f"{source}: line 1: missing column(s) {', '.join(map(repr, missing))} "
                          "(the steady state is solved from them)")
    out_header = header + [c for c in patient_table.FILE_REQUIRED if c not in header]
    out_rows, changed = [], {}
    for line, cells in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in cells):
            continue
        if len(cells) != len(header):
            raise CohortError(f"{source}: line {line}: {len(cells)} values for {len(header)} columns")
        row = dict(zip(header, cells))
        name = row["Name"]
        p: dict[str, float] = {}
        for c in needs:
            try:
                p[c] = float(row[c])
            except ValueError:
                raise CohortError(f"{source}: line {line} ({name}), column {c!r}: "
                                  f"{row[c]!r} is not a number") from None
            if not math.isfinite(p[c]) or (p[c] <= 0 and c not in ("HEb",)):
                raise CohortError(f"{source}: line {line} ({name}), column {c!r}: {row[c]!r} "
                                  "must be a finite number > 0")
        if from_clearance:
            if not 0 < p["HEb"] < 1:
                raise CohortError(f"{source}: line {line} ({name}), column 'HEb': must be in (0, 1)")
            p |= insulin_rates(p)
        try:
            new = {**(insulin_rates(p) if from_clearance else {}),
                   **(steady_state(p) if mode == "targets" else steady_state_kept(p))}
        except CohortError as exc:
            raise CohortError(f"{source}: line {line} ({name}): {exc}") from None
        diffs = []
        for c, v in new.items():
            if c not in out_header:
                continue
            try:
                old = float(row.get(c, "nan"))
            except ValueError:
                old = math.nan
            if not abs(v - old) <= 1e-9 * max(abs(old), abs(v), 1e-300):
                diffs.append(c)
                row[c] = _cell(v)   # (a value within 1e-9 stays as the file wrote it)
        changed[name] = diffs
        out_rows.append([row[c] for c in out_header])
    if not out_rows:
        raise CohortError(f"{source}: no patient rows under the header")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(out_header)
    w.writerows(out_rows)
    result = buf.getvalue()
    try:
        patient_table.parse_patients(result, source)
    except patient_table.PatientFileError as exc:
        raise CohortError(f"after solving the steady state: {exc}") from None
    return Resolved(result, mode, changed)


assert len(X0) == N_STATES
