"""A batch of simulated rollouts: patients, seeds and rollouts are rows of one tensor.

``Simulator`` steps every row together in control steps of ``control_minutes`` simulator
minutes (5 in the paper). Within a step, insulin (U/min) is given per row, held over the
step or given per minute; meals come from each row's schedule; the CGM reads every
``sample_time`` minutes and holds in between. A step returns the per-step means of BG (true
subcutaneous glucose Gsub, mg/dL), CGM (mg/dL), CHO (g/min) and insulin (U/min), and the
per-minute values. The last ``history`` steps of those means are kept per row (the RL
observation window). Rows keep their own clocks: any row can be reset with a new seed while
the others go on.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, fields
from functools import lru_cache
from typing import NamedTuple, Protocol

import numpy as np
import torch
from torch import Tensor

from glucorl.simulation import kernel, model
from glucorl.simulation.meals import (
    MealPlan,
    draw_days,
    meal_rng,
    paper_slots,
    parse_meal_table,
    predictable_slots,
    simglucose_random_scenario,
    table_days,
)
from glucorl.simulation.model import PARAM_NAMES, STORED_START_MINUTE, PatientRow, StoredStart
from glucorl.simulation.sensor import NoiseStream, TiledNoise, get_pump, get_sensor
from glucorl.validation import check, ints

HISTORY_KEYS = ("bg", "cgm", "cho", "insulin", "meal")
#: meal sources; ``predictable:H`` and ``predictable-kg:H`` take a meal-time SD of H hours
MEAL_SOURCES = ("paper", "paper-real-age", "predictable:H", "predictable-kg:H", "simglucose", "none", "file")


def parse_meals(source: str) -> tuple[str, float | None]:
    """(kind, meal-time SD in hours or None) of a meal source name; ValueError if unknown.
    ``predictable:0.1`` is the paper's predictable schedule with an SD of 0.1 h (6 min),
    ``predictable-kg:1`` the same with per-kg amounts."""
    kind, colon, sd = str(source).partition(":")
    if kind in ("predictable", "predictable-kg") and colon:
        try:
            value = float(sd)
        except ValueError:
            value = float("nan")
        if not (value >= 0 and math.isfinite(value)):
            raise ValueError(
                f"invalid meals={source!r}: the meal-time SD after ':' must be a "
                f"number of hours >= 0, e.g. {kind}:0.1"
            )
        return kind, value
    if kind in ("paper", "paper-real-age", "simglucose", "none", "file") and not colon:
        return kind, None
    raise ValueError(
        f"invalid meals={source!r}; valid: {', '.join(MEAL_SOURCES)} "
        f"(e.g. predictable:0.1, predictable:1, predictable:10)"
    )


@dataclass(frozen=True)
class SimConfig:
    """Settings of the simulator (units: minutes, mg/dL, U/min, g)."""

    sensor: str = "dexcom"  #: see glucorl.simulation.sensor.get_sensor
    dbar_units: str = "mg"  #: "mg" (simglucose 0.2.11) or "paper" (authors' code)
    substeps: int = 3  #: RK4 steps per simulator minute (3 meets 0.01 mg/dL)
    control_minutes: int = 5  #: simulator minutes per control step
    meals: str = "paper"  #: meal schedule, one of MEAL_SOURCES
    dtype: str = "float64"  #: "float64" or "float32"
    device: str = "cpu"  #: "cpu" or "cuda[:k]"
    backend: str = "auto"  #: "auto" (C kernel on CPU, torch elsewhere), "kernel", "torch"
    pump: str = "insulet"  #: pump limits (simglucose's table)
    history: int = 48  #: control steps of history kept per row
    #: the CSV text of the user's patients file ("": simglucose's 30 only), carried with the
    #: settings so Ray workers and checkpoints know its patients (docs/patients.md); the
    #: simulator itself is handed its patients' rows and never reads it
    cohort: str = field(default="", repr=False)
    #: the CSV text of the user's meals file when ``meals="file"`` (docs/patients.md)
    meal_table: str = field(default="", repr=False)

    def __post_init__(self) -> None:
        check(
            self,
            {
                "dbar_units": (self.dbar_units in ("mg", "paper"), "mg, paper"),
                "dtype": (self.dtype in ("float64", "float32"), "float64, float32"),
                "backend": (self.backend in ("auto", "kernel", "torch"), "auto, kernel, torch"),
                **ints(self, 1, "substeps", "control_minutes", "history"),
            },
        )
        parse_meals(self.meals)
        if (self.meals == "file") != bool(self.meal_table):
            raise ValueError(
                "meals='file' takes the meals file's CSV text in meal_table (and only it)"
                if self.meal_table
                else "meals='file' needs the meals file's text in meal_table"
            )
        if self.meal_table:
            parse_meal_table(self.meal_table)
        get_sensor(self.sensor)
        get_pump(self.pump)

    @classmethod
    def from_dict(cls, values: dict) -> SimConfig:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"unknown simulator setting(s) {unknown}; valid: {sorted(names)}")
        return cls(**values)

    @property
    def torch_dtype(self) -> torch.dtype:
        return torch.float64 if self.dtype == "float64" else torch.float32

    @property
    def dbar_scale(self) -> float:
        """Factor of last_foodtaken (g) in Dbar (protocol §2): 1000 (mg) or 1 (the paper's code)."""
        return 1000.0 if self.dbar_units == "mg" else 1.0


class StepResult(NamedTuple):
    """What one control step returns; [B] are per-step means, [B, M] per-minute values."""

    bg: Tensor  #: [B] mean Gsub (mg/dL)
    cgm: Tensor  #: [B] mean CGM (mg/dL)
    cho: Tensor  #: [B] mean carbohydrate eaten (g/min), the model's input
    insulin: Tensor  #: [B] mean insulin delivered (U/min)
    meal: Tensor  #: [B] mean carbohydrate put on the plate (g/min): the scenario's CHO
    bg_minutes: Tensor  #: [B, M]
    cgm_minutes: Tensor  #: [B, M]
    cho_minutes: Tensor  #: [B, M]
    insulin_minutes: Tensor  #: [B, M]


class Controller(Protocol):
    """What the simulator's loop needs of a controller (glucorl.controllers implements it)."""

    def act(self, sim: Simulator) -> Tensor:
        """Insulin (U/min) for every row, [B], held over the next control step."""
        ...


def meal_spread(source: str) -> int:
    """Minutes over which a meal of ``source`` goes on the plate: 5 in the paper's
    environment (a meals file's too), 1 for simglucose's scenario."""
    return 1 if source in ("none", "simglucose") else 5


def meal_lists(
    source: str, patients: Sequence[PatientRow], seeds: Sequence[int], days: int, table: str = ""
) -> list[list[tuple[int, float]]]:
    """Meals (start minute, grams) of every row (``patients``: one row each) for ``days`` days
    from a named source (``file``: the meals file's CSV ``table``), sorted by minute. Rows of
    the same (patient, seed) share one list object, drawn once (lists are never modified in
    place)."""
    if source == "none":
        return [[] for _ in patients]
    kind, sd = parse_meals(source)
    rows = parse_meal_table(table) if kind == "file" else []
    drawn: dict[tuple[str, int], list[tuple[int, float]]] = {}

    def draw(p: PatientRow, seed: int) -> list[tuple[int, float]]:
        if kind == "simglucose":
            return simglucose_random_scenario(seed, days)
        if kind == "file":
            return table_days(meal_rng(seed), rows, days)
        if sd is not None:
            amounts = "per-kg" if kind == "predictable-kg" else "harris-benedict"
            slots = predictable_slots(p, sd, amounts)
        else:
            slots = paper_slots(p, real_age=kind == "paper-real-age")
        return draw_days(meal_rng(seed), slots, days)

    out = []
    for p, seed in zip(patients, seeds):
        key = (p.name, int(seed))
        if key not in drawn:
            drawn[key] = draw(p, int(seed))
        out.append(drawn[key])
    return out


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """Torch's CPU operations on one thread inside (the caller's count restored after). The
    simulator's own operations are on small tensors (minutes × rows): a second thread saves
    microseconds when the machine is quiet, and costs milliseconds per operation when its
    cores are busy, as every parallel operation then waits for a thread the OS put aside."""
    n = torch.get_num_threads()
    if n == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def announced(meal_minute: Tensor, meal_grams: Tensor, t: Tensor, minutes: int) -> Tensor:
    """Grams of the meals that start in (t, t + minutes] per row [B], from a plan's meals
    (``meal_minute`` [B, K] sorted per row, ``meal_grams`` [B, K]) and the rows' clocks t [B]."""
    with one_torch_thread():
        col = torch.searchsorted(meal_minute, t[:, None], right=True)  # [B, 1]: first after t
        total = torch.zeros(len(t), dtype=meal_grams.dtype, device=meal_grams.device)
        while True:  # once per meal in the window (the last column is padding, never in it)
            inside = meal_minute.gather(1, col)[:, 0] <= t + minutes
            if not bool(inside.any()):
                return total
            total = total + torch.where(inside, meal_grams.gather(1, col)[:, 0], 0.0)
            col = (col + 1).clamp_(max=meal_minute.shape[1] - 1)


@lru_cache(maxsize=32)
def _cgm_tables(sample_time: int, minutes: int, device: torch.device) -> tuple[Tensor, Tensor]:
    """For a step of ``minutes`` starting at phase p = t0 mod sample_time (the row): the
    minute of the step (0-based, clamped to its last) at which the row takes its j-th reading
    of the step, at[p, j] = (j + 1)·sample_time − 1 − p, j < ceil(minutes / sample_time); and
    how many it has taken after each minute m, slot[p, m] = (p + m + 1) // sample_time, i.e.
    the index of the reading shown in [previous reading, this step's readings]."""
    p = torch.arange(sample_time, device=device)[:, None]
    j = torch.arange(1, -(-minutes // sample_time) + 1, device=device)
    at = (j * sample_time - 1 - p).clamp(max=minutes - 1)
    slot = (p + torch.arange(1, minutes + 1, device=device)) // sample_time
    return at, slot


def param_matrix(
    patients: Sequence[PatientRow], dtype: torch.dtype = torch.float64, device: str | torch.device = "cpu"
) -> Tensor:
    """Model parameters of the rows, [len(PARAM_NAMES), batch], for the simulator kernels."""
    rows = np.array([[p.params[k] for k in PARAM_NAMES] for p in patients], dtype=np.float64)
    return torch.as_tensor(rows.T.copy(), dtype=dtype, device=device)


def init_states(
    patients: Sequence[PatientRow], dtype: torch.dtype = torch.float64, device: str | torch.device = "cpu"
) -> Tensor:
    """Initial states of the rows, [13, batch]."""
    rows = np.array([p.init_state for p in patients], dtype=np.float64)
    return torch.as_tensor(rows.T.copy(), dtype=dtype, device=device)


class Simulator:
    """A batch of rollouts of the UVA/Padova model.

    patients: one row each, its patient's parameters (:class:`~glucorl.simulation.model.PatientRow`,
    e.g. ``glucorl.patients.rows(["adult#001"])``); seeds: one int per row (CGM noise and meals);
    days: the horizon (days) for which meal schedules are drawn, counted from minute 0 =
    midnight of day 0; meals: explicit per-row (minute, grams) lists instead of ``config.meals``
    (grams put on the plate at that minute).
    """

    def __init__(
        self,
        patients: Sequence[PatientRow],
        seeds: Sequence[int],
        config: SimConfig | None = None,
        days: float = 11,
        meals: list[list[tuple[int, float]]] | None = None,
    ):
        self.config = config or SimConfig()
        cfg = self.config
        self.patients = list(patients)
        for p in self.patients:
            if isinstance(p, str):
                raise TypeError(
                    f"Simulator takes its patients' rows, not names ({p!r}): "
                    "glucorl.patients.rows(names) gives them"
                )
        self.names = [p.name for p in self.patients]
        if len(seeds) != len(self.names):
            raise ValueError(f"{len(self.names)} patients but {len(seeds)} seeds")
        if meals is not None:
            if len(meals) != len(self.names):
                raise ValueError(f"{len(self.names)} patients but {len(meals)} meal lists")
            for row in meals:
                for minute, grams in row:
                    if not (math.isfinite(grams) and grams >= 0) or minute < 0:
                        raise ValueError(
                            f"bad meal ({minute}, {grams}): minute and grams must be >= 0 and finite"
                        )
        self.days = days
        self.dtype = cfg.torch_dtype
        self.device = torch.device(cfg.device)
        self.sensor = get_sensor(cfg.sensor)
        self.pump = get_pump(cfg.pump)
        if cfg.backend == "kernel":
            if self.device.type != "cpu":
                raise RuntimeError("backend='kernel' runs on the CPU only; use 'auto' or 'torch'")
            kernel.load()  # raises with the compiler's message
        self.use_kernel = cfg.backend != "torch" and self.device.type == "cpu" and kernel.available()
        B = len(self.names)
        self.params = param_matrix(self.patients, self.dtype, self.device)
        self.basal = torch.tensor(
            [p.basal for p in self.patients], dtype=self.dtype, device=self.device
        )  #: U/min per row
        self.x = torch.empty((model.N_STATES, B), dtype=self.dtype, device=self.device)
        self.eat = torch.zeros((4, B), dtype=self.dtype, device=self.device)
        self.t = torch.zeros(B, dtype=torch.int64, device=self.device)  #: minutes since start
        self.reading = torch.zeros(B, dtype=self.dtype, device=self.device)  #: latest CGM reading
        self.seeds = np.asarray(seeds, dtype=np.int64)
        self.noise = NoiseStream(self.sensor, self.seeds)
        H = cfg.history
        # ring buffers written twice (at c and c + H), so the window is always one slice
        self._hist = {k: torch.zeros((2 * H, B), dtype=self.dtype, device=self.device) for k in HISTORY_KEYS}
        self._hpos = 0
        self._explicit_meals = meals is not None
        self._meal_lists = (
            [sorted(row, key=lambda m: m[0]) for row in meals]
            if meals is not None
            else meal_lists(cfg.meals, self.patients, self.seeds, math.ceil(days), cfg.meal_table)
        )
        self._spread = 1 if meals is not None else meal_spread(cfg.meals)
        #: per row: index of its next plate addition in the plan, and that addition's minute
        self._ptr = torch.zeros(B, dtype=torch.int64, device=self.device)
        self._next_add = torch.zeros(B, dtype=torch.int64, device=self.device)
        self._build_plan()
        self._init_rows(torch.arange(B, device=self.device))

    # ----------------------------------------------------------------- rows
    def __len__(self) -> int:
        return len(self.names)

    def _build_plan(self) -> None:
        """The meal plan of every row, built once per distinct meal list object (rows of one
        (patient, seed) share theirs, see :func:`meal_lists`) and gathered into rows."""
        first: dict[int, int] = {}
        index = [first.setdefault(id(m), len(first)) for m in self._meal_lists]
        distinct = list({id(m): m for m in self._meal_lists}.values())
        plan = MealPlan.from_lists(distinct, self._spread, self.dtype, self.device)
        if len(distinct) < len(self._meal_lists):
            rows = torch.tensor(index, device=self.device)
            plan = MealPlan(*(getattr(plan, f.name)[rows] for f in fields(MealPlan)))
        self.plan = plan

    def _init_rows(self, rows: Tensor) -> None:
        self.x[:, rows] = init_states([self.patients[i] for i in rows.tolist()], self.dtype, self.device)
        self.eat[:, rows] = 0.0
        self.eat[2, rows] = self.x[0, rows] + self.x[1, rows]
        self.t[rows] = 0
        self._point(rows, 0)
        bg0 = model.glucose(tuple(self.x[:, rows]), tuple(self.params[:, rows]))
        noise0 = torch.as_tensor(
            self.noise.window()[rows.cpu().numpy(), 0], dtype=self.dtype, device=self.device
        )
        self.reading[rows] = self._clip(bg0 + noise0)
        for k in self._hist:
            self._hist[k][:, rows] = 0.0
        self._set_window(rows, "bg", bg0[:, None])
        self._set_window(rows, "cgm", self.reading[rows][:, None])

    def reset_rows(self, rows: Sequence[int] | Tensor, seeds: Sequence[int]) -> None:
        """Start rows afresh at minute 0 with new seeds (new meals and CGM noise)."""
        rows_t = torch.as_tensor(rows, dtype=torch.int64, device=self.device).reshape(-1)
        rows_np = rows_t.cpu().numpy()
        seeds = np.asarray(seeds, dtype=np.int64).reshape(-1)
        if len(seeds) != len(rows_np):
            raise ValueError("one seed per reset row")
        if self._explicit_meals:
            raise ValueError("rows with user-given meals cannot be re-seeded")
        self.seeds[rows_np] = seeds
        self.noise.reset_rows(rows_np, seeds)
        new = meal_lists(
            self.config.meals,
            [self.patients[i] for i in rows_np],
            seeds,
            math.ceil(self.days),
            self.config.meal_table,
        )
        for i, m in zip(rows_np, new):
            self._meal_lists[i] = m
        self.plan = self.plan.with_rows(rows_t, new, self._spread)
        self._init_rows(rows_t)

    def start_stored(self, starts: Sequence[StoredStart]) -> None:
        """Start every row from the authors' stored start (protocol §3): the patient's model state
        at t = 1440 min, the last ``config.history`` steps of the stored warm-up day as the
        history (so the first observation window is the table's last 48 steps), the eating
        model at its reset values (empty plate, last_Qsto of the patient's initial state,
        nothing eaten). The row's own meals and CGM noise go on from t = 1440: meals of the
        schedule's day 0 are skipped, and the reading shown at t = 1440 is the stored Gsub plus
        the row's noise of that minute. The table's CHO (what the scenario served) fills both
        the ``meal`` and the ``cho`` history. ``starts``: one per row (the authors' for the 30:
        ``glucorl.patients.stored_start``). Every row must be at minute 0."""
        if bool((self.t != 0).any()):
            raise ValueError("start_stored needs every row at minute 0")
        if len(starts) != len(self):
            raise ValueError(f"{len(self)} rows but {len(starts)} stored starts")
        t0 = STORED_START_MINUTE
        if t0 % self.config.control_minutes:
            raise ValueError(
                f"the stored start (minute {t0}) is not on a "
                f"{self.config.control_minutes}-minute control step"
            )
        rows = torch.arange(len(self), device=self.device)
        self.x[:] = torch.tensor([s.state for s in starts], dtype=self.dtype, device=self.device).T
        init = init_states(self.patients, self.dtype, self.device)
        self.eat.zero_()
        self.eat[2] = init[0] + init[1]
        self.t.fill_(t0)
        self._point(rows, (self.plan.add_minute < t0).sum(1))
        noise = self.noise.readings(np.full(len(self), t0 // self.sensor.sample_time))
        self.reading = self._clip(self.glucose + torch.as_tensor(noise, dtype=self.dtype, device=self.device))
        H = self.config.history
        for key, column in (
            ("bg", "bg"),
            ("cgm", "cgm"),
            ("cho", "cho"),
            ("insulin", "insulin"),
            ("meal", "cho"),
        ):
            values = np.stack([getattr(s, column)[-H:] for s in starts])
            self._set_window(rows, key, torch.as_tensor(values, dtype=self.dtype, device=self.device))

    def load_rows(self, rows: Sequence[int] | Tensor, other: Simulator) -> None:
        """Copy every row of ``other`` (same patients, same config) into ``rows`` of this batch:
        how a row gets a warm-up day simulated apart while the others go on."""
        rows_t = torch.as_tensor(rows, dtype=torch.int64, device=self.device).reshape(-1)
        rows_np = rows_t.cpu().numpy()
        if [self.names[i] for i in rows_np] != other.names or other.config != self.config:
            raise ValueError("load_rows needs a simulator of the same patients and config")
        self.x[:, rows_t] = other.x
        self.eat[:, rows_t] = other.eat
        self.t[rows_t] = other.t
        self.reading[rows_t] = other.reading
        for k in self._hist:
            self._set_window(rows_t, k, other.history(k))
        self.seeds[rows_np] = other.seeds
        for src, dst in enumerate(rows_np):
            self._meal_lists[dst] = other._meal_lists[src]
        self.noise.load_rows(rows_np, other.noise)
        self.plan = self.plan.with_rows(rows_t, other._meal_lists, self._spread)
        self._point(rows_t, other._ptr)

    def tiled(self, copies: int, move: bool = False) -> Simulator:
        """A batch of ``copies`` copies of this one's rows: copy c is rows [c·B, (c+1)·B), each
        row in the state of this batch's row (model, clock, CGM reading, history, meals and
        CGM noise stream), as :meth:`load_rows` of this batch into every block of a new one
        would give, without redrawing any meal plan or copying a random generator per copy:
        the copies' noise is drawn once for all (:class:`~glucorl.simulation.sensor.TiledNoise`),
        so their rows cannot be reset or loaded into. This batch is left as it was, its noise
        stream copied, unless ``move``: then the tiled batch takes the stream itself (no copy
        of its generators) and this batch cannot be stepped again. The grid search
        (:mod:`glucorl.tuning`) and the baselines' shared batches
        (:func:`glucorl.evaluation.run_methods`) run their copies of each rollout so."""
        n = int(copies)
        if n < 1:
            raise ValueError(f"copies must be >= 1 (got {copies})")
        if isinstance(self.noise, TiledNoise):
            raise ValueError("a tiled batch cannot be tiled again")
        out = object.__new__(Simulator)
        out.__dict__.update(self.__dict__)

        def rep(t: Tensor) -> Tensor:  # [..., B]: the rows along the last dimension
            return t.repeat(*([1] * (t.dim() - 1)), n)

        out.patients, out.names = self.patients * n, self.names * n
        out.params, out.x, out.eat = rep(self.params), rep(self.x), rep(self.eat)
        out.basal, out.t, out.reading = rep(self.basal), rep(self.t), rep(self.reading)
        out._ptr, out._next_add = rep(self._ptr), rep(self._next_add)
        out.seeds = np.tile(self.seeds, n)
        out._hist = {k: rep(v) for k, v in self._hist.items()}
        out._meal_lists = self._meal_lists * n
        out.plan = MealPlan(*(getattr(self.plan, f.name).repeat(n, 1) for f in fields(MealPlan)))
        out.noise = TiledNoise(self.noise if move else copy.deepcopy(self.noise), n)
        if move:
            self.noise = _Moved()
        return out

    # ----------------------------------------------------------------- views
    @property
    def state(self) -> Tensor:
        """True model state, [B, 13] (a view)."""
        return self.x.T

    @property
    def glucose(self) -> Tensor:
        """Current Gsub (mg/dL), [B]."""
        return model.glucose(tuple(self.x), tuple(self.params))

    def upcoming_meals(self, minutes: int | None = None) -> Tensor:
        """Grams of the meals that start in (t, t + minutes] per row (meal announcements);
        ``minutes`` defaults to one control step."""
        m = self.config.control_minutes if minutes is None else minutes
        return announced(self.plan.meal_minute, self.plan.meal_grams, self.t, m)

    def rows(self, start: int, stop: int) -> RowView:
        """Rows [start, stop) as a controller of their own sees them (:class:`RowView`)."""
        return RowView(self, start, stop)

    def _clip(self, cgm: Tensor) -> Tensor:
        return torch.clamp(cgm, self.sensor.min, self.sensor.max)

    # ----------------------------------------------------------------- step
    def _check_insulin(self, insulin: Tensor | float, M: int) -> Tensor:
        ins = torch.as_tensor(insulin, dtype=self.dtype, device=self.device)
        B = len(self)
        if ins.dim() == 0:
            ins = ins.expand(B)
        if ins.shape not in ((B,), (B, M)):
            raise ValueError(f"insulin must have shape [{B}] or [{B}, {M}], got {list(ins.shape)}")
        lo, hi = (v.item() for v in torch.aminmax(ins))  # both NaN where one is
        if not (lo >= 0 and hi < math.inf):
            if not torch.isfinite(ins).all():
                raise ValueError("insulin must be finite (got NaN or infinity)")
            raise ValueError(f"insulin must be >= 0 U/min (got {lo:.4g})")
        ins = torch.clamp(ins, self.pump.min_rate, self.pump.max_rate)
        return ins.expand(M, B).contiguous() if ins.dim() == 1 else ins.T.contiguous()

    def _meal_additions(self, M: int) -> Tensor:
        """Grams put on the plate at each of the next M minutes [M, B]. A row's plate additions
        are sorted, at distinct minutes, and its pointer is at the first one at or after t:
        those due before t + M are among its next M, put on the plate at their minute and
        passed."""
        adds = torch.zeros((M, len(self)), dtype=self.dtype, device=self.device)
        end = self.t + M
        rows = (self._next_add < end).nonzero()[:, 0]
        if len(rows):
            col = (self._ptr[rows, None] + torch.arange(M, device=self.device)).clamp_(
                max=self.plan.add_minute.shape[1] - 1
            )  # [R, M]
            minute = self.plan.add_minute[rows[:, None], col]
            due = minute < end[rows, None]
            offset = torch.where(due, minute - self.t[rows, None], 0)
            grams = torch.where(due, self.plan.add_grams[rows[:, None], col], 0.0)
            adds.index_put_((offset, rows[:, None].expand_as(offset)), grams, accumulate=True)
            self._point(rows, self._ptr[rows] + due.sum(1))
        return adds

    def _point(self, rows: Tensor, ptr: Tensor | int) -> None:
        """Point rows at plate addition ``ptr`` of their plan (and note its minute)."""
        self._ptr[rows] = ptr
        self._next_add[rows] = self.plan.add_minute[rows, self._ptr[rows]]

    def step(self, insulin: Tensor | float, minutes: int | None = None) -> StepResult:
        """Advance every row by one control step (``minutes`` overrides its length).

        insulin: U/min, [B] held over the step or [B, minutes] per minute; NaN, infinite or
        negative values are refused; rates are capped at the pump's maximum. The step's own
        tensor operations run on one torch thread (:func:`one_torch_thread`), the C kernel on
        as many threads as the caller's torch.
        """
        threads = torch.get_num_threads()
        with one_torch_thread():
            M = self.config.control_minutes if minutes is None else int(minutes)
            ins = self._check_insulin(insulin, M)  # [M, B]
            meal = self._meal_additions(M)  # [M, B]
            if self.use_kernel:
                bg, cho = kernel.advance(
                    self.x,
                    self.eat,
                    self.params,
                    meal,
                    ins,
                    self.config.substeps,
                    self.config.dbar_scale,
                    threads,
                )
            else:
                bg, cho = self._advance_torch(meal, ins, self.config.dbar_scale)
            t0 = self.t
            self.t = self.t + M
            cgm = self._read_cgm(t0, bg)
            res = StepResult(
                bg.mean(0), cgm.mean(0), cho.mean(0), ins.mean(0), meal.mean(0), bg.T, cgm.T, cho.T, ins.T
            )
            H = self.config.history
            for k, buf in self._hist.items():
                v = getattr(res, k)
                buf[self._hpos] = v
                buf[self._hpos + H] = v
            self._hpos = (self._hpos + 1) % H
        return res

    def _advance_torch(self, meal: Tensor, ins: Tensor, scale: float) -> tuple[Tensor, Tensor]:
        x = tuple(self.x)
        p = tuple(self.params)
        e = model.EatState(*self.eat)
        bgs, chos = [], []
        for m in range(meal.shape[0]):
            cho, e = model.eat(e, x, meal[m])
            dbar = e.last_qsto + scale * e.last_food
            x = model.rk4_minute(x, cho, ins[m], dbar, p, self.config.substeps)
            bgs.append(model.glucose(x, p))
            chos.append(cho)
        self.x = torch.stack(x)
        self.eat = torch.stack(tuple(e))
        return torch.stack(bgs), torch.stack(chos)

    def _read_cgm(self, t0: Tensor, bg: Tensor) -> Tensor:
        """Per-minute CGM [M, B] over minutes t0 + 1 … t0 + M: reading k is taken at minute
        k·st (st: the sensor's sample time) as clip(Gsub + noise of reading k) and shown until
        the next one. A row takes readings t0 // st + 1 + j, j < J = ceil(M / st), the last
        possibly after the step (then unused); where each is taken and which one each minute
        shows depend only on the row's phase t0 mod st (:func:`_cgm_tables`). Rows on one
        clock (the common case) share the phase: plain row indexing then serves them all."""
        st = self.sensor.sample_time
        at_table, slot_table = _cgm_tables(st, bg.shape[0], self.device)
        J = at_table.shape[1]
        first, last = (int(v) for v in torch.aminmax(t0))
        if first == last:
            before, phase = divmod(first, st)
            k = before + 1 + np.arange(J)[None]  # [1, J]: every row's

            def pick(values: Tensor, table: Tensor) -> Tensor:
                return values.index_select(0, table[phase])
        else:
            before = t0 // st
            phase = t0 - before * st
            k = (before[:, None] + torch.arange(1, J + 1, device=self.device)).cpu().numpy()

            def pick(values: Tensor, table: Tensor) -> Tensor:
                return values.gather(0, table[phase].T)

        nz = torch.as_tensor(self.noise.readings(k), dtype=self.dtype, device=self.device)
        new = self._clip(pick(bg, at_table) + nz.T)  # [J, B]
        out = pick(torch.cat([self.reading[None], new]), slot_table)  # [M, B]
        self.reading = out[-1]
        return out

    def last(self, key: str) -> Tensor:
        """The latest per-step mean of ``key`` (bg, cgm, cho, insulin, meal), [B]."""
        H = self.config.history
        return self._hist[key][self._hpos + H - 1]

    def history(self, key: str) -> Tensor:
        """The last ``config.history`` per-step means of ``key``, oldest first, [B, H] (a view;
        zeros before the rollout's first step, the initial BG and CGM as the newest)."""
        H = self.config.history
        return self._hist[key][self._hpos : self._hpos + H].T

    def _set_window(self, rows: Tensor, key: str, values: Tensor) -> None:
        """Write ``values`` [R, n] as the newest n entries of rows' history of ``key``."""
        H = self.config.history
        n = values.shape[1]
        cols = (self._hpos + torch.arange(H - n, H, device=self.device)) % H
        buf = self._hist[key]
        buf[cols[:, None], rows[None, :]] = values.T
        buf[cols[:, None] + H, rows[None, :]] = values.T

    # ----------------------------------------------------------------- loops
    def warm_up(self, controller: Controller, minutes: int = 1440) -> None:
        """Simulate the history before a rollout (protocol §3: one day) with ``controller``; the
        rows must be at minute 0. Metrics start after it."""
        if bool((self.t != 0).any()):
            raise ValueError("warm_up needs every row at minute 0")
        self.run(controller, minutes // self.config.control_minutes)

    def run(
        self,
        controller: Controller,
        steps: int,
        on_step: Callable[[Simulator, StepResult], None] | None = None,
    ) -> dict[str, Tensor]:
        """Run ``steps`` control steps with ``controller``; returns per-step means [B, steps]
        under keys bg, cgm, cho, insulin, meal (and calls ``on_step`` after each step)."""
        out: dict[str, list[Tensor]] = {k: [] for k in HISTORY_KEYS}
        for _ in range(steps):
            res = self.step(controller.act(self))
            for k in out:
                out[k].append(getattr(res, k))
            if on_step is not None:
                on_step(self, res)
        return {
            k: (torch.stack(v, 1) if v else torch.zeros((len(self), 0), dtype=self.dtype, device=self.device))
            for k, v in out.items()
        }


class _Moved:
    """The noise of a batch whose rows were moved into a tiled one (``tiled(move=True)``)."""

    def __getattr__(self, name):
        raise ValueError("this batch's rows were moved into a tiled batch (Simulator.tiled(move=True))")


class RowView:
    """Rows [start, stop) of a :class:`Simulator`, as a controller of their own reads them:
    patients (rows and names), seeds, basal rates, clock, config, model state, per-step history and announced
    meals, each a view into the batch at the time it is read. Several controllers can so
    drive blocks of one batch (``glucorl.evaluation.run_methods``); stepping stays with the
    batch."""

    def __init__(self, sim: Simulator, start: int, stop: int):
        if not 0 <= start < stop <= len(sim):
            raise ValueError(f"rows [{start}, {stop}) are not inside a batch of {len(sim)}")
        self.sim, self.start, self.stop = sim, start, stop
        self.config, self.dtype, self.device = sim.config, sim.dtype, sim.device
        self.sensor, self.pump = sim.sensor, sim.pump
        self.patients, self.names = sim.patients[start:stop], sim.names[start:stop]

    def __len__(self) -> int:
        return self.stop - self.start

    @property
    def _rows(self) -> slice:
        return slice(self.start, self.stop)

    @property
    def seeds(self) -> np.ndarray:
        return self.sim.seeds[self._rows]

    @property
    def basal(self) -> Tensor:
        return self.sim.basal[self._rows]

    @property
    def t(self) -> Tensor:
        return self.sim.t[self._rows]

    @property
    def state(self) -> Tensor:
        return self.sim.state[self._rows]

    def last(self, key: str) -> Tensor:
        return self.sim.last(key)[self._rows]

    def history(self, key: str) -> Tensor:
        return self.sim.history(key)[self._rows]

    def upcoming_meals(self, minutes: int | None = None) -> Tensor:
        m = self.config.control_minutes if minutes is None else minutes
        plan = self.sim.plan
        return announced(plan.meal_minute[self._rows], plan.meal_grams[self._rows], self.t, m)
