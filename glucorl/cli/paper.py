"""``launch.py paper``: the paper's experiments as one resumable job (``workers.paper``), or
its plan and estimated cost (``--dry-run``)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from glucorl.cli.args import (
    CliError,
    add_patients_file,
    add_pid_gains,
    add_reconnect,
    builtin,
    cohort_of,
    disk_full_or,
    output_dir,
    patient_names,
    patients_table,
    pid_gains_for,
    positive,
)

#: the command's one-line help
SUMMARY = "the paper's experiments: Table 1, Table 2, figures, analyses"
#: the usage lines (argparse would show every option in brackets: the required ones depend on
#: each other)
USAGE = (
    "%(prog)s --out DIR [--scale SCALE] [options]\n"
    "       %(prog)s --dry-run [--scale SCALE] [--calibrate [SECONDS]] [options]\n"
    "       %(prog)s --resume DIR [options]"
)


def run(args: argparse.Namespace) -> int:
    """The paper's experiments (protocol §6-§7) as one resumable job; see workers/paper.py."""
    import json

    from glucorl import experiments
    from glucorl import patients as patient_table
    from workers import paper

    if args.resume:
        out = Path(args.resume)
        f = out / "paper.json"
        if not f.exists():
            raise CliError(f"--resume {str(out)!r}: no paper.json there (not a paper job folder)")
        try:
            req = json.loads(f.read_text())["request"]
        except (json.JSONDecodeError, KeyError):
            raise CliError(f"{f} is corrupt") from None
        for k in ("scale", "patients", "restarts", "updates"):
            given = getattr(args, k)
            if given is not None and given != req.get(k):
                raise CliError(f"--{k} {given!r}: the folder's job has {req.get(k)!r}")
        scale, patients, restarts = experiments.SCALES[req["scale"]], req["patients"], req["restarts"]
        if req.get("updates"):
            scale = scale.with_updates(req["updates"])
        cohort = req.get("cohort", "")
        if cohort and patients_table().text not in ("", cohort):
            raise CliError("--patients-file: the folder's job ran on another patients file")
        table = patient_table.table(cohort, "the paper job's patients file")
    else:
        scale = experiments.SCALES[args.scale or "laptop"]
        if args.updates:
            scale = scale.with_updates(args.updates)
        patients, restarts = args.patients, args.restarts
        pid_gains_for(args.pid_gains, ["pid", "pidma"], [n for n in patients or [] if not builtin(n)])
        cohort = cohort_of(patients or [])
        table = patients_table()
        if not args.out and not args.dry_run:
            raise CliError("paper needs --out DIR (or --resume DIR, or --dry-run)")
        out = output_dir(args.out) if args.out else None
        if out is not None and not args.dry_run and (out / "paper.json").exists():
            raise CliError(f"{out} already holds a paper job: go on with --resume {out}")
    if args.refill_lost_buffer and not args.resume:
        raise CliError("--refill-lost-buffer is a resume's: give --resume DIR")
    if args.calibrate and not args.dry_run:
        raise CliError("--calibrate measures the rates of a --dry-run's estimate: give --dry-run")
    if args.calibrate and args.updates_per_s:
        raise CliError("--calibrate measures the learner's rate and --updates-per-s gives it: not both")
    if args.dry_run:
        from workers import job as jobs

        cpus = os.cpu_count() or 1
        measured = None
        if args.calibrate:  # on this machine, its learner on the threads a job would give it
            from glucorl.calibration import calibrate

            threads = jobs.plan_actors(
                cpus, collectors=None, evaluators=None, groups=1
            ).resources.learner_threads
            print(
                f"calibrating the plan's learners and evaluations on this machine "
                f"({args.calibrate:g} s each) ...",
                file=sys.stderr,
                flush=True,
            )
            measured = calibrate(
                experiments.plan(scale, patients, restarts, table), scale, args.calibrate, threads
            )
        if args.address:
            try:
                cpus = jobs.connect(args.address, dashboard=False)["cpus"]
            except jobs.JobError as exc:
                raise CliError(str(exc)) from None
        print(paper.dry_run(scale, patients, restarts, cpus, args.updates_per_s, measured, table))
        return 0
    job = paper.PaperJob(
        scale,
        out,
        patients,
        restarts,
        updates=req.get("updates") if args.resume else args.updates,
        refill_lost_buffer=args.refill_lost_buffer,
        address=args.address,
        quiet=args.quiet,
        dashboard=not args.no_dashboard,
        logger=args.logger,
        cohort=cohort,
        reconnect_minutes=args.reconnect_minutes,
    )
    try:
        return job.run()
    except KeyboardInterrupt:  # Ctrl-C, or `docker stop` (SIGTERM: workers.job.sigterm_as_interrupt)
        print(
            f"interrupted: finished stages are kept; go on with `python launch.py paper --resume {out}`",
            file=sys.stderr,
        )
        return 130
    except paper.PaperError as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise disk_full_or(exc, "paper", out) from None


def add_options(p: argparse.ArgumentParser) -> None:
    add_patients_file(p)
    add_pid_gains(p)
    from glucorl.loggers import LOGGERS

    p.add_argument("--scale", choices=["smoke", "laptop", "paper"], help="default: laptop")
    p.add_argument("--patients", type=patient_names, help="default: the scale's (laptop: the three sources)")
    p.add_argument("--restarts", type=positive(int), help="default: the scale's (paper: 3)")
    p.add_argument(
        "--updates",
        type=positive(int),
        metavar="N",
        help="gradient updates per run of RL-Scratch, RL-MA, Oracle and the studies "
        "(RL-Trans: N/6), with no wall-minutes cap: the budget a learning curve "
        "chose (default: the scale's; laptop: 36,000 within minutes caps)",
    )
    p.add_argument(
        "--refill-lost-buffer",
        action="store_true",
        help="with --resume: a training stage whose replay-buffer shards are gone (the "
        "folder moved without them) refills its buffers by collection; its runs "
        "pause learning for one epoch's frames (default: refused, naming them)",
    )
    p.add_argument("--address", help="join a Ray cluster: auto or HOST:PORT (default: embedded local Ray)")
    add_reconnect(p)
    p.add_argument("--resume", metavar="DIR", help="go on with the paper job in DIR")
    p.add_argument("--dry-run", action="store_true", help="print the plan and its estimated cost")
    p.add_argument(
        "--updates-per-s",
        type=positive(float),
        help="dry run: every learner's agent-updates/s (bench/learner_throughput.py on its "
        "device); default: the reference rates, measured once in December 2026 on a "
        "2-core machine (glucorl/experiments.py), not this machine's",
    )
    p.add_argument(
        "--calibrate",
        type=positive(float),
        nargs="?",
        const=3.0,
        metavar="SECONDS",
        help="dry run: also measure the rates on this machine (the plan's learners and "
        "evaluations, about SECONDS each, default 3: about a minute for the laptop scale, "
        "a few for the paper's) and "
        "print the estimate at them beside the reference one",
    )
    p.add_argument("--no-dashboard", action="store_true", help="embedded Ray without its dashboard")
    p.add_argument(
        "--logger",
        default="tensorboard",
        choices=LOGGERS,
        help="experiment logger of every run (TorchRL's; mlflow and "
        "wandb need their extras: pip install 'glucorl[mlflow]')",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--out", help="required for a new job (not with --dry-run): its output folder")
