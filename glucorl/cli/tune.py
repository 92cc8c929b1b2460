"""``launch.py tune pid``: the authors' PID grid search (glucorl.tuning); writes a gains file."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from glucorl.cli.args import (
    CliError,
    add_patients_file,
    add_protocol_options,
    count,
    patient_names,
    patients_table,
    positive,
)

#: the command's one-line help
SUMMARY = "tune PID / PID-MA gains of any patient (the authors' grid search)"


def run(args: argparse.Namespace) -> int:
    """The authors' PID grid search (glucorl.tuning) on training seeds; writes a gains file."""
    from tqdm import tqdm

    from glucorl import tuning
    from glucorl.evaluation import get_protocol
    from glucorl.gains import write_gains

    out = Path(args.out)
    if out.is_dir():
        raise CliError(f"--out {args.out!r} is a folder: give the gains file to write, e.g. gains.csv")
    parent = out.absolute().parent
    if not os.access(parent, os.W_OK | os.X_OK):
        raise CliError(f"folder of --out {str(parent)!r} is not writable")
    forms = list(tuning.FORMS) if args.form == "both" else ["pid" if args.form == "pid" else "pidma"]
    grid = tuning.Grid(iterations=args.iterations, points=args.points)
    sim_overrides = ({"substeps": args.substeps} if args.substeps else {}) | (args.meals or {})
    protocol = get_protocol(args.preset, args.warmup, **sim_overrides)
    seeds = tuning.training_seeds(args.seeds, args.first_seed)
    total = tuning.steps_of(
        len(args.patients),
        len(forms),
        grid,
        args.days,
        protocol.sim.control_minutes,
        args.max_batch,
        len(seeds),
    )
    sizes = grid.sizes()
    print(
        f"tuning {', '.join(tuning.FORM_LABEL[f] for f in forms)} gains of {len(args.patients)} "
        f"patient(s): {len(sizes)} iteration(s) of {'/'.join(map(str, sizes))} candidates x "
        f"{len(seeds)} training seeds x {args.days:g} days (rows per batch: "
        f"{'/'.join(str(len(forms) * len(args.patients) * c * len(seeds)) for c in sizes)}), "
        f"{args.law} form",
        file=sys.stderr,
    )
    with tqdm(total=total, unit="step", desc="tune", disable=args.quiet) as bar:
        result = tuning.tune(
            args.patients,
            forms,
            seeds,
            args.days,
            protocol,
            args.law,
            grid,
            args.max_batch,
            progress=bar.update,
            table=patients_table(),
        )
    write_gains(out, result.gains)
    print(tuning.table(result))
    print(
        f"wrote {out}: gains of {len(result.gains)} patient(s) (risk: mean Magni risk over "
        f"training seeds {seeds[0]}..{seeds[-1]}, {args.days:g} days, {args.law} form; "
        f"{result.seconds:.0f} s)"
    )
    return 0


def add_options(p: argparse.ArgumentParser) -> None:
    add_patients_file(p)
    p.add_argument("controller", choices=["pid"], help="what to tune: pid (PID and PID-MA gains)")
    p.add_argument(
        "--patients",
        type=patient_names,
        required=True,
        help="all (the patients file's, else the 30), a group, or NAME,NAME",
    )
    p.add_argument(
        "--form",
        choices=["both", "pid", "pid-ma"],
        default="both",
        help="gains to tune: PID, PID-MA, or both in one batch",
    )
    p.add_argument(
        "--law",
        choices=["tuning", "paper"],
        default="tuning",
        help="PID law scored: the authors' tuning form, setpoint 120 without basal "
        "(protocol §5), or the paper form that runs (setpoint 140 + basal)",
    )
    p.add_argument(
        "--iterations",
        type=positive(int),
        default=3,
        help="grid iterations (the authors': 3); the first is their 3x3x3 decade grid",
    )
    p.add_argument(
        "--points",
        type=positive(int),
        default=5,
        help="values per gain of each refined grid, at half the previous spacing (the authors': 5)",
    )
    p.add_argument(
        "--seeds", type=positive(int), default=3, help="training seeds per candidate (the authors': 3)"
    )
    p.add_argument("--first-seed", type=count, default=0, help="first training seed")
    p.add_argument(
        "--days",
        type=positive(float),
        default=10.0,
        help="days per rollout (the authors' 10, the test rollouts' length: "
        "the integral term makes gains depend on it)",
    )
    p.add_argument(
        "--preset",
        default="paper",
        choices=["paper", "simglucose"],
        help="the protocol the candidates are scored on (see baseline --preset)",
    )
    add_protocol_options(p)  # --meals, --warmup (a patients file's patients: simulated warm-up)
    p.add_argument("--substeps", type=positive(int), default=None, help="RK4 steps per minute")
    p.add_argument(
        "--max-batch",
        type=positive(int),
        help="at most this many rows per simulator batch (default: one batch)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--out", required=True, help="the gains file to write (CSV)")
