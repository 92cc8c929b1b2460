"""What each change of the protocol fix (protocol §3-§5, December 2026) moved in the baseline
table, measured by switching each change alone on the protocol before the fix.

Before the fix: a warm-up day simulated per seed under the ideal BB; BB with carb errors and
missed boluses (bb-noisy); PID and PID-MA in the tuning form (setpoint 120, no basal, no
derivative at the first step); PID-MA with the BB bolus rule. Each row below applies one
change alone and prints how far it moved the median risk, % time 70-180 and % time > 180
of the methods it touches (30 patients x 100 test rollouts x 10 days, the same seeds).

    .venv/bin/python bench/protocol_changes.py [--rollouts 100] [--days 10]

Last line: old_bb=... old_pid=... old_pidma=... new_bb=... new_pid=... new_pidma=... (median risk)
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import _common  # noqa: F401  (puts the repo on sys.path)
from glucorl import patients as patient_table
from glucorl.controllers import PAPER_PID, TUNING_PID, BBController, PIDController, PIDForm, PIDMAController
from glucorl.evaluation import get_protocol, run_rollouts, seeds_for_test

OLD_PID = TUNING_PID


def controllers():
    """name -> factory(sim) of every controller the rows need."""
    return {
        "bb-noisy": lambda sim: BBController(sim, 0.2, 0.05),
        "bb": lambda sim: BBController(sim),
        "pid-old": lambda sim: PIDController(sim, OLD_PID),
        "pid-setpoint": lambda sim: PIDController(sim, PIDForm(140.0, False, False)),
        "pid-basal": lambda sim: PIDController(sim, PIDForm(120.0, True, False)),
        "pid-prev0": lambda sim: PIDController(sim, PIDForm(120.0, False, True)),
        "pid": lambda sim: PIDController(sim, PAPER_PID),
        "pidma-old": lambda sim: PIDMAController(sim, OLD_PID, "bb"),
        "pidma-pidform": lambda sim: PIDMAController(sim, PAPER_PID, "bb"),
        "pidma-rule": lambda sim: PIDMAController(sim, OLD_PID, "announced"),
        "pidma": lambda sim: PIDMAController(sim, PAPER_PID, "announced"),
    }


#: (change, warm-up, [(method, before, after)])
CHANGES = [
    (
        "start: stored state at t=1440 instead of a simulated BB day",
        None,
        [("BB", "bb-noisy", "bb-noisy"), ("PID", "pid-old", "pid-old"), ("PID-MA", "pidma-old", "pidma-old")],
    ),
    ("BB: ideal instead of carb errors + missed boluses", "simulated", [("BB", "bb-noisy", "bb")]),
    ("PID: setpoint 140 instead of 120", "simulated", [("PID", "pid-old", "pid-setpoint")]),
    ("PID: basal rate added", "simulated", [("PID", "pid-old", "pid-basal")]),
    (
        "PID: previous error 0 at reset (kd*e at the first step)",
        "simulated",
        [("PID", "pid-old", "pid-prev0")],
    ),
    ("PID: all three (the paper's PID form)", "simulated", [("PID", "pid-old", "pid")]),
    ("PID-MA: the paper's PID form", "simulated", [("PID-MA", "pidma-old", "pidma-pidform")]),
    ("PID-MA: the authors' announced-bolus rule", "simulated", [("PID-MA", "pidma-old", "pidma-rule")]),
]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rollouts", type=int, default=100)
    ap.add_argument("--days", type=float, default=10.0)
    args = ap.parse_args()
    names = patient_table.table().all_names()
    seeds = seeds_for_test(0, args.rollouts)
    rows_p = [p for p in names for _ in seeds]
    rows_s = [s for _ in names for s in seeds]
    make = controllers()
    cache: dict[tuple[str, str], dict[str, float]] = {}

    def figures(method: str, warmup: str) -> dict[str, float]:
        if (method, warmup) not in cache:
            t = time.perf_counter()
            protocol = get_protocol("paper", warmup=warmup)
            m = run_rollouts(make[method], rows_p, rows_s, protocol, args.days).metrics()
            cache[method, warmup] = {
                "risk": float(np.median(m["risk"])),
                "eu": float(np.median(m["eu"])),
                "hyper": float(np.median(m["hyper"])),
                "fail": float(100 * np.mean(m["failure"])),
            }
            print(f"  ({method}, {warmup}: {time.perf_counter() - t:.0f} s)", flush=True)
        return cache[method, warmup]

    t0 = time.perf_counter()
    lines = []
    for change, warmup, pairs in CHANGES:
        for label, before, after in pairs:
            a = figures(before, "simulated")
            b = figures(after, warmup or "stored")
            lines.append(
                f"| {change} | {label} | {a['risk']:.2f} → {b['risk']:.2f} | "
                f"{a['eu']:.1f} → {b['eu']:.1f} | {a['hyper']:.1f} → {b['hyper']:.1f} | "
                f"{a['fail']:.2f} → {b['fail']:.2f} |"
            )
    print(
        "\n| change (alone, on the protocol before the fix) | method | median risk | % eu 70-180 "
        "| % hyper > 180 | % failure |\n|---|---|---|---|---|---|"
    )
    print("\n".join(lines))
    old = {
        k: figures(m, "simulated")["risk"]
        for k, m in (("bb", "bb-noisy"), ("pid", "pid-old"), ("pidma", "pidma-old"))
    }
    new = {k: figures(k, "stored")["risk"] for k in ("bb", "pid", "pidma")}
    print(f"\n{time.perf_counter() - t0:.0f} s in all")
    print(
        " ".join(f"old_{k}={v:.2f}" for k, v in old.items())
        + " "
        + " ".join(f"new_{k}={v:.2f}" for k, v in new.items())
    )


if __name__ == "__main__":
    main()
