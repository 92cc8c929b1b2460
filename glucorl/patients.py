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
                                PATIENT_data.pkl``) loaded for every rollout (protocol §3).
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from glucorl.gains import GainsFileError, read_gains
from glucorl.simulation.meals import age_height
from glucorl.simulation.model import N_STATES, PARAM_NAMES, STORED_START_MINUTE, StoredStart, derivatives
from glucorl.validation import finite_float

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
    cr: float  #: carbohydrate ratio (g/U)
    cf: float  #: correction factor (mg/dL per U)
    age: float  #: real age (years), from the paper's table
    tdi: float  #: total daily insulin (U/day)
    group: str = ""  #: child, adolescent or adult ("" : the name's prefix before ``#``)
    source: str = ""  #: the patients file it came from ("": simglucose's table)
    #: PID and PID-MA gains (kp, ki, kd) of a file patient (columns pid_kp, pid_ki, pid_kd and
    #: pid_ma_kp, pid_ma_ki, pid_ma_kd, e.g. from ``glucorl tune pid``); None: not given (the 30's are in pid_gains.csv)
    pid: tuple[float, float, float] | None = None
    pid_ma: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        if not self.group:
            object.__setattr__(self, "group", self.name.split("#")[0])

    @property
    def bw(self) -> float:
        """Body weight (kg)."""
        return self.params["BW"]

    @property
    def basal(self) -> float:
        """Steady-state basal rate u2ss·BW/6000 (U/min)."""
        return self.params["u2ss"] * self.params["BW"] / 6000.0


@lru_cache(maxsize=1)
def _builtin() -> dict[str, Patient]:
    """simglucose's 30 patients with the paper's clinical parameters."""
    clinical = {r["patient"]: r for r in _read_csv("bb_params.csv")}
    out: dict[str, Patient] = {}
    for row in _read_csv("vpatient_params.csv"):
        name = row["Name"]
        keys = [k for k in row if k not in ("Name", "patient_history")]
        params = {k.strip(): float(row[k]) for k in keys}
        init = tuple(float(row[c]) for c in X0_COLUMNS)
        c = clinical[name]
        out[name] = Patient(
            name, params, init, float(c["CR"]), float(c["CF"]), float(c["age"]), float(c["TDI"])
        )
    return out


def builtin_names() -> list[str]:
    """simglucose's 30 names, grouped child, adolescent, adult, each #001..#010."""
    t = _builtin()
    return [n for g in GROUPS for n in sorted(t) if n.startswith(g + "#")]


def has_stored_start(name: str) -> bool:
    """Whether the authors' stored warm-up day exists for this patient (the 30 only)."""
    return name in _builtin()


