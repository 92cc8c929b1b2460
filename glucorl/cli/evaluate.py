"""``launch.py evaluate``: a checkpoint, or the user's controller (module:Class), on the
test seeds, with PID and BB on the same seeds."""

from __future__ import annotations

import argparse
from pathlib import Path

from glucorl import seeds as seed_pools
from glucorl.cli.args import (
    CliError,
    add_patients_file,
    add_pid_gains,
    add_trust,
    patient_names,
    patients_table,
    pid_gains_for,
    positive,
    read_checkpoint,
    results_dir,
)

#: the command's one-line help
SUMMARY = "test a checkpoint or your own controller (module:Class), with PID and BB on the same seeds"

#: evaluate's options of a --controller only (a checkpoint is tested on its own run's protocol)
CONTROLLER_ONLY = ("name", "preset", "seed_base", "warmup", "batch")


def run(args: argparse.Namespace) -> int:
    """A checkpoint (``--checkpoint``) or the user's controller (``--controller``) on the
    test seeds, with PID and BB on the same seeds."""
    if args.controller:
        return _evaluate_controller(args)
    given = [f"--{k.replace('_', '-')}" for k in CONTROLLER_ONLY if getattr(args, k) is not None]
    if given:
        raise CliError(
            f"{', '.join(given)}: only with --controller (a checkpoint is tested on its own "
            "run's protocol and test seeds)"
        )
    if args.patients and len(args.patients) > 1:
        raise CliError(f"--patient: a checkpoint is tested on one patient (got {len(args.patients)})")
    import dataclasses as dc

    from glucorl import patients as patient_table
    from glucorl.agents.config import make_config
    from glucorl.agents.evaluate import evaluate_on_test_seeds
    from glucorl.io import folder_as_a_set

    out = results_dir(args.out)
    state = read_checkpoint(args.checkpoint, args.trust_checkpoint)
    from glucorl.agents.networks import NetConfig
    from glucorl.envs import EnvConfig

    env = EnvConfig.from_saved(state["env"])
    table = patients_table()
    if table.text:  # --patients-file: the policy tested on its patients
        env = dc.replace(env, sim=dc.replace(env.sim, cohort=table.text))
    elif env.sim.cohort:  # trained on a patients file: its patients are in it
        table = patient_table.table(env.sim.cohort, f"{args.checkpoint}'s patients file")
    cfg = dc.replace(
        make_config("laptop", state["method"]),
        env=env,
        net=NetConfig(**state["net"]),
        test_rollouts=args.rollouts,
        test_days=args.days,
        preset="checkpoint",
    )
    patient = args.patients[0] if args.patients else state["patient"]
    if patient not in table.known_names():
        raise CliError(
            f"the checkpoint is a population policy (trained on "
            f"{len(state.get('train_patients') or [])} patients): give --patient"
        )
    with folder_as_a_set(out) as tmp:
        summary = evaluate_on_test_seeds(
            cfg,
            patient,
            Path(args.checkpoint),
            tmp,
            baselines=tuple(args.baselines),
            state=state,
            safety=args.safety,
        )
    _print_methods(summary)
    print(f"wrote {out}")
    return 0


def _print_methods(summary: dict) -> None:
    for method, v in summary["methods"].items():
        print(
            f"{method:>10}: median risk {v['risk']['median']:.2f} "
            f"({v['risk']['q25']:.2f}-{v['risk']['q75']:.2f}), failure {v['fail_rate']:.2f}%"
        )


