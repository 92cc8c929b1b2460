"""Table 1's budget from a learning curve: a training job run far past any affordable budget
(e.g. the three source patients × 3 restarts to 200,000 updates, validation every epoch, test
rollouts every few), its median validation risk over the runs, the update budget where that
median has flattened (glucorl.curves: the first epoch whose moving median is within 5 % of the
curve's whole drop of its minimum), and what the paper job costs at that budget.

    .venv/bin/python launch.py train --method rl-scratch --patients child#001,adolescent#004,adult#001 \\
        --restarts 3 --set updates=200000 --set test_every=5 --minutes 900 --out runs/curve
    .venv/bin/python bench/learning_curve.py runs/curve --out docs/results/paper-laptop-30-r3/curve

The cost is the paper job's dry-run estimate (laptop scale, all 30 patients, 3 restarts:
glucorl.experiments.estimate at the reference rates, or every learner at ``--updates-per-s``)
at the flattened budget, and the largest budget (a whole number of epochs' updates) that fits
``--hours``; where that is below the flattened budget, the curve's figures at it say what is
lost. Writes OUT/curve.png, OUT/curve.csv, OUT/budget.json and OUT/README.md. Last line:
``runs=… epochs=… flat_updates=… flat=… afford_updates=… hours_at_flat=… val_lost=… test_lost=…``.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import sys
from pathlib import Path

import numpy as np

import _common  # noqa: F401  (the repository on sys.path)
from glucorl import curves
from glucorl import experiments as ex
from glucorl import patients as patient_table
from glucorl.io import atomic_write_bytes, atomic_write_json, atomic_write_text
from glucorl.jobs import JobFolder, TrainRequest


def plan_hours(updates: int, restarts: int, rate: float | None) -> float:
    """Hours of the laptop-scale paper job on all 30 patients at ``updates`` per run
    (reference rates, or every learner at ``rate``), on 2 CPUs."""
    scale = ex.SCALES["laptop"].with_updates(updates)
    stages = ex.plan(scale, patient_table.table().all_names(), restarts)
    return sum(ex.stage_seconds(stages, scale, 2, rate).values()) / 3600


def affordable(hours: float, restarts: int, rate: float | None, step: int, top: int) -> int:
    """The largest multiple of ``step`` updates (≤ ``top``) whose plan fits ``hours``."""
    lo, hi = 0, top // step
    while lo < hi:
        mid = (lo + hi + 1) // 2
        lo, hi = (mid, hi) if plan_hours(mid * step, restarts, rate) <= hours else (lo, mid - 1)
    return lo * step


def figure(
    val: curves.Curve,
    test: curves.Curve | None,
    names: list[str],
    budget: dict,
    afford: int,
    pid: dict[str, float],
    path: Path,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    patients = list(dict.fromkeys(n.split(" r")[0] for n in names))
    fig, axes = plt.subplots(1, len(patients) + 1, figsize=(4.2 * (len(patients) + 1), 3.8), sharey=True)
    x = val.updates / 1000
    for ax, p in zip(axes, patients):
        rows = [i for i, n in enumerate(names) if n.startswith(p + " ")]
        for i in rows:
            ax.plot(x, val.per_run[i], lw=0.6, alpha=0.45, label=names[i].split(" ", 1)[1])
        ax.plot(
            x,
            curves.moving_median(np.nanmedian(val.per_run[rows], axis=0), budget["rule"]["window"]),
            color="k",
            lw=1.8,
            label="median (moving)",
        )
        if test is not None:
            ax.plot(
                test.updates / 1000,
                np.nanmedian(test.per_run[rows], axis=0),
                "o",
                color="tab:red",
                ms=3.5,
                label="test (median)",
            )
        if p in pid:
            ax.axhline(pid[p], color="tab:green", ls="--", lw=1.2, label="PID (test)")
        ax.set_title(p)
        ax.set_xlabel("updates per run (thousands)")
        ax.legend(fontsize=7)
    ax = axes[-1]
    ax.plot(x, val.median, color="0.6", lw=0.8, label="median of all runs")
    ax.plot(x, val.smooth, color="k", lw=1.8, label=f"moving median ({budget['rule']['window']} epochs)")
    if test is not None:
        ax.plot(test.updates / 1000, test.median, "o-", color="tab:red", ms=3.5, lw=1, label="test (median)")
    ax.axvline(budget["updates"] / 1000, color="tab:blue", lw=1.2, label=f"flattened: {budget['updates']:,}")
    if afford < budget["updates"]:
        ax.axvline(afford / 1000, color="tab:orange", ls=":", lw=1.4, label=f"affordable: {afford:,}")
    ax.set_title(f"all {len(names)} runs")
    ax.set_xlabel("updates per run (thousands)")
    ax.legend(fontsize=7)
    axes[0].set_ylabel("risk index (validation: lines; test: dots)")
    # the first epochs' figures (near-random policies, early terminations) are an order of
    # magnitude above the rest: the axis shows the range where the budget is decided
    lo = np.nanpercentile(val.per_run, 1)
    hi = max([np.nanpercentile(val.median, 75) * 1.6] + list(pid.values()))
    axes[0].set_ylim(max(0.0, lo - 1), hi)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("job", type=Path, help="the learning-curve training job's folder")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--window", type=int, default=curves.Flattening.window, help="moving median, epochs")
    ap.add_argument(
        "--share",
        type=float,
        default=curves.Flattening.share,
        help="improvement still allowed after the budget (share of the whole drop)",
    )
    ap.add_argument("--hours", type=float, default=8.0, help="training time the table may take")
    ap.add_argument("--restarts", type=int, default=3, help="restarts per patient of the table")
    ap.add_argument(
        "--updates-per-s",
        type=float,
        default=None,
        help="every learner's agent-updates/s (default: the reference rates)",
    )
    ap.add_argument("--command", default="", help="the command that made the job (written in README)")
    args = ap.parse_args(argv)

    folder = JobFolder(args.job)
    request = TrainRequest.from_dict(folder.saved()["request"])
    spec = request.spec()
    runs = spec.runs()
    records = [folder.run(p, r).records() for p, r in runs]
    if not all(records):
        print(f"{args.job}: a run has no epoch record yet", file=sys.stderr)
        return 2
    names = [f"{p} r{r}" for p, r in runs]
    rule = curves.Flattening(window=args.window, share=args.share)
    val = curves.median_curve(records, rule.figure, rule.window, rule.skip)
    budget = curves.flattened_at(records, rule)
    per_patient = {
        p: curves.flattened_at([rs for (q, _), rs in zip(runs, records) if q == p], rule)
        for p in dict.fromkeys(p for p, _ in runs)
    }
    try:
        test = curves.median_curve(records, "test_risk", 1, rule.skip)
        fails = curves.median_curve(records, "test_fail_rate", 1, rule.skip)
    except ValueError:
        test = fails = None
    pid = {}
    for p in per_patient:
        f = folder.patient_summary(p)
        if f.exists():
            m = json.loads(f.read_text())["methods"]
            if "pid" in m:
                pid[p] = m["pid"]["risk"]["median"]

    cfg = spec.config
    step = int(round(cfg.utd * cfg.epoch_frames))  # one epoch's updates per run
    top = int(val.updates[-1])
    afford = affordable(args.hours, args.restarts, args.updates_per_s, step, top)
    h_flat = plan_hours(budget["updates"], args.restarts, args.updates_per_s)
    val_lost = curves.value_at(val, afford) - budget["smooth"] if afford < budget["updates"] else 0.0
    test_at = (lambda u: curves.value_at(test, u, smooth=False)) if test is not None else (lambda u: math.nan)
    test_lost = test_at(afford) - test_at(budget["updates"]) if afford < budget["updates"] else 0.0

    args.out.mkdir(parents=True, exist_ok=True)
    figure(val, test, names, budget, afford, pid, args.out / "curve.png")
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(
        [
            "epoch",
            "updates",
            "val_risk_median",
            "val_risk_moving_median",
            "runs",
            "test_risk_median",
            "test_fail_rate_median",
        ]
    )
    tmed = {} if test is None else dict(zip(test.epochs.tolist(), test.median.tolist()))
    fmed = {} if fails is None else dict(zip(fails.epochs.tolist(), fails.median.tolist()))
    for i, e in enumerate(val.epochs.tolist()):
        w.writerow(
            [
                e,
                int(val.updates[i]),
                f"{val.median[i]:.4f}",
                f"{val.smooth[i]:.4f}",
                int(val.runs[i]),
                f"{tmed[e]:.4f}" if e in tmed else "",
                f"{fmed[e]:.4f}" if e in fmed else "",
            ]
        )
    atomic_write_text(args.out / "curve.csv", buf.getvalue())
    result = {
        "job": str(args.job),
        "runs": names,
        "rule": budget["rule"],
        "budget": budget,
        "per_patient": per_patient,
        "pid_test_risk": pid,
        "table": {
            "restarts": args.restarts,
            "hours_limit": args.hours,
            "updates_per_s": args.updates_per_s,
            "hours_at_flat": h_flat,
            "affordable_updates": afford,
            "hours_at_affordable": plan_hours(afford, args.restarts, args.updates_per_s) if afford else 0.0,
            "val_lost": val_lost,
            "test_lost": test_lost,
        },
    }
    atomic_write_json(args.out / "budget.json", result)

    lines = [
        "# Table 1's budget from a learning curve",
        "",
        f"`{args.command}`" if args.command else "",
        "",
        f"`.venv/bin/python bench/learning_curve.py {args.job} --out {args.out}`",
        "",
        f"{len(runs)} runs ({', '.join(per_patient)} × {spec.restarts} restarts), "
        f"{len(val.epochs)} epochs to {top:,} updates per run; validation "
        f"{cfg.val_rollouts} × {cfg.val_days:g}-day rollouts every epoch (new seeds each epoch), "
        f"test {cfg.test_rollouts} × {cfg.test_days:g} days every {cfg.test_every} epochs.",
        "",
        "![learning curves](curve.png)",
        "",
        f"**Rule** (glucorl/curves.py): the median validation risk over the runs, a centred moving median "
        f"of {rule.window} epochs; the budget is the first epoch where it is within {rule.share:.0%} of the "
        f"curve's whole drop of its minimum.",
        "",
        "| runs | flattened at (updates) | epoch | moving median there | minimum (at updates) | drop | flat |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    for label, b in [("all", budget)] + list(per_patient.items()):
        lines.append(
            f"| {label} | {b['updates']:,} | {b['epoch']} | {b['smooth']:.2f} | {b['best']:.2f} "
            f"({b['best_updates']:,}) | {b['drop']:.2f} | {'yes' if b['flat'] else 'no: a lower bound'} |"
        )
    if test is not None:
        lines += [
            "",
            "Test risk (median over the runs, 100 × 10-day rollouts per run) at the test epochs:",
            "",
            "| updates | " + " | ".join(f"{int(u):,}" for u in test.updates) + " |",
            "|---|" + "---:|" * len(test.updates),
            "| test risk | " + " | ".join(f"{v:.2f}" for v in test.median) + " |",
        ]
        if fails is not None:
            lines.append(
                "| failures (median %) | " + " | ".join(f"{100 * v:.1f}" for v in fails.median) + " |"
            )
    if pid:
        lines += [
            "",
            "PID on the same test seeds: " + ", ".join(f"{p} {v:.2f}" for p, v in pid.items()) + ".",
        ]
    rate = (
        f"every learner at {args.updates_per_s:g} agent-updates/s"
        if args.updates_per_s
        else "the reference rates"
    )
    lines += [
        "",
        f"**The table's cost** (laptop scale, all 30 patients, {args.restarts} restarts, the paper job's "
        f"dry run at {rate}, 2 CPUs): {h_flat:.1f} hours at the flattened budget; within "
        f"{args.hours:g} hours it affords {afford:,} updates per run "
        f"({result['table']['hours_at_affordable']:.1f} h).",
    ]
    if afford < budget["updates"]:
        lines.append(
            f"At {afford:,} the curve's moving median validation risk is {val_lost:+.2f} above the "
            f"flattened budget's, the test median {test_lost:+.2f}."
        )
    atomic_write_text(args.out / "README.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    print(
        f"runs={len(runs)} epochs={len(val.epochs)} flat_updates={budget['updates']} flat={budget['flat']} "
        f"afford_updates={afford} hours_at_flat={h_flat:.2f} val_lost={val_lost:.3f} test_lost={test_lost:.3f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
