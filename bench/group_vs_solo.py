"""A run trained in a group against the same run trained alone, at the same number of updates
and on the same test seeds: reads two finished ``launch.py train`` jobs (e.g. the 30-run laptop
group and ``bench/learn_adult001.py``'s solo run) and compares one patient's run.

    .venv/bin/python bench/group_vs_solo.py GROUP_JOB SOLO_JOB [--patient adult#001]

For the epochs both runs trained (the same epoch = the same frames and updates: both keep
``utd`` updates per transition), it prints the per-epoch test risk (100 × 10-day rollouts on
the run's test seeds, recorded for every checkpoint) and the epoch the selection rule of
protocol §6 picks among those epochs, with its test figures.
Last line: epochs=… updates=… group_selected_test_risk=… solo_selected_test_risk=…
group_median_test_risk=… solo_median_test_risk=…
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

import _common  # noqa: F401  (puts the repo on sys.path)
from glucorl.agents.selection import select_epoch
from glucorl.jobs import JobFolder


def records(job: Path, patient: str) -> list[dict]:
    return JobFolder(job).run(patient, 0).records()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("group")
    ap.add_argument("solo")
    ap.add_argument("--patient", default="adult#001")
    args = ap.parse_args()
    g, s = records(Path(args.group), args.patient), records(Path(args.solo), args.patient)
    n = min(len(g), len(s))
    g, s = g[:n], s[:n]
    if any("test_risk" not in r for r in g + s):
        raise SystemExit("both jobs need test figures for every checkpoint (test_every=1)")
    print(
        f"{args.patient}: {n} epochs in both; updates at the last: group {g[-1]['updates']}, "
        f"solo {s[-1]['updates']}; group size {g[-1].get('group_size')}"
    )
    print("epoch  updates(group/solo)  test risk group  solo")
    for a, b in zip(g, s):
        if a["epoch"] % max(1, n // 15) == 0 or a is g[-1]:
            print(
                f"{a['epoch']:5d}  {a['updates']:8d}/{b['updates']:<8d}  {a['test_risk']:15.2f}  {b['test_risk']:5.2f}"
            )
    sg, ss = select_epoch(g) or g[-1], select_epoch(s) or s[-1]
    print(
        f"selected (protocol §6 rule among these epochs): group epoch {sg['epoch']} test risk "
        f"{sg['test_risk']:.2f} ({sg['test_fail_rate']:.1f}% failures); solo epoch {ss['epoch']} "
        f"{ss['test_risk']:.2f} ({ss['test_fail_rate']:.1f}% failures)"
    )
    half = slice(n // 2, n)  # the second half of training: where the runs have learned
    mg = statistics.median(r["test_risk"] for r in g[half])
    ms = statistics.median(r["test_risk"] for r in s[half])
    print(
        f"epochs={n} updates={g[-1]['updates']} group_selected_test_risk={sg['test_risk']:.2f} "
        f"solo_selected_test_risk={ss['test_risk']:.2f} group_median_test_risk={mg:.2f} "
        f"solo_median_test_risk={ms:.2f}"
    )


if __name__ == "__main__":
    main()
