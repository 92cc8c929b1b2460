"""Table 1's rows of an unfinished paper job: each method's test rollouts from its test stage
(``test-METHOD/rollouts.csv``) or, before that stage has run, from its training job's own final
test (``train-METHOD/PATIENT/rollouts.csv``: the same selected epoch and test seeds), and the
baselines from ``baselines/rollouts.csv``.

    .venv/bin/python bench/partial_table.py runs/paper-laptop-30

Prints a markdown table: pooled median risk (IQR), % eu/hypo/hyper, % failure (BG < 5 mg/dL),
the median over patients of each patient's median risk (all, child, adolescent, adult), and on
how many patients the method's median is below PID's (RL-Trans: and below RL-Scratch's).
RL-Trans's rows come from its three test stages (``test-rl-trans-GROUP``): the selected epoch
of each target's fine-tuning, and the source policy on the same seeds before it.
"""

from __future__ import annotations

import csv
import statistics as st
import sys
from collections import defaultdict
from pathlib import Path

METHODS = {
    "bb": "BB",
    "pid": "PID",
    "pidma": "PID-MA",
    "rl-scratch": "RL-Scratch",
    "rl-ma": "RL-MA",
    "oracle": "Oracle",
    "rl-trans@0": "RL-Trans before fine-tuning (the source policy)",
    "rl-trans": "RL-Trans",
}
GROUPS = ("child", "adolescent", "adult")


def rollouts(job: Path) -> dict[str, dict[str, list[dict[str, str]]]]:
    """method -> patient -> rollout rows (restart 0)."""
    out: dict[str, dict[str, list[dict[str, str]]]] = defaultdict(lambda: defaultdict(list))

    def add(f: Path, only: str | None = None) -> None:
        with open(f, newline="") as fh:
            for r in csv.DictReader(fh):
                m = r.get("label") or r.get("method")
                if (only is None or m == only) and r.get("restart", "0") in ("0", ""):
                    out[m][r["patient"]].append(r)

    add(job / "baselines" / "rollouts.csv")
    for m in ("rl-scratch", "rl-ma", "oracle"):
        if (job / f"test-{m}" / "rollouts.csv").exists():
            add(job / f"test-{m}" / "rollouts.csv")
        else:
            for f in sorted((job / f"train-{m}").glob("*/rollouts.csv")):
                add(f, only=m)
    for g in GROUPS:  # RL-Trans: its selected epoch ("rl-trans") and the source before ("rl-trans@0")
        if (job / f"test-rl-trans-{g}" / "rollouts.csv").exists():
            add(job / f"test-rl-trans-{g}" / "rollouts.csv")
    return out


def main() -> None:
    job = Path(sys.argv[1])
    data = rollouts(job)
    pid = {p: st.median(float(r["risk"]) for r in v) for p, v in data["pid"].items()}
    print(
        "| method | pooled risk (IQR) | % eu | % hypo | % hyper | % failure | median of patients' medians: "
        "all / child / adolescent / adult | patients below PID |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for m, label in METHODS.items():
        if m not in data:
            continue
        rows = [r for v in data[m].values() for r in v]
        risk = [float(r["risk"]) for r in rows]
        q = st.quantiles(risk, n=4)
        meds = {p: st.median(float(r["risk"]) for r in v) for p, v in data[m].items()}
        by_group = [st.median(meds.values())] + [
            st.median([v for p, v in meds.items() if p.startswith(g + "#")]) for g in GROUPS
        ]
        below = "–" if m == "pid" else str(sum(meds[p] < pid[p] for p in meds))
        if m.startswith("rl-trans") and "rl-scratch" in data:
            scratch = {p: st.median(float(r["risk"]) for r in v) for p, v in data["rl-scratch"].items()}
            below += f" (below RL-Scratch: {sum(meds[p] < scratch[p] for p in meds)})"
        pct = lambda k: st.median(float(r[k]) for r in rows)  # noqa: E731
        fail = 100 * sum(float(r["failure"]) for r in rows) / len(rows)
        print(
            f"| {label} | {st.median(risk):.2f} ({q[0]:.2f}–{q[2]:.2f}) | {pct('eu'):.1f} | {pct('hypo'):.1f} | "
            f"{pct('hyper'):.1f} | {fail:.2f} | " + " / ".join(f"{v:.2f}" for v in by_group) + f" | {below} |"
        )


if __name__ == "__main__":
    main()
