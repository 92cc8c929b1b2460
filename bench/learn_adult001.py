"""Does it learn? RL-Scratch on adult#001 with the laptop preset, trained alone (a group of
one) on the real path (``launch.py train`` on an embedded local Ray: collectors, the stacked
learner, the evaluator pool) within a wall-time budget, then 100 × 10-day test rollouts of
the selected epoch with PID and BB on the same test seeds.

    .venv/bin/python bench/learn_adult001.py [--minutes 45] [--out runs/learn_adult001]

Last line: rl_median_risk=... pid_median_risk=... bb_median_risk=... fail_rate=... updates=... minutes=...
(minutes = whole wall time: training, validation and the test evaluation).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import _common  # noqa: F401  (puts the repo on sys.path)
from glucorl.cli import main as launch
from glucorl.jobs import JobFolder


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=45.0, help="training budget")
    ap.add_argument("--out", default="runs/learn_adult001")
    args = ap.parse_args()
    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    t0 = time.monotonic()
    rc = launch(
        [
            "train",
            "--method",
            "rl-scratch",
            "--patients",
            "adult#001",
            "--preset",
            "laptop",
            "--minutes",
            str(args.minutes),
            "--no-dashboard",
            "--out",
            str(out),
        ]
    )
    if rc:
        raise SystemExit(rc)
    folder = JobFolder(out)
    summary = json.loads(folder.patient_summary("adult#001").read_text())
    records = folder.run("adult#001", 0).records()
    m = summary["methods"]
    print(f"selected: {summary['settings']['selected']}")
    print(
        f"rl_median_risk={m['rl-scratch']['risk']['median']:.3f} "
        f"pid_median_risk={m['pid']['risk']['median']:.3f} bb_median_risk={m['bb']['risk']['median']:.3f} "
        f"fail_rate={m['rl-scratch']['fail_rate']:.2f} updates={records[-1]['updates']} "
        f"minutes={(time.monotonic() - t0) / 60:.1f}"
    )


if __name__ == "__main__":
    main()
