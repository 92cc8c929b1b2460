"""Before and after the methods were made the authors' (issue 20, SPEC §5-§6 of December 2026)
on the three source patients, from two paper jobs' results: the 3-patient laptop run made
before (docs/results/paper-laptop/tables.json: RL-MA floored first with residual basal, Oracle
with BatchNorm, α starting at 1 under rewards × 0.01, RL-Trans with random frames and its
source's α; 20-minute budgets) and the 30-patient laptop run after (a paper job folder: the
authors' RL-MA map, Oracle without normalisation, α starting at the reward scale, RL-Trans
warm-started; 36,000 updates per run). The budgets differ too, so each row is "the method as
glucorl ran it then" against "as it runs now", not one change alone.

    .venv/bin/python bench/before_after.py --new /work/runs/paper-laptop-30 [--old docs/results/paper-laptop/tables.json]

Prints a markdown table: patient, method, what changed, median test risk and % failure
before and after (100 test rollouts × 10 days each, the same test seeds).
"""
from __future__ import annotations

import argparse
import csv
import json
import statistics
from pathlib import Path

import _common  # noqa: F401  (puts the repo on sys.path)

PATIENTS = {"child": "child#001", "adolescent": "adolescent#004", "adult": "adult#001"}
CHANGES = {
    "rl-scratch": "α starts at the reward scale (0.01) instead of 1",
    "rl-ma": "the authors' map: max(0, a·ω_b + bolus/5), no basal under the bolus (was: agent floored, residual basal)",
    "oracle": "no BatchNorm (was: BatchNorm on the 13 states)",
    "rl-trans": "α restarts; one epoch of the loaded policy's data, no random frames",
    "pid": "none (the same baseline, the same seeds)",
}
LABEL_KEYS = {"rl-scratch": "rl-scratch", "rl-ma": "rl-ma", "oracle": "oracle", "rl-trans": "rl-trans", "pid": "pid"}


def before(tables: Path) -> dict[tuple[str, str], tuple[float, float]]:
    t = json.loads(tables.read_text())["table1"]
    out = {}
    for group, patient in PATIENTS.items():
        for method, v in t.get(group, {}).items():
            out[(patient, method)] = (v["risk"]["median"], v["fail_rate"])
    return out


def after(job: Path) -> dict[tuple[str, str], tuple[float, float]]:
    out = {}
    files = sorted(job.glob("test-*/rollouts.csv")) + [job / "baselines" / "rollouts.csv"]
    for f in files:
        if not f.exists():
            continue
        rows: dict[tuple[str, str], list[tuple[float, float]]] = {}
        with open(f, newline="") as fh:
            for r in csv.DictReader(fh):
                label = r.get("label") or r.get("method")
                label = "rl-trans" if label and label.startswith("rl-trans") else label
                if r["patient"] in PATIENTS.values() and r.get("restart", "0") in ("0", ""):
                    rows.setdefault((r["patient"], label), []).append((float(r["risk"]), float(r["failure"])))
        for key, v in rows.items():
            if key in out:
                continue
            out[key] = (statistics.median(x for x, _ in v), 100.0 * sum(f for _, f in v) / len(v))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", type=Path, default=Path("docs/results/paper-laptop/tables.json"))
    ap.add_argument("--new", type=Path, required=True, help="the 30-patient paper job folder")
    args = ap.parse_args()
    old, new = before(args.old), after(args.new)
    print("| patient | method | what changed | before: risk, % fail | after: risk, % fail |")
    print("|---|---|---|---|---|")
    for patient in PATIENTS.values():
        for method, what in CHANGES.items():
            b, a = old.get((patient, method)), new.get((patient, method))
            cell = lambda x: "not run" if x is None else f"{x[0]:.2f}, {x[1]:.1f} %"  # noqa: E731
            print(f"| {patient} | {method} | {what} | {cell(b)} | {cell(a)} |")


if __name__ == "__main__":
    main()
