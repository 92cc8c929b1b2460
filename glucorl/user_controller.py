"""Your own controller on the test protocol, beside PID and BB on the same seeds
(docs/controllers.md): ``glucorl.evaluate_controller`` and ``launch.py evaluate --controller
module:Class``.

A controller decides the insulin of every row of a batch at once (the interface of
:mod:`glucorl.controllers`): ``Class(sim)`` is built for a
:class:`~glucorl.simulation.simulator.Simulator` (or a view of some of its rows), then
``reset(sim, rows)`` clears the state of rows that start afresh (``rows`` None: all) and
``act(sim)`` returns insulin in U/min, a tensor of shape [B] (or a number for every row),
held over the next 5-minute control step. It reads what a pump could know: ``sim.last("cgm")``
(mg/dL, the last step's mean CGM), ``sim.history("cgm")`` / ``sim.history("insulin")`` (the last
48 steps), ``sim.last("meal")`` (g/min put on the plate in the last step), ``sim.upcoming_meals()``
(g announced for the next step), ``sim.basal`` (U/min), ``sim.names`` (patients; their CR and CF
``sim.patients``, the rows' :class:`~glucorl.patients.Patient`) and ``sim.t`` (minutes).

Every insulin rate it returns is checked (:class:`CheckedController`): NaN, infinite or
negative insulin ends the evaluation with a one-line :class:`ControllerError` naming the
controller, the patient, the seed and the minute.
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from glucorl import patients as patient_table
from glucorl.controllers import CONTROLLERS, REFERENCES


class ControllerError(ValueError):
    """A user's controller that cannot be evaluated: not importable, without ``act`` /
    ``reset``, failing, or giving NaN, infinite or negative insulin (one line)."""


def _label(controller: Any) -> str:
    name = getattr(controller, "name", None)
    if isinstance(name, str) and name:
        return name
    return getattr(controller, "__name__", type(controller).__name__)


def check_controller_class(obj: Any, spec: str) -> None:
    """Refuse (:class:`ControllerError`) what cannot be a controller factory: a class without
    callable ``act`` and ``reset``, an instance instead of its class, something not callable."""
    if inspect.isclass(obj):
        missing = [m for m in ("act", "reset") if not callable(getattr(obj, m, None))]
        if missing:
            raise ControllerError(
                f"controller {spec} has no {' and no '.join(f'{m}()' for m in missing)} "
                "method: a controller needs act(sim) -> insulin [B] (U/min) and "
                "reset(sim, rows) (docs/controllers.md)"
            )
        return
    if callable(getattr(obj, "act", None)) and not callable(obj):
        raise ControllerError(
            f"controller {spec} is an instance ({type(obj).__name__}): give its "
            "class, or a function that builds one for a simulator, so every batch "
            "gets a fresh controller"
        )
    if not callable(obj):
        raise ControllerError(
            f"controller {spec} is a {type(obj).__name__}, not a class or a function of the simulator"
        )


def load_controller(spec: str) -> Any:
    """The controller class (or factory) named ``module:Class`` (an importable module, the
    working directory included) or ``path/to/file.py:Class``, checked by
    :func:`check_controller_class`; :class:`ControllerError` (one line) if it is not there."""
    module, colon, name = spec.rpartition(":")
    if not (colon and module and name):
        raise ControllerError(
            f"--controller {spec!r}: expected module:Class or file.py:Class, "
            "e.g. my_controllers:ConstantBasal"
        )
    try:
        if module.endswith(".py"):
            path = Path(module)
            if not path.is_file():
                raise ControllerError(f"--controller {spec!r}: no file {module!r}")
            mod_spec = importlib.util.spec_from_file_location(f"glucorl_user_{path.stem}", path)
            mod = importlib.util.module_from_spec(mod_spec)
            sys.modules[mod_spec.name] = mod  # dataclasses and pickling look it up there
            mod_spec.loader.exec_module(mod)
        else:
            if os.getcwd() not in sys.path and "" not in sys.path:
                sys.path.append(os.getcwd())  # as `python -m` would find it
            mod = importlib.import_module(module)
    except ControllerError:
        raise
    except ModuleNotFoundError as exc:
        raise ControllerError(
            f"--controller {spec!r}: cannot import module {module!r} ({exc}); it "
            "must be importable from here (PYTHONPATH or the working folder), or give "
            "a file: path/to/file.py:Class"
        ) from None
    except Exception as exc:  # noqa: BLE001 - whatever the user's module raises as it imports
        raise ControllerError(
            f"--controller {spec!r}: importing {module!r} failed: {type(exc).__name__}: {exc}"
        ) from None
    if not hasattr(mod, name):
        raise ControllerError(f"--controller {spec!r}: module {module!r} has no {name!r}")
    obj = getattr(mod, name)
    check_controller_class(obj, spec)
    return obj


class CheckedController:
    """A user's controller with every call checked: ``act`` must give finite insulin >= 0
    U/min, shape [B] (a number or a 0-d tensor: the same for every row); whatever it raises,
    or a bad rate, becomes a one-line :class:`ControllerError`."""

    def __init__(self, inner: Any, name: str):
        for m in ("act", "reset"):
            if not callable(getattr(inner, m, None)):
                raise ControllerError(
                    f"controller {name}: what it built ({type(inner).__name__}) "
                    f"has no {m}() method (docs/controllers.md)"
                )
        self.inner, self.name = inner, name

    def reset(self, sim, rows: torch.Tensor | None = None) -> None:
        try:
            self.inner.reset(sim, rows)
        except Exception as exc:  # noqa: BLE001
            raise ControllerError(
                f"controller {self.name}: reset(sim, rows) raised {type(exc).__name__}: {exc}"
            ) from None

    def act(self, sim) -> torch.Tensor:
        try:
            out = self.inner.act(sim)
        except ControllerError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise ControllerError(
                f"controller {self.name}: act(sim) raised {type(exc).__name__}: {exc}"
            ) from None
        try:
            u = torch.as_tensor(out, dtype=sim.dtype, device=sim.device)
        except (TypeError, ValueError, RuntimeError):
            raise ControllerError(
                f"controller {self.name}: act(sim) returned {type(out).__name__}; "
                "expected insulin in U/min, a tensor of shape [B]"
            ) from None
        B = len(sim)
        if u.dim() == 0:
            u = u.expand(B)
        if tuple(u.shape) not in ((B,), (B, 1)):
            raise ControllerError(
                f"controller {self.name}: act(sim) returned shape {list(u.shape)} "
                f"for {B} rows; expected [{B}] (insulin in U/min per row)"
            )
        u = u.reshape(B)
        bad = ~torch.isfinite(u) | (u < 0)
        if bad.any():
            i = int(bad.nonzero()[0, 0])
            raise ControllerError(
                f"controller {self.name} gave insulin {float(u[i]):.4g} U/min for {sim.names[i]} "
                f"(seed {int(sim.seeds[i])}) at simulator minute {int(sim.t[i])}: insulin must be "
                f"finite and >= 0 U/min ({int(bad.sum())} of {B} rows)"
            )
        return u


def checked_factory(make: Callable[[Any], Any], name: str) -> Callable[[Any], CheckedController]:
    """``make`` (a class or a function of the simulator) whose controllers are checked."""

    def build(sim):
        try:
            inner = make(sim)
        except ControllerError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise ControllerError(
                f"controller {name}: building it for a simulator failed: {type(exc).__name__}: {exc}"
            ) from None
        return CheckedController(inner, name)

    return build


@dataclass
class ControllerEvaluation:
    """What :func:`evaluate_controller` gives: ``summary`` (as ``summary.json``: per method
    ``risk`` / ``eu`` / ``hypo`` / ``hyper`` → median, q25, q75 (Magni risk, % time), ``fail_rate``
    (%), ``by_group``, pairwise ``comparisons``, ``settings``), ``table`` (``table.md``'s text),
    ``results`` ({method: (Rollouts, per-rollout metrics)}: traces in mg/dL, U/min, g/min) and
    ``out`` (the folder written, or None)."""

    summary: dict[str, Any]
    table: str
    results: dict[str, tuple[Any, dict[str, np.ndarray]]]
    out: Path | None = None

    @property
    def name(self) -> str:
        """The user's controller's row."""
        return next(iter(self.results))


def _patients(patients: str | Sequence[str], table: patient_table.PatientTable) -> list[str]:
    try:
        return table.resolve(patients)
    except patient_table.UnknownPatientError as exc:
        raise ValueError(str(exc)) from None


def evaluate_controller(
    controller: Any,
    *,
    patients: str | Sequence[str] = "all",
    rollouts: int = 100,
    days: float = 10.0,
    baselines: Sequence[str] = REFERENCES,
    name: str | None = None,
    preset: str = "paper",
    warmup: str | None = None,
    seed_base: int = 0,
    out: str | Path | None = None,
    max_batch: int = 3000,
    safety: str | Any | None = None,
    progress: Callable[[int], None] | None = None,
    description: str | None = None,
    table: patient_table.PatientTable | None = None,
) -> ControllerEvaluation:
    """Test ``controller`` on the test protocol beside ``baselines`` (default PID and BB), on
    the same test seeds (protocol §3: indices 0 … ``rollouts`` − 1 of block ``seed_base`` of the
    test pool), from the same start, in the same simulator batches: ``rollouts`` rollouts of
    ``days`` days per patient (``patients``: a name, a list, a group, or ``all``; the paper:
    all 30, 100 rollouts of 10 days), under the ``preset`` protocol (``paper``: protocol §3-§5).

    ``controller``: a class ``Class(sim)`` with ``act(sim)`` → insulin [B] (U/min) and
    ``reset(sim, rows)``, or any function of the simulator that builds one (a
    :class:`glucorl.policy.Policy` from :func:`glucorl.load_policy` is one). Its row is named
    ``name`` (default: its ``name`` attribute, else the class's name). ``safety``: also the
    controller behind that safety layer (:mod:`glucorl.safety`: ``"lgs"``, ``"plgs"``,
    ``"cap"``, ``"key=value,..."`` or a :class:`~glucorl.safety.SafetyLayer`), a row of its own,
    ``NAME+LAYER``, on the same seeds; the other rows are as without it.

    With ``out``: the result files of ``launch.py evaluate`` (``rollouts.csv``,
    ``summary.json``, ``table.md``, ``risk_by_patient.png``, ``one_day.png``, ``agp.png``),
    written as one set (the folder replaced whole; one that holds other files is refused).
    Bad input raises ``ValueError`` (:class:`ControllerError` for the controller) before any
    rollout; a controller that gives NaN or negative insulin raises :class:`ControllerError`
    then, and nothing is written."""
    from glucorl.evaluation import (
        baseline_factory,
        check_results_folder,
        get_protocol,
        markdown_table,
        run_methods,
        seeds_for_test,
        summarize_methods,
        write_results,
    )

    label = _label(controller) if name is None else str(name)
    check_controller_class(controller, label)
    table = table or patient_table.table()
    names = _patients(patients, table)
    bad = [b for b in baselines if b not in CONTROLLERS]
    if bad:
        raise ValueError(f"unknown baseline {bad[0]!r}; valid: {', '.join(CONTROLLERS)}")
    if label in baselines or not label:
        raise ValueError(f"the controller's name {label!r} is a baseline's: give it another (name=...)")
    if not (isinstance(rollouts, int) and rollouts >= 1):
        raise ValueError(f"rollouts must be an integer >= 1 (got {rollouts!r})")
    if not (isinstance(days, (int, float)) and np.isfinite(days) and days > 0):
        raise ValueError(f"days must be a number > 0 (got {days!r})")
    protocol = get_protocol(preset, warmup)
    if out is not None:
        out = Path(out)
        check_results_folder(out)
    makes = {label: checked_factory(controller, label)}
    descriptions = {label: description or _describe(controller)}
    if safety is not None:
        from glucorl import safety as safety_layers

        layer = safety if isinstance(safety, safety_layers.SafetyLayer) else safety_layers.get(str(safety))
        makes[f"{label}+{layer.name}"] = safety_layers.wrap_factory(makes[label], layer)
        descriptions[f"{label}+{layer.name}"] = (
            f"{label} behind the safety layer {layer.name}: {layer.describe()}"
        )
    makes |= {b: baseline_factory(b, protocol) for b in baselines}
    seeds = seeds_for_test(seed_base, rollouts)
    rows_p = [p for p in names for _ in seeds]
    rows_s = [s for _ in names for s in seeds]
    ro = run_methods(
        makes, rows_p, rows_s, protocol, days, max_batch=max_batch, progress=progress, table=table
    )
    results = {m: (r, r.metrics()) for m, r in ro.items()}
    meta = {
        "preset": preset,
        "protocol": protocol.to_dict(),
        "rollouts": rollouts,
        "days": days,
        "seed_base": seed_base,
        "patients": names,
        "controller": label,
        "seeds": {"pool": "test", "first": seeds[0], "last": seeds[-1]},
    }
    title = f"{label} beside {', '.join(baselines) or 'no baseline'}, {preset} protocol"
    if out is None:
        from glucorl.controllers import DESCRIPTIONS

        methods = {m: descriptions.get(m) or DESCRIPTIONS.get(m, m) for m in results}
        summary = summarize_methods(results) | {"settings": {"methods": methods, **meta}}
        return ControllerEvaluation(summary, markdown_table(summary, title), results)
    from glucorl.agents.evaluate import agp_of_test_days, first_test_day
    from glucorl.io import folder_as_a_set

    with folder_as_a_set(out) as tmp:
        summary = write_results(tmp, results, meta, title=title, descriptions=descriptions)
        first_test_day(results, names[0], tmp / "one_day.png")
        agp_of_test_days(results, names[0], tmp / "agp.png")
        table = (tmp / "table.md").read_text()
    return ControllerEvaluation(summary, table, results, out)


def _describe(controller: Any) -> str:
    """The one-line description of a user's controller in a result's settings and caption:
    the first line of its docstring, else its qualified name."""
    doc = (inspect.getdoc(controller) or "").strip().splitlines()
    where = (
        f"{getattr(controller, '__module__', '?')}.{getattr(controller, '__qualname__', _label(controller))}"
    )
    if getattr(controller, "path", None) and hasattr(controller, "method"):  # a Policy
        return f"{controller.method} policy of checkpoint {controller.path}"
    return f"{doc[0]} ({where})" if doc else where
