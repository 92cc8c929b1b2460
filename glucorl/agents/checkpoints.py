"""Checkpoints of trained policies (format ``glucorl-policy-1``) and the torch-file loader.

A checkpoint is one run's networks as the state dicts of its TorchRL modules
(:func:`glucorl.agents.networks.make_modules`: ``ProbabilisticActor`` and two
``ValueOperator``) with the settings that shaped them (method, patient, network, observation
and environment settings), the epoch's record and the run's temperature ``log_alpha`` (a
float, ln α; absent in checkpoints written before it was kept), what fine-tuning that run
goes on with. The stacked engine trains K runs at once;
:func:`split` turns its stacked networks into K such checkpoints, and :func:`stacked_weights`
turns checkpoints back into the stacked policy weights the collectors and evaluators act with.
"""
from __future__ import annotations

import dataclasses
import io
import math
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


def atomic_torch_save(path: Path, obj: Any) -> None:
    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_torch_file(path: str | Path, fmt: str | None, error: type[Exception], what: str) -> Any:
    """torch.load of a glucorl file; ``error`` with a one-line reason if it is missing,
    corrupt, or (``fmt`` given) not a dict of that format."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise error(f"{what} {str(path)!r} does not exist") from None
    except Exception as exc:  # noqa: BLE001 - torch raises many kinds on corrupt files
        raise error(f"{what} {str(path)!r} is corrupt or not a glucorl {what} "
                    f"({type(exc).__name__})") from None
    if fmt is not None and (not isinstance(state, dict) or state.get("format") != fmt):
        raise error(f"{str(path)!r} is not a {fmt} file")
    return state


def checkpoint(cfg: TrainConfig, patient: str, states: dict[str, Any], record: dict[str, Any],
               log_alpha: float) -> dict[str, Any]:
    """A checkpoint of one run from its three networks' state dicts and its ln α."""
    return {"format": CHECKPOINT_FORMAT, "method": cfg.method, "patient": patient,
            "train_patients": list(cfg.run_patients(patient)),
            "net": dataclasses.asdict(cfg.net), "obs_shape": list(cfg.env.obs_shape),
            "env": dataclasses.asdict(cfg.env), "record": record, "log_alpha": float(log_alpha),
            **{k: states[k] for k in stacked.NETS}}


def save(path: Path, cfg: TrainConfig, patient: str, states: dict[str, Any],
         record: dict[str, Any], log_alpha: float | None = None) -> None:
    """:func:`checkpoint` to ``path``; ``log_alpha`` None: a fresh run's, ln ``cfg.sac.alpha_init``."""
    la = math.log(cfg.sac.alpha_init) if log_alpha is None else log_alpha
    atomic_torch_save(path, checkpoint(cfg, patient, states, record, la))


def load(path: str | Path) -> dict[str, Any]:
    return load_torch_file(path, CHECKPOINT_FORMAT, CheckpointError, "checkpoint")


def check_shape(state: dict[str, Any], cfg: TrainConfig) -> None:
    """Refuse a checkpoint of another network shape or observation than ``cfg``'s."""
    if state["net"] != dataclasses.asdict(cfg.net) or tuple(state["obs_shape"]) != cfg.env.obs_shape:
        raise CheckpointError(f"checkpoint network {state['net']} / observation {state['obs_shape']} "
                              f"does not match {dataclasses.asdict(cfg.net)} / {list(cfg.env.obs_shape)}")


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
    other = [f"{k}={env.get(k)!r} (this run: {getattr(cfg.env, k)!r})"
             for k in keys if env.get(k) != getattr(cfg.env, k)]
    if other:
        raise CheckpointError(f"source checkpoint of {state.get('method')} acts with another action "
                              f"map: {', '.join(other)}")


def per_run(params: TensorDict, stats: TensorDict, cfg: TrainConfig, patients: list[str],
          records: list[dict[str, Any]], log_alpha: torch.Tensor) -> list[dict[str, Any]]:
    """K per-run checkpoints from stacked networks and temperatures ``log_alpha`` [K] (run k:
    ``patients[k]``, ``records[k]``)."""
    states = stacked.to_states(params, stats, cfg.net, cfg.env.obs_shape)
    return [checkpoint(cfg, p, s, r, la)
            for p, s, r, la in zip(patients, states, records, log_alpha.tolist())]


def stacked_networks(states: list[dict[str, Any]], cfg: TrainConfig) -> tuple[TensorDict, TensorDict]:
    """Stacked (params, stats) [K] of K checkpoints (or their state dicts), shape-checked.

    The networks only: a learner started from them (RL-Trans from its source) draws its own
    target V, optimiser and temperature, log α = ln ``cfg.sac.alpha_init`` (SPEC §6: RL-Trans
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
