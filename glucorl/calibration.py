"""The cost estimate's rates measured on this machine, for one plan (``launch.py paper
--dry-run --calibrate``): what :func:`glucorl.experiments.estimate` otherwise takes from the
reference rates measured once on another machine.

* A train stage's learner: :meth:`~glucorl.agents.sac.StackedSAC.update` of the stage's
  networks for its K runs as one group (the stage's own SAC settings and device, so its
  compile mode: eager on the CPU), on random batches of its batch size, timed for about
  ``seconds`` after a first update, on the learner's torch threads. Where one update of K
  agents would take longer than ``seconds`` (judged from one agent's speed), it is measured
  at the largest K that fits, and the calibration says so.
* An evaluation (a baselines stage's, a test stage's checkpoint, an epoch-budget stage's
  validation): :func:`glucorl.experiments.evaluate_items` on that work's batch and horizon,
  one torch thread (as the evaluation tasks run). Its set-up is timed whole and its control
  steps for about ``seconds``, after which it is stopped; the rate is that of the whole
  evaluation at those speeds. The baselines are timed with PID.

Measurements of the same shape are made once.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict

from glucorl import experiments as ex
from glucorl.agents import stacked
from glucorl.agents.checkpoints import policy_weights
from glucorl.agents.config import TrainConfig
from glucorl.agents.sac import StackedSAC

#: rollouts of one batch of a baselines task (glucorl.evaluation.run_rollouts' ``max_batch``)
BASELINE_BATCH = 3000


@dataclass(frozen=True)
class Calibration:
    """Rates measured on this machine for every stage of a plan, and how."""

    rates: dict[str, ex.StageRates]  #: stage name → its rates
    seconds: float  #: the time of each measurement's timed part
    threads: int  #: torch threads of the learner measurements
    notes: tuple[str, ...] = ()  #: where a measurement departs from its stage


def random_batch(
    K: int, B: int, obs_shape: tuple[int, ...], device: str | torch.device = "cpu"
) -> tuple[TensorDict, torch.Tensor]:
    """A replay batch [K, B] of random transitions shaped as the learner's (observations
    ``obs_shape``, actions in [-1, 1], rewards <= 0, none terminated) and its policy noise."""
    td = TensorDict(
        {
            "observation": torch.randn(K, B, *obs_shape),
            "action": torch.rand(K, B, 1) * 2 - 1,
            "reward": -torch.rand(K, B, 1),
            "terminated": torch.zeros(K, B, 1, dtype=torch.bool),
            "next_observation": torch.randn(K, B, *obs_shape),
        },
        [K, B],
    ).to(device)
    return td, torch.randn(K, B, 1, device=device)


def agent_updates_per_s(cfg: TrainConfig, K: int, seconds: float) -> float:
    """Agent-updates/s (K × updates/s) of StackedSAC.update for K agents of ``cfg``'s
    networks, SAC settings and device on a random batch of ``cfg.batch_size`` per agent:
    a first update, then updates for about ``seconds`` (two at least), on the current torch
    threads."""
    return timed_updates(cfg, K, seconds)[0]


def timed_updates(cfg: TrainConfig, K: int, seconds: float) -> tuple[float, float | None]:
    """(agent-updates/s, seconds of the first call where the update is compiled) as
    :func:`agent_updates_per_s` measures them; a compiled update gets 6 more calls before the
    timing (a CUDA graph is captured at the 5th), and CUDA is synchronised around it."""
    params, stats = stacked.init_params(cfg.net, cfg.env.obs_shape, list(range(K)))
    sac = StackedSAC(params, stats, cfg.net, cfg.sac, cfg.device)
    batch, noise = random_batch(K, cfg.batch_size, cfg.env.obs_shape, cfg.device)
    sac.update(batch, noise)  # the first call (compiles where cfg.sac asks)
    for _ in range(6 if sac.mode != "off" else 0):
        sac.update(batch, noise)
    sync = torch.cuda.synchronize if sac.device.type == "cuda" else (lambda: None)
    sync()
    n, t0 = 0, time.perf_counter()
    while n < 2 or time.perf_counter() - t0 < seconds:
        sac.update(batch, noise)
        n += 1
    sync()
    return K * n / (time.perf_counter() - t0), sac.compile_seconds


class _Enough(Exception):
    """Stops an evaluation whose control steps have been timed for long enough."""


def patient_minutes_per_s(
    evaluate: Callable[[Callable[[int], None]], Any], rows: int, steps: int, step_minutes: int, seconds: float
) -> float:
    """Patient-minutes/s of ``evaluate(progress)``, an evaluation of ``rows`` rollouts of
    ``steps`` control steps of ``step_minutes`` that calls ``progress(n)`` as it does n
    more steps: timed whole if it ends within ``seconds`` of its first call, else stopped
    there and its set-up (to the first call, less those steps) plus all its steps at the
    speed timed between the calls."""
    marks: list[tuple[float, int]] = []  # (time, steps done)

    def progress(n: int) -> None:
        marks.append((time.perf_counter(), (marks[-1][1] if marks else 0) + n))
        if n and len(marks) > 1 and marks[-1][0] - marks[0][0] >= seconds:
            raise _Enough

    t0 = time.perf_counter()
    try:
        evaluate(progress)
        return rows * steps * step_minutes / (time.perf_counter() - t0)
    except _Enough:
        (t1, s1), (t2, s2) = marks[0], marks[-1]
        per_step = (t2 - t1) / (s2 - s1)
        return rows * steps * step_minutes / (t1 - t0 - s1 * per_step + steps * per_step)


def _evaluation_rate(
    items: list[ex.Item],
    cfg: TrainConfig,
    weights: TensorDict | None,
    rollouts: int,
    days: float,
    seconds: float,
) -> float:
    """:func:`patient_minutes_per_s` of ``evaluate_items(items, cfg, weights, rollouts, days)``."""
    step = cfg.env.sim.control_minutes
    return patient_minutes_per_s(
        lambda progress: ex.evaluate_items(items, cfg, weights, rollouts, days, progress=progress),
        len(items) * rollouts,
        int(round(days * 1440 / step)),
        step,
        seconds,
    )


def _policies(cfg: TrainConfig, K: int) -> TensorDict:
    """K fresh policies of ``cfg``'s networks, stacked as a checkpoint group's."""
    return policy_weights(*stacked.init_params(cfg.net, cfg.env.obs_shape, list(range(K))))


def calibrate(stages: Sequence[ex.Stage], scale: ex.Scale, seconds: float, threads: int = 1) -> Calibration:
    """Every stage's rates measured here (see the module docstring): ``seconds`` is the timed
    part of each measurement, ``threads`` the learner's torch threads (a job's learner's:
    ``workers.job.plan``)."""
    saved = torch.get_num_threads()
    memo: dict[tuple, Any] = {}
    notes: list[str] = []

    def once(key: tuple, measure: Callable[[], Any]) -> Any:
        if key not in memo:
            memo[key] = measure()
        return memo[key]

    def learner(stage: ex.Stage, cfg: TrainConfig) -> float:
        torch.set_num_threads(threads)
        shape = (repr(cfg.net), cfg.env.obs_shape, cfg.batch_size, repr(cfg.sac), cfg.device)
        one = once(("learner", *shape, 1, 0.0), lambda: agent_updates_per_s(cfg, 1, 0.0))
        K = max(1, min(stage.runs, int(seconds * one)))
        if K < stage.runs:
            notes.append(
                f"{stage.name}: learner measured at K={K}, not {stage.runs} (one update of "
                f"{stage.runs} agents would take ~{stage.runs / one:,.1f} s)"
            )
        return once(("learner", *shape, K, seconds), lambda: agent_updates_per_s(cfg, K, seconds))

    def evaluation(kind: str, items: list[ex.Item], cfg: TrainConfig, rollouts: int, days: float) -> float:
        def measure() -> float:
            weights = None if kind == "baselines" else _policies(cfg, len(items))
            return _evaluation_rate(items, cfg, weights, rollouts, days, seconds)

        torch.set_num_threads(1)
        return once((kind, repr(cfg.net), repr(cfg.env), len(items), rollouts, days), measure)

    rates = {}
    try:
        for stage in stages:
            if stage.kind == "report":
                rates[stage.name] = ex.StageRates()
                continue
            cfg = ex.stage_config(stage, scale)
            n = cfg.test_rollouts
            if stage.kind == "baselines":
                items = [
                    ex.Item("pid", p, 0, 0, baseline="pid")
                    for p in stage.patients[: max(1, BASELINE_BATCH // n)]
                ]
                rates[stage.name] = ex.StageRates(sim=evaluation("baselines", items, cfg, n, cfg.test_days))
            elif stage.kind == "test":
                item = ex.Item(stage.method, stage.patients[0], 0, 0, checkpoint="calibration")
                rates[stage.name] = ex.StageRates(sim=evaluation("test", [item], cfg, n, cfg.test_days))
            else:
                sim = 0.0
                if cfg.minutes is None:  # its validation every epoch: the group's K policies
                    items = [
                        ex.Item(stage.method, p, r, r, checkpoint="calibration")
                        for p in stage.patients
                        for r in range(stage.restarts)
                    ]
                    sim = evaluation("validation", items, cfg, cfg.val_rollouts, cfg.val_days)
                rates[stage.name] = ex.StageRates(learner(stage, cfg), sim)
    finally:
        torch.set_num_threads(saved)
    return Calibration(rates, seconds, threads, tuple(notes))
