"""Throughput of the Ray layer on a real local Ray: one run group of the laptop preset.

    .venv/bin/python bench/distributed_throughput.py [--seconds 20] [--runs 30]

1. Environment steps per second collected by 1 and by 2 collector actors, each holding 8
   rollouts of each of the group's K runs, with every transition forwarded (as an
   ObjectRef) to the learner's replay buffer, measured one after the other in this run.
2. Learner agent-updates per second (K agents × updates/s, batch 256 each) alone, then while
   2 collectors keep collecting: the cost of sharing the machine.
3. Checkpoint → evaluated records: the wall time from handing the group's policies to the
   evaluator pool to having every run's validation (4 × 2 days) and test (100 × 10 days)
   figures back.

Each actor gets 0.5 logical CPU (the whole shape fits on 2 cores). Run it alone: on a
2-core machine anything else running changes the figures.
Last line: steps_per_s_1=... steps_per_s_2=... agent_updates_per_s=... eval_latency_s=...
"""

from __future__ import annotations

import argparse
import logging
import os
import threading
import time

import ray
import torch

import _common  # noqa: F401  (puts the repo on sys.path)
from glucorl.agents import stacked
from glucorl.agents.checkpoints import policy_weights
from glucorl.agents.config import make_config
from workers.collector import CollectorWorker
from workers.evaluator import EvaluatorPool
from workers.job import WORKER_ENV
from workers.learner import LearnerWorker
from workers.loop import Loop

NAMES = ["adult#001", "child#003", "adolescent#007"]


def start_collectors(cfg, runs, n: int, weights):
    remote = ray.remote(CollectorWorker).options(num_cpus=0.5)
    cs = [
        remote.remote(
            cfg, runs, rows=cfg.n_envs, first_seeds=[k * 100_000] * len(runs), random_frames=0, seed=k
        )
        for k in range(n)
    ]
    ray.get([c.collect.options(num_returns=2).remote(weights, 1, [0] * len(runs))[0] for c in cs])
    return cs


def collect_for(cs, weights, learner, K: int, seconds: float, steps: int = 32) -> float:
    """Environment steps per second of these collectors kept busy for ``seconds``."""

    def call(c):
        counters, data = c.collect.options(num_returns=2).remote(weights, steps, [0] * K)
        learner.add.remote(data)
        return counters

    pending = {call(c): c for c in cs}
    frames, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        ready, _ = ray.wait(list(pending), num_returns=1)
        c = pending.pop(ready[0])
        frames += ray.get(ready[0])["frames"] * K
        pending[call(c)] = c
    dt = time.perf_counter() - t0
    ray.get(list(pending))
    return frames / dt


def learn_for(learner, K: int, seconds: float, chunk: int = 8) -> float:
    ray.get(learner.learn.options(num_returns=2).remote(chunk)[0])  # warm
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        ray.get(learner.learn.options(num_returns=2).remote(chunk)[0])
        n += chunk
    return K * n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--runs", type=int, default=30, help="runs in the group (K)")
    args = ap.parse_args()
    os.environ["RL_LOGGING_LEVEL"] = "WARNING"
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    ray.init(
        address="local",
        num_cpus=2,
        include_dashboard=False,
        logging_level="WARNING",
        runtime_env={
            "env_vars": {
                "RL_LOGGING_LEVEL": "WARNING",
                **WORKER_ENV,
                "PYTHONWARNINGS": "ignore::DeprecationWarning,ignore::UserWarning",
            }
        },
    )
    cfg = make_config("laptop", "rl-scratch")
    torch.set_num_threads(1)
    K = args.runs
    runs = [(NAMES[k % 3], k // 3 % 3) for k in range(K)]
    init = stacked.init_params(cfg.net, cfg.env.obs_shape, list(range(K)))
    w = ray.put(policy_weights(*init))
    remote_learner = ray.remote(LearnerWorker).options(num_cpus=0.5)

    steps = {}
    for n in (1, 2):
        learner = remote_learner.remote(cfg, init, seed=0)
        cs = start_collectors(cfg, runs, n, w)
        steps[n] = collect_for(cs, w, learner, K, args.seconds)
        print(f"{n} collector(s) x {K} runs x {cfg.n_envs} rollouts: {steps[n]:,.0f} env steps/s", flush=True)
        for c in cs:
            ray.kill(c)
        ray.kill(learner)

    learner = remote_learner.remote(cfg, init, seed=0)
    cs = start_collectors(cfg, runs, 2, w)
    collect_for(cs, w, learner, K, 2.0)  # enough transitions to sample batches from
    alone = learn_for(learner, K, args.seconds)
    print(f"learner alone (K={K}): {alone:.1f} agent-updates/s", flush=True)
    stop = time.perf_counter() + args.seconds + 5

    def keep_collecting():
        while time.perf_counter() < stop:
            collect_for(cs, w, learner, K, 2.0)

    t = threading.Thread(target=keep_collecting, daemon=True)
    t.start()
    busy = learn_for(learner, K, args.seconds)
    t.join()
    print(
        f"learner while 2 collectors run: {busy:.1f} agent-updates/s ({busy / alone:.2f} x alone)", flush=True
    )
    for c in cs:
        ray.kill(c)
    ray.kill(learner)

    loop = Loop()
    pool = EvaluatorPool(1, 0.5, loop)
    weights = policy_weights(*init)
    got = []
    pool.submit("epoch", (cfg, runs[:1], weights[:1], False, 0), got.append)  # warm the actor
    while not got:
        loop.step()
    got.clear()
    t0 = time.perf_counter()
    pool.submit("epoch", (cfg, runs, weights, True, 0), got.append)
    while not got:
        loop.step()
    latency = time.perf_counter() - t0
    print(f"group checkpoint -> {K} runs' validation (4 x 2 d) + test (100 x 10 d) figures: {latency:.1f} s")
    pool.shutdown()
    ray.shutdown()
    print(
        f"steps_per_s_1={steps[1]:.0f} steps_per_s_2={steps[2]:.0f} agent_updates_per_s={busy:.1f} "
        f"eval_latency_s={latency:.1f}"
    )


if __name__ == "__main__":
    main()
