"""The training procedure of SPEC §6 in one process, top to bottom.

    for each epoch:  collect one training episode per parallel rollout (TorchRL Collector,
                     exploration by sampling π), ``utd`` SAC updates per transition from
                     the replay buffer; validate the epoch's policy (deterministic tanh(μ))
                     on validation seeds with the evaluation harness; checkpoint it.
    then:            select the epoch (no early termination, min BG ≥ 30 mg/dL, lowest
                     risk), evaluate it on the test seeds with PID and BB beside it.

The Ray layer (workers/) reuses these pieces unchanged.
"""
from __future__ import annotations

import dataclasses
import io
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler
from torchrl.envs.utils import ExplorationType

from glucorl import seeds as seed_pools
from glucorl.agents.config import TrainConfig
from glucorl.agents.networks import deterministic_action, make_modules
from glucorl.agents.sac import SAC
from glucorl.envs import GlucoseEnv, PolicyController
from glucorl.evaluation import (Protocol, Rollouts, baseline_factory, get_protocol, run_rollouts,
                                write_results)
from glucorl.io import atomic_save_figure, atomic_write_bytes, atomic_write_json

CHECKPOINT_FORMAT = "glucorl-policy-1"
MIN_BG_SELECT = 30.0  # mg/dL


class CheckpointError(ValueError):
    """A checkpoint that cannot be used (corrupt, another format or network shape)."""


# ------------------------------------------------------------------ model selection
def select_epoch(records: list[dict[str, Any]]) -> dict[str, Any] | None:
    """SPEC §6: drop epochs whose validation terminated early or had min BG < 30 mg/dL;
    the lowest validation risk among the rest wins (None if every epoch was dropped)."""
    ok = [r for r in records if not r["val_terminated"] and r["val_min_bg"] >= MIN_BG_SELECT]
    return min(ok, key=lambda r: r["val_risk"]) if ok else None


def select_restart(best: list[dict[str, Any] | None]) -> int | None:
    """Index of the best restart by the same rule applied to each restart's selected epoch."""
    cands = [(r["val_risk"], i) for i, r in enumerate(best) if r is not None]
    return min(cands)[1] if cands else None


# ------------------------------------------------------------------ checkpoints
def save_policy(path: Path, cfg: TrainConfig, patient: str, modules, record: dict[str, Any]) -> None:
    actor, qvalue, value = modules
    save_policy_states(path, cfg, patient, {"actor": actor.state_dict(), "qvalue": qvalue.state_dict(),
                                            "value": value.state_dict()}, record)


def save_policy_states(path: Path, cfg: TrainConfig, patient: str, states: dict[str, Any],
                       record: dict[str, Any]) -> None:
    """Write a checkpoint (format glucorl-policy-1) from the three networks' state dicts."""
    state = {"format": CHECKPOINT_FORMAT, "method": cfg.method, "patient": patient,
             "net": dataclasses.asdict(cfg.net), "obs_shape": list(cfg.env.obs_shape),
             "env": dataclasses.asdict(cfg.env), "record": record,
             **{k: states[k] for k in ("actor", "qvalue", "value")}}
    atomic_torch_save(path, state)


def atomic_torch_save(path: Path, obj: Any) -> None:
    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    return load_torch_file(path, CHECKPOINT_FORMAT, CheckpointError, "checkpoint")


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


def load_into(modules, state: dict[str, Any], cfg: TrainConfig) -> None:
    """Load a checkpoint's weights, refusing one of another network shape."""
    if state["net"] != dataclasses.asdict(cfg.net) or tuple(state["obs_shape"]) != cfg.env.obs_shape:
        raise CheckpointError(f"checkpoint network {state['net']} / observation {state['obs_shape']} "
                              f"does not match {dataclasses.asdict(cfg.net)} / {list(cfg.env.obs_shape)}")
    for m, key in zip(modules, ("actor", "qvalue", "value")):
        m.load_state_dict(state[key])


# ------------------------------------------------------------------ evaluation helpers
def protocol_of(cfg: TrainConfig) -> Protocol:
    base = get_protocol("paper")
    return dataclasses.replace(base, name=f"train-{cfg.preset}", sim=cfg.env.sim,
                               warmup=cfg.env.warmup, warmup_days=cfg.env.warmup_days,
                               warmup_controller=cfg.env.warmup_controller)


def policy_factory(actor, cfg: TrainConfig) -> Callable:
    return lambda sim: PolicyController(sim, cfg.env, lambda obs: deterministic_action(actor, obs))


