"""An optional safety layer around any controller or policy, as deployed insulin pumps have
(docs/controllers.md): off by default, and evaluated as a row of its own (``evaluate --safety
lgs``: ``NAME+lgs`` beside ``NAME``), never inside the paper's rows.

What it does to the insulin a controller asks for (U/min), in this order, every 5-minute step:

* **low-glucose suspend** (``suspend_below``, mg/dL): no insulin while the last CGM reading is
  below the threshold (threshold suspend of Medtronic's 530G; Loop's and OpenAPS's glucose
  safety limit), resumed as soon as it is not;
* **predictive suspend** (``predict_below``, mg/dL): no insulin while the CGM projected
  ``horizon`` minutes ahead on its trend over the last ``trend`` minutes (linear, as
  Tandem's Basal-IQ projects 30 minutes from the last readings) is below the threshold;
* **a cap on the rate** (``max_rate``, a multiple of the patient's basal rate: OpenAPS's
  max basal, "4 × the current basal");
* **a cap on insulin on board** (``max_iob``, U): the insulin delivered above the basal rate
  that is still active (Loop's and OpenAPS's exponential insulin curve, peak ``peak``
  minutes, duration of action ``dia`` minutes; negative while insulin is suspended below
  basal) plus this step's may not exceed it: OpenAPS's max IOB.

Named layers (:data:`LAYERS`): ``lgs`` (suspend below 70 mg/dL), ``plgs`` (also when 30
minutes ahead on the last 15 minutes' trend is below 80 mg/dL), ``cap`` (4 × basal, 3 U
on board above basal); or ``key=value,...`` of :class:`SafetyLayer`'s fields.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor


@dataclass(frozen=True)
class SafetyLayer:
    """What the layer does (module docstring); None switches a part off. Units: mg/dL,
    minutes, U, multiples of the basal rate."""

    name: str = "custom"
    suspend_below: float | None = None  #: mg/dL: no insulin while CGM is below
    predict_below: float | None = None  #: mg/dL: no insulin while the projected CGM is below
    horizon: float = 30.0  #: minutes ahead of the projection
    trend: float = 15.0  #: minutes of CGM the trend is taken over
    max_rate: float | None = None  #: the rate's cap, a multiple of the basal rate
    max_iob: float | None = None  #: U: the cap on insulin on board above basal
    peak: float = 75.0  #: minutes: the insulin curve's peak activity
    dia: float = 360.0  #: minutes: the insulin's duration of action

    def __post_init__(self) -> None:
        for key in ("suspend_below", "predict_below", "max_rate", "max_iob"):
            v = getattr(self, key)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"invalid safety {key}={v!r}: a number >= 0, or off")
        for key in ("horizon", "trend", "peak", "dia"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"invalid safety {key}={v!r}: a number of minutes > 0")
        if not 2 * self.peak < self.dia:
            raise ValueError(
                f"invalid safety peak={self.peak!r}: less than half the duration of "
                f"action dia={self.dia!r} (the exponential curve needs it)"
            )
        if all(getattr(self, k) is None for k in ("suspend_below", "predict_below", "max_rate", "max_iob")):
            raise ValueError(
                "a safety layer that does nothing: give suspend_below, predict_below, max_rate or max_iob"
            )

    def describe(self) -> str:
        """One line of what it does (a result's settings and caption)."""
        parts = []
        if self.suspend_below is not None:
            parts.append(f"no insulin while CGM < {self.suspend_below:g} mg/dL")
        if self.predict_below is not None:
            parts.append(
                f"no insulin while CGM {self.horizon:g} min ahead (trend of the last "
                f"{self.trend:g} min) < {self.predict_below:g} mg/dL"
            )
        if self.max_rate is not None:
            parts.append(f"rate at most {self.max_rate:g} x basal")
        if self.max_iob is not None:
            parts.append(
                f"insulin on board above basal at most {self.max_iob:g} U "
                f"(exponential curve, peak {self.peak:g} min, DIA {self.dia:g} min)"
            )
        return "; ".join(parts)

    def wrap(self, controller: Any, sim) -> SafeController:
        """``controller`` (of ``sim``'s rows) behind this layer."""
        return SafeController(controller, sim, self)


#: the named layers of ``--safety``
LAYERS = {
    "lgs": SafetyLayer("lgs", suspend_below=70.0),
    "plgs": SafetyLayer("plgs", suspend_below=70.0, predict_below=80.0),
    "cap": SafetyLayer("cap", max_rate=4.0, max_iob=3.0),
}


def get(spec: str) -> SafetyLayer:
    """A named layer (:data:`LAYERS`) or ``key=value,...`` of :class:`SafetyLayer`'s fields
    (``off`` for a part switched off), e.g. ``suspend_below=65,max_iob=2``; ValueError (one
    line) otherwise."""
    if spec in LAYERS:
        return LAYERS[spec]
    fields = {f.name for f in dataclasses.fields(SafetyLayer)} - {"name"}
    values: dict[str, Any] = {}
    for item in filter(None, (s.strip() for s in spec.split(","))):
        key, eq, text = item.partition("=")
        if not eq or key.strip() not in fields:
            raise ValueError(
                f"unknown safety layer {spec!r}; valid: {', '.join(LAYERS)}, or KEY=VALUE,... "
                f"of {', '.join(sorted(fields))}"
            )
        try:
            values[key.strip()] = None if text.strip() == "off" else float(text)
        except ValueError:
            raise ValueError(f"safety {key.strip()}={text!r}: a number or off") from None
    if not values:
        raise ValueError(f"unknown safety layer {spec!r}; valid: {', '.join(LAYERS)}")
    return SafetyLayer(name="safety", **values)


def iob_fraction(age: Tensor, peak: float = 75.0, dia: float = 360.0) -> Tensor:
    """The share of a dose still on board ``age`` minutes after it (1 at 0, 0 from ``dia`` on):
    the exponential insulin curve of Loop and OpenAPS (peak activity at ``peak`` minutes)."""
    tau = peak * (1 - peak / dia) / (1 - 2 * peak / dia)
    a = 2 * tau / dia
    S = 1 / (1 - a + (1 + a) * math.exp(-dia / tau))
    t = torch.clamp(age, min=0.0)
    left = 1 - S * (1 - a) * ((t**2 / (tau * dia * (1 - a)) - t / tau - 1) * torch.exp(-t / tau) + 1)
    return torch.where(t < dia, left, torch.zeros_like(left))


class SafeController:
    """A controller behind a :class:`SafetyLayer`: the same ``reset(sim, rows)`` and ``act(sim)``
    (insulin in U/min, [B]), the layer applied to what the controller asks for."""

    def __init__(self, inner: Any, sim, layer: SafetyLayer):
        self.inner, self.layer = inner, layer
        self.name = f"{getattr(inner, 'name', type(inner).__name__)}+{layer.name}"
        self.M = sim.config.control_minutes
        self.basal = sim.basal.clone()
        self.trend_steps = max(1, int(round(layer.trend / self.M)))
        n = int(math.ceil(layer.dia / self.M))
        #: U above basal delivered in each of the last n steps, newest first
        self.above = torch.zeros((len(sim), n), dtype=sim.dtype, device=sim.device)
        ages = (torch.arange(n, dtype=sim.dtype, device=sim.device) + 0.5) * self.M
        self.on_board = iob_fraction(ages, layer.peak, layer.dia)  #: share left, by step age

    def reset(self, sim, rows: Tensor | None = None) -> None:
        self.inner.reset(sim, rows)
        if rows is None:
            self.above.zero_()
        else:
            self.above[rows] = 0.0

    def iob(self) -> Tensor:
        """[B] insulin on board above basal (U)."""
        return self.above @ self.on_board

    def suspended(self, sim) -> Tensor:
        """[B] bool: rows whose insulin the layer stops this step."""
        layer = self.layer
        cgm = sim.last("cgm")
        stop = torch.zeros(len(cgm), dtype=torch.bool, device=cgm.device)
        if layer.suspend_below is not None:
            stop |= cgm < layer.suspend_below
        if layer.predict_below is not None:
            past = sim.history("cgm")[:, -1 - self.trend_steps]
            slope = torch.where(past > 0, (cgm - past) / (self.trend_steps * self.M), torch.zeros_like(cgm))
            stop |= cgm + slope * layer.horizon < layer.predict_below
        return stop

    def act(self, sim) -> Tensor:
        u = torch.as_tensor(self.inner.act(sim), dtype=self.basal.dtype, device=self.basal.device)
        u = u.expand(len(self.basal)) if u.dim() == 0 else u.reshape(len(self.basal))
        layer = self.layer
        u = torch.where(self.suspended(sim), torch.zeros_like(u), u)
        if layer.max_rate is not None:
            u = torch.minimum(u, layer.max_rate * self.basal)
        if layer.max_iob is not None:  # iob + (u - basal)·M <= max_iob
            room = torch.clamp(layer.max_iob - self.iob(), min=0.0) / self.M
            u = torch.minimum(u, self.basal + room)
        self.above = torch.cat([((u - self.basal) * self.M)[:, None], self.above[:, :-1]], 1)
        return u


def wrap_factory(make: Callable[[Any], Any], layer: SafetyLayer) -> Callable[[Any], SafeController]:
    """A controller factory whose controllers are behind ``layer``."""
    return lambda sim: SafeController(make(sim), sim, layer)
