"""The columns and rows of a patients file (docs/patients.md): simglucose's columns, then
the clinical ones, each cell written as the file keeps it; and the one error type of the
cohort generator and solver."""

from __future__ import annotations

import csv
import io
from collections.abc import Iterable, Sequence

from glucorl import patients as patient_table
from glucorl.simulation.model import N_STATES

X0 = patient_table.X0_COLUMNS
#: the columns of simglucose's vpatient_params.csv, in its order
SIMGLUCOSE_COLUMNS = (
    "Name",
    "i",
    *X0,
    "BW",
    "EGPb",
    "Gb",
    "Ib",
    "kabs",
    "kmax",
    "kmin",
    "b",
    "d",
    "Vg",
    "Vi",
    "Ipb",
    "Vmx",
    "Km0",
    "k2",
    "k1",
    "p2u",
    "m1",
    "m5",
    "CL",
    "HEb",
    "m2",
    "m4",
    "m30",
    "Ilb",
    "ki",
    "kp2",
    "kp3",
    "f",
    "Gpb",
    "ke1",
    "ke2",
    "Fsnc",
    "Gtb",
    "Vm0",
    "Rdb",
    "PCRb",
    "kd",
    "ksc",
    "ka1",
    "ka2",
    "dosekempt",
    "u2ss",
    "isc1ss",
    "isc2ss",
    "kp1",
    "patient_history",
)
#: the columns a sampled patients file has: simglucose's, then the clinical ones
SAMPLE_COLUMNS = (*SIMGLUCOSE_COLUMNS, "CR", "CF", "age", "TDI", "group")


class CohortError(ValueError):
    """Bad input of the generator or the solver (one line)."""


def basal_rate(p: dict[str, float]) -> float:
    """u2ss·BW/6000 (U/min)."""
    return p["u2ss"] * p["BW"] / 6000.0


def cell(v: object) -> str:
    if isinstance(v, str):
        return v
    f = float(v)
    return repr(int(f)) if f.is_integer() and abs(f) < 1e15 else repr(f)


def patient_row(name: str, p: dict[str, float], group: str, index: int) -> dict[str, object]:
    """The cells (:data:`SAMPLE_COLUMNS`) of a completed draw ``p`` named ``name``: CR, CF
    and TDI from the 500/1800 rules (:func:`glucorl.patients.clinical_rule`)."""
    cr, cf, tdi = patient_table.clinical_rule(basal_rate(p))
    cells = {"Name": name, "i": index, "patient_history": 0, "group": group, "CR": cr, "CF": cf, "TDI": tdi}
    return {c: cells[c] if c in cells else p[c] for c in SAMPLE_COLUMNS}


def patients_csv(rows: Iterable[dict[str, object]], columns: Sequence[str] = SAMPLE_COLUMNS) -> str:
    """The CSV text of a patients file of ``rows`` (dicts with every column)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for row in rows:
        w.writerow([cell(row[c]) for c in columns])
    return buf.getvalue()


assert len(X0) == N_STATES