def validate(actor, cfg: TrainConfig, patient: str) -> dict[str, float]:
    seeds = [seed_pools.validation_seed(cfg.seed_base, i) for i in range(cfg.val_rollouts)]
    r = run_rollouts(policy_factory(actor, cfg), [patient] * len(seeds), seeds,
                     protocol_of(cfg), cfg.val_days)
    m = r.metrics()
    return {"val_risk": float(np.mean(m["risk"])), "val_min_bg": float(np.min(m["min_bg"])),
            "val_terminated": bool(np.any(m["terminated"])), "val_eu": float(np.mean(m["eu"]))}


# ------------------------------------------------------------------ training
@dataclass
class RunResult:
    records: list[dict[str, Any]]
    best: dict[str, Any] | None
    out: Path


def train_one(cfg: TrainConfig, patient: str, out: Path, *, restart: int = 0,
              source_checkpoint: str | None = None, progress: bool = True,
              log: Callable[[dict[str, Any]], None] | None = None) -> RunResult:
    """Train one restart of ``cfg.method`` on ``patient``; checkpoints in ``out/checkpoints``."""
    from tqdm import tqdm

    torch.manual_seed(1000 * cfg.seed_base + restart)
    ckpt_dir = out / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    modules = make_modules(cfg.net, cfg.env.obs_shape)
    if source_checkpoint:
        load_into(modules, load_checkpoint(source_checkpoint), cfg)
    actor = modules[0]
    sac = SAC(*modules, cfg.sac)
    env = GlucoseEnv([patient] * cfg.n_envs, cfg.env, seed_base=cfg.seed_base, pool="train")
    buffer = ReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size), sampler=RandomSampler(),
                          batch_size=cfg.batch_size)
    collector = Collector(env, actor, frames_per_batch=cfg.n_envs * cfg.frames_per_batch,
                          total_frames=-1, init_random_frames=cfg.random_frames,
                          exploration_type=ExplorationType.RANDOM,
                          auto_register_policy_transforms=False)
    batches = iter(collector)
    frames_per_epoch = cfg.env.episode_steps * cfg.n_envs
    records: list[dict[str, Any]] = []
    t_start = time.monotonic()
    updates, frames, debt = 0, 0, 0.0
    bar = tqdm(total=cfg.epochs, unit="epoch", desc=f"{cfg.method} {patient}", disable=not progress)
    try:
        for epoch in range(cfg.epochs):
            ep_frames, ep_reward, losses = 0, 0.0, {}
            t_epoch = time.monotonic()
            while ep_frames < frames_per_epoch:
                data = next(batches).reshape(-1)
                buffer.extend(data)
                n = data.numel()
                ep_frames += n
                frames += n
                ep_reward += float(data["next", "reward"].sum())
                if frames >= cfg.random_frames and len(buffer) >= cfg.batch_size:
                    debt += cfg.utd * n
                    while debt >= 1:
                        losses = sac.update(buffer.sample())
                        updates += 1
                        debt -= 1
            record = {"epoch": epoch, "train_return": ep_reward / cfg.n_envs / cfg.env.reward_scale,
                      "frames": frames, "updates": updates,
                      "updates_per_s": updates / max(1e-9, time.monotonic() - t_start),
                      "epoch_seconds": time.monotonic() - t_epoch, **losses,
                      **validate(actor, cfg, patient)}
            record["wall_minutes"] = (time.monotonic() - t_start) / 60
            records.append(record)
            save_policy(ckpt_dir / f"epoch_{epoch:04d}.pt", cfg, patient, modules, record)
            atomic_write_json(out / "epochs.json", records)
            if log is not None:
                log(record)
            bar.update(1)
            bar.set_postfix(val_risk=f"{record['val_risk']:.2f}", min_bg=f"{record['val_min_bg']:.0f}",
                            upd_s=f"{record['updates_per_s']:.0f}")
            if cfg.minutes is not None and record["wall_minutes"] >= cfg.minutes:
                break
    finally:
        bar.close()
        collector.shutdown()
    best = select_epoch(records)
    return RunResult(records, best, out)


