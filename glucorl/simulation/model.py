"""UVA/Padova 2008 type-1-diabetes model (as in simglucose 0.2.11), batched in torch.

Everything here is a pure function of tensors whose leading dimension is the batch
(rollouts). A row can be any patient with any seed: parameters are per row.

State layout (13 values per row, protocol §2):
    0 Qsto1, 1 Qsto2, 2 Qgut (mg); 3 Gp, 4 Gt (mg/kg); 5 Ip (pmol/kg);
    6 X, 7 I', 8 XL (pmol/L); 9 Il, 10 Isc1, 11 Isc2 (pmol/kg); 12 Gs (mg/kg).

Inputs, held constant over one simulator minute:
    cho      carbohydrate eaten this minute (g/min)
    insulin  insulin delivered this minute (U/min)

The observation of the whole system is the subcutaneous glucose Gsub = Gs / Vg (mg/dL).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np
import torch
from torch import Tensor

N_STATES = 13

#: Parameters the derivatives read, in the order of the packed parameter tensor.
PARAM_NAMES: tuple[str, ...] = (
    "BW",
    "kabs",
    "kmax",
    "kmin",
    "b",
    "d",
    "f",
    "kp1",
    "kp2",
    "kp3",
    "Fsnc",
    "ke1",
    "ke2",
    "k1",
    "k2",
    "Vm0",
    "Vmx",
    "Km0",
    "m1",
    "m2",
    "m4",
    "m30",
    "ka1",
    "ka2",
    "kd",
    "Vi",
    "p2u",
    "Ib",
    "ki",
    "ksc",
    "Vg",
)
P = {name: i for i, name in enumerate(PARAM_NAMES)}


class PatientRow(Protocol):
    """What the simulator is handed of one patient (a row of its batch): the model's
    parameters and initial state, and what the meal schedules read. ``glucorl.patients.Patient``
    is one; the simulator never looks a patient up by name."""

    name: str  #: the row's label (records, meal-list sharing)
    params: Mapping[str, float]  #: at least :data:`PARAM_NAMES` and ``u2ss`` (pmol/kg/min)
    init_state: tuple[float, ...]  #: the 13 initial states (units as above)
    group: str  #: child, adolescent or adult (the meal model's tables)
    age: float  #: real age (years): the ``paper-real-age`` meal schedule

    @property
    def bw(self) -> float:
        """Body weight (kg)."""

    @property
    def basal(self) -> float:
        """Steady-state basal rate u2ss·BW/6000 (U/min)."""


STORED_START_MINUTE = 1440  #: a stored start's time (min): the end of the warm-up day


@dataclass(frozen=True)
class StoredStart:
    """A stored start of one row (protocol §3): the model state at t = 1440 min and the warm-up
    day's per-step history (oldest first, 289 steps of 5 min, minute 0 … 1440); the authors'
    are read by ``glucorl.patients.stored_start``."""

    state: tuple[float, ...]  #: 13 model states, units as above
    bg: np.ndarray  #: mg/dL
    cgm: np.ndarray  #: mg/dL
    cho: np.ndarray  #: g/min
    insulin: np.ndarray  #: U/min


class EatState(NamedTuple):
    """Per-row state of the eating model of simglucose (all shape [batch]).

    plate       grams announced but not eaten yet (g)
    last_cho    grams eaten in the previous minute (g/min), to detect the start of eating
    last_qsto   Qsto1 + Qsto2 when the current meal started (mg)
    last_food   grams eaten since the current meal started (g)
    """

    plate: Tensor
    last_cho: Tensor
    last_qsto: Tensor
    last_food: Tensor


EAT_RATE = 5.0  # g/min


def eat(eat_state: EatState, x: Tensor, meal: Tensor) -> tuple[Tensor, EatState]:
    """One minute of simglucose's eating model.

    ``meal`` (g) is put on the plate; the patient eats min(5 g, plate) this minute.
    Returns (cho eaten this minute in g/min, new eating state).
    """
    plate = eat_state.plate + meal
    cho = torch.clamp(plate, max=EAT_RATE)
    cho = torch.where(plate > 0, cho, torch.zeros_like(cho))
    plate = torch.clamp(plate - cho, min=0.0)
    starts = (cho > 0) & (eat_state.last_cho <= 0)
    last_qsto = torch.where(starts, x[0] + x[1], eat_state.last_qsto)
    last_food = torch.where(starts, torch.zeros_like(cho), eat_state.last_food) + cho
    return cho, EatState(plate, cho, last_qsto, last_food)


def derivatives(
    x: tuple[Tensor, ...], cho: Tensor, insulin: Tensor, dbar: Tensor, p: tuple[Tensor, ...]
) -> tuple[Tensor, ...]:
    """dx/dt (per minute) of the 13 states, shape [batch, 13].

    x [batch, 13]; cho (g/min), insulin (U/min), dbar (mg) [batch]; p [batch, len(PARAM_NAMES)].
    ``dbar`` is the amount of the current meal, last_Qsto + last_foodtaken in mg
    (see :func:`meal_dbar`).
    """

    def q(name: str) -> Tensor:
        return p[P[name]]

    x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11, x12 = x
    BW, kmax, kmin, kabs, b, d = q("BW"), q("kmax"), q("kmin"), q("kabs"), q("b"), q("d")
    d_mg = cho * 1000.0
    ins = insulin * 6000.0 / BW
    qsto = x0 + x1
    has_meal = dbar > 0
    safe = torch.where(has_meal, dbar, torch.ones_like(dbar))
    aa = 5.0 / (2.0 * safe * (1.0 - b))
    cc = 5.0 / (2.0 * safe * d)
    kgut_meal = kmin + (kmax - kmin) / 2.0 * (
        torch.tanh(aa * (qsto - b * safe)) - torch.tanh(cc * (qsto - d * safe)) + 2.0
    )
    kgut = torch.where(has_meal, kgut_meal, kmax)

    dx0 = -kmax * x0 + d_mg
    dx1 = kmax * x0 - kgut * x1
    dx2 = kgut * x1 - kabs * x2

    ra = q("f") * kabs * x2 / BW
    egp = q("kp1") - q("kp2") * x3 - q("kp3") * x8
    et = torch.where(x3 > q("ke2"), q("ke1") * (x3 - q("ke2")), torch.zeros_like(x3))
    k1, k2 = q("k1"), q("k2")
    dx3 = torch.clamp(egp, min=0.0) + ra - q("Fsnc") - et - k1 * x3 + k2 * x4
    uid = (q("Vm0") + q("Vmx") * x6) * x4 / (q("Km0") + x4)
    dx4 = -uid + k1 * x3 - k2 * x4

    m1, m2, m4, m30, ka1, ka2, kd = q("m1"), q("m2"), q("m4"), q("m30"), q("ka1"), q("ka2"), q("kd")
    dx5 = -(m2 + m4) * x5 + m1 * x9 + ka1 * x10 + ka2 * x11
    it = x5 / q("Vi")
    p2u, ki = q("p2u"), q("ki")
    dx6 = -p2u * x6 + p2u * (it - q("Ib"))
    dx7 = -ki * (x7 - it)
    dx8 = -ki * (x8 - x7)
    dx9 = -(m1 + m30) * x9 + m2 * x5
    dx10 = ins - (ka1 + kd) * x10
    dx11 = kd * x10 - ka2 * x11
    ksc = q("ksc")
    dx12 = -ksc * x12 + ksc * x3

    def guard(dx: Tensor, xi: Tensor) -> Tensor:  # simglucose: dx *= (x >= 0)
        return torch.where(xi >= 0, dx, torch.zeros_like(dx))

    return (
        dx0,
        dx1,
        dx2,
        guard(dx3, x3),
        guard(dx4, x4),
        guard(dx5, x5),
        dx6,
        dx7,
        dx8,
        guard(dx9, x9),
        guard(dx10, x10),
        guard(dx11, x11),
        guard(dx12, x12),
    )


def meal_dbar(eat_state: EatState, dbar_units: str) -> Tensor:
    """Dbar (mg) of simglucose: last_Qsto + 1000·last_foodtaken (``"mg"``, simglucose 0.2.11),
    or the paper code's last_Qsto + last_foodtaken (``"paper"``, grams added to mg)."""
    scale = 1000.0 if dbar_units == "mg" else 1.0
    return eat_state.last_qsto + scale * eat_state.last_food


def rk4_minute(x: Tensor, cho: Tensor, insulin: Tensor, dbar: Tensor, p: Tensor, substeps: int) -> Tensor:
    """Advance the state by one minute with ``substeps`` classical RK4 steps, inputs held."""
    h = 1.0 / substeps
    for _ in range(substeps):
        k1 = derivatives(x, cho, insulin, dbar, p)
        k2 = derivatives(tuple(a + 0.5 * h * k for a, k in zip(x, k1)), cho, insulin, dbar, p)
        k3 = derivatives(tuple(a + 0.5 * h * k for a, k in zip(x, k2)), cho, insulin, dbar, p)
        k4 = derivatives(tuple(a + h * k for a, k in zip(x, k3)), cho, insulin, dbar, p)
        x = tuple(
            a + (h / 6.0) * (b1 + 2.0 * b2 + 2.0 * b3 + b4) for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4)
        )
    return x


def glucose(x: Tensor, p: Tensor) -> Tensor:
    """Subcutaneous glucose Gsub = Gs / Vg (mg/dL), shape [batch]."""
    return x[12] / p[P["Vg"]]
