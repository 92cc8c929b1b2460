"""Env steps/s of the native Gymnasium vector env (one batched simulator,
``vectorization_mode="vector_entry_point"``) beside Gymnasium's ``SyncVectorEnv`` over N
single envs, at N ∈ {1, 100, 1000}, in one run, the paper's env. Actions uniform on
[-1, 1] (the default: many rows end within hours, so resets, which build each row's new
rollout, weigh in), or with ``--high 0.04`` uniform on [-1, 0.04] (about the basal rate on
average: long episodes, the step itself).

    .venv/bin/python bench/gym_vector.py [--seconds 3] [--high 1.0]

Last line: native_n1000=… sync_n1000=… ratio=…
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch

import _common  # noqa: F401  (puts the repo on sys.path)
import glucorl  # noqa: F401  (registers glucorl/T1D-v0)


def steps_per_s(envs, seconds: float, high: float) -> float:
    envs.reset(seed=0)
    rng = np.random.default_rng(0)
    n = envs.num_envs
    envs.step(rng.uniform(-1, high, (n, 1)).astype(np.float32))  # first step outside the clock
    steps, t0 = 0, time.perf_counter()
    while steps < 5 or time.perf_counter() - t0 < seconds:
        envs.step(rng.uniform(-1, high, (n, 1)).astype(np.float32))
        steps += 1
    return steps * n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=3.0, help="time per measurement")
    ap.add_argument("--high", type=float, default=1.0, help="actions uniform on [-1, HIGH]")
    args = ap.parse_args()
    torch.set_num_threads(1)
    out = {}
    for n in (1, 100, 1000):
        native = gym.make_vec(
            "glucorl/T1D-v0", num_envs=n, vectorization_mode="vector_entry_point", patients="all"
        )
        names = native.unwrapped.names
        sync = gym.vector.SyncVectorEnv([lambda p=p: gym.make("glucorl/T1D-v0", patient=p) for p in names])
        out[n] = (steps_per_s(native, args.seconds, args.high), steps_per_s(sync, args.seconds, args.high))
        print(
            f"N = {n:>4}: native {out[n][0]:>10,.0f} env steps/s   SyncVectorEnv {out[n][1]:>8,.0f}"
            f"   ratio {out[n][0] / out[n][1]:.1f}×",
            flush=True,
        )
    nat, syn = out[1000]
    print(f"native_n1000={nat:.0f} sync_n1000={syn:.0f} ratio={nat / syn:.1f}")


if __name__ == "__main__":
    main()
