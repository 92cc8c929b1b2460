"""Does it learn? RL-Scratch on adult#001 with the laptop preset, within a wall-time budget
on this machine, then 100 x 10-day test rollouts of the selected epoch with PID (and BB) on
the same test seeds.

    .venv/bin/python bench/learn_adult001.py [--minutes 45] [--out runs/learn_adult001]

Last line: rl_median_risk=... pid_median_risk=... fail_rate=... minutes=...
(minutes = whole wall time: training, validation and the test evaluation).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import _common  # noqa: F401  (puts the repo on sys.path)
from glucorl.agents.config import make_config
from glucorl.agents.train import run_training


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=45.0, help="training budget")
    ap.add_argument("--out", default="runs/learn_adult001")
    args = ap.parse_args()
    t0 = time.monotonic()
    cfg = make_config("laptop", "rl-scratch", minutes=args.minutes)
    summary = run_training(cfg, "adult#001", Path(args.out), progress=True)
    m = summary["methods"]
    print(f"selected: {summary['settings']['selected']}")
    print(f"rl_median_risk={m['rl-scratch']['risk']['median']:.3f} "
          f"pid_median_risk={m['pid']['risk']['median']:.3f} "
          f"fail_rate={m['rl-scratch']['fail_rate']:.2f} minutes={(time.monotonic() - t0) / 60:.1f}")


if __name__ == "__main__":
    main()
