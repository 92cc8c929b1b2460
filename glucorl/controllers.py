"""Clinical baselines as batched controllers (protocol §5).

A controller decides for every row of a :class:`~glucorl.simulation.simulator.Simulator` at
once: ``act(sim)`` returns insulin (U/min) of shape [B], held over the next control step.
It reads what a real controller could know: the last step's mean CGM (mg/dL), the
carbohydrate the patient reported (``sim.last("meal")``, g/min put on the plate in the last
step, the authors' "CHO"), announced meals (``sim.upcoming_meals()``), and the patient's
clinical parameters. ``reset(sim, rows)`` clears the state of rows that start afresh.
The RL policies implement the same two methods.

Random parts (the paper's carb-count errors and missed boluses) come from a counter-based
generator keyed by (rollout seed, minute), so a row's result never depends on the rest of
its batch.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from importlib import resources

import numpy as np
import torch
from torch import Tensor

from glucorl.patients import Patient
from glucorl.simulation.simulator import Simulator

TARGET = 140.0  # mg/dL, correction target of the bolus rules
COOLDOWN = 180  # minutes between corrections
BB_STREAM = 0x5EED_BB  # keys of the counter-based streams
#: the paper's clinical baselines (protocol §5), in the order of its tables
BASELINES = ("bb", "pid", "pidma")
#: the baselines a trained policy is tested beside, on its own test seeds
REFERENCES = ("pid", "bb")
CONTROLLERS = ("basal", "bb", "bb-noisy", "pid", "pid-tuning", "pidma", "pidma-tuning")
#: one line per baseline: what it does (written into every result's settings and caption)
DESCRIPTIONS = {
    "basal": "constant basal rate u2ss·BW/6000",
    "bb": "ideal basal-bolus: basal + (carbs/CR + correction)/5 for the previous step's carbs; "
    "positive correction at most once per 180 min, bolus floored at 0",
    "bb-noisy": "basal-bolus as the authors' released script: relative carb error N(0, 0.2), "
    "5% missed boluses",
    "pid": "PID on CGM, setpoint 140 mg/dL, basal added, appendix gains, floored at 0",
    "pid-tuning": "PID on CGM, setpoint 120 mg/dL, no basal term (the gains' tuning form)",
    "pidma": "PID (setpoint 140, basal added, PID-MA gains) + bolus announced 5 min ahead: "
    "carbs/CR + (CGM-140)/CF, correction only >180 min after the last meal bolus, "
    "total floored at 0",
    "pidma-tuning": "PID (setpoint 120, no basal, PID-MA gains) + the BB bolus rule for the "
    "announced meal (PID-MA before the protocol fix)",
}


@dataclass(frozen=True)
class PIDForm:
    """The shape of the PID law: its setpoint (mg/dL), whether the basal rate is added, and
    whether the previous error starts at 0 after a reset (the authors' ``pid.py``: the first
    step's derivative term is kd·e) or the first step has no derivative term."""

    setpoint: float
    add_basal: bool
    prev_error_zero: bool


PAPER_PID = PIDForm(140.0, True, True)  #: what ran for the paper's test table (protocol §5)
TUNING_PID = PIDForm(120.0, False, False)  #: the tuning form, as glucorl ran it before the fix


@cache
def _gains(file: str) -> dict[str, tuple[float, float, float]]:
    with resources.files("glucorl.data").joinpath(file).open(newline="") as fh:
        return {r["patient"]: (float(r["kp"]), float(r["ki"]), float(r["kd"])) for r in csv.DictReader(fh)}


#: where the PID law of each controller family finds a patient's gains (kp, ki, kd): the
#: :class:`~glucorl.patients.Patient` field (a patients file's gain columns, or a gains file
#: merged into the patients table of the command line), else the packaged table of simglucose's 30
GAIN_SOURCES = {"pid": ("pid", "pid_gains.csv", "PID"), "pidma": ("pid_ma", "pid_ma_gains.csv", "PID-MA")}


class MissingGainsError(ValueError):
    """A patient of a patients file without PID (or PID-MA) gains."""


def patient_gains(patients: Sequence[Patient], kind: str = "pid") -> list[tuple[float, float, float]]:
    """The (kp, ki, kd) of every patient (a row of a :class:`~glucorl.patients.PatientTable`) for the PID law of ``kind`` ("pid" or "pidma", see
    :data:`GAIN_SOURCES`): the patient's own gains (``Patient.pid`` / ``Patient.pid_ma``)
    when set, else the paper's (``data/pid_gains.csv`` / ``pid_ma_gains.csv``, the 30).
    :class:`MissingGainsError` (one line, naming the patients and how to tune them) when a
    patient has neither."""
    if kind not in GAIN_SOURCES:
        raise ValueError(f"unknown gains kind {kind!r}; valid: {', '.join(GAIN_SOURCES)}")
    field, file, label = GAIN_SOURCES[kind]
    table = _gains(file)
    out: list[tuple[float, float, float]] = []
    missing: dict[str, str] = {}  # name: its patients file
    for p in patients:
        given = getattr(p, field)
        gains = tuple(given) if given is not None else table.get(p.name)
        if gains is None:
            missing.setdefault(p.name, p.source)
            continue
        out.append(gains)
    if missing:
        shown = list(missing)
        listed = ", ".join(shown[:5]) + (f" and {len(shown) - 5} more" if len(shown) > 5 else "")
        source = next(iter(missing.values())) or "F"
        raise MissingGainsError(
            f"no {label} gains for {listed}: tune them with `glucorl tune pid --patients-file "
            f"{source} --out gains.csv` and pass --pid-gains gains.csv"
        )
    return out


def _splitmix(x: np.ndarray) -> np.ndarray:
    x = (x + np.uint64(0x9E3779B97F4A7C15)).astype(np.uint64)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def counter_uniform(seeds: np.ndarray, minute: np.ndarray, stream: int) -> np.ndarray:
    """Uniforms in (0, 1) that depend only on (seed, minute, stream), vectorised."""
    with np.errstate(over="ignore"):
        key = _splitmix(np.asarray(seeds, dtype=np.uint64) ^ _splitmix(np.uint64(stream)))
        bits = _splitmix(key ^ np.asarray(minute, dtype=np.uint64) * np.uint64(0xD1B54A32D192ED03))
    return ((bits >> np.uint64(11)).astype(np.float64) + 0.5) / float(1 << 53)


class _BolusRule:
    """What both bolus rules hold per row: CR (g/U), CF (mg/dL per U) and the minute of the
    event their 180-minute cooldown counts from (``last``; far in the past after a reset)."""

    def __init__(self, sim: Simulator):
        info = sim.patients
        self.cr = torch.tensor([p.cr for p in info], dtype=sim.dtype, device=sim.device)
        self.cf = torch.tensor([p.cf for p in info], dtype=sim.dtype, device=sim.device)
        self.last = torch.full((len(sim),), -(10**9), dtype=torch.int64, device=sim.device)

    def reset(self, rows: Tensor | None = None) -> None:
        if rows is None:
            self.last.fill_(-(10**9))
        else:
            self.last[rows] = -(10**9)


class BolusCalculator(_BolusRule):
    """The BB bolus rule of protocol §5 for a batch: carbs/CR plus a correction, +(CGM−140)/CF
    above 140 mg/dL when no positive correction was given in the past 180 minutes (``last``:
    the last positive correction), and −(140−CGM)/CF below it. A bolus is never negative (a
    pump cannot take insulin back). (PID-MA and RL-MA use :class:`AnnouncedBolus`; PID-MA
    before the protocol fix used this rule, which the ``pidma-tuning`` variant keeps.)"""

    def __call__(self, carbs: Tensor, cgm: Tensor, t: Tensor, give: Tensor) -> Tensor:
        """Bolus (U) for ``carbs`` (g) at CGM (mg/dL) and time ``t`` (min), for rows where
        ``give`` (bool) is set; zero elsewhere. Records positive corrections."""
        high = (cgm > TARGET) & (t - self.last >= COOLDOWN)
        corr = torch.where(
            high,
            (cgm - TARGET) / self.cf,
            torch.where(cgm < TARGET, -(TARGET - cgm) / self.cf, torch.zeros_like(cgm)),
        )
        bolus = torch.clamp(carbs / self.cr + corr, min=0.0)
        self.last = torch.where(give & high, t, self.last)
        return torch.where(give, bolus, torch.zeros_like(bolus))


class AnnouncedBolus(_BolusRule):
    """The authors' announced-meal bolus of PID-MA and RL-MA (protocol §5), for a batch:
    carbs/CR + (CGM − 140)/CF, the correction (either sign) only when more than 180 minutes
    have passed since the last meal bolus (``last``); every meal bolus restarts that timer and
    the first meal may correct. The bolus is not floored: a negative one lowers the total
    rate, which the controller floors at 0 (as the pump did)."""

    def __call__(self, carbs: Tensor, cgm: Tensor, t: Tensor) -> Tensor:
        """Bolus (U, any sign) for the announced ``carbs`` (g) at CGM (mg/dL) and time ``t``
        (min, the start of the step); zero where no meal is announced."""
        give = carbs > 0
        correct = give & (t - self.last > COOLDOWN)
        bolus = carbs / self.cr + torch.where(correct, (cgm - TARGET) / self.cf, torch.zeros_like(cgm))
        self.last = torch.where(give, t, self.last)
        return torch.where(give, bolus, torch.zeros_like(bolus))


class BasalController:
    """Constant insulin: the patient's basal rate u2ss·BW/6000, or ``rate`` (U/min)."""

    name = "basal"

    def __init__(self, sim: Simulator, rate: float | None = None):
        self.rate = sim.basal.clone() if rate is None else torch.full_like(sim.basal, rate)

    def reset(self, sim: Simulator, rows: Tensor | None = None) -> None:
        pass

    def act(self, sim: Simulator) -> Tensor:
        return self.rate


class BBController:
    """Basal-bolus (protocol §5): basal plus, for the carbs reported in the previous step, the BB
    bolus spread over the next step. ``carb_error_sd`` (relative, N(0, sd)) and
    ``miss_prob`` reproduce the authors' released script (0.2 and 0.05, method ``bb-noisy``);
    0 and 0 is the ideal BB of the paper's table (``bb``)."""

    def __init__(self, sim: Simulator, carb_error_sd: float = 0.0, miss_prob: float = 0.0):
        self.name = "bb-noisy" if (carb_error_sd or miss_prob) else "bb"
        self.carb_error_sd, self.miss_prob = carb_error_sd, miss_prob
        self.calc = BolusCalculator(sim)

    def reset(self, sim: Simulator, rows: Tensor | None = None) -> None:
        self.calc.reset(rows)

    def act(self, sim: Simulator) -> Tensor:
        M = sim.config.control_minutes
        carbs = sim.last("meal") * M
        give = carbs > 0
        if self.carb_error_sd or self.miss_prob:
            seeds, minute = sim.seeds, sim.t.cpu().numpy()
            u1 = counter_uniform(seeds, minute, BB_STREAM)
            u2 = counter_uniform(seeds, minute, BB_STREAM + 1)
            u3 = counter_uniform(seeds, minute, BB_STREAM + 2)
            z = np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)
            err = torch.as_tensor(z * self.carb_error_sd, dtype=sim.dtype, device=sim.device)
            carbs = torch.clamp(carbs * (1.0 + err), min=0.0)
            give = give & torch.as_tensor(u3 >= self.miss_prob, device=sim.device)
        bolus = self.calc(carbs, sim.last("cgm"), sim.t, give)
        return sim.basal + bolus / M


