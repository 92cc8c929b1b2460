"""The 30 virtual patients of the UVA/Padova simulator (simglucose 0.2.11's table) and the
paper's per-patient clinical parameters.

Data (package data in ``glucorl/data``):
    vpatient_params.csv   simglucose's patient table (MIT licence, LICENSE-simglucose.txt)
    bb_params.csv         Fox et al. 2020 appendix: carb ratio CR (g/U), correction factor
                          CF (mg/dL/U), age (years), total daily insulin TDI (U)
    pid_gains.csv, pid_ma_gains.csv   the paper's PID gains (used by glucorl.controllers)
    authors_warmup_state.csv    the 13 model states (simglucose's order) of the authors' stored
                                start at t = 1440 min, one row per patient
    authors_warmup_history.csv  that warm-up day's 289 five-minute steps per patient (BG, CGM
                                in mg/dL, CHO in g/min, insulin in U/min; minute 0 … 1440)
                                Both are the numbers of the stored warm-up day that the
                                authors' code (GitHub MLD3/RL4BG, ``bgp/simglucose/params/
                                PATIENT_data.pkl``) loaded for every rollout (SPEC §3).
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np
import torch

from glucorl.simulation.model import N_STATES, PARAM_NAMES

GROUPS = ("child", "adolescent", "adult")
#: the held-out split of the population study: the first three patients of each group are
#: never trained on (``heldout``), the other seven of each group are the training set
#: (``heldin``); both names work wherever a patient list is read
HELD_OUT = tuple(f"{g}#{i:03d}" for g in GROUPS for i in (1, 2, 3))
SPLITS = ("heldout", "heldin")
#: the patient context of the population policy (:func:`context`): four standardized logs and
#: the age group one-hot
CONTEXT_FEATURES = ("ln_basal", "ln_bw", "ln_cr", "ln_cf", *GROUPS)


class UnknownPatientError(ValueError):
    """A patient name or group that is not in the table."""


def _read_csv(name: str) -> list[dict[str, str]]:
    with resources.files("glucorl.data").joinpath(name).open(newline="") as fh:
        return list(csv.DictReader(fh))


@dataclass(frozen=True)
class Patient:
    """One virtual patient.

    ``params`` holds every column of simglucose's table (floats); ``init_state`` the 13
    initial states (units as in :mod:`glucorl.simulation.model`).
    """

    name: str
    params: dict[str, float]
    init_state: tuple[float, ...]
    cr: float    #: carbohydrate ratio (g/U)
    cf: float    #: correction factor (mg/dL per U)
    age: float   #: real age (years), from the paper's table
    tdi: float   #: total daily insulin (U/day)

    @property
    def group(self) -> str:
        return self.name.split("#")[0]

    @property
    def bw(self) -> float:
        """Body weight (kg)."""
        return self.params["BW"]

    @property
    def basal(self) -> float:
        """Steady-state basal rate u2ss·BW/6000 (U/min)."""
        return self.params["u2ss"] * self.params["BW"] / 6000.0


@lru_cache(maxsize=1)
def _table() -> dict[str, Patient]:
    clinical = {r["patient"]: r for r in _read_csv("bb_params.csv")}
    out: dict[str, Patient] = {}
    for row in _read_csv("vpatient_params.csv"):
        name = row["Name"]
        keys = [k for k in row if k not in ("Name", "patient_history")]
        params = {k.strip(): float(row[k]) for k in keys}
        init = tuple(float(row[f"x0_{i:2d}"]) for i in range(1, N_STATES + 1))
        c = clinical[name]
        out[name] = Patient(name, params, init, float(c["CR"]), float(c["CF"]),
                            float(c["age"]), float(c["TDI"]))
    return out


def all_names() -> list[str]:
    """All 30 names, grouped child, adolescent, adult, each #001..#010."""
    t = _table()
    return [n for g in GROUPS for n in sorted(t) if n.startswith(g + "#")]


def get(name: str) -> Patient:
    """The patient called ``name`` (e.g. ``adult#001``)."""
    try:
        return _table()[name]
    except KeyError:
        raise UnknownPatientError(
            f"unknown patient {name!r}; valid: {', '.join(all_names())}, "
            f"or a group: all, {', '.join(GROUPS + SPLITS)}") from None


