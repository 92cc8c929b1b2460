"""Validation and test of trained policies with the evaluation harness (protocol §6-§7).

The policies of K runs are evaluated together: every (run, seed) rollout is a row of one
simulator batch, and the stacked policy acts for all rows at once (deterministic tanh(μ),
BatchNorm in eval mode). Run k uses its own seed base b_k: validation seeds
of b_k's validation block (i from :func:`validation_indices`: new ones each epoch, or the same),
its screening and test seeds likewise (:mod:`glucorl.seeds`), every seed checked against its pool, and the training run's
environment settings (start, meals, sensor, action map). An rl-pop run
(:data:`~glucorl.agents.config.POPULATION`) is validated on every one of its training
patients (the same seeds each): its figures are over all of them, with each patient's mean
risk beside them (``val_risk_by_patient``); its test is per test patient (a run named by the
patient).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from glucorl import seeds as seed_pools
from glucorl.agents.config import TrainConfig
from glucorl.agents.sac import stacked_policy
from glucorl.controllers import REFERENCES
from glucorl.envs import ActionMap, observation, oracle_reference
from glucorl.evaluation import (
    Protocol,
    Rollouts,
    baseline_factory,
    get_protocol,
    run_methods,
    run_rollouts,
    write_results,
)
from glucorl.simulation.simulator import Simulator

#: a run to evaluate: (patient, seed base)
EvalRun = tuple[str, int]


def protocol_of(cfg: TrainConfig) -> Protocol:
    """The evaluation protocol of a training config: its simulator and start settings."""
    base = get_protocol("paper")
    return dataclasses.replace(
        base,
        name=f"train-{cfg.preset}",
        sim=cfg.env.sim,
        warmup=cfg.env.warmup,
        warmup_days=cfg.env.warmup_days,
        warmup_controller=cfg.env.warmup_controller,
    )


class StackedPolicyController:
    """K policies as one controller of the harness: the simulator's rows are K blocks of
    equal size, block k acting with run k's policy."""

    def __init__(self, sim: Simulator, cfg: TrainConfig, weights: TensorDict):
        self.cfg, self.weights = cfg, weights
        self.K = weights.shape[0]
        if len(sim) % self.K:
            raise ValueError(f"{len(sim)} rows do not split into {self.K} equal blocks")
        self.actions = ActionMap(sim, cfg.env)
        self._ref = oracle_reference(sim) if cfg.env.variant == "oracle" else None
        self.name = cfg.method

    def reset(self, sim: Simulator, rows: torch.Tensor | None = None) -> None:
        self.actions.reset(rows)

    def act(self, sim: Simulator) -> torch.Tensor:
        obs = observation(sim, self.cfg.env, self._ref)
        a = stacked_policy(self.weights, self.cfg.net, obs.reshape(self.K, -1, *obs.shape[1:]))
        return self.actions(sim, a.reshape(-1, 1))


def rollouts(
    weights: TensorDict,
    cfg: TrainConfig,
    runs: Sequence[EvalRun],
    pool: str,
    n: int,
    days: float,
    first: int = 0,
) -> Rollouts:
    """``n`` rollouts of ``days`` for each run (for each of its patients), on seeds
    ``first`` … ``first + n - 1`` of its ``pool`` (checked: a seed that would leave the pool
    raises :class:`~glucorl.seeds.SeedPoolError`), in one batch: run k's rows are a block, as
    the stacked policy expects."""
    patients = [q for p, _ in runs for q in cfg.run_patients(p) for _ in range(n)]
    seeds = [
        seed_pools.pool_seed(pool, b, first + i)
        for p, b in runs
        for _ in cfg.run_patients(p)
        for i in range(n)
    ]
    seed_pools.check_pool(seeds, pool)
    return run_rollouts(
        lambda sim: StackedPolicyController(sim, cfg, weights),
        patients,
        seeds,
        protocol_of(cfg),
        days,
        max_batch=len(patients),
    )