def _evaluate_controller(args: argparse.Namespace) -> int:
    """``evaluate --controller module:Class``: the user's controller on the test protocol
    (``glucorl.evaluate_controller``), PID and BB beside it on the same seeds."""
    from tqdm import tqdm

    from glucorl.evaluation import get_protocol
    from glucorl.user_controller import evaluate_controller, load_controller

    if args.trust_checkpoint:
        raise CliError("--trust-checkpoint: only with --checkpoint")
    make = load_controller(args.controller)  # one line if it is not there or no controller
    out = results_dir(args.out)
    patients = args.patients or patients_table().all_names()
    pid_gains_for(args.pid_gains, args.baselines, patients)
    preset = args.preset or "paper"
    protocol = get_protocol(preset, args.warmup)
    batch = args.batch or 3000
    methods = 1 + len(args.baselines) + (args.safety is not None)
    steps = int(round(args.days * 1440 / protocol.sim.control_minutes))
    rows = len(patients) * args.rollouts
    with tqdm(
        total=steps * -(-rows // max(1, batch // methods)), unit="step", desc="evaluate", disable=args.quiet
    ) as bar:
        ev = evaluate_controller(
            make,
            patients=patients,
            rollouts=args.rollouts,
            days=args.days,
            baselines=tuple(args.baselines),
            name=args.name,
            preset=preset,
            warmup=args.warmup,
            seed_base=args.seed_base or 0,
            out=out,
            max_batch=batch,
            safety=args.safety,
            progress=bar.update,
            table=patients_table(),
        )
    _print_methods(ev.summary)
    print(f"wrote {out}/rollouts.csv, summary.json, table.md, risk_by_patient.png, one_day.png, agp.png")
    return 0


def _safety(text: str):
    """``--safety``: a named safety layer or KEY=VALUE,... (glucorl.safety)."""
    from glucorl import safety

    try:
        return safety.get(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _baselines(text: str) -> list[str]:
    """evaluate's ``--baselines``: a comma list of baselines ('' for none)."""
    from glucorl.controllers import CONTROLLERS

    items = [b.strip() for b in text.split(",") if b.strip()]
    for b in items:
        if b not in CONTROLLERS:
            raise argparse.ArgumentTypeError(f"unknown baseline {b!r}; valid: {', '.join(CONTROLLERS)}")
    return list(dict.fromkeys(items))


def add_options(p: argparse.ArgumentParser) -> None:
    add_patients_file(p)
    add_pid_gains(p)
    from glucorl.controllers import REFERENCES

    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument(
        "--checkpoint",
        metavar="PT",
        help="a trained policy's checkpoint (runs/JOB/PATIENT/restart_R/checkpoints/"
        "epoch_EEEE.pt), tested on its run's protocol and test seeds",
    )
    what.add_argument(
        "--controller",
        metavar="MODULE:CLASS",
        help="your controller: a class with act(sim) -> insulin [B] (U/min) and "
        "reset(sim, rows), as module:Class or path/to/file.py:Class, tested on the "
        "test protocol (docs/controllers.md)",
    )
    add_trust(p, "--checkpoint")
    p.add_argument(
        "--patients",
        "--patient",
        dest="patients",
        type=patient_names,
        help="--controller: all (default), a group (child/adolescent/adult) or NAME,NAME; "
        "--checkpoint: one patient (default: the checkpoint's; required for a "
        "population policy)",
    )
    p.add_argument("--rollouts", type=positive(int), default=100, help="test rollouts per patient")
    p.add_argument("--days", type=positive(float), default=10.0, help="days per rollout")
    p.add_argument(
        "--baselines",
        type=_baselines,
        default=list(REFERENCES),
        metavar="LIST",
        help="comma list of baselines beside it, on the same seeds ('' for none)",
    )
    p.add_argument(
        "--name",
        help="--controller: its row in the tables (default: the class's `name` "
        "attribute, else the class's name)",
    )
    p.add_argument(
        "--safety",
        type=_safety,
        metavar="LAYER",
        help="also the policy or controller behind a pump's safety layer, as a row of its own "
        "(NAME+LAYER) on the same seeds: lgs (no insulin while CGM < 70 mg/dL), plgs (also "
        "on a low predicted 30 min ahead, < 80 mg/dL), cap (rate <= 4 x basal, insulin on "
        "board above basal <= 3 U), or KEY=VALUE,... (docs/controllers.md; default: none)",
    )
    p.add_argument(
        "--preset",
        choices=["paper", "simglucose"],
        help="--controller: the test protocol (default: paper, protocol §3-§5)",
    )
    p.add_argument(
        "--warmup",
        choices=["stored", "simulated"],
        help="--controller: start of every rollout: the authors' stored state at t = 1440 "
        "min (stored, the paper preset's) or a warm-up day simulated per seed",
    )
    p.add_argument(
        "--seed-base",
        type=int,
        choices=range(seed_pools.BASES),
        metavar="0..9",
        help="--controller: the test seeds' block (default 0: seeds 2,000,000 + k)",
    )
    p.add_argument(
        "--batch", type=positive(int), help="--controller: rollouts per simulator batch (default 3000)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--out", required=True, help="output folder (replaced whole by the result set)")
