"""``launch.py train``: a training job on Ray (``workers.job.train``): the request of the
command line (or of the folder it resumes) and the Ray options."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from glucorl.actor_counts import default_collectors, default_evaluators
from glucorl.cli.args import (
    CliError,
    add_patients_file,
    add_pid_gains,
    add_protocol_options,
    add_reconnect,
    add_trust,
    builtin,
    cohort_of,
    count,
    device_name,
    disk_full_or,
    output_dir,
    patient_names,
    patients_table,
    pid_gains_for,
    positive,
    read_checkpoint,
)

if TYPE_CHECKING:  # annotations only: workers is imported by the commands that run a job
    from glucorl.jobs import TrainRequest
    from workers.job import RayOptions

#: the command's one-line help
SUMMARY = "train RL agents on Ray (collectors, learner, evaluator pool)"
#: the usage lines (argparse would show every option in brackets: the required ones depend on
#: each other)
USAGE = (
    "%(prog)s --method METHOD --patients NAMES --out DIR [options]\n"
    "       %(prog)s --method rl-pop [--train-patients NAMES] [--test-patients NAMES] --out DIR [options]\n"
    "       %(prog)s --resume DIR [options]"
)


def _setting(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` of ``--set``; VALUE is read as JSON (numbers, true/false, null) or a string."""
    import json

    key, eq, value = text.partition("=")
    if not eq or not key.strip():
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected KEY=VALUE, e.g. utd=0.5 or env.reward_scale=0.1"
        )
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        parsed = value
    return key.strip(), parsed


#: train options that define the job (a resume may repeat them, never change them): the
#: fields of :class:`glucorl.jobs.TrainRequest` (rl-pop's --test-patients are its patients)
JOB_OPTIONS = (
    "method",
    "patients",
    "preset",
    "restarts",
    "epochs",
    "minutes",
    "updates",
    "settings",
    "source_checkpoint",
    "collectors",
    "device",
    "group_size",
    "train_patients",
    "test_patients",
)


def _population_patients(given: dict, method: str | None) -> None:
    """rl-pop's --train-patients / --test-patients (default all 30 each) into the request's
    ``train_patients`` and ``patients`` (its test patients); refused for other methods."""
    if method != "rl-pop":
        for k in ("train_patients", "test_patients"):
            if k in given:
                raise CliError(
                    f"--{k.replace('_', '-')}: only rl-pop trains on one set of patients "
                    f"and tests on another (use --patients)"
                )
        return
    if "patients" in given:
        raise CliError(
            "rl-pop trains one policy for a set of patients: give --train-patients and "
            "--test-patients (default: all 30 each), not --patients"
        )
    given["patients"] = given.pop("test_patients", None) or patients_table().all_names()
    given.setdefault("train_patients", patients_table().all_names())


def _train_request(args: argparse.Namespace, saved: dict | None) -> TrainRequest:
    """The :class:`~glucorl.jobs.TrainRequest` of the command line, or the saved one of a
    resume (which the options given must repeat)."""
    from glucorl.jobs import BUDGETS, TrainRequest

    given = {k: getattr(args, k) for k in JOB_OPTIONS if getattr(args, k, None) not in (None, [])}
    if "settings" in given:
        given["settings"] = dict(given["settings"])
    if saved is not None and saved["request"].get("method") == "rl-pop" and "test_patients" in given:
        given["patients"] = given.pop("test_patients")
    elif saved is None:
        _population_patients(given, given.get("method"))
    if saved is not None:
        req = saved["request"]

        def saved_value(k: str):  # a budget of an older folder may be in its settings
            v = req.get(k)
            return req.get("settings", {}).get(k) if v is None and k in BUDGETS else v

        changed = [
            f"--{k.replace('_', '-')} {v!r} (saved: {saved_value(k)!r})"
            for k, v in given.items()
            if saved_value(k) != v
        ]
        if changed:
            raise CliError("the resume folder was made by another job: " + ", ".join(changed))
        return TrainRequest.from_dict(req)
    if "method" not in given or "patients" not in given:
        raise CliError("train needs --method and --patients (or --resume DIR)")
    return TrainRequest(**given, cohort=cohort_of(given["patients"] + given.get("train_patients", [])))


