"""Wall time of `tune pid` (glucorl.tuning.tune) against the simulator kernel on the same work,
and against another revision of glucorl on the same work, side by side.

    .venv/bin/python bench/tune_pid.py                        # 60 cohort patients x 1 seed x 3 days
    .venv/bin/python bench/tune_pid.py --patients 300 --against HEAD~3 --repeat 1

Work: the authors' grid search (3 iterations of 27/125/125 candidates, PID only unless
``--form both``) for the first ``--patients`` patients of ``--patients-file`` (default: the
300 new virtual patients of docs/results/population/cohort2026, started with a simulated
warm-up day) on ``--seeds`` training seeds of ``--days`` days, paper preset, torch's default
threads (the kernel's OpenMP threads follow them): what ``launch.py tune pid --patients-file
… --form pid --seeds S --days D`` runs.

Every run is its own process (this script with ``--worker``); ``kernel_seconds`` is the time
spent inside the C kernel (``glucorl.simulation.kernel.advance``, timed around each call) in
that same run, on that run's rows and steps (the warm-up days included): ``ratio`` =
seconds / kernel_seconds is what the search costs beyond the model's arithmetic, on the same
patient-minutes.

``--against REV`` also runs the search with glucorl as it is at git revision REV (its
``glucorl/`` exported into a temporary folder: ``_common.exported``), interleaved with
today's (old, new, old, new for ``--repeat 2``; best of each),
and checks that both found the same gains and objectives (``max_objective_diff``: the
largest difference of a candidate's objective, every iteration).

Last line: ``seconds=… kernel_seconds=… ratio=…x rows=… patient_minutes=… threads=…`` (rows:
of every iteration's batches; patient-minutes: rows × days, the warm-up days aside) and, with
``--against``, ``old_seconds=… old_ratio=…x speedup=…x same_gains=… max_objective_diff=…``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import time

import _common

ROOT = _common.ROOT
COHORT = "docs/results/population/cohort2026/cohort300.csv"


def worker(args) -> None:
    """One search in this process (glucorl from :data:`_common.TREE`); prints one JSON line."""
    import numpy as np
    import torch

    from glucorl import patients as patient_table
    from glucorl import tuning
    from glucorl.evaluation import get_protocol

    _common.check_tree()
    if args.threads:
        torch.set_num_threads(args.threads)
    if hasattr(patient_table, "read_table"):  # the patients table handed on (issue 35)
        table = patient_table.read_table(ROOT / args.patients_file)
        names, given = table.all_names()[: args.patients], {"table": table}
    else:  # a tree of before: the process's patients file
        names, given = patient_table.use_file(ROOT / args.patients_file)[: args.patients], {}
    forms = ["pid", "pidma"] if args.form == "both" else [args.form]
    with _common.time_in_kernel() as spent:
        t0 = time.perf_counter()
        result = tuning.tune(
            names,
            forms,
            tuning.training_seeds(args.seeds),
            args.days,
            get_protocol("paper"),
            grid=tuning.Grid(iterations=args.iterations),
            **given,
        )
        seconds = time.perf_counter() - t0
    objectives = [
        {f"{f}|{p}": np.asarray(v).tolist() for (f, p), v in sc.objective.items()} for sc in result.scores
    ]
    print(
        json.dumps(
            {
                "seconds": seconds,
                "kernel_seconds": spent[0],
                "rows": sum(result.batches),
                "threads": torch.get_num_threads(),
                "gains": result.gains,
                "objectives": objectives,
            }
        ),
        flush=True,
    )


def run(tree, args) -> dict:
    """:func:`worker` in a child process, with glucorl from ``tree`` (None: this checkout)."""
    cmd = [
        sys.executable,
        __file__,
        "--worker",
        "--patients",
        str(args.patients),
        "--patients-file",
        args.patients_file,
        "--seeds",
        str(args.seeds),
        "--days",
        str(args.days),
        "--form",
        args.form,
        "--iterations",
        str(args.iterations),
    ]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    env = {k: v for k, v in os.environ.items() if k != _common.TREE_VAR}
    if tree is not None:
        env[_common.TREE_VAR] = str(tree)
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env)
    if out.returncode:
        raise SystemExit(f"error: the run of {tree} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def compare(a: dict, b: dict) -> tuple[bool, float]:
    same = a["gains"] == b["gains"]
    diff = 0.0
    for x, y in zip(a["objectives"], b["objectives"], strict=True):
        for key in x.keys() | y.keys():
            for u, v in zip(x[key], y[key], strict=True):
                diff = max(diff, abs(u - v) if u != v else 0.0)
    return same, diff


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--patients", type=int, default=60, help="the first N patients of the file")
    ap.add_argument("--patients-file", default=COHORT, help="patients file (relative to the repository)")
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--days", type=float, default=3.0)
    ap.add_argument("--form", default="pid", choices=["pid", "pidma", "both"])
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--against", default=None, help="git revision of the old code to time beside")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each (interleaved; best of each)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args)
        return
    with _common.exported(args.against) if args.against else contextlib.nullcontext() as old_tree:
        new, old = [], []
        for _ in range(args.repeat):
            if old_tree:
                old.append(run(old_tree, args))
                print(
                    f"old ({args.against}): {old[-1]['seconds']:.1f} s, kernel {old[-1]['kernel_seconds']:.1f} s",
                    flush=True,
                )
            new.append(run(None, args))
            print(f"new: {new[-1]['seconds']:.1f} s, kernel {new[-1]['kernel_seconds']:.1f} s", flush=True)
    best = min(new, key=lambda r: r["seconds"])
    minutes = best["rows"] * args.days * 1440
    line = (
        f"seconds={best['seconds']:.1f} kernel_seconds={best['kernel_seconds']:.1f} "
        f"ratio={best['seconds'] / best['kernel_seconds']:.2f}x rows={best['rows']} "
        f"patient_minutes={minutes:.3g} threads={best['threads']}"
    )
    if old:
        ref = min(old, key=lambda r: r["seconds"])
        same, diff = compare(ref, best)
        line += (
            f" old_seconds={ref['seconds']:.1f} old_ratio={ref['seconds'] / ref['kernel_seconds']:.2f}x "
            f"speedup={ref['seconds'] / best['seconds']:.2f}x same_gains={same} "
            f"max_objective_diff={diff:.3g}"
        )
    print(line, flush=True)


if __name__ == "__main__":
    main()