def resolve(spec: str | list[str]) -> list[str]:
    """Names from ``all``, a group (``child``), a split of the population study (``heldout``:
    :data:`HELD_OUT`, ``heldin``: the other 21), a name, or a comma-separated mix of those."""
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    names: list[str] = []
    for item in (s.strip() for s in items):
        if item == "all":
            found = all_names()
        elif item in GROUPS:
            found = [n for n in all_names() if n.startswith(item + "#")]
        elif item == "heldout":
            found = list(HELD_OUT)
        elif item == "heldin":
            found = [n for n in all_names() if n not in HELD_OUT]
        else:
            found = [get(item).name]
        names.extend(n for n in found if n not in names)
    if not names:
        raise UnknownPatientError("no patient given")
    return names


@lru_cache(maxsize=1)
def _context_table() -> dict[str, np.ndarray]:
    t = _table()
    names = all_names()
    logs = np.log([[t[n].basal, t[n].bw, t[n].cr, t[n].cf] for n in names])
    z = (logs - logs.mean(0)) / logs.std(0)   # standardized over the 30 patients of the table
    onehot = np.array([[float(t[n].group == g) for g in GROUPS] for n in names])
    return {n: np.concatenate([z[i], onehot[i]]) for i, n in enumerate(names)}


def context(names: list[str]) -> np.ndarray:
    """The patient context of each name, [len(names), 7] float64 (:data:`CONTEXT_FEATURES`):
    ln basal (U/min), ln body weight (kg), ln CR (g/U), ln CF (mg/dL/U), each standardized
    by its mean and SD over the 30 patients (the table's constants, whatever the training
    set), then the age group one-hot."""
    table = _context_table()
    return np.stack([table[get(n).name] for n in names]) if names else np.zeros((0, len(CONTEXT_FEATURES)))


STORED_START_MINUTE = 1440  #: the stored start's time (min): the end of the warm-up day


@dataclass(frozen=True)
class StoredStart:
    """The authors' stored start of one patient (SPEC §3): the model state at t = 1440 min
    and the warm-up day's per-step history (oldest first, 289 steps of 5 min, minute 0 … 1440)."""

    state: tuple[float, ...]   #: 13 model states, units as in glucorl.simulation.model
    bg: np.ndarray             #: mg/dL
    cgm: np.ndarray            #: mg/dL
    cho: np.ndarray            #: g/min
    insulin: np.ndarray        #: U/min


@lru_cache(maxsize=1)
def _stored_starts() -> dict[str, StoredStart]:
    states = {r["patient"]: tuple(float(r[f"x{i}"]) for i in range(N_STATES))
              for r in _read_csv("authors_warmup_state.csv")}
    hist: dict[str, list[dict[str, str]]] = {}
    for r in _read_csv("authors_warmup_history.csv"):
        hist.setdefault(r["patient"], []).append(r)
    out = {}
    for name, state in states.items():
        rows = sorted(hist[name], key=lambda r: int(r["step"]))
        if [int(r["minute"]) for r in rows] != list(range(0, STORED_START_MINUTE + 1, 5)):
            raise ValueError(f"authors_warmup_history.csv: {name} does not cover minutes 0..1440")
        cols = {k: np.array([float(r[k]) for r in rows]) for k in ("bg", "cgm", "cho", "insulin")}
        out[name] = StoredStart(state, **cols)
    return out


def stored_start(name: str) -> StoredStart:
    """The authors' stored start of patient ``name`` (SPEC §3)."""
    get(name)
    return _stored_starts()[name]


def param_matrix(names: list[str], dtype: torch.dtype = torch.float64,
                 device: str | torch.device = "cpu") -> torch.Tensor:
    """Model parameters of the rows, [len(PARAM_NAMES), batch], for the simulator kernels."""
    t = _table()
    rows = np.array([[t[n].params[k] for k in PARAM_NAMES] for n in names], dtype=np.float64)
    return torch.as_tensor(rows.T.copy(), dtype=dtype, device=device)


def init_states(names: list[str], dtype: torch.dtype = torch.float64,
                device: str | torch.device = "cpu") -> torch.Tensor:
    """Initial states of the rows, [13, batch]."""
    t = _table()
    rows = np.array([t[n].init_state for n in names], dtype=np.float64)
    return torch.as_tensor(rows.T.copy(), dtype=dtype, device=device)
