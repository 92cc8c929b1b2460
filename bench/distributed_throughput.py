"""Throughput of the Ray layer on a real local Ray, with the laptop preset's networks and env.

    .venv/bin/python bench/distributed_throughput.py [--seconds 20] [--rollouts 8]

1. Environment steps per second collected by 1 and by 2 collector actors (each running
   ``--rollouts`` rollouts of adult#001 with the current policy and writing every transition
   into the Ray-hosted TorchRL replay buffer), measured one after the other in this run.
2. Learner updates per second (batch 256, from the Ray buffer) alone, then while 2
   collectors keep collecting: the cost of sharing the machine and the buffer.
3. Checkpoint → evaluated record: the wall time from handing a checkpoint to the evaluator
   pool to having its validation (4 × 2 days) and test (100 × 10 days) figures back.

Each actor gets 0.5 logical CPU (the whole shape fits on 2 cores). Run it alone: on a
2-core machine anything else running changes the figures.
Last line: steps_per_s_1=... steps_per_s_2=... updates_per_s=... eval_latency_s=...
"""
from __future__ import annotations

import argparse
import logging
import os
import threading
import time
from functools import partial

import _common  # noqa: F401
import ray
import torch
from tensordict import TensorDict

from glucorl.agents.config import make_config
from glucorl.agents.networks import make_modules
from workers.collector import CollectorWorker
from workers.evaluator import EvaluatorPool
from workers.learner import LearnerWorker
from workers.loop import Loop
from workers.run import _replay_buffer_cls


def make_buffer(cfg):
    from torchrl.data import LazyTensorStorage, RayReplayBuffer
    from torchrl.data.replay_buffers.samplers import RandomSampler

    return RayReplayBuffer(storage=partial(LazyTensorStorage, cfg.buffer_size), sampler=RandomSampler,
                           replay_buffer_cls=_replay_buffer_cls(),
                           remote_config={"num_cpus": 0, "max_restarts": 0})


def start_collectors(cfg, buffer, n: int, rollouts: int):
    remote = ray.remote(CollectorWorker).options(num_cpus=0.5)
    cs = [remote.remote(cfg, "adult#001", buffer.client(), n_envs=rollouts, first_seed=k * 100_000,
                        random_frames=0) for k in range(n)]
    w = ray.put(TensorDict.from_module(make_modules(cfg.net, cfg.env.obs_shape)[0]).data.clone())
    ray.get([c.collect.remote(w, 1) for c in cs])  # warm: envs reset, first batch
    return cs, w


def collect_for(cs, w, seconds: float) -> float:
    """Steps per second of these collectors kept busy for ``seconds``."""
    pending = {c.collect.remote(w, 4): c for c in cs}
    frames, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        ready, _ = ray.wait(list(pending), num_returns=1)
        c = pending.pop(ready[0])
        frames += ray.get(ready[0])["frames"]
        pending[c.collect.remote(w, 4)] = c
    dt = time.perf_counter() - t0
    ray.get(list(pending))
    return frames / dt


def learn_for(learner, seconds: float, chunk: int = 32) -> float:
    ray.get(learner.learn.options(num_returns=2).remote(chunk)[0])  # warm
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        ray.get(learner.learn.options(num_returns=2).remote(chunk)[0])
        n += chunk
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rollouts", type=int, default=8, help="rollouts per collector")
    args = ap.parse_args()
    os.environ["RL_LOGGING_LEVEL"] = "WARNING"
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="WARNING",
             runtime_env={"env_vars": {"RL_LOGGING_LEVEL": "WARNING",
                                       "PYTHONWARNINGS": "ignore::DeprecationWarning,ignore::UserWarning"}})
    cfg = make_config("laptop", "rl-scratch")
    torch.set_num_threads(1)

    steps = {}
    for n in (1, 2):
        buffer = make_buffer(cfg)
        cs, w = start_collectors(cfg, buffer, n, args.rollouts)
        steps[n] = collect_for(cs, w, args.seconds)
        print(f"{n} collector(s) x {args.rollouts} rollouts: {steps[n]:.0f} env steps/s", flush=True)
        for c in cs:
            ray.kill(c)
        buffer.close()

    buffer = make_buffer(cfg)
    cs, w = start_collectors(cfg, buffer, 2, args.rollouts)
    ray.get([c.collect.remote(w, 8) for c in cs])  # enough transitions to sample batches from
    learner = ray.remote(LearnerWorker).options(num_cpus=0.5).remote(cfg, buffer.client(), seed=0)
    alone = learn_for(learner, args.seconds)
    print(f"learner alone: {alone:.1f} updates/s", flush=True)
    pending = {c.collect.remote(w, 4): c for c in cs}
    stop = time.perf_counter() + args.seconds + 5

    def keep_collecting():
        while pending and time.perf_counter() < stop:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
            for r in ready:
                c = pending.pop(r)
                pending[c.collect.remote(w, 4)] = c

    t = threading.Thread(target=keep_collecting, daemon=True)
    t.start()
    busy = learn_for(learner, args.seconds)
    t.join()
    print(f"learner while 2 collectors run: {busy:.1f} updates/s ({busy / alone:.2f} x alone)", flush=True)
    for c in cs:
        ray.kill(c)
    ray.kill(learner)
    buffer.close()

    loop = Loop()
    pool = EvaluatorPool(1, 0.5, loop)
    actor_state = make_modules(cfg.net, cfg.env.obs_shape)[0].state_dict()
    got = []
    pool.submit("checkpoint", (cfg, "adult#001", actor_state, False), got.append)  # warm the actor
    while not got:
        loop.step()
    got.clear()
    t0 = time.perf_counter()
    pool.submit("checkpoint", (cfg, "adult#001", actor_state, True), got.append)
    while not got:
        loop.step()
    latency = time.perf_counter() - t0
    print(f"checkpoint -> validation (4 x 2 d) + test (100 x 10 d) figures: {latency:.1f} s")
    pool.shutdown()
    ray.shutdown()
    print(f"steps_per_s_1={steps[1]:.0f} steps_per_s_2={steps[2]:.0f} updates_per_s={busy:.1f} "
          f"eval_latency_s={latency:.1f}")


if __name__ == "__main__":
    main()