def _per_run(m: dict[str, np.ndarray], K: int) -> list[dict[str, np.ndarray]]:
    return [{k: v.reshape(K, -1)[i] for k, v in m.items()} for i in range(K)]


def validation_indices(cfg: TrainConfig, epoch: int) -> range:
    """The validation seeds of epoch ``epoch`` (indices i in the seed base's validation block):
    ``val_seeds="per-epoch"`` a new one per rollout and epoch, epoch·val_rollouts + 0 … (protocol §6:
    the authors' validation env took the next seed at every reset), ``"fixed"`` 0 … val_rollouts - 1
    every epoch."""
    first = epoch * cfg.val_rollouts if cfg.val_seeds == "per-epoch" else 0
    return range(first, first + cfg.val_rollouts)


def validate(
    weights: TensorDict, cfg: TrainConfig, runs: Sequence[EvalRun], epoch: int
) -> list[dict[str, float]]:
    """Validation figures of each run at epoch ``epoch`` (what model selection reads), on the
    epoch's :func:`validation_indices`: mean risk, min BG, any termination, mean % time 70-180
    over its rollouts (run full length), and, as the training env would have stopped them,
    ``val_steps`` (mean control steps up to the terminating one) and ``val_reward`` (mean
    unscaled reward per step over those steps: the authors' fallback selection reads both)."""
    from glucorl.envs import episode_figures

    seeds = validation_indices(cfg, epoch)
    ro = rollouts(weights, cfg, runs, "validation", len(seeds), cfg.val_days, seeds.start)
    m = ro.metrics() | episode_figures(ro.bg, cfg.env)
    out = []
    for (name, _), r in zip(runs, _per_run(m, len(runs))):
        fig = {
            "val_risk": float(np.mean(r["risk"])),
            "val_min_bg": float(np.min(r["min_bg"])),
            "val_terminated": bool(np.any(r["terminated"])),
            "val_eu": float(np.mean(r["eu"])),
            "val_steps": float(np.mean(r["steps"])),
            "val_reward": float(np.sum(r["reward"]) / np.sum(r["steps"])),
        }
        patients = cfg.run_patients(name)
        if len(patients) > 1:  # rows: patient-major blocks of val_rollouts
            risk = r["risk"].reshape(len(patients), -1).mean(1)
            fig["val_risk_by_patient"] = {p: float(v) for p, v in zip(patients, risk)}
        out.append(fig)
    return out


def screen(weights: TensorDict, cfg: TrainConfig, runs: Sequence[EvalRun]) -> list[dict[str, Any]]:
    """The safety screen of candidate checkpoints (weights [M], one per entry of ``runs``:
    the candidate's patient and its run's seed base): ``cfg.screen_rollouts`` rollouts of
    ``cfg.screen_days`` each on seeds 0 … n - 1 of the run's screening pool (the same seeds
    for every candidate of a run), in one batch. Per candidate: rollouts, failures (BG < 5
    mg/dL), the lowest BG over them (mg/dL), and its share of the batch's seconds. What passes is
    :func:`glucorl.agents.selection.passes_screen`'s to say."""
    import time

    t0 = time.perf_counter()
    n = cfg.screen_rollouts
    m = rollouts(weights, cfg, runs, "screen", n, cfg.screen_days).metrics()
    seconds = (time.perf_counter() - t0) / len(runs)
    return [
        {
            "rollouts": n,
            "days": cfg.screen_days,
            "failures": int(np.sum(r["failure"])),
            "min_bg": float(np.min(r["min_bg"])),
            "seconds": round(seconds, 3),
        }
        for r in _per_run(m, len(runs))
    ]


def screen_to_the_end(sc, cfg: TrainConfig, patient: str, bases: Sequence[int], checkpoint_of) -> None:
    """Screen ``sc`` (a :class:`glucorl.agents.selection.Screening` of ``patient``'s restarts,
    restart k on seed base ``bases[k]``) in this process, a chunk of candidates per simulator
    batch, until it is decided; ``checkpoint_of(restart, epoch)``: the candidate's file."""
    from glucorl.agents import checkpoints

    while not sc.done:
        chunk = sc.next_chunk()
        weights = checkpoints.stacked_weights(
            [checkpoints.load(checkpoint_of(k, rec["epoch"])) for k, rec in chunk], cfg
        )
        sc.add(screen(weights, cfg, [(patient, bases[k]) for k, _ in chunk]))


