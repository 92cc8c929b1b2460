"""The basal steady state of a patient (UVA/Padova 2008, Dalla Man et al. 2007, as
simglucose's table holds it), and ``glucorl cohort steady``: a user's patients file
re-solved (:func:`resteady`).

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
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass

import numpy as np

from glucorl import patients as patient_table
from glucorl.cohort.table import X0, CohortError, cell
from glucorl.simulation.model import PARAM_NAMES

#: what the basal steady state determines (:func:`steady_state`), besides x0
DERIVED = ("Gpb", "Gtb", "Vm0", "kp1", "Ipb", "Ilb", "u2ss", "isc1ss", "isc2ss", "Rdb", "PCRb")
#: the insulin rates that follow from CL and HEb (:func:`insulin_rates`)
RATES = ("m2", "m4", "m30")
#: the steady-state inputs besides the model's parameters, where a file has them
BASAL_TARGETS = ("Gb", "EGPb")


class NoSteadyState(CohortError):
    """A patient with no physiological basal steady state (:func:`steady_state`): the message,
    and the quantity that failed, its figure and the bound it broke (the generator's record
    of a rejected draw, glucorl.cohort.screening)."""

    def __init__(self, message: str, quantity: str = "", value: float = math.nan, bound: str = "") -> None:
        super().__init__(message)
        self.quantity, self.value, self.bound = quantity, value, bound


def insulin_rates(p: dict[str, float]) -> dict[str, float]:
    """m2, m4, m30 (1/min) from CL (L/min), HEb, Vi (L/kg), BW (kg) and m1 (Dalla Man 2007's
    basal constraints, as simglucose's table has them)."""
    cl, he, vi, bw = p["CL"], p["HEb"], p["Vi"], p["BW"]
    return {"m2": 0.6 * cl / (he * vi * bw), "m4": 0.4 * cl / (vi * bw), "m30": he * p["m1"] / (1.0 - he)}


def _insulin_state(p: dict[str, float]) -> dict[str, float]:
    ipb = p["Ib"] * p["Vi"]
    ilb = p["m2"] * ipb / (p["m1"] + p["m30"])
    u2ss = (p["m2"] + p["m4"]) * ipb - p["m1"] * ilb
    isc1 = u2ss / (p["kd"] + p["ka1"])
    return {"Ipb": ipb, "Ilb": ilb, "u2ss": u2ss, "isc1ss": isc1, "isc2ss": p["kd"] * isc1 / p["ka2"]}


def _with_x0(d: dict[str, float], ib: float) -> dict[str, float]:
    x0 = (
        0.0,
        0.0,
        0.0,
        d["Gpb"],
        d["Gtb"],
        d["Ipb"],
        0.0,
        ib,
        ib,
        d["Ilb"],
        d["isc1ss"],
        d["isc2ss"],
        d["Gpb"],
    )
    return d | dict(zip(X0, x0))


def _renal(p: dict[str, float], gp: float) -> float:
    return p["ke1"] * (gp - p["ke2"]) if gp > p["ke2"] else 0.0


def steady_state(p: dict[str, float]) -> dict[str, float]:
    """The derived values (:data:`DERIVED`) and x0 of the basal steady state at fasting BG Gb
    (mg/dL) and endogenous production EGPb (mg/kg/min), from the model's other parameters
    (m2, m4, m30 as given; :func:`insulin_rates` derives them from CL and HEb).
    :class:`NoSteadyState` where none is physiological (EGPb <= Fsnc + renal excretion, or
    Gtb <= 0)."""
    gpb = p["Gb"] * p["Vg"]
    et = _renal(p, gpb)
    uid = p["EGPb"] - p["Fsnc"] - et
    gtb = (p["Fsnc"] + et - p["EGPb"] + p["k1"] * gpb) / p["k2"]
    if not uid > 0:
        raise NoSteadyState(
            f"no basal state: EGPb = {p['EGPb']:.6g} <= Fsnc + renal excretion = "
            f"{p['Fsnc'] + et:.6g} mg/kg/min (no insulin-dependent uptake left)",
            "EGPb",
            p["EGPb"],
            f"> Fsnc + Et {p['Fsnc'] + et:.6g} mg/kg/min",
        )
    if not gtb > 0:
        raise NoSteadyState(
            f"no basal state: Gtb = (Fsnc − EGPb + k1·Gb·Vg)/k2 = {gtb:.6g} <= 0", "Gtb", gtb, "> 0 mg/kg"
        )
    d = {
        "Gpb": gpb,
        "Gtb": gtb,
        "Vm0": uid * (p["Km0"] + gtb) / gtb,
        "kp1": p["EGPb"] + p["kp2"] * gpb + p["kp3"] * p["Ib"],
        **_insulin_state(p),
        "Rdb": p["EGPb"],
        "PCRb": p["EGPb"] / p["Gb"],
    }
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

    def balance(gp: float) -> float:  # decreasing in gp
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
    d = {
        "Gpb": gpb,
        "Gtb": gtb,
        "Vm0": vm0,
        "kp1": p["kp1"],
        **_insulin_state(p),
        "Rdb": egpb,
        "PCRb": egpb / gb,
        "Gb": gb,
        "EGPb": egpb,
    }
    return _with_x0(d, p["Ib"])


@dataclass
class Resolved:
    """What :func:`resteady` did: the new CSV text, the mode, and per row the columns whose
    value changed by more than 1e-9 relative (the only cells rewritten)."""

    text: str
    mode: str  #: "targets" (Gb, EGPb kept) or "kept" (kp1, Vm0 kept)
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
    if mode == "targets":  # kp1 and Vm0 follow from Gb and EGPb
        needs = [c for c in (*PARAM_NAMES, *BASAL_TARGETS) if c not in ("kp1", "Vm0", *rates)]
    else:  # kp1 and Vm0 kept, Gb and EGPb follow
        needs = [c for c in PARAM_NAMES if c not in rates]
    needs += ["CL", "HEb"] if from_clearance else []
    missing = [c for c in needs if c not in header]
    if missing:
        raise CohortError(
            f"{source}: line 1: missing column(s) {', '.join(map(repr, missing))} "
            "(the steady state is solved from them)"
        )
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
                raise CohortError(
                    f"{source}: line {line} ({name}), column {c!r}: {row[c]!r} is not a number"
                ) from None
            if not math.isfinite(p[c]) or (p[c] <= 0 and c not in ("HEb",)):
                raise CohortError(
                    f"{source}: line {line} ({name}), column {c!r}: {row[c]!r} must be a finite number > 0"
                )
        if from_clearance:
            if not 0 < p["HEb"] < 1:
                raise CohortError(f"{source}: line {line} ({name}), column 'HEb': must be in (0, 1)")
            p |= insulin_rates(p)
        try:
            new = {
                **(insulin_rates(p) if from_clearance else {}),
                **(steady_state(p) if mode == "targets" else steady_state_kept(p)),
            }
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
                row[c] = cell(v)  # (a value within 1e-9 stays as the file wrote it)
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