class PIDController:
    """PID on CGM (protocol §5): u = basal + kp·e + ki·Σe + kd·(e_t − e_{t−1}), e = 140 − CGM
    (mg/dL), the paper's per-patient (negative) gains, insulin = max(0, u) U/min. Σe is a
    sum over control steps; the previous error starts at 0 (the authors' reset), so the first
    step's derivative term is kd·e. ``form=TUNING_PID`` is the form the gains were tuned with
    (setpoint 120 mg/dL, no basal term; no derivative at the first step, as glucorl ran it
    before the protocol fix), method ``pid-tuning``."""

    gains_kind = "pid"  #: which gains the law reads (:func:`patient_gains`)

    def __init__(self, sim: Simulator, form: PIDForm = PAPER_PID, gains=None):
        """``gains``: (kp, ki, kd) per row, [B, 3] (e.g. the candidates of a grid search);
        default: each row's patient's gains (:func:`patient_gains`)."""
        if gains is None:
            gains = patient_gains(sim.patients, self.gains_kind)
        g = torch.as_tensor(gains, dtype=sim.dtype).to(sim.device).reshape(-1, 3)
        if len(g) != len(sim):
            raise ValueError(f"{len(g)} gain triples for {len(sim)} rows")
        self.kp, self.ki, self.kd = g.T
        self.form = form
        self.offset = sim.basal.clone() if form.add_basal else torch.zeros_like(sim.basal)
        self.integral = torch.zeros(len(sim), dtype=sim.dtype, device=sim.device)
        self.prev = torch.full(
            (len(sim),), 0.0 if form.prev_error_zero else float("nan"), dtype=sim.dtype, device=sim.device
        )
        self.name = "pid" if form == PAPER_PID else "pid-tuning" if form == TUNING_PID else "pid-custom"

    def reset(self, sim: Simulator, rows: Tensor | None = None) -> None:
        rows = slice(None) if rows is None else rows
        self.integral[rows] = 0.0
        self.prev[rows] = 0.0 if self.form.prev_error_zero else float("nan")

    def pid(self, sim: Simulator) -> Tensor:
        """u (U/min, not floored) for the latest CGM; advances the integral and the error."""
        e = self.form.setpoint - sim.last("cgm")
        self.integral = self.integral + e
        de = torch.where(torch.isnan(self.prev), torch.zeros_like(e), e - self.prev)
        self.prev = e
        return self.offset + self.kp * e + self.ki * self.integral + self.kd * de

    def act(self, sim: Simulator) -> Tensor:
        return torch.clamp(self.pid(sim), min=0.0)