def summarize_test(m: dict[str, np.ndarray]) -> dict[str, float]:
    """The test figures kept per checkpoint: median (IQR) risk, time in 70-180, failures."""
    q25, med, q75 = np.percentile(m["risk"], [25, 50, 75])
    return {
        "test_risk": float(med),
        "test_risk_q25": float(q25),
        "test_risk_q75": float(q75),
        "test_eu": float(np.median(m["eu"])),
        "test_fail_rate": float(100 * np.mean(m["failure"])),
        "test_terminated": float(100 * np.mean(m["terminated"])),
    }


def figures_on_test_seeds(
    weights: TensorDict, cfg: TrainConfig, runs: Sequence[EvalRun]
) -> list[dict[str, float]]:
    """Test figures of each run on its test seeds."""
    m = rollouts(weights, cfg, runs, "test", cfg.test_rollouts, cfg.test_days).metrics()
    return [summarize_test(r) for r in _per_run(m, len(runs))]


def results_on_test_seeds(
    weights: TensorDict,
    cfg: TrainConfig,
    runs: Sequence[EvalRun],
    baselines: tuple[str, ...] = (),
    safety=None,
) -> list[dict[str, tuple[Rollouts, dict[str, np.ndarray]]]]:
    """K policies (weights [K], run k's row block) and ``baselines`` on each run's test seeds,
    one simulator batch per method: per run {method: (rollouts, metrics)}, the baselines from
    the same start as the policy. ``safety`` (a :class:`glucorl.safety.SafetyLayer`): also the
    policies behind it, as the row ``METHOD+NAME`` on the same seeds."""
    r = rollouts(weights, cfg, runs, "test", cfg.test_rollouts, cfg.test_days)
    by_method = {cfg.method: r}
    if safety is not None:
        by_method[f"{cfg.method}+{safety.name}"] = run_rollouts(
            lambda sim: safety.wrap(StackedPolicyController(sim, cfg, weights), sim),
            r.patients,
            r.seeds,
            protocol_of(cfg),
            cfg.test_days,
            max_batch=len(r.patients),
        )
    if baselines:  # every baseline in the same simulator batches
        paper = get_protocol("paper")
        by_method |= run_methods(
            {b: baseline_factory(b, paper) for b in baselines},
            r.patients,
            r.seeds,
            protocol_of(cfg),
            cfg.test_days,
            max_batch=len(r.patients) * len(baselines),
        )
    n = cfg.test_rollouts
    out = []
    for k in range(len(runs)):
        rows = slice(k * n, (k + 1) * n)
        parts = {m: _rows(ro, rows) for m, ro in by_method.items()}
        out.append({m: (ro, ro.metrics()) for m, ro in parts.items()})
    return out


def _rows(r: Rollouts, rows: slice) -> Rollouts:
    """The rollouts ``rows`` of ``r``."""
    return dataclasses.replace(
        r,
        patients=r.patients[rows],
        seeds=r.seeds[rows],
        bg=r.bg[rows],
        cgm=r.cgm[rows],
        insulin=r.insulin[rows],
        cho=r.cho[rows],
        groups=r.groups[rows],
    )


