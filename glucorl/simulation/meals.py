"""Meal schedules (protocol §4), one per rollout, drawn from the rollout's seed.

A schedule is a list of meals (start minute since the rollout's midnight, grams). The
simulator turns meals into *plate additions*: grams put on the patient's plate at a minute
(the patient then eats at most 5 g/min). The paper's environment spreads a meal over 5
minutes (amount/5 g per minute; where two meals overlap, the earlier one keeps the minute);
simglucose's scenarios and user-given meals put the whole meal on the plate at its start.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.special import ndtr, ndtri

from glucorl.simulation.model import PatientRow

MEAL_STREAM = 1  # seed-sequence key of the meal stream (the CGM noise uses RandomState(seed))

# Slots: breakfast, snack, lunch, snack, dinner, snack (protocol §4); times in hours.
_PROB = (0.95, 0.3, 0.95, 0.3, 0.95, 0.3)
_T_MEAN = (7.0, 9.5, 12.0, 15.0, 18.0, 21.5)
_T_SD = (1.0, 0.5, 1.0, 0.5, 1.0, 0.5)
_T_LB = (5.0, 9.0, 10.0, 14.0, 16.0, 20.0)
_T_UB = (9.0, 10.0, 14.0, 16.0, 20.0, 23.0)
_FRACTION = (1.1, 0.15, 1.3, 0.15, 1.55, 0.15)  # of daily carbs / 4.4

_CHILD = (
    (25.6, 7, 121.9),
    (28.6, 8, 128.0),
    (32.0, 9, 133.3),
    (35.6, 10, 138.4),
    (39.9, 11, 143.5),
    (float("inf"), 12, 149.1),
)
_ADOLESCENT = (
    (50.8, 13, 156.2),
    (56.0, 14, 163.8),
    (60.8, 15, 170.1),
    (64.4, 16, 173.4),
    (66.9, 17, 175.2),
    (68.9, 18, 175.7),
    (70.3, 19, 176.5),
    (float("inf"), 20, 177.0),
)


@dataclass(frozen=True)
class Slot:
    """One meal slot of a day: probability, time (minutes of day: mean, SD, bounds), grams."""

    prob: float
    t_mean: float
    t_sd: float
    t_lb: float
    t_ub: float
    g_mean: float
    g_sd: float


def age_height(patient: PatientRow, real_age: bool = False) -> tuple[float, float]:
    """(age in years, height in cm) as the authors' code looked them up from body weight, or
    with the patient's real age from the paper's table (``real_age=True``; height stays the
    weight-based estimate)."""
    w = patient.bw
    if patient.group == "adult":
        age, height = 45.0, 177.0
    else:
        table = _CHILD if patient.group == "child" else _ADOLESCENT
        age, height = next((a, h) for bound, a, h in table if w <= bound)
    return (patient.age if real_age else age), height


def daily_carbs(patient: PatientRow, real_age: bool = False) -> float:
    """Expected daily carbohydrate (g): 1.2·BMR·0.45/4, BMR by Harris-Benedict."""
    age, height = age_height(patient, real_age)
    bmr = 66.5 + 13.75 * patient.bw + 5.003 * height - 6.755 * age
    return 1.2 * bmr * 0.45 / 4.0


def paper_slots(patient: PatientRow, real_age: bool = False) -> list[Slot]:
    """The six slots of the paper's Harris-Benedict schedule for ``patient``."""
    carbs = daily_carbs(patient, real_age)
    return [
        Slot(p, 60 * m, 60 * s, 60 * lb, 60 * ub, carbs * f / 4.4, 0.15 * carbs * f / 4.4)
        for p, m, s, lb, ub, f in zip(_PROB, _T_MEAN, _T_SD, _T_LB, _T_UB, _FRACTION)
    ]


# Predictable meals (paper §5.1.2, the authors' code): breakfast, lunch, dinner; hours.
_PRED_T_MEAN = (7.5, 13.0, 19.0)
_PRED_T_LB = (5.0, 10.0, 16.0)
_PRED_T_UB = (10.0, 16.0, 22.0)
_PRED_HB_FRACTION = (1.1, 1.3, 1.55)  # of daily carbs / 4.4: the paper schedule's main meals
_PRED_PER_KG = (0.7, 1.1, 1.25)  # g per kg of body weight (the variant)
PREDICTABLE_AMOUNTS = ("harris-benedict", "per-kg")


