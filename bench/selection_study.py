"""The paper's model-selection study (its Figure 4b, §5.4) on a finished training job: every
epoch's checkpoint of every run tested on the run's test seeds, then the test figures of the
epoch four selection rules pick, per run (a restart on its own):

    last epoch               the run's last checkpoint
    lowest validation risk   no filter
    the rule, before         protocol §6's rule on the former laptop validation (4 fixed two-day
                             rollouts, re-validated here: ``--old-validation``)
    the rule                 protocol §6: lowest validation risk among epochs without termination
                             and min validation BG >= 30 (the authors' fallback where none)
    the rule + screen        the rule's candidates in order, the first whose safety screen
                             passes (agents.selection.Screening; the job's screen size, or
                             100 × 2 days where the job had none)

and, per patient across its restarts, the rule and the rule + screen (what the job tests).

    .venv/bin/python bench/selection_study.py runs/main --out docs/results/selection/main
    .venv/bin/python bench/selection_study.py JOB --rollouts 100 --days 10 --dry-run   # the cost only

The cost (rollouts × days of every checkpoint) and its estimate are printed first; a job that
tested every epoch on the same rollouts (``test_every=1``, the laptop preset's) has its figures
in its records, which are used instead. Writes
``OUT/epochs_tested.json`` (per run, per epoch: test risk and failures), ``OUT/study.json`` and
``OUT/README.md`` (the table). Last line: ``runs=… last_fail=… lowest_fail=… before_fail=…
rule_fail=… screen_fail=… (the mean over runs of the % of test rollouts failing) unsafe=… seconds=…``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

import _common  # noqa: F401  (the repository on sys.path)
from glucorl.agents import checkpoints, evaluate, selection
from glucorl.io import atomic_write_json, atomic_write_text
from glucorl.jobs import JobFolder, TrainRequest
from workers.paper import screen_run

#: test rollouts per simulator batch
MAX_ROWS = 3000
#: patient-days per second of one process for an MLP policy (measured: bench/validation_cost.py)
DAYS_PER_S = 250.0


def runs_of(folder: JobFolder, spec) -> list[tuple[str, int]]:
    return [
        (spec.run_name(p), r)
        for p in spec.patients
        for r in range(spec.restarts)
        if folder.run(spec.run_name(p), r).records()
    ]


def test_every_epoch(
    cfg, folder: JobFolder, patient: str, restart: int, base: int, n: int, days: float
) -> dict[int, dict[str, float]]:
    """Per epoch of the run: median test risk, % failing rollouts, rollouts (the records' own
    test figures where the job tested every epoch on this many rollouts of these days)."""
    recs = folder.run(patient, restart).records()
    if (
        cfg.test_every == 1
        and (cfg.test_rollouts, cfg.test_days) == (n, days)
        and all("test_fail_rate" in r for r in recs)
    ):
        return {
            r["epoch"]: {"test_risk": r["test_risk"], "test_fail_rate": r["test_fail_rate"], "rollouts": n}
            for r in recs
        }
    tcfg = dataclasses.replace(cfg, test_rollouts=n, test_days=days)
    out = {}
    per = max(1, MAX_ROWS // n)
    for i in range(0, len(recs), per):
        chunk = recs[i : i + per]
        w = checkpoints.stacked_weights(
            [checkpoints.load(folder.run(patient, restart).checkpoint(r["epoch"])) for r in chunk], tcfg
        )
        figs = evaluate.figures_on_test_seeds(w, tcfg, [(patient, base)] * len(chunk))
        for r, f in zip(chunk, figs):
            out[r["epoch"]] = {
                "test_risk": f["test_risk"],
                "test_fail_rate": f["test_fail_rate"],
                "rollouts": n,
            }
    return out


def old_validation(cfg, folder: JobFolder, patient: str, restart: int, base: int, n: int) -> list[dict]:
    """The run's epoch records as the laptop preset's former validation would have written
    them: the same ``n`` two-day rollouts every epoch (``val_seeds="fixed"``)."""
    recs = folder.run(patient, restart).records()
    vcfg = dataclasses.replace(cfg, val_rollouts=n, val_seeds="fixed", val_days=2.0)
    out = []
    per = max(1, MAX_ROWS // n)
    for i in range(0, len(recs), per):
        chunk = recs[i : i + per]
        w = checkpoints.stacked_weights(
            [checkpoints.load(folder.run(patient, restart).checkpoint(r["epoch"])) for r in chunk], vcfg
        )
        figs = evaluate.validate(w, vcfg, [(patient, base)] * len(chunk), 0)
        out += [r | f for r, f in zip(chunk, figs)]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("job", type=Path, help="a finished training job's folder (launch.py train / run --out)")
    ap.add_argument("--out", type=Path, help="where the study's files go (default JOB/selection-study)")
    ap.add_argument("--rollouts", type=int, default=100, help="test rollouts per checkpoint")
    ap.add_argument("--days", type=float, default=10.0, help="days per test rollout")
    ap.add_argument("--dry-run", action="store_true", help="print the cost and stop")
    ap.add_argument(
        "--old-validation",
        type=int,
        default=4,
        metavar="N",
        help="also the rule on the former laptop validation: N fixed two-day rollouts (0: not)",
    )
    args = ap.parse_args()
    folder = JobFolder(args.job)
    request = TrainRequest.from_dict(folder.saved()["request"])
    source = checkpoints.load(request.source_checkpoint) if request.source_checkpoint else None
    spec = request.spec(source)
    cfg = spec.config
    runs = runs_of(folder, spec)
    tested_already = cfg.test_every == 1 and (cfg.test_rollouts, cfg.test_days) == (args.rollouts, args.days)
    n_ckpt = 0 if tested_already else sum(len(folder.run(p, r).records()) for p, r in runs)
    days = n_ckpt * args.rollouts * args.days
    print(
        f"{len(runs)} runs, {n_ckpt} checkpoints × {args.rollouts} × {args.days:g}-day test rollouts = "
        f"{days:,.0f} patient-days: ~{days / DAYS_PER_S / 60:.1f} min here",
        flush=True,
    )
    if args.dry_run:
        return
    out = args.out or folder.path / "selection-study"
    t0 = time.perf_counter()
    scr = (cfg.screen_rollouts, cfg.screen_days) if cfg.screen_rollouts else selection.STUDY_SCREEN
    scfg = dataclasses.replace(cfg, screen_rollouts=scr[0], screen_days=scr[1])
    tested, per_run = {}, {}
    for patient, r in runs:
        base = cfg.seed_base + r
        run = folder.run(patient, r)
        recs = run.records()
        tested[f"{patient} r{r}"] = t = test_every_epoch(
            cfg, folder, patient, r, base, args.rollouts, args.days
        )
        sc = screen_run(scfg, run, patient, base)
        picks = {
            "last epoch": recs[-1]["epoch"],
            "lowest validation risk": min(recs, key=lambda x: x["val_risk"])["epoch"],
        }
        if args.old_validation:
            old = old_validation(cfg, folder, patient, r, base, args.old_validation)
            picks[f"the rule, {args.old_validation} fixed validation rollouts (before)"] = selection.select(
                [old]
            )[1]["epoch"]
        picks |= {
            "the rule": selection.select([recs])[1]["epoch"],
            "the rule + screen": sc.pick()[1]["epoch"],
        }
        per_run[f"{patient} r{r}"] = {
            "patient": patient,
            "restart": r,
            "safe": sc.safe,
            "screen": sc.to_dict(),
            "picks": {k: {"epoch": e, **t[e]} for k, e in picks.items()},
        }
        print(
            f"{patient} r{r}: "
            + ", ".join(
                f"{k} ep {v['epoch']} {v['test_fail_rate']:.0f}% fail risk {v['test_risk']:.2f}"
                for k, v in per_run[f"{patient} r{r}"]["picks"].items()
            )
            + ("" if sc.safe else " UNSAFE"),
            flush=True,
        )
    rules = list(next(iter(per_run.values()))["picks"])
    table = {}
    for k in rules:
        fails = [v["picks"][k]["test_fail_rate"] for v in per_run.values()]
        risks = [v["picks"][k]["test_risk"] for v in per_run.values()]
        table[k] = {
            "fail_rate": float(np.mean(fails)),
            "runs_failing": int(sum(f > 0 for f in fails)),
            "runs_over_1pct": int(sum(f > 1 for f in fails)),
            "median_risk": float(np.median(risks)),
        }
    seconds = time.perf_counter() - t0
    lines = [
        f"# Model selection: {args.job.name}",
        "",
        f"{len(runs)} runs ({cfg.method}, {cfg.preset} preset), every epoch's checkpoint tested on its run's "
        f"{args.rollouts} × {args.days:g}-day test rollouts; the screen: {scr[0]} × {scr[1]:g}-day rollouts "
        f"of the screening pool. % failure = test rollouts with BG < 5 mg/dL, the mean over runs (each run "
        f"the same number of rollouts); risk = the median over runs of the run's median.",
        "",
        "| rule | % failure | runs with a failure | runs > 1 % | median risk |",
        "|---|---|---|---|---|",
    ]
    lines += [
        f"| {k} | {v['fail_rate']:.2f} | {v['runs_failing']} | {v['runs_over_1pct']} | {v['median_risk']:.2f} |"
        for k, v in table.items()
    ]
    unsafe = [k for k, v in per_run.items() if not v["safe"]]
    lines += [
        "",
        f"Runs none of whose candidates passed the screen: {', '.join(unsafe) or 'none'}.",
        f"{seconds:.0f} s on this machine (`bench/selection_study.py {args.job} --rollouts {args.rollouts} "
        f"--days {args.days:g}`).",
        "",
        "Per run (epoch picked, % failing test rollouts, median risk):",
        "",
        "| run | " + " | ".join(rules) + " |",
        "|---|" + "---|" * len(rules),
    ]
    lines += [
        f"| {k} | "
        + " | ".join(
            f"{v['picks'][r]['epoch']}: {v['picks'][r]['test_fail_rate']:.0f} %, "
            f"{v['picks'][r]['test_risk']:.2f}"
            for r in rules
        )
        + " |"
        for k, v in per_run.items()
    ]
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "epochs_tested.json", tested)
    atomic_write_json(
        out / "study.json",
        {"table": table, "runs": per_run, "rollouts": args.rollouts, "days": args.days, "screen": list(scr)},
    )
    atomic_write_text(out / "README.md", "\n".join(lines) + "\n")
    short = {
        "last epoch": "last",
        "lowest validation risk": "lowest",
        "the rule": "rule",
        "the rule + screen": "screen",
    }
    print(
        f"runs={len(runs)} "
        + " ".join(f"{short.get(k, 'before')}_fail={v['fail_rate']:.2f}" for k, v in table.items())
        + f" unsafe={len(unsafe)} seconds={seconds:.0f}"
    )


if __name__ == "__main__":
    main()
