"""Checkpoints of trained policies (format ``glucorl-policy-1``) and the torch-file loader.

A checkpoint is one run's networks as the state dicts of its TorchRL modules
(:func:`glucorl.agents.networks.make_modules`: ``ProbabilisticActor`` and two
``ValueOperator``) with the settings that shaped them (method, patient, network, observation
and environment settings), the epoch's record and the run's temperature ``log_alpha`` (a
float, ln α; absent in checkpoints written before it was kept), what fine-tuning that run
goes on with. The stacked engine trains K runs at once;
:func:`split` turns its stacked networks into K such checkpoints, and :func:`stacked_weights`
turns checkpoints back into the stacked policy weights the collectors and evaluators act with.

Safe to load: a checkpoint holds tensors and plain data only (str, int, float, bool, None,
lists and dicts; the settings as :func:`plain` makes them, which a JSON round trip leaves
as they are), and :func:`load` reads it with ``torch.load(weights_only=True)``, which cannot
run code from the file. A file that needs more (a pickled object of any class: a crafted
file's ``__reduce__``, or numpy scalars of a checkpoint written by hand) is refused with
:class:`UntrustedCheckpointError`, naming what it holds, before anything in it runs;
``load(path, trust=True)`` (``--trust-checkpoint`` on the command line) reads it with the full
pickle after a warning (:class:`TrustedCheckpointWarning`). Checkpoints written by glucorl
so far hold plain data already and load without it. The job's own run state and replay
shards (``workers/run.py``) hold TensorDicts and go through :func:`load_torch_file`.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import pickletools
import warnings
import zipfile
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from glucorl.agents import stacked
from glucorl.agents.config import TrainConfig
from glucorl.envs import LEGACY_MA_MAP
from glucorl.io import atomic_write_bytes

CHECKPOINT_FORMAT = "glucorl-policy-1"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used (corrupt, another format or network shape)."""


class UntrustedCheckpointError(CheckpointError):
    """A checkpoint that holds more than tensors and plain data: reading it would run the
    pickle's code (refused unless ``trust=True`` / ``--trust-checkpoint``)."""


class TrustedCheckpointWarning(UserWarning):
    """A checkpoint read with the full pickle because the caller trusted it."""


def atomic_torch_save(path: Path, obj: Any) -> None:
    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_torch_file(
    path: str | Path, fmt: str | None, error: type[Exception], what: str, *, weights_only: bool = False
) -> Any:
    """torch.load of a glucorl file; ``error`` with a one-line reason if it is missing,
    corrupt, or (``fmt`` given) not a dict of that format. With the full pickle unless
    ``weights_only``: for the files a job writes for itself (its run state and replay shards,
    TensorDicts); a checkpoint, which people share, goes through :func:`load`."""
    try:
        with warnings.catch_warnings():  # torch's note on a pickle protocol it reads warily
            warnings.simplefilter("ignore", UserWarning)
            state = torch.load(path, map_location="cpu", weights_only=weights_only)
    except FileNotFoundError:
        raise error(f"{what} {str(path)!r} does not exist") from None
    except Exception as exc:  # noqa: BLE001 - torch raises many kinds on corrupt files
        raise error(
            f"{what} {str(path)!r} is corrupt or not a glucorl {what} ({type(exc).__name__})"
        ) from None
    if fmt is not None and (not isinstance(state, dict) or state.get("format") != fmt):
        raise error(f"{str(path)!r} is not a {fmt} file")
    return state


def pickled_globals(path: str | Path) -> list[str] | None:
    """The classes and functions (``module.name``) a torch file or pickle would import when
    unpickled beyond what ``torch.load(weights_only=True)`` allows, read from its opcodes
    without running any; None when the file is no pickle at all (corrupt)."""
    path = Path(path)
    if zipfile.is_zipfile(path):
        try:
            return list(torch.serialization.get_unsafe_globals_in_checkpoint(path))
        except Exception:  # noqa: BLE001 - a damaged archive
            return None
    names: list[str] = []
    strings: list[str] = []  # the last strings pushed: STACK_GLOBAL's module and name
    try:
        for op, arg, _ in pickletools.genops(path.read_bytes()):
            if op.name == "GLOBAL":
                names.append(str(arg).replace(" ", "."))
            elif op.name == "STACK_GLOBAL" and len(strings) >= 2:
                names.append(f"{strings[-2]}.{strings[-1]}")
            elif isinstance(arg, str):
                strings.append(arg)
            elif op.name == "STOP":
                break
    except Exception:  # noqa: BLE001 - not a pickle
        return None
    return names