class PatientTable:
    """The patients a name can refer to: simglucose's 30, and those of a patients file
    (docs/patients.md) when one is given. Immutable; what travels is its CSV text
    (``SimConfig.cohort``, ``TrainRequest.cohort``, job.json, checkpoints), and
    :func:`table` of that text gives it back anywhere (a Ray worker, a resume). The simulator
    is handed the rows it gives (:meth:`rows`), never a name.

    Args:
        text: a patients file's CSV text ("": simglucose's 30 only).
        source: where it came from (for messages).
    """

    def __init__(self, text: str = "", source: str = "patients file"):
        self.text = text
        self.source = source if text else ""
        #: the patients file's patients, in the file's order (empty: none)
        self.patients: dict[str, Patient] = parse_patients(text, source) if text else {}
        self._context: dict[str, np.ndarray] | None = None

    def __repr__(self) -> str:
        return (
            f"PatientTable({len(self.patients)} file patients from {self.source!r})"
            if self.text
            else "PatientTable(simglucose's 30)"
        )

    def _all(self) -> dict[str, Patient]:
        return {**_builtin(), **self.patients} if self.patients else _builtin()

    def all_names(self) -> list[str]:
        """What ``all`` means: the patients file's patients (in the file's order), else
        simglucose's 30 (:func:`builtin_names`)."""
        return list(self.patients) if self.patients else builtin_names()

    def known_names(self) -> list[str]:
        """Every name a patient can be called by here: the 30, then the patients file's."""
        return builtin_names() + list(self.patients)

    def get(self, name: str) -> Patient:
        """The patient called ``name`` (e.g. ``adult#001``, or a name of the patients file)."""
        try:
            return self._all()[name]
        except KeyError:
            shown = self.all_names()
            listed = ", ".join(shown) if len(shown) <= 40 else ", ".join(shown[:40]) + ", …"
            raise UnknownPatientError(
                f"unknown patient {name!r}; valid: {listed}, or a group: all, {', '.join(GROUPS + SPLITS)}"
            ) from None

    def rows(self, names: Sequence[str]) -> list[Patient]:
        """The patients of ``names``, one row each (what :class:`~glucorl.simulation.simulator.Simulator`
        is handed); :class:`UnknownPatientError` names the valid ones."""
        return [self.get(n) for n in names]

    def group_of(self, name: str) -> str:
        """The age group of a patient (child, adolescent, adult)."""
        return self.get(name).group

    def resolve(self, spec: str | Sequence[str]) -> list[str]:
        """Names from ``all`` (:meth:`all_names`), a group (``child``: those of :meth:`all_names`
        in it), a split of the population study (``heldout``: :data:`HELD_OUT`, ``heldin``: the
        other 21 of the 30), a name (of the 30 or of the patients file), or a comma-separated
        mix of those."""
        items = spec.split(",") if isinstance(spec, str) else list(spec)
        names: list[str] = []
        for item in (s.strip() for s in items):
            if item == "all":
                found = self.all_names()
            elif item in GROUPS:
                found = [n for n in self.all_names() if self.get(n).group == item]
            elif item == "heldout":
                found = list(HELD_OUT)
            elif item == "heldin":
                found = [n for n in builtin_names() if n not in HELD_OUT]
            else:
                found = [self.get(item).name]
            names.extend(n for n in found if n not in names)
        if not names:
            raise UnknownPatientError("no patient given")
        return names

    def context(self, names: Sequence[str]) -> np.ndarray:
        """The patient context of each name, [len(names), 7] float64 (:data:`CONTEXT_FEATURES`):
        ln basal (U/min), ln body weight (kg), ln CR (g/U), ln CF (mg/dL/U), each standardized
        by its mean and SD over the 30 patients (the table's constants, whatever the training
        set), then the age group one-hot."""
        if not names:
            return np.zeros((0, len(CONTEXT_FEATURES)))
        if self._context is None:
            t = self._all()

            def logs(names: list[str]) -> np.ndarray:
                return np.log([[t[n].basal, t[n].bw, t[n].cr, t[n].cf] for n in names])

            ref = logs(builtin_names())  # standardized over the 30 patients of the table, always
            every = list(t)
            z = (logs(every) - ref.mean(0)) / ref.std(0)
            onehot = np.array([[float(t[n].group == g) for g in GROUPS] for n in every])
            self._context = {n: np.concatenate([z[i], onehot[i]]) for i, n in enumerate(every)}
        return np.stack([self._context[self.get(n).name] for n in names])

    def stored_start(self, name: str) -> StoredStart:
        """The authors' stored start of patient ``name`` (protocol §3); the 30 only."""
        patient = self.get(name)
        if not has_stored_start(name):
            raise ValueError(
                f"{name} (from {patient.source}) has no stored start: the authors' "
                "warm-up day exists for simglucose's 30 only; use warmup=simulated"
            )
        return _stored_starts()[name]

    def with_gains(self, path: str | Path) -> PatientTable:
        """This table with the PID / PID-MA gains of a gains file (``glucorl tune pid``'s,
        checked by :func:`glucorl.gains.read_gains`) given to its file's patients: written
        into the file's text (columns :data:`GAIN_COLUMNS`), so they travel wherever the
        patients do. Gains for one of the 30 are refused (theirs are the paper's tables)."""
        gains = read_gains(path, self.known_names(), self.all_names())
        builtin = [n for n in gains if n in _builtin()]
        if builtin:
            raise GainsFileError(
                f"{path}: gains for {', '.join(builtin)}: simglucose's 30 run with the "
                "paper's gains (data/pid_gains.csv, pid_ma_gains.csv); a gains file is "
                "for the patients of a patients file"
            )
        rows = list(csv.DictReader(io.StringIO(self.text)))
        header = list(rows[0]) if rows else []
        header += [c for c in GAIN_COLUMNS if c not in header]
        for row in rows:
            for kind, cols in (("pid", GAIN_COLUMNS[:3]), ("pid_ma", GAIN_COLUMNS[3:])):
                triple = gains.get(row["Name"], {}).get(kind)
                for col, v in zip(cols, triple or ()):
                    row[col] = repr(float(v))
                for col in cols:
                    row.setdefault(col, "")
        buf = io.StringIO()
        writer = csv.DictWriter(buf, header, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
        return table(buf.getvalue(), self.source)


@lru_cache(maxsize=16)
def table(text: str = "", source: str = "patients file") -> PatientTable:
    """The :class:`PatientTable` of a patients file's CSV ``text`` ("": simglucose's 30 only),
    parsed and checked once per text (:func:`parse_patients`)."""
    return PatientTable(text, source)


def read_table(path: str | Path) -> PatientTable:
    """The :class:`PatientTable` of the patients file at ``path``; :class:`PatientFileError`
    if unreadable or not a valid patients file."""
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise PatientFileError(
            f"cannot read patients file {str(path)!r}: {exc.strerror if isinstance(exc, OSError) else exc}"
        ) from None
    if not text.strip():
        raise PatientFileError(f"{path}: empty file (expected a header line with Name, 'x0_ 1', …)")
    return table(text, str(path))


# ---------------------------------------------------------------------------------------------
# The user's patients: a patients file (docs/patients.md)

#: PID gains (U/min per mg/dL, per mg/dL·min, per mg/dL) of PID and PID-MA: <= 0, as the 30's
GAIN_COLUMNS = ("pid_kp", "pid_ki", "pid_kd", "pid_ma_kp", "pid_ma_ki", "pid_ma_kd")
#: simglucose's spelling of the 13 initial-state columns
X0_COLUMNS = tuple(f"x0_{i:2d}" for i in range(1, N_STATES + 1))
#: columns a patients file must have: the name, the initial states, what the model reads and
#: the basal rate's u2ss
FILE_REQUIRED = ("Name", *X0_COLUMNS, *PARAM_NAMES, "u2ss")
#: the other columns of simglucose's table (read and checked as numbers, not used by the model)
#: and the clinical ones of the paper's table
FILE_OPTIONAL = (
    "i",
    "EGPb",
    "Gb",
    "Ipb",
    "m5",
    "CL",
    "HEb",
    "Ilb",
    "Gpb",
    "Gtb",
    "Rdb",
    "PCRb",
    "dosekempt",
    "isc1ss",
    "isc2ss",
    "patient_history",
    "CR",
    "CF",
    "age",
    "TDI",
    "group",
    *GAIN_COLUMNS,
)
_NOT_NUMBERS = ("Name", "group", "patient_history", "i")
_OPTIONAL_NUMBERS = ("CR", "CF", "age", "TDI", *GAIN_COLUMNS)
#: parameters that must lie in (0, 1): fractions of the gut model and bioavailability
_FRACTIONS = ("b", "d", "f")
#: steady-state tolerance: |dx_i/dt| at x0 under the basal rate <= this · max(|x0_i|, 1) per
#: minute for every state (simglucose's own 30 rows hold to 5e-12; 1e-6 is 0.14 % a day)
STEADY_TOLERANCE = 1e-6
#: basal share of the total daily insulin for the CR/CF rule where a file gives neither CR/CF
#: nor TDI (the 30: 0.21-0.78, mean 0.50)
BASAL_SHARE = 0.5
_STATE_NAMES = ("Qsto1", "Qsto2", "Qgut", "Gp", "Gt", "Ip", "X", "I'", "XL", "Il", "Isc1", "Isc2", "Gs")


class PatientFileError(ValueError):
    """A patients file that cannot be used; the message names the file, line and column."""


def clinical_rule(basal: float, tdi: float | None = None) -> tuple[float, float, float]:
    """(CR g/U, CF mg/dL/U, TDI U/day) where a file gives no CR/CF: the 500 and 1800 rules
    of the paper's table (CR = 500/TDI, CF = 1800/TDI), with TDI = basal·1440/:data:`BASAL_SHARE`
    when the file gives no TDI either (basal in U/min)."""
    tdi = basal * 1440.0 / BASAL_SHARE if tdi is None else tdi
    return 500.0 / tdi, 1800.0 / tdi, tdi


def steady_state_residual(params: dict[str, float], x0: tuple[float, ...]) -> np.ndarray:
    """|dx/dt| (per minute) of the 13 states at ``x0`` with no carbohydrate and the basal rate
    u2ss·BW/6000 U/min, relative to max(|x0_i|, 1)."""
    p = torch.tensor([[params[k]] for k in PARAM_NAMES], dtype=torch.float64)
    x = torch.tensor([[v] for v in x0], dtype=torch.float64)
    zero = torch.zeros(1, dtype=torch.float64)
    basal = torch.tensor([params["u2ss"] * params["BW"] / 6000.0], dtype=torch.float64)
    dx = torch.cat(derivatives(tuple(x), zero, basal, zero, tuple(p))).numpy()
    return np.abs(dx) / np.maximum(np.abs(np.asarray(x0)), 1.0)


def parse_patients(text: str, source: str = "patients file") -> dict[str, Patient]:
    """The patients of a patients file's CSV ``text`` (docs/patients.md), checked: columns
    (missing, unknown), every number finite, positive where the model needs it (x0 >= 0),
    b, d, f in (0, 1), names unique, not one of the 30 nor a group word, a known age group,
    and the steady state at x0 (:data:`STEADY_TOLERANCE`). Raises :class:`PatientFileError`
    naming the line and column of the first problem."""
    rows = list(csv.reader(io.StringIO(text)))
    if not rows or not any(cell.strip() for cell in rows[0]):
        raise PatientFileError(
            f"{source}: empty file (expected a header line with {FILE_REQUIRED[0]}, {FILE_REQUIRED[1]!r}, …)"
        )
    header = rows[0]
    if header[0] != "Name":
        raise PatientFileError(f"{source}: line 1: the first column must be Name (found {header[0]!r})")
    known = set(FILE_REQUIRED) | set(FILE_OPTIONAL)
    for col in header:
        if col not in known:
            close = [k for k in known if k.replace(" ", "").lower() == col.replace(" ", "").lower()]
            hint = f" (simglucose spells it {close[0]!r})" if close else ""
            raise PatientFileError(
                f"{source}: line 1: unknown column {col!r}{hint}; the columns "
                "are simglucose's vpatient_params.csv plus CR, CF, age, TDI, group "
                "(docs/patients.md)"
            )
    if len(set(header)) != len(header):
        dup = next(c for c in header if header.count(c) > 1)
        raise PatientFileError(f"{source}: line 1: column {dup!r} appears twice")
    missing = [c for c in FILE_REQUIRED if c not in header]
    if missing:
        raise PatientFileError(f"{source}: line 1: missing column(s) {', '.join(map(repr, missing))}")
    builtin = _builtin()
    out: dict[str, Patient] = {}
    for line, cells in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in cells):
            continue
        if len(cells) != len(header):
            raise PatientFileError(f"{source}: line {line}: {len(cells)} values for {len(header)} columns")
        row = dict(zip(header, cells))
        name = row["Name"].strip()

        def bad(col: str, why: str) -> PatientFileError:
            return PatientFileError(f"{source}: line {line} ({name or 'no name'}), column {col!r}: {why}")

        if not name or "," in name or name != row["Name"]:
            raise bad("Name", f"{row['Name']!r} is not a name (no commas, no surrounding spaces)")
        if name in builtin:
            raise bad("Name", f"{name!r} is one of simglucose's 30 patients; give it a new name")
        if name in ("all", *GROUPS, *SPLITS):
            raise bad("Name", f"{name!r} is a group word (all, {', '.join(GROUPS + SPLITS)})")
        if name in out:
            raise bad("Name", f"{name!r} appears twice in the file")
        values: dict[str, float] = {}
        for col in header:
            if col in _NOT_NUMBERS or (col in _OPTIONAL_NUMBERS and not row[col].strip()):
                continue
            try:
                values[col] = finite_float(row[col])
            except ValueError as exc:
                raise bad(col, str(exc)) from None
        for col, v in values.items():
            if col in X0_COLUMNS:
                if v < 0:
                    raise bad(col, f"{v} < 0: an initial state is an amount or concentration (>= 0)")
            elif col in GAIN_COLUMNS:
                if v > 0:
                    raise bad(col, f"{v} > 0: PID gains act on e = setpoint - CGM and are <= 0")
            elif col in _FRACTIONS:
                if not 0 < v < 1:
                    raise bad(col, f"{v} is not in (0, 1)")
            elif v <= 0:
                raise bad(col, f"{v} <= 0: the model needs it positive")
        group = row.get("group", "").strip() or name.split("#")[0]
        if group not in GROUPS:
            raise bad(
                "group" if "group" in row else "Name",
                f"age group {group!r} is not one of {', '.join(GROUPS)} (the meal model and "
                "the population context need it: add a group column)",
            )
        params = {k: v for k, v in values.items() if k not in X0_COLUMNS and k not in _OPTIONAL_NUMBERS}
        init = tuple(values[c] for c in X0_COLUMNS)
        basal = params["u2ss"] * params["BW"] / 6000.0
        if ("CR" in values) != ("CF" in values):
            raise bad(
                "CR" if "CR" not in values else "CF", "give both CR and CF, or neither (the 500/1800 rule)"
            )
        cr, cf, tdi = clinical_rule(basal, values.get("TDI"))
        cr, cf = values.get("CR", cr), values.get("CF", cf)
        if "age" in values:
            age = values["age"]
        else:
            age = age_height(Patient(name, params, init, cr, cf, 0.0, tdi, group))[0]
        residual = steady_state_residual(params, init)
        worst = int(np.argmax(residual))
        if not residual[worst] <= STEADY_TOLERANCE:
            raise bad(
                X0_COLUMNS[worst],
                f"x0 is not a steady state under the basal rate u2ss·BW/6000 = {basal:.5g} U/min: "
                f"d{_STATE_NAMES[worst]}/dt = {residual[worst] * max(abs(init[worst]), 1.0):.3g} "
                f"per minute at x0 (tolerance {STEADY_TOLERANCE:g}·max(|x0|, 1)); "
                "`glucorl cohort steady` solves x0 for the other parameters",
            )

        def gains(cols: tuple[str, ...]) -> tuple[float, float, float] | None:
            given = [c in values for c in cols]
            if any(given) and not all(given):
                raise bad(cols[given.index(False)], f"give all of {', '.join(cols)} or none")
            return tuple(values[c] for c in cols) if all(given) else None

        out[name] = Patient(
            name,
            params,
            init,
            cr,
            cf,
            age,
            tdi,
            group,
            source,
            gains(GAIN_COLUMNS[:3]),
            gains(GAIN_COLUMNS[3:]),
        )
    if not out:
        raise PatientFileError(f"{source}: no patient rows under the header")
    return out


@lru_cache(maxsize=1)
def _stored_starts() -> dict[str, StoredStart]:
    states = {
        r["patient"]: tuple(float(r[f"x{i}"]) for i in range(N_STATES))
        for r in _read_csv("authors_warmup_state.csv")
    }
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