def predictable_slots(
    patient: PatientRow, time_sd_hours: float, amounts: str = "harris-benedict", real_age: bool = False
) -> list[Slot]:
    """Paper §5.1.2 (protocol §4): three meals a day, always eaten, at truncated-normal times
    (means 7.5, 13 and 19 h, bounds [5, 10], [10, 16], [16, 22] h, SD ``time_sd_hours``:
    0.1, 1 or 10 in the paper), constant amounts rounded to the gram: the Harris-Benedict
    means of breakfast, lunch and dinner, or (``amounts="per-kg"``) 0.7, 1.1 and 1.25 g per
    kg of body weight."""
    if not (time_sd_hours >= 0 and np.isfinite(time_sd_hours)):
        raise ValueError(f"meal-time SD must be a finite number of hours >= 0 (got {time_sd_hours})")
    if amounts == "harris-benedict":
        carbs = daily_carbs(patient, real_age)
        grams = [carbs * f / 4.4 for f in _PRED_HB_FRACTION]
    elif amounts == "per-kg":
        grams = [g * patient.bw for g in _PRED_PER_KG]
    else:
        raise ValueError(f"unknown meal amounts {amounts!r}; valid: {', '.join(PREDICTABLE_AMOUNTS)}")
    return [
        Slot(1.0, 60 * m, 60 * time_sd_hours, 60 * lb, 60 * ub, float(round(g)), 0.0)
        for m, lb, ub, g in zip(_PRED_T_MEAN, _PRED_T_LB, _PRED_T_UB, grams)
    ]


def simglucose_slots() -> list[Slot]:
    """simglucose 0.2.11's ``RandomScenario`` (fixed grams 45/10/70/10/80/10, SD 10/5)."""
    g_mean, g_sd = (45, 10, 70, 10, 80, 10), (10, 5, 10, 5, 10, 5)
    return [
        Slot(p, 60 * m, 60 * s, 60 * lb, 60 * ub, g, gs)
        for p, m, s, lb, ub, g, gs in zip(_PROB, _T_MEAN, _T_SD, _T_LB, _T_UB, g_mean, g_sd)
    ]


def truncated_normal(rng: np.random.RandomState, a: float, b: float) -> float:
    """A standard normal truncated to [a, b] by inverse CDF of one ``rng.uniform()``: the
    draw of ``scipy.stats.truncnorm.rvs(a, b, random_state=rng)`` (equal within 1e-13,
    same stream position) at a fraction of its per-call cost."""
    pa, pb = ndtr(a), ndtr(b)
    return float(ndtri(pa + rng.uniform() * (pb - pa)))


def draw_days(rng: np.random.RandomState, slots: list[Slot], days: int) -> list[tuple[int, float]]:
    """Meals for ``days`` days, in simglucose's order of draws (per day, per slot: a uniform
    for occurrence, then a truncated normal time rounded to the minute, then a normal amount
    rounded and floored at 0). Meals of 0 g are dropped."""
    meals: list[tuple[int, float]] = []
    for day in range(days):
        for s in slots:
            _draw(rng, s, day, meals)
    return sorted(meals, key=lambda m: m[0])


def _draw(rng: np.random.RandomState, s: Slot, day: int, out: list[tuple[int, float]]) -> None:
    """One slot of one day (simglucose's draws: occurrence, time, amount), appended to ``out``."""
    if rng.rand() < s.prob:
        if s.t_sd > 0:
            z = truncated_normal(rng, (s.t_lb - s.t_mean) / s.t_sd, (s.t_ub - s.t_mean) / s.t_sd)
            t = s.t_mean + s.t_sd * z
        else:
            t = s.t_mean
        grams = max(round(rng.normal(s.g_mean, s.g_sd)), 0) if s.g_sd > 0 else round(s.g_mean)
        if grams > 0:
            out.append((day * 1440 + int(np.round(t)), float(grams)))


