"""What validation and the safety screen cost against an epoch's training, laptop preset.

    .venv/bin/python bench/validation_cost.py            # K = 6 (make run) and 30 (a stage)
    .venv/bin/python bench/validation_cost.py --k 6      # one group size

For each group size K, in one process on one torch thread (as the evaluator runs):

* the learner's agent-updates/s for K laptop agents (``calibration.timed_updates``), and from
  it the seconds of one epoch's training: ``epoch_frames × utd`` updates per run;
* :func:`glucorl.agents.evaluate.validate` of K randomly initialised laptop policies with n
  two-day rollouts each (n = 4, 16, 32, 64): seconds, and their share of the epoch;
* :func:`glucorl.agents.selection` 's screen of one candidate on 100 rollouts of 2 and of 10
  days (``evaluate.screen``): seconds per candidate.

The validation runs on the evaluator beside training (it delays the epoch's record, not the
learner), so the share says how far behind the records fall, not what training loses.

Last line: ``k=6 epoch_s=… val4_s=… val16_s=… val32_s=… val64_s=… screen2d_s=… screen10d_s=…``
and the same for each K.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch

import _common  # noqa: F401  (the repository on sys.path)
from glucorl import patients as patient_table
from glucorl.agents import evaluate, stacked
from glucorl.agents.checkpoints import policy_weights
from glucorl.agents.config import make_config
from glucorl.calibration import timed_updates


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k", type=int, nargs="+", default=[6, 30], help="group sizes (runs per learner)")
    ap.add_argument("--seconds", type=float, default=5.0, help="timed part of the learner measurement")
    args = ap.parse_args()
    torch.set_num_threads(1)
    names = patient_table.table().all_names()
    last = []
    for K in args.k:
        cfg = make_config("laptop", "rl-scratch")
        rate, _ = timed_updates(cfg, K, args.seconds)
        epoch_s = cfg.epoch_frames * cfg.utd * K / rate
        p, st = stacked.init_params(cfg.net, cfg.env.obs_shape, list(range(K)))
        weights = policy_weights(p, st)
        runs = [(names[k % len(names)], k // len(names)) for k in range(K)]
        fig = {"epoch_s": epoch_s}
        evaluate.validate(weights, dataclasses.replace(cfg, val_rollouts=1), runs[:1], 0)  # warm-up
        print(
            f"K={K}: {rate:.0f} agent-updates/s, one epoch ({cfg.epoch_frames} frames × utd {cfg.utd} "
            f"per run) {epoch_s:.1f} s of training",
            flush=True,
        )
        for n in (4, 16, 32, 64):
            c = dataclasses.replace(cfg, val_rollouts=n)
            s = timed(lambda: evaluate.validate(weights, c, runs, 1))
            fig[f"val{n}_s"] = s
            print(
                f"  validation {n:>2} × {c.val_days:g} days per run: {s:6.2f} s ({100 * s / epoch_s:.1f} % of the "
                f"epoch)",
                flush=True,
            )
        one = weights[:1]
        for days in (2.0, 10.0):
            c = dataclasses.replace(cfg, screen_rollouts=100, screen_days=days)
            s = timed(lambda: evaluate.screen(one, c, runs[:1]))
            fig[f"screen{days:g}d_s"] = s
            print(f"  screen of one candidate, 100 × {days:g} days: {s:.2f} s", flush=True)
        last.append(f"k={K} " + " ".join(f"{k}={v:.2f}" for k, v in fig.items()))
    print(" ".join(last))


if __name__ == "__main__":
    main()