def plain(value: Any) -> Any:
    """``value`` as plain data (dict, list, str, int, float, bool, None): what a checkpoint's
    settings and record are saved as, so ``torch.load(weights_only=True)`` reads them and a
    JSON round trip leaves them as they are (tuples become lists, numpy and 0-d torch
    scalars Python numbers, dict keys strings)."""

    def convert(v: Any) -> Any:
        if hasattr(v, "tolist"):  # numpy arrays and scalars, tensors
            return v.tolist()
        raise TypeError(f"a checkpoint's settings hold plain data only, not {type(v).__name__}")

    return json.loads(json.dumps(value, default=convert))


def checkpoint(
    cfg: TrainConfig, patient: str, states: dict[str, Any], record: dict[str, Any], log_alpha: float
) -> dict[str, Any]:
    """A checkpoint of one run from its three networks' state dicts and its ln α: tensors
    and plain data only (:func:`plain`), so :func:`load` reads it with ``weights_only=True``."""
    meta = plain(
        {
            "format": CHECKPOINT_FORMAT,
            "method": cfg.method,
            "patient": patient,
            "train_patients": list(cfg.run_patients(patient)),
            "net": dataclasses.asdict(cfg.net),
            "obs_shape": list(cfg.env.obs_shape),
            "env": dataclasses.asdict(cfg.env),
            "record": record,
            "log_alpha": float(log_alpha),
        }
    )
    return meta | {k: states[k] for k in stacked.NETS}


def save(
    path: Path,
    cfg: TrainConfig,
    patient: str,
    states: dict[str, Any],
    record: dict[str, Any],
    log_alpha: float | None = None,
) -> None:
    """:func:`checkpoint` to ``path``; ``log_alpha`` None: a fresh run's, ln ``cfg.sac.alpha_init``."""
    la = math.log(cfg.sac.alpha_init) if log_alpha is None else log_alpha
    atomic_torch_save(path, checkpoint(cfg, patient, states, record, la))


#: how the one-line refusal of an unsafe checkpoint ends: what to do if it is trusted
TRUST_HINT = (
    "if you trust where it came from (e.g. a checkpoint of an older glucorl), "
    "pass --trust-checkpoint (Python: trust=True)"
)


def load(path: str | Path, *, trust: bool = False) -> dict[str, Any]:
    """The checkpoint at ``path`` (format ``glucorl-policy-1``), read with
    ``torch.load(weights_only=True)``: tensors and plain data only, no code of the file runs.
    One that holds other objects raises :class:`UntrustedCheckpointError` (one line, naming
    them) unless ``trust``, which reads it with the full pickle after a
    :class:`TrustedCheckpointWarning`; a missing, corrupt or foreign file raises
    :class:`CheckpointError`."""
    try:
        return _complete(
            load_torch_file(path, CHECKPOINT_FORMAT, CheckpointError, "checkpoint", weights_only=True), path
        )
    except CheckpointError:
        names = pickled_globals(path) if Path(path).is_file() else None
        if not names:  # missing, no pickle, or plain data that is not a checkpoint
            raise
    shown = ", ".join(sorted(set(names))[:4]) + (", ..." if len(set(names)) > 4 else "")
    if not trust:
        raise UntrustedCheckpointError(
            f"checkpoint {str(path)!r} holds Python objects besides tensors and plain data "
            f"({shown}): reading it could run code from the file, so it is refused; {TRUST_HINT}"
        )
    warnings.warn(
        f"reading checkpoint {str(path)!r} with the full pickle (trusted): it holds "
        f"{shown}, and the file's code runs as it loads",
        TrustedCheckpointWarning,
        stacklevel=2,
    )
    state = load_torch_file(path, CHECKPOINT_FORMAT, CheckpointError, "checkpoint")
    try:  # from here on plain data like every other checkpoint
        state = {k: (v if k in stacked.NETS else plain(v)) for k, v in state.items()}
    except TypeError as exc:
        raise CheckpointError(f"checkpoint {str(path)!r}: {exc}") from None
    return _complete(state, path)