class PIDMAController(PIDController):
    """PID-MA (protocol §5): the PID law (gains of pid_ma_gains.csv) plus a meal announced 5
    minutes ahead: in the step that ends at the meal's start (start rounded up to the step),
    :class:`AnnouncedBolus` for the whole meal is added at bolus/step-length U/min, and the
    total rate is floored at 0. ``pidma-tuning`` is the form before the protocol fix: the
    tuning PID form (floored at 0) plus the BB rule of :class:`BolusCalculator`."""

    gains_kind = "pidma"

    def __init__(self, sim: Simulator, form: PIDForm = PAPER_PID, bolus_rule: str = "announced", gains=None):
        super().__init__(sim, form, gains)
        if bolus_rule not in ("announced", "bb"):
            raise ValueError(f"unknown bolus rule {bolus_rule!r}; valid: announced, bb")
        self.bolus_rule = bolus_rule
        self.calc = AnnouncedBolus(sim) if bolus_rule == "announced" else BolusCalculator(sim)
        paper = form == PAPER_PID and bolus_rule == "announced"
        tuning = form == TUNING_PID and bolus_rule == "bb"
        self.name = "pidma" if paper else "pidma-tuning" if tuning else "pidma-custom"

    def reset(self, sim: Simulator, rows: Tensor | None = None) -> None:
        super().reset(sim, rows)
        self.calc.reset(rows)

    def act(self, sim: Simulator) -> Tensor:
        carbs = sim.upcoming_meals()
        M = sim.config.control_minutes
        if self.bolus_rule == "announced":
            bolus = self.calc(carbs, sim.last("cgm"), sim.t)
            return torch.clamp(self.pid(sim) + bolus / M, min=0.0)
        bolus = self.calc(carbs, sim.last("cgm"), sim.t, carbs > 0)
        return torch.clamp(self.pid(sim), min=0.0) + bolus / M


def make_controller(name: str, sim: Simulator, *, carb_error_sd: float = 0.2, miss_prob: float = 0.05):
    """A baseline by name (protocol §5): basal; bb (ideal, the paper's table); bb-noisy (the
    authors' released BB script: relative carb error N(0, ``carb_error_sd``) and a
    ``miss_prob`` chance of a missed bolus); pid and pidma (as run for the test table);
    pid-tuning and pidma-tuning (setpoint 120, no basal term: the form the gains were tuned
    with; pidma-tuning with the BB bolus rule, i.e. PID-MA before the protocol fix)."""
    if name == "basal":
        return BasalController(sim)
    if name == "bb":
        return BBController(sim)
    if name == "bb-noisy":
        return BBController(sim, carb_error_sd, miss_prob)
    if name == "pid":
        return PIDController(sim)
    if name == "pid-tuning":
        return PIDController(sim, TUNING_PID)
    if name == "pidma":
        return PIDMAController(sim)
    if name == "pidma-tuning":
        return PIDMAController(sim, TUNING_PID, bolus_rule="bb")
    raise ValueError(f"unknown controller {name!r}; valid: {', '.join(CONTROLLERS)}")
