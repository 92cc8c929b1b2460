"""Would the clinical baselines pass the safety screen? The screen (agents.selection) accepts a
checkpoint only if none of its screening rollouts fails (BG < 5 mg/dL) and their lowest BG is
>= 30 mg/dL. A bar that PID or BB miss on many patients would reject good policies; this
measures it on the screening seeds of base 0 for every patient, 100 rollouts of 2 and of 10 days.

    .venv/bin/python bench/screen_baselines.py [--rollouts 100] [--patients all]

Prints a row per patient (lowest BG and failures of PID and BB for each length) and a last line
``rollouts=100 pid_pass_2d=… bb_pass_2d=… pid_pass_10d=… bb_pass_10d=… seconds=…``
(patients of the 30 on which the baseline would pass the screen).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import _common  # noqa: F401  (the repository on sys.path)
from glucorl import patients as patient_table
from glucorl import seeds as seed_pools
from glucorl.agents.selection import MIN_BG_SELECT
from glucorl.evaluation import baseline_factory, get_protocol, run_methods


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rollouts", type=int, default=100, help="screening rollouts per patient")
    ap.add_argument("--patients", nargs="+", default=["all"], help="patient names, or all")
    args = ap.parse_args()
    names = patient_table.table().all_names() if args.patients == ["all"] else args.patients
    protocol = get_protocol("paper")
    methods = {m: baseline_factory(m, protocol) for m in ("pid", "bb")}
    patients = [p for p in names for _ in range(args.rollouts)]
    seeds = [seed_pools.screen_seed(0, i) for _ in names for i in range(args.rollouts)]
    t0 = time.perf_counter()
    passes = {}
    rows = {}
    for days in (2.0, 10.0):
        out = run_methods(methods, patients, seeds, protocol, days, max_batch=3000)
        for m, r in out.items():
            mt = r.metrics()
            low = mt["min_bg"].reshape(len(names), -1)
            fail = mt["failure"].reshape(len(names), -1).sum(1)
            ok = (low.min(1) >= MIN_BG_SELECT) & (fail == 0)
            passes[f"{m}_pass_{days:g}d"] = int(ok.sum())
            for p, lo, f in zip(names, low.min(1), fail):
                rows.setdefault(p, []).append(f"{m} {days:g}d {lo:6.1f} ({int(f)} fail)")
    seconds = time.perf_counter() - t0
    for p, cells in rows.items():
        print(f"{p:16s} " + " | ".join(cells))
    print(
        f"rollouts={args.rollouts} "
        + " ".join(f"{k}={v}" for k, v in passes.items())
        + f" patients={len(names)} seconds={seconds:.0f}"
    )


if __name__ == "__main__":
    np.set_printoptions(precision=1)
    main()
