"""Collector throughput: environment steps per second of one collector (one torch thread)
holding K runs × 8 rollouts in one batched environment, acting with the stacked policy of
the laptop networks (sampled actions), for K ∈ {1, 30}. Beside it, in the same run, the
simulator alone on the same batch (the ceiling), and TorchRL's ``Collector`` over the same
environment and a per-run policy for K = 1 (the path this collector replaced).

    .venv/bin/python bench/collect_throughput.py [--seconds 10]

Last line: steps_per_s_k1=… steps_per_s_k30=…
"""

from __future__ import annotations

import argparse
import time

import torch

import _common
from glucorl.agents import stacked
from glucorl.agents.checkpoints import policy_weights
from glucorl.agents.config import make_config
from glucorl.envs import GlucoseEnv
from workers.collector import CollectorWorker


def collector_rate(K: int, seconds: float) -> float:
    cfg = make_config("laptop", "rl-scratch")
    names = ["adult#001", "child#003", "adolescent#007"]
    runs = [(names[k % 3], k % 3) for k in range(K)]
    w = policy_weights(*stacked.init_params(cfg.net, cfg.env.obs_shape, list(range(K))))
    c = CollectorWorker(cfg, runs, rows=cfg.n_envs, first_seeds=[0] * K, random_frames=0, seed=0)
    cursors = c.collect(w, 4, [0] * K)[0]["seed_cursors"]
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        cursors = c.collect(w, 32, cursors)[0]["seed_cursors"]
        steps += 32 * K * cfg.n_envs
    return steps / (time.perf_counter() - t0)


def simulator_rate(K: int, seconds: float) -> float:
    cfg = make_config("laptop", "rl-scratch")
    env = GlucoseEnv(["adult#001"] * (K * cfg.n_envs), cfg.env)
    env.reset()
    sim = env.sim
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        sim.step(sim.basal)
        steps += len(sim)
    return steps / (time.perf_counter() - t0)


def torchrl_collector_rate(seconds: float) -> float:
    from torchrl.collectors import Collector
    from torchrl.envs.utils import ExplorationType

    from glucorl.agents.networks import make_modules

    cfg = make_config("laptop", "rl-scratch")
    env = GlucoseEnv(["adult#001"] * cfg.n_envs, cfg.env)
    actor = make_modules(cfg.net, cfg.env.obs_shape)[0]
    col = Collector(
        env,
        actor,
        frames_per_batch=cfg.n_envs * 32,
        total_frames=-1,
        exploration_type=ExplorationType.RANDOM,
        auto_register_policy_transforms=False,
    )
    it = iter(col)
    next(it)
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        steps += next(it).numel()
    col.shutdown()
    return steps / (time.perf_counter() - t0)


def main() -> None:
    _common.worker_environment()
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    ref = torchrl_collector_rate(args.seconds)
    print(f"TorchRL Collector, 1 run x 8 rollouts: {ref:9,.0f} env steps/s")
    rates = {}
    for K in (1, 30):
        rates[K] = collector_rate(K, args.seconds)
        sim = simulator_rate(K, args.seconds)
        print(
            f"collector, {K:2d} runs x 8 rollouts: {rates[K]:9,.0f} env steps/s "
            f"(simulator alone on {8 * K} rows: {sim:9,.0f}; {rates[K] / sim:.0%} of it)"
        )
    print(f"K=1 against TorchRL's Collector: {rates[1] / ref:.1f}x")
    print(f"steps_per_s_k1={rates[1]:.0f} steps_per_s_k30={rates[30]:.0f}")


if __name__ == "__main__":
    main()