# ---------------------------------------------------------------------------------------------
# A meals file (docs/patients.md): the user's meal protocol, one row per meal

#: columns of a meals file: ``minute`` and ``grams`` required; ``day`` (empty or absent: every
#: day), ``probability`` (default 1), ``minute_sd`` and ``grams_sd`` (default 0) optional
MEAL_FILE_COLUMNS = ("minute", "grams", "day", "probability", "minute_sd", "grams_sd")


class MealFileError(ValueError):
    """A meals file that cannot be used; the message names the line and column."""


@dataclass(frozen=True)
class TableMeal:
    """One row of a meals file: a slot (time in minutes of the day, grams) on ``day`` only
    (None: every day). Times are drawn within ±3 SD, inside the day."""

    day: int | None
    slot: Slot


def parse_meal_table(text: str, source: str = "meals file") -> list[TableMeal]:
    """The meals of a meals file's CSV ``text``, checked (columns, numbers, ranges); a
    :class:`MealFileError` names the line and column of the first problem."""
    rows = list(csv.reader(io.StringIO(text)))
    if not rows or not any(c.strip() for c in rows[0]):
        raise MealFileError(
            f"{source}: empty file (expected a header: minute,grams[,day,probability,minute_sd,grams_sd])"
        )
    header = [c.strip() for c in rows[0]]
    for col in header:
        if col not in MEAL_FILE_COLUMNS:
            raise MealFileError(
                f"{source}: line 1: unknown column {col!r}; valid: {', '.join(MEAL_FILE_COLUMNS)}"
            )
    for col in ("minute", "grams"):
        if col not in header:
            raise MealFileError(f"{source}: line 1: missing column {col!r}")
    out: list[TableMeal] = []
    for line, cells in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in cells):
            continue
        if len(cells) != len(header):
            raise MealFileError(f"{source}: line {line}: {len(cells)} values for {len(header)} columns")
        row = dict(zip(header, (c.strip() for c in cells)))

        def number(col: str, default: float | None, low: float, high: float = math.inf) -> float | None:
            text = row.get(col, "")
            if not text:
                return default
            try:
                v = float(text)
            except ValueError:
                raise MealFileError(
                    f"{source}: line {line}, column {col!r}: {text!r} is not a number"
                ) from None
            if not (math.isfinite(v) and low <= v <= high):
                raise MealFileError(
                    f"{source}: line {line}, column {col!r}: {text} is not in [{low:g}, {high:g}]"
                )
            return v

        day = number("day", None, 0)
        if day is not None and day != int(day):
            raise MealFileError(f"{source}: line {line}, column 'day': {row['day']} is not a whole day")
        minute = number("minute", None, 0, 1439)
        if minute is None:
            raise MealFileError(f"{source}: line {line}, column 'minute': empty")
        grams = number("grams", None, 0)
        if grams is None:
            raise MealFileError(f"{source}: line {line}, column 'grams': empty")
        sd = number("minute_sd", 0.0, 0)
        slot = Slot(
            number("probability", 1.0, 0, 1),
            minute,
            sd,
            max(minute - 3 * sd, 0.0),
            min(minute + 3 * sd, 1439.0),
            grams,
            number("grams_sd", 0.0, 0),
        )
        out.append(TableMeal(None if day is None else int(day), slot))
    return out


def table_days(rng: np.random.RandomState, meals: list[TableMeal], days: int) -> list[tuple[int, float]]:
    """Meals (start minute since midnight of day 0, grams) for ``days`` days of a meals file:
    per day, its rows in file order, drawn as simglucose draws a slot."""
    out: list[tuple[int, float]] = []
    for day in range(days):
        for m in meals:
            if m.day is None or m.day == day:
                _draw(rng, m.slot, day, out)
    return sorted(out, key=lambda m: m[0])


def meal_rng(seed: int) -> np.random.RandomState:
    """The meal stream of a rollout seed (independent of its CGM noise stream)."""
    state = np.random.SeedSequence([int(seed), MEAL_STREAM]).generate_state(1)[0]
    return np.random.RandomState(int(state))