def run(args: argparse.Namespace) -> int:
    """Train on Ray: collectors, replay buffer, learner per run; a shared evaluator pool
    (``workers.job.train``)."""
    from glucorl.jobs import JobError, JobFolder
    from workers.job import RayOptions

    try:
        if args.resume:
            out = Path(args.resume)
            saved = JobFolder(out).saved()
        else:
            if not args.out:
                raise CliError("train needs --out DIR (or --resume DIR)")
            out = output_dir(args.out)
            saved = None
        source = args.source_checkpoint or (saved or {}).get("request", {}).get("source_checkpoint")
        if source:  # refused (or trusted, with a warning line) before Ray starts
            read_checkpoint(source, args.trust_checkpoint)
        if args.pid_gains or saved is None:  # the test compares with PID on the same seeds
            names = (
                list(args.patients or []) + list(args.train_patients or []) + list(args.test_patients or [])
            )
            pid_gains_for(args.pid_gains, ["pid"], [n for n in names if not builtin(n)])
        # --meals and --warmup are shorthands of --set env.sim.meals=… and --set env.warmup=…
        args.settings += [(f"env.sim.{k}", v) for k, v in (args.meals or {}).items()]
        args.settings += [("env.warmup", args.warmup)] if args.warmup else []
        request = _train_request(args, saved)
    except JobError as exc:
        raise CliError(str(exc)) from None
    options = RayOptions(
        address=args.address,
        dashboard=not args.no_dashboard,
        reconnect_minutes=args.reconnect_minutes,
        evaluators=args.evaluators,
        parallel_groups=args.parallel_groups,
        learner_threads=args.learner_threads,
        gpus_per_group=args.gpus_per_group,
        max_recoveries=args.max_recoveries,
        stall_s=args.stall_seconds,
        wait_s=args.wait_minutes * 60,
    )
    if args.refill_lost_buffer and saved is None:
        raise CliError("--refill-lost-buffer is a resume's: give --resume DIR")
    return train_job(
        request,
        out,
        options,
        resume=saved is not None,
        progress=not args.quiet,
        logger=args.logger,
        trust_checkpoint=args.trust_checkpoint,
        refill_lost_buffer=args.refill_lost_buffer,
    )


def train_job(
    request: TrainRequest,
    out: Path,
    options: RayOptions,
    *,
    resume: bool,
    progress: bool,
    logger: str,
    trust_checkpoint: bool = False,
    refill_lost_buffer: bool = False,
) -> int:
    """Run the training job of ``request`` (a :class:`~glucorl.jobs.TrainRequest`) in ``out``
    (``workers.job.train`` with the :class:`~workers.job.RayOptions` ``options``) and print
    its result lines. Returns the exit code: 0 done, 1 a group failed, 130 interrupted;
    raises :class:`CliError` for a job that cannot run."""
    import warnings

    from glucorl.agents.checkpoints import TrustedCheckpointWarning
    from glucorl.jobs import JobError
    from workers import job as jobs

    try:
        with warnings.catch_warnings():  # a trusted source was said before, in one line
            warnings.filterwarnings("ignore", category=TrustedCheckpointWarning)
            result = jobs.train(
                request,
                out,
                options,
                resume=resume,
                progress=progress,
                logger=logger,
                trust_checkpoint=trust_checkpoint,
                refill_lost_buffer=refill_lost_buffer,
            )
    except KeyboardInterrupt:  # Ctrl-C, or `docker stop` (SIGTERM: workers.job.sigterm_as_interrupt)
        print(
            f"interrupted: the run state is saved at every epoch; go on with "
            f"`python launch.py train --resume {out}`",
            file=sys.stderr,
        )
        return 130
    except JobError as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise disk_full_or(exc, "train", out) from None
    print("\n".join(jobs.result_lines(result)))
    for line in result.failed:
        print(f"error: {line}", file=sys.stderr)
    return 1 if result.failed else 0


