"""Learner updates per second for the paper (GRU 2x128) and laptop (MLP 2x64) networks on
one batch of 256 (CPU here; CUDA too where a GPU is present), and the wall time of the test
evaluation of one checkpoint (100 x 10-day rollouts, after the warm-up day).

    .venv/bin/python bench/learner_throughput.py [--seconds 10]

Last line: paper_updates_per_s=... laptop_updates_per_s=... eval_seconds=...
"""
from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict

import _common  # noqa: F401
from glucorl import seeds
from glucorl.agents.config import make_config
from glucorl.agents.networks import make_modules
from glucorl.agents.sac import SAC
from glucorl.agents.train import policy_factory, protocol_of
from glucorl.evaluation import run_rollouts


def updates_per_s(preset: str, device: str, seconds: float) -> float:
    cfg = make_config(preset, "rl-scratch", device=device)
    modules = [m.to(device) for m in make_modules(cfg.net, cfg.env.obs_shape)]
    sac = SAC(*modules, cfg.sac)
    B = cfg.batch_size
    shape = cfg.env.obs_shape
    batch = TensorDict({"observation": torch.randn(B, *shape), "action": torch.rand(B, 1) * 2 - 1,
                        ("next", "observation"): torch.randn(B, *shape),
                        ("next", "reward"): -torch.rand(B, 1),
                        ("next", "done"): torch.zeros(B, 1, dtype=torch.bool),
                        ("next", "terminated"): torch.zeros(B, 1, dtype=torch.bool)}, [B],
                       device=device)
    sac.update(batch)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds or n < 3:
        sac.update(batch)
        n += 1
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    res = {}
    for device in devices:
        for preset in ("paper", "laptop"):
            res[(device, preset)] = updates_per_s(preset, device, args.seconds)
            print(f"{device} {preset}: {res[(device, preset)]:.1f} updates/s (batch 256)")
    cfg = make_config("laptop", "rl-scratch")
    actor = make_modules(cfg.net, cfg.env.obs_shape)[0]
    test = [seeds.test_seed(0, k) for k in range(100)]
    t0 = time.perf_counter()
    run_rollouts(policy_factory(actor, cfg), ["adult#001"] * 100, test, protocol_of(cfg), 10.0)
    eval_s = time.perf_counter() - t0
    print(f"test evaluation of one laptop checkpoint, 100 x 10 days: {eval_s:.1f} s")
    print(f"paper_updates_per_s={res[('cpu', 'paper')]:.2f} "
          f"laptop_updates_per_s={res[('cpu', 'laptop')]:.1f} eval_seconds={eval_s:.1f}")


if __name__ == "__main__":
    main()
