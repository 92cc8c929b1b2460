"""Clinical baselines as batched controllers (SPEC §5).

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
from importlib import resources

import numpy as np
import torch
from torch import Tensor

from glucorl import patients as patient_table
from glucorl.simulation.simulator import Simulator

TARGET = 140.0          # mg/dL, correction target of the BB rule
COOLDOWN = 180          # minutes without a second positive correction
SETPOINT = 120.0        # mg/dL, PID
BB_STREAM = 0x5EED_BB   # keys of the counter-based streams
CONTROLLERS = ("basal", "bb", "bb-ideal", "pid", "pidma")


def _gains(file: str) -> dict[str, tuple[float, float, float]]:
    with resources.files("glucorl.data").joinpath(file).open(newline="") as fh:
        return {r["patient"]: (float(r["kp"]), float(r["ki"]), float(r["kd"]))
                for r in csv.DictReader(fh)}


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


class BolusCalculator:
    """The BB bolus rule of SPEC §5 for a batch: carbs/CR plus a correction, +(CGM−140)/CF
    above 140 mg/dL when no positive correction was given in the past 180 minutes, and
    −(140−CGM)/CF below it. A bolus is never negative (a pump cannot take insulin back)."""

    def __init__(self, sim: Simulator):
        info = [patient_table.get(n) for n in sim.names]
        self.cr = torch.tensor([p.cr for p in info], dtype=sim.dtype, device=sim.device)
        self.cf = torch.tensor([p.cf for p in info], dtype=sim.dtype, device=sim.device)
        self.last_correction = torch.full((len(sim),), -10**9, dtype=torch.int64, device=sim.device)

    def reset(self, rows: Tensor | None = None) -> None:
        if rows is None:
            self.last_correction.fill_(-10**9)
        else:
            self.last_correction[rows] = -10**9

    def __call__(self, carbs: Tensor, cgm: Tensor, t: Tensor, give: Tensor) -> Tensor:
        """Bolus (U) for ``carbs`` (g) at CGM (mg/dL) and time ``t`` (min), for rows where
        ``give`` (bool) is set; zero elsewhere. Records positive corrections."""
        high = (cgm > TARGET) & (t - self.last_correction >= COOLDOWN)
        corr = torch.where(high, (cgm - TARGET) / self.cf,
                           torch.where(cgm < TARGET, -(TARGET - cgm) / self.cf, torch.zeros_like(cgm)))
        bolus = torch.clamp(carbs / self.cr + corr, min=0.0)
        self.last_correction = torch.where(give & high, t, self.last_correction)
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
    """Basal-bolus (SPEC §5): basal plus, for the carbs reported in the previous step, the BB
    bolus spread over the next step. ``carb_error_sd`` (relative, N(0, sd)) and
    ``miss_prob`` reproduce the authors' run (0.2 and 0.05); 0 and 0 is the ideal BB."""

    def __init__(self, sim: Simulator, carb_error_sd: float = 0.0, miss_prob: float = 0.0):
        self.name = "bb" if (carb_error_sd or miss_prob) else "bb-ideal"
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
    """PID on CGM (SPEC §5): u = kp·e + ki·Σe + kd·(e_t − e_{t−1}), e = 120 − CGM (mg/dL),
    per-patient (negative) gains of the paper, insulin = max(0, u) U/min. Σe is a sum over
    control steps; the first step of a rollout has no derivative term."""

    name = "pid"
    gains_file = "pid_gains.csv"

    def __init__(self, sim: Simulator):
        table = _gains(self.gains_file)
        g = torch.tensor([table[n] for n in sim.names], dtype=sim.dtype, device=sim.device)
        self.kp, self.ki, self.kd = g.T
        self.integral = torch.zeros(len(sim), dtype=sim.dtype, device=sim.device)
        self.prev = torch.full((len(sim),), float("nan"), dtype=sim.dtype, device=sim.device)

    def reset(self, sim: Simulator, rows: Tensor | None = None) -> None:
        rows = slice(None) if rows is None else rows
        self.integral[rows] = 0.0
        self.prev[rows] = float("nan")

    def pid(self, sim: Simulator) -> Tensor:
        e = SETPOINT - sim.last("cgm")
        self.integral = self.integral + e
        de = torch.where(torch.isnan(self.prev), torch.zeros_like(e), e - self.prev)
        self.prev = e
        return torch.clamp(self.kp * e + self.ki * self.integral + self.kd * de, min=0.0)

    def act(self, sim: Simulator) -> Tensor:
        return self.pid(sim)


class PIDMAController(PIDController):
    """PID-MA (SPEC §5): the PID (gains of pid_ma_gains.csv) sets the basal; a meal is
    announced 5 minutes ahead, and in the step that ends at its start (start rounded up to
    the step), the BB bolus for the whole meal is added at bolus/step-length U/min."""

    name = "pidma"
    gains_file = "pid_ma_gains.csv"

    def __init__(self, sim: Simulator):
        super().__init__(sim)
        self.calc = BolusCalculator(sim)

    def reset(self, sim: Simulator, rows: Tensor | None = None) -> None:
        super().reset(sim, rows)
        self.calc.reset(rows)

    def act(self, sim: Simulator) -> Tensor:
        carbs = sim.upcoming_meals()
        bolus = self.calc(carbs, sim.last("cgm"), sim.t, carbs > 0)
        return self.pid(sim) + bolus / sim.config.control_minutes


def make_controller(name: str, sim: Simulator, *, carb_error_sd: float = 0.2,
                    miss_prob: float = 0.05):
    """A baseline by name: basal, bb (the authors' run, with carb errors and missed boluses),
    bb-ideal, pid, pidma."""
    if name == "basal":
        return BasalController(sim)
    if name == "bb":
        return BBController(sim, carb_error_sd, miss_prob)
    if name == "bb-ideal":
        return BBController(sim)
    if name == "pid":
        return PIDController(sim)
    if name == "pidma":
        return PIDMAController(sim)
    raise ValueError(f"unknown controller {name!r}; valid: {', '.join(CONTROLLERS)}")