def add_options(p: argparse.ArgumentParser) -> None:
    add_patients_file(p)
    add_pid_gains(p)
    from glucorl import patients as patient_table
    from glucorl.loggers import LOGGERS

    cpus = os.cpu_count() or 1
    p.add_argument(
        "--method",
        choices=["rl-scratch", "rl-trans", "rl-ma", "oracle", "rl-pop"],
        help="required for a new job: what to train (protocol §6; rl-pop: one policy for a set of patients)",
    )
    p.add_argument(
        "--patients",
        "--patient",
        dest="patients",
        type=patient_names,
        help="all, a group (child/adolescent/adult), or NAME,NAME: one run per patient",
    )
    p.add_argument(
        "--train-patients",
        type=patient_names,
        help="rl-pop: the patients its one policy trains on (default all; heldin: the "
        "21 of the held-out study)",
    )
    p.add_argument(
        "--test-patients",
        type=patient_names,
        help="rl-pop: the patients it is tested on, each apart (default all; heldout: "
        f"{', '.join(patient_table.HELD_OUT)})",
    )
    p.add_argument("--preset", choices=["paper", "laptop", "smoke"], help="default: laptop")
    p.add_argument("--restarts", type=positive(int), help="random restarts per patient (default 1)")
    p.add_argument("--epochs", type=positive(int), help="override the preset's epoch count")
    p.add_argument(
        "--updates",
        type=positive(int),
        help="budget of gradient updates per run: training ends at the first epoch end "
        "where every run has done them (the same as --set updates=N)",
    )
    p.add_argument("--minutes", type=positive(float), help="wall-time budget of each run's training")
    p.add_argument(
        "--set",
        dest="settings",
        action="append",
        type=_setting,
        default=[],
        metavar="KEY=VALUE",
        help="any config field, e.g. utd=0.5, env.reward_scale=0.1",
    )
    add_protocol_options(p)
    p.add_argument("--source-checkpoint", help="RL-Trans: checkpoint of a trained source patient")
    add_trust(p, "--source-checkpoint")
    p.add_argument(
        "--refill-lost-buffer",
        action="store_true",
        help="with --resume: a group whose replay-buffer shards are gone (the folder moved "
        "without them) refills its buffer by collection; its runs pause learning for "
        "one epoch's frames, then go on (default: refused, naming the shards)",
    )
    p.add_argument(
        "--collectors",
        type=positive(int),
        help=f"collector actors per group (default from the CPUs: {default_collectors(cpus)} here)",
    )
    p.add_argument(
        "--group-size",
        type=positive(int),
        help="runs trained together by one stacked learner (default: all runs of the job)",
    )
    p.add_argument(
        "--evaluators",
        type=positive(int),
        help=f"evaluator actors (default from the CPUs: {default_evaluators(cpus)} here)",
    )
    p.add_argument("--parallel-groups", type=positive(int), help="groups at once (default: what fits)")
    p.add_argument(
        "--learner-threads",
        type=positive(int),
        help="torch threads of each group's learner (default: the cores of its share of the "
        "cluster that no evaluator holds whole, at most 8)",
    )
    p.add_argument(
        "--gpus-per-group",
        type=positive(float),
        default=1.0,
        help="with --device cuda: the GPU share of each group's learner (e.g. 0.25: "
        "four groups share one GPU)",
    )
    p.add_argument(
        "--max-recoveries",
        type=count,
        default=3,
        help="rebuilds of a group's dead learner from its last epoch before the group "
        "fails and the job goes on without it",
    )
    p.add_argument(
        "--stall-seconds",
        type=positive(float),
        default=120.0,
        metavar="S",
        help="a group whose actors give no answer for S seconds (one waits for a CPU that "
        "went with a lost node) is rebuilt to fit the cluster left",
    )
    p.add_argument(
        "--wait-minutes",
        type=positive(float),
        default=5.0,
        metavar="MIN",
        help="how long a rebuilt group waits for a node that can host its learner, even at "
        "the smallest plan, before the recovery fails",
    )
    p.add_argument("--address", help="join a Ray cluster: auto or HOST:PORT (default: embedded local Ray)")
    add_reconnect(p)
    p.add_argument("--resume", metavar="DIR", help="go on with the job in DIR from its last epoch")
    p.add_argument(
        "--device",
        type=device_name,
        help="learner device: cpu (default), cuda or cuda:N (checked here unless --address)",
    )
    p.add_argument("--no-dashboard", action="store_true", help="embedded Ray without its dashboard")
    p.add_argument(
        "--logger",
        default="tensorboard",
        choices=LOGGERS,
        help="experiment logger of every run (TorchRL's; mlflow and "
        "wandb need their extras: pip install 'glucorl[mlflow]')",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar (one line per epoch)")
    p.add_argument("--out", help="required for a new job: its output folder")