#: what every checkpoint holds (``log_alpha`` is absent in those written before it was kept)
REQUIRED = ("method", "patient", "net", "obs_shape", "env", *stacked.NETS)


def _complete(state: dict[str, Any], path: str | Path) -> dict[str, Any]:
    missing = [k for k in REQUIRED if k not in state]
    if missing:
        raise CheckpointError(f"checkpoint {str(path)!r} lacks {', '.join(missing)}")
    bad = [
        k
        for k in stacked.NETS
        if not isinstance(state[k], dict) or not all(isinstance(t, torch.Tensor) for t in state[k].values())
    ]
    if bad:
        raise CheckpointError(f"checkpoint {str(path)!r}: {', '.join(bad)} must be state dicts of tensors")
    return state


def check_shape(state: dict[str, Any], cfg: TrainConfig) -> None:
    """Refuse a checkpoint of another network shape or observation than ``cfg``'s."""
    if state["net"] != dataclasses.asdict(cfg.net) or tuple(state["obs_shape"]) != cfg.env.obs_shape:
        raise CheckpointError(
            f"checkpoint network {state['net']} / observation {state['obs_shape']} "
            f"does not match {dataclasses.asdict(cfg.net)} / {list(cfg.env.obs_shape)}"
        )


#: what a policy's outputs mean: a source must share them with the run that starts from it
#: (and, for RL-MA, ``ma_map``)
ACTION_SETTINGS = ("variant", "residual_basal", "action_scale")


def check_source(state: dict[str, Any], cfg: TrainConfig) -> None:
    """Refuse a source checkpoint (RL-Trans) that ``cfg``'s run cannot start from: another
    network shape or observation, or another action map (its actions would mean other doses;
    a checkpoint without ``ma_map`` ran :data:`~glucorl.envs.LEGACY_MA_MAP`)."""
    check_shape(state, cfg)
    env = {"ma_map": LEGACY_MA_MAP} | (state.get("env") or {})
    keys = ACTION_SETTINGS + (("ma_map",) if cfg.env.variant == "ma" else ())
    other = [
        f"{k}={env.get(k)!r} (this run: {getattr(cfg.env, k)!r})"
        for k in keys
        if env.get(k) != getattr(cfg.env, k)
    ]
    if other:
        raise CheckpointError(
            f"source checkpoint of {state.get('method')} acts with another action map: {', '.join(other)}"
        )


def per_run(
    params: TensorDict,
    stats: TensorDict,
    cfg: TrainConfig,
    patients: list[str],
    records: list[dict[str, Any]],
    log_alpha: torch.Tensor,
) -> list[dict[str, Any]]:
    """K per-run checkpoints from stacked networks and temperatures ``log_alpha`` [K] (run k:
    ``patients[k]``, ``records[k]``)."""
    states = stacked.to_states(params, stats, cfg.net, cfg.env.obs_shape)
    return [
        checkpoint(cfg, p, s, r, la) for p, s, r, la in zip(patients, states, records, log_alpha.tolist())
    ]


def stacked_networks(states: list[dict[str, Any]], cfg: TrainConfig) -> tuple[TensorDict, TensorDict]:
    """Stacked (params, stats) [K] of K checkpoints (or their state dicts), shape-checked.

    The networks only: a learner started from them (RL-Trans from its source) draws its own
    target V, optimiser and temperature, log α = ln ``cfg.sac.alpha_init`` (protocol §6: RL-Trans
    does not carry α from the source), whatever the checkpoint's ``log_alpha``."""
    for s in states:
        if "format" in s:
            check_shape(s, cfg)
    return stacked.load_states(states, cfg.net, cfg.env.obs_shape)


def stacked_weights(states: list[dict[str, Any]], cfg: TrainConfig) -> TensorDict:
    """The stacked policy weights [K] (``params``, ``stats`` of the actors) of K checkpoints:
    what :func:`glucorl.agents.sac.stacked_policy` acts with."""
    params, stats = stacked_networks(states, cfg)
    return policy_weights(params, stats)


def policy_weights(params: TensorDict, stats: TensorDict) -> TensorDict:
    K = params.shape[0]
    return TensorDict({"params": params["actor"], "stats": stats.get("actor", TensorDict({}, [K]))}, [K])