def simglucose_random_scenario(seed: int, days: int) -> list[tuple[int, float]]:
    """simglucose's ``RandomScenario(start_time=midnight, seed)``: its reset draws one day that
    is then replaced at minute 0, so the first day's meals come from the second draw."""
    rng = np.random.RandomState(seed)
    draw_days(rng, simglucose_slots(), 1)  # the day drawn at reset and discarded at 00:00
    out = []
    for day in range(days):
        out += [(m + 1440 * day, g) for m, g in draw_days(rng, simglucose_slots(), 1)]
    return out


@dataclass
class MealPlan:
    """Meals and plate additions of a batch of rollouts, padded to a common length.

    meal_minute, meal_grams     [B, K]  meal starts (min since midnight of day 0) and grams;
                                        padding has minute = PAD and 0 g
    add_minute, add_grams       [B, E]  plate additions, sorted by minute, padded alike
    """

    meal_minute: torch.Tensor
    meal_grams: torch.Tensor
    add_minute: torch.Tensor
    add_grams: torch.Tensor

    PAD = 2**40

    @staticmethod
    def from_lists(
        meals: list[list[tuple[int, float]]],
        spread: int,
        dtype: torch.dtype = torch.float64,
        device: str | torch.device = "cpu",
    ) -> MealPlan:
        """``meals[b]`` is row b's list of (start minute, grams); ``spread`` 1 or 5 minutes."""
        adds = [plate_additions(m, spread) for m in meals]
        return MealPlan(*_pad(meals, dtype, device), *_pad(adds, dtype, device))

    def with_rows(self, rows: torch.Tensor, meals: list[list[tuple[int, float]]], spread: int) -> MealPlan:
        """This plan with ``rows`` holding ``meals`` instead (the other rows untouched, the
        plan widened with padding where a new row needs more columns): what a batch's
        per-row reset needs, without rebuilding every row's plan."""
        new = MealPlan.from_lists(meals, spread, self.meal_grams.dtype, self.meal_minute.device)

        def put(minute, grams, new_minute, new_grams):
            w = max(minute.shape[1], new_minute.shape[1])
            minute, grams = _widen(minute, grams, w)
            new_minute, new_grams = _widen(new_minute, new_grams, w)
            minute[rows], grams[rows] = new_minute, new_grams
            return minute, grams

        return MealPlan(
            *put(self.meal_minute, self.meal_grams, new.meal_minute, new.meal_grams),
            *put(self.add_minute, self.add_grams, new.add_minute, new.add_grams),
        )


def plate_additions(meals: list[tuple[int, float]], spread: int) -> list[tuple[int, float]]:
    """Per-minute plate additions of a meal list: each meal as ``spread`` additions of
    grams/spread; a minute already taken by an earlier meal stays with it."""
    taken: dict[int, float] = {}
    for start, grams in sorted(meals, key=lambda m: m[0]):
        for k in range(spread):
            taken.setdefault(start + k, grams / spread)
    return sorted(taken.items())


def _pad(
    rows: list[list[tuple[int, float]]], dtype: torch.dtype, device
) -> tuple[torch.Tensor, torch.Tensor]:
    n = max(1, max((len(r) for r in rows), default=0))
    minute = torch.full((len(rows), n + 1), MealPlan.PAD, dtype=torch.int64)
    grams = torch.zeros((len(rows), n + 1), dtype=dtype)
    for b, r in enumerate(rows):
        if r:
            minute[b, : len(r)] = torch.tensor([m for m, _ in r], dtype=torch.int64)
            grams[b, : len(r)] = torch.tensor([g for _, g in r], dtype=dtype)
    return minute.to(device), grams.to(device)


def _widen(minute: torch.Tensor, grams: torch.Tensor, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Copies of a padded (minute, grams) pair with ``width`` columns (more padding)."""
    extra = width - minute.shape[1]
    return (
        torch.cat(
            [
                minute,
                torch.full((minute.shape[0], extra), MealPlan.PAD, dtype=minute.dtype, device=minute.device),
            ],
            1,
        ),
        torch.cat([grams, grams.new_zeros((grams.shape[0], extra))], 1),
    )