def learning_curve(records: list[dict[str, Any]], path: Path, title: str) -> None:
    """Training return, validation risk and min validation BG per epoch."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [r["epoch"] for r in records]
    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    axes[0].plot(ep, [r["train_return"] for r in records])
    axes[0].set_ylabel("training return")
    axes[1].plot(ep, [r["val_risk"] for r in records], color="C1")
    axes[1].set_ylabel("validation risk")
    axes[1].set_yscale("log")
    axes[2].plot(ep, [r["val_min_bg"] for r in records], color="C2")
    axes[2].axhline(MIN_BG_SELECT, color="k", lw=0.8, ls="--")
    axes[2].set_ylabel("min validation BG (mg/dL)")
    axes[2].set_xlabel("epoch")
    fig.suptitle(title)
    fig.tight_layout()
    atomic_save_figure(fig, path, dpi=110)


def test_metrics(m: dict[str, np.ndarray]) -> dict[str, float]:
    """The test figures kept per checkpoint: median (IQR) risk, time in 70-180, failures."""
    q25, med, q75 = np.percentile(m["risk"], [25, 50, 75])
    return {"test_risk": float(med), "test_risk_q25": float(q25), "test_risk_q75": float(q75),
            "test_eu": float(np.median(m["eu"])), "test_fail_rate": float(100 * np.mean(m["failure"])),
            "test_terminated": float(100 * np.mean(m["terminated"]))}


def test_results(actor, cfg: TrainConfig, patient: str, baselines: tuple[str, ...] = ()
                 ) -> dict[str, tuple[Rollouts, dict[str, np.ndarray]]]:
    """The policy (and ``baselines``) on the test seeds of ``cfg``: {method: (rollouts, metrics)}."""
    seeds = [seed_pools.test_seed(cfg.seed_base, k) for k in range(cfg.test_rollouts)]
    protocol = protocol_of(cfg)
    names = [patient] * len(seeds)
    r = run_rollouts(policy_factory(actor, cfg), names, seeds, protocol, cfg.test_days)
    results = {cfg.method: (r, r.metrics())}
    paper = get_protocol("paper")
    for b in baselines:
        rb = run_rollouts(baseline_factory(b, paper), names, seeds, protocol, cfg.test_days)
        results[b] = (rb, rb.metrics())
    return results


test_results.__test__ = False


def write_test_results(cfg: TrainConfig, patient: str, results, out: Path, checkpoint: Path,
                       record: dict[str, Any]) -> dict[str, Any]:
    meta = {"train_config": cfg.to_dict(), "patient": patient, "checkpoint": str(checkpoint),
            "selected": record, "protocol": protocol_of(cfg).to_dict()}
    return write_results(out, results, meta, title=f"{cfg.method} on {patient} ({cfg.preset} preset)")


def test_evaluation(cfg: TrainConfig, patient: str, checkpoint: Path, out: Path,
                    baselines: tuple[str, ...] = ("pid", "bb")) -> dict[str, Any]:
    """The selected policy on the test seeds, with the baselines on the same seeds."""
    state = load_checkpoint(checkpoint)
    modules = make_modules(cfg.net, cfg.env.obs_shape)
    load_into(modules, state, cfg)
    results = test_results(modules[0], cfg, patient, baselines)
    return write_test_results(cfg, patient, results, out, checkpoint, state["record"])


test_evaluation.__test__ = False


def run_training(cfg: TrainConfig, patient: str, out: Path, *, restarts: int = 1,
                 source_checkpoint: str | None = None, progress: bool = True) -> dict[str, Any]:
    """Restarts, best-restart choice, learning curves and the test evaluation, in ``out``."""
    if cfg.method == "rl-trans" and not source_checkpoint:
        raise ValueError("rl-trans fine-tunes a trained model: give --source-checkpoint")
    if source_checkpoint:  # refuse a bad source before anything is written
        load_into(make_modules(cfg.net, cfg.env.obs_shape), load_checkpoint(source_checkpoint), cfg)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "config.json", {"config": cfg.to_dict(), "patient": patient,
                                            "restarts": restarts, "source_checkpoint": source_checkpoint})
    per_restart = cfg if cfg.minutes is None else dataclasses.replace(cfg, minutes=cfg.minutes / restarts)
    runs = []
    for r in range(restarts):
        res = train_one(per_restart, patient, out / f"restart_{r}", restart=r,
                        source_checkpoint=source_checkpoint, progress=progress)
        learning_curve(res.records, res.out / "learning_curve.png", f"{cfg.method} {patient}, restart {r}")
        runs.append(res)
    i = select_restart([r.best for r in runs])
    if i is None:  # no epoch passed the safety filter: say so, and fall back to lowest risk
        i, rec = min(((k, rec) for k, run in enumerate(runs) for rec in run.records),
                     key=lambda kr: kr[1]["val_risk"])
        selection = "no epoch passed the filter (terminated or min BG < 30); lowest risk used"
    else:
        rec = runs[i].best
        selection = "lowest validation risk among epochs without termination and min BG >= 30"
    ckpt = runs[i].out / "checkpoints" / f"epoch_{rec['epoch']:04d}.pt"
    learning_curve(runs[i].records, out / "learning_curve.png", f"{cfg.method} {patient} (restart {i})")
    summary = test_evaluation(cfg, patient, ckpt, out)
    atomic_write_json(out / "selection.json", {"restart": i, "epoch": rec["epoch"], "rule": selection,
                                               "checkpoint": str(ckpt), "record": rec})
    return summary