def write_test_results(
    cfg: TrainConfig,
    patient: str,
    results,
    out: Path,
    checkpoint: Path | str,
    record: dict[str, Any],
    seed_base: int,
    selection: dict[str, Any] | None = None,
    safety=None,
) -> dict[str, Any]:
    """The test result files of a selected policy; ``selection``: how it was picked (restart,
    epoch, rule, ``safe``: False where no candidate passed the safety screen, the screen);
    ``safety``: the optional safety layer of its ``METHOD+LAYER`` row (glucorl.safety)."""
    meta = {
        "train_config": cfg.to_dict(),
        "patient": patient,
        "checkpoint": str(checkpoint),
        "selected": record,
        "protocol": protocol_of(cfg).to_dict(),
        "seed_base": seed_base,
        "rollouts": cfg.test_rollouts,
        "days": cfg.test_days,
    }
    if selection is not None:
        meta["selection"] = selection
    descriptions = (
        {}
        if safety is None
        else {
            f"{cfg.method}+{safety.name}": f"the {cfg.method} policy behind the safety layer {safety.name}: "
            f"{safety.describe()}"
        }
    )
    first_test_day(results, patient, out / "one_day.png")
    agp_of_test_days(results, patient, out / "agp.png")
    return write_results(
        out,
        results,
        meta,
        title=f"{cfg.method} on {patient} ({cfg.preset} preset)",
        descriptions=descriptions,
    )


def first_test_day(results, patient: str, path: Path) -> None:
    """The first day of the first test rollout of every method (the same seed, meals and
    sensor noise): BG and insulin, meals marked (:func:`glucorl.figures.one_day_figure`)."""
    from types import SimpleNamespace

    from glucorl.evaluation import LABELS
    from glucorl.figures import one_day_figure

    traces = {}
    for method, (r, _) in results.items():
        rows = [i for i, p in enumerate(r.patients) if p == patient][:1]
        if not rows:
            return
        i, n = rows[0], int(round(1440 / r.step_minutes))
        traces[method] = SimpleNamespace(
            bg=r.bg[i : i + 1, :n],
            insulin=r.insulin[i : i + 1, :n],
            cho=r.cho[i : i + 1, :n],
            step_minutes=r.step_minutes,
            seed=r.seeds[i],
        )
    seeds = {t.seed for t in traces.values()}
    if len(seeds) == 1:  # the same seed for every method, or no figure
        one_day_figure(traces, patient, seeds.pop(), path, LABELS)


def agp_of_test_days(results, patient: str, path: Path) -> int:
    """The ambulatory glucose profile of ``patient`` per method over every day of its test
    rollouts (:func:`glucorl.figures.agp_figure`); returns the number of days drawn, 0 where a
    method has no rollout of ``patient`` (no figure)."""
    from types import SimpleNamespace

    from glucorl.evaluation import LABELS
    from glucorl.figures import agp_days, agp_figure

    traces = {}
    for method, (r, _) in results.items():
        rows = [i for i, p in enumerate(r.patients) if p == patient]
        if not rows:
            return 0
        traces[method] = SimpleNamespace(bg=r.bg[rows], step_minutes=r.step_minutes)
    r0 = next(iter(traces.values()))
    n = agp_days(r0.bg, r0.step_minutes).shape[0]
    return agp_figure(
        traces,
        path,
        LABELS,
        f"Ambulatory glucose profile of {patient}: median BG and 25-75 % / 5-95 % bands over {n} test days",
    )


def evaluate_on_test_seeds(
    cfg: TrainConfig,
    patient: str,
    checkpoint: Path,
    out: Path,
    baselines: tuple[str, ...] = REFERENCES,
    seed_base: int | None = None,
    state: dict[str, Any] | None = None,
    safety=None,
) -> dict[str, Any]:
    """A checkpoint on the test seeds (base ``seed_base``, default the config's), with the
    baselines on the same seeds; writes the result files into ``out``. ``state``: the
    checkpoint as already read (default: read here, ``weights_only=True``); ``safety``: also
    the policy behind that :class:`glucorl.safety.SafetyLayer`, a row of its own."""
    from glucorl.agents import checkpoints

    state = checkpoints.load(checkpoint) if state is None else state
    weights = checkpoints.stacked_weights([state], cfg)
    base = cfg.seed_base if seed_base is None else seed_base
    (results,) = results_on_test_seeds(weights, cfg, [(patient, base)], baselines, safety)
    return write_test_results(cfg, patient, results, out, checkpoint, state["record"], base, safety=safety)
