"""``launch.py run``: the main job on a laptop, RL-Scratch on the three source patients in one
stacked learner, tested beside PID and BB; then its table and where to look."""

from __future__ import annotations

import argparse

from glucorl.cli.args import CliError, output_dir, patient_names, positive
from glucorl.cli.train import train_job

#: the main job's patients: the paper's three source (and PID tuning) patients, one per age
#: group (protocol §6), stacked in one learner
RUN_PATIENTS = ("child#001", "adolescent#004", "adult#001")
#: the main job's budget per run: the laptop scale's for RL-Scratch (glucorl.experiments), so
#: its figures are those the 30-patient laptop run gives these three
RUN_UPDATES = 36_000
#: the main job's training runs per patient (restarts, protocol §3's seed bases), stacked in its
#: one learner; the selection rule picks each patient's restart by validation. Two, not one:
#: a single run's spread (up to 3.6 risk points, docs/results/paper-laptop-30) is larger than
#: adult#001's margin over PID, and K = 6 stacked runs cost less than twice K = 3 (the main
#: job's timings: docs/results/history.md)
RUN_RESTARTS = 2

#: the command's one-line help
SUMMARY = (
    f"the main job: RL-Scratch on the three source patients ({RUN_RESTARTS} runs each, one "
    "learner), tested beside PID and BB"
)


def run(args: argparse.Namespace) -> int:
    """The main job on a laptop: RL-Scratch on three patients (:data:`RUN_PATIENTS`),
    :data:`RUN_RESTARTS` runs each, in one stacked learner for :data:`RUN_UPDATES` updates per
    run (``--minutes`` caps the training); each patient's run picked by validation (protocol §6's
    rule) and tested beside PID and BB on the same test seeds; then the table and where to look."""
    import json
    import statistics

    from glucorl.jobs import JobError, JobFolder, TrainRequest
    from workers.job import RayOptions

    out = output_dir(args.out)
    folder = JobFolder(out)
    resume = folder.job.exists()
    try:  # a resumed job is the folder's own (its restarts and budget, not this command line's)
        request = (
            TrainRequest.from_dict(folder.saved()["request"])
            if resume
            else TrainRequest(
                "rl-scratch",
                tuple(args.patients),
                preset="laptop",
                restarts=args.restarts,
                minutes=args.minutes,
                updates=args.updates,
                settings={"test_rollouts": args.rollouts},
            )
        )
    except JobError as exc:
        raise CliError(str(exc)) from None
    rc = train_job(request, out, RayOptions(), resume=resume, progress=not args.quiet, logger=args.logger)
    if rc or not folder.summary.exists():
        return rc
    summary = json.loads(folder.summary.read_text())
    per_patient, unsafe = summary.get("patients", {}), summary.get("unsafe", [])
    records = [json.loads(f.read_text()) for f in folder.run_records()]
    updates = min((r[-1].get("updates", 0) for r in records if r), default=0)
    medians = {
        m: statistics.median(v[m]["risk_median"] for v in per_patient.values())
        for m in ("rl-scratch", "pid", "bb")
        if all(m in v for v in per_patient.values())
    }
    print()
    # the budget of updates: the request's own (a folder of an older glucorl: its settings')
    restarts, budget = request.restarts, request.updates or request.settings.get("updates")
    print(
        f"main job: RL-Scratch on {', '.join(per_patient)}, "
        + (f"{restarts} restarts each (the one with the best validation tested), " if restarts > 1 else "")
        + f"{updates:,} updates per run"
        + (" (stopped by the --minutes cap)" if budget and updates < budget else "")
    )
    if len(medians) == 3:
        rl, pid, bb = medians["rl-scratch"], medians["pid"], medians["bb"]
        fails = max(v["rl-scratch"]["fail_rate"] for v in per_patient.values())
        print(
            f"median over patients of the median test risk: RL-Scratch {rl:.2f}, PID {pid:.2f}, "
            f"BB {bb:.2f}: RL {abs(100 * (1 - rl / pid)):.0f} % {'below' if rl < pid else 'above'} PID; RL failures: "
            + ("none" if fails == 0 else f"up to {fails:.1f} % of a patient's rollouts")
        )
    if unsafe:
        print(
            f"UNSAFE: no checkpoint of {', '.join(unsafe)} passed the safety screen; its row is the rule's "
            f"first candidate (selection.json → screen)"
        )
    first = next(iter(per_patient), None)
    selected = json.loads(folder.selection(first).read_text())["checkpoint"] if first else "CKPT"
    print(
        f"report: {folder.report} (risk per patient: {out / 'risk_by_patient.png'}; per "
        f"patient: {out}/PATIENT/one_day.png (its first test day), agp.png, risk_by_patient.png, "
        f"learning_curve.png, rollouts.csv)"
    )
    print(
        "next: python launch.py paper --dry-run  (the paper's experiments and their cost) | "
        f"python launch.py evaluate --checkpoint {selected} --out runs/eval  (a policy, "
        f"tested again) | tensorboard --logdir {out}"
    )
    return 0


def add_options(p: argparse.ArgumentParser) -> None:
    from glucorl.loggers import LOGGERS

    p.add_argument("--out", default="runs/main", help="job folder (an unfinished one goes on)")
    p.add_argument("--rollouts", type=positive(int), default=100, help="test rollouts per patient")
    p.add_argument(
        "--patients",
        type=patient_names,
        default=list(RUN_PATIENTS),
        help="all, a group, or NAME,NAME (unless given: the paper's source patients, one per age group)",
    )
    p.add_argument(
        "--updates",
        type=positive(int),
        default=RUN_UPDATES,
        help="gradient updates per run (the laptop scale's)",
    )
    p.add_argument(
        "--restarts",
        type=positive(int),
        default=RUN_RESTARTS,
        help="training runs per patient, one learner for all; each patient's best by "
        "validation (protocol §6's rule) is tested",
    )
    p.add_argument(
        "--minutes", type=positive(float), default=12.0, help="cap on the training's wall time (minutes)"
    )
    p.add_argument(
        "--logger", default="tensorboard", choices=LOGGERS, help="experiment logger of every run (TorchRL's)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
