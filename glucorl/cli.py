"""Command line of glucorl (``python launch.py COMMAND --help``).

Every command fails with a one-line ``error: ...`` and a non-zero exit on bad input, and
writes its result files atomically.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

import torch

from glucorl import patients as patient_table
from glucorl.io import atomic_write_csv
from glucorl.simulation.sensor import sensor_names
from glucorl.simulation.simulator import MEAL_SOURCES, SimConfig, Simulator


class CliError(Exception):
    """Bad input on the command line; printed as one line."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one-line reason, exit 2
        self.exit(2, f"error: {message}\n")


def _events(text: str, what: str, unit: str) -> list[tuple[int, float]]:
    """Parse ``MIN:AMOUNT,MIN:AMOUNT`` (minute >= 0 integer, amount >= 0 finite)."""
    out = []
    for item in filter(None, (s.strip() for s in text.split(","))):
        try:
            minute_s, amount_s = item.split(":")
            minute, amount = int(minute_s), float(amount_s)
        except ValueError:
            raise CliError(f"bad {what} {item!r}: expected MINUTE:{unit}, e.g. 420:45") from None
        if minute < 0:
            raise CliError(f"bad {what} {item!r}: the minute must be >= 0")
        if not math.isfinite(amount) or amount < 0:
            raise CliError(f"bad {what} {item!r}: the amount must be a finite number >= 0 {unit}")
        out.append((minute, amount))
    return out


def _positive(kind):
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not (value > 0 and math.isfinite(value)):
            raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
        return value
    return parse


def _patient(text: str) -> str:
    try:
        return patient_table.get(text).name
    except patient_table.UnknownPatientError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _add_sim_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sensor", default="dexcom", choices=sensor_names(),
                   help="CGM sensor (default: the paper's Dexcom clipped to [40, 400])")
    p.add_argument("--dbar-units", default="mg", choices=["mg", "paper"],
                   help="Dbar of the gut model: simglucose 0.2.11 (mg) or the paper's code")
    p.add_argument("--substeps", type=_positive(int), default=SimConfig.substeps,
                   help="RK4 steps per simulator minute")
    p.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    p.add_argument("--device", default="cpu")


def cmd_simulate(args: argparse.Namespace) -> int:
    warm = 1440 if args.warmup else 0
    res = args.resolution
    minutes = int(round(args.days * 1440))
    if minutes % res:
        raise CliError(f"--days {args.days} is not a whole number of {res}-minute steps")
    explicit = None
    if args.meals is not None:
        explicit = [[(m + warm, g) for m, g in _events(args.meals, "meal", "grams")]]
    boluses = _events(args.bolus or "", "bolus", "units")
    cfg = SimConfig(sensor=args.sensor, dbar_units=args.dbar_units, substeps=args.substeps,
                    meals=args.schedule, dtype=args.dtype, device=args.device,
                    control_minutes=res)
    sim = Simulator([args.patient], [args.seed], cfg, days=(warm + minutes) / 1440 + 1,
                    meals=explicit)
    base = sim.basal if args.insulin == "basal" else torch.full_like(sim.basal, float(args.insulin))
    total = warm + minutes
    ins = base[:, None].repeat(1, total)
    for m, units in boluses:
        if m + warm < total:
            ins[0, m + warm] += units  # a bolus of U units delivered over that one minute
    controller = None
    if args.controller:
        if res != 5 and args.controller != "basal":
            raise CliError("--controller needs --resolution 5 (the controllers' step)")
        from glucorl.controllers import make_controller
        controller = make_controller(args.controller, sim)
    rows = []
    for start in range(0, total, res):
        step_ins = ins[:, start:start + res]
        if controller is not None:
            step_ins = step_ins - base[:, None] + controller.act(sim)[:, None]
        r = sim.step(step_ins, minutes=res)
        if start >= warm:
            rows.append((start + res - warm, float(r.bg[0]), float(r.cgm[0]), float(r.cho[0]),
                         float(r.insulin[0])))
    atomic_write_csv(args.out, ["minute", "bg", "cgm", "cho", "insulin"],
                     [(m, f"{b:.6f}", f"{c:.6f}", f"{h:.6f}", f"{i:.8f}") for m, b, c, h, i in rows])
    bgs = [r[1] for r in rows]
    print(f"wrote {args.out}: {len(rows)} rows, {args.patient}, BG {min(bgs):.1f}-{max(bgs):.1f} mg/dL")
    return 0


BASELINES = ("bb", "pid", "pidma")


def _methods(text: str) -> list[str]:
    from glucorl.controllers import CONTROLLERS
    items = [m.strip() for m in text.split(",") if m.strip()]
    out = []
    for m in items:
        if m == "all":
            out += [b for b in BASELINES if b not in out]
        elif m in CONTROLLERS:
            out += [m] if m not in out else []
        else:
            raise argparse.ArgumentTypeError(
                f"unknown method {m!r}; valid: all, {', '.join(CONTROLLERS)}")
    if not out:
        raise argparse.ArgumentTypeError("no method given")
    return out


def _patients(text: str) -> list[str]:
    try:
        return patient_table.resolve(text)
    except patient_table.UnknownPatientError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _output_dir(path: str) -> Path:
    """Check before a long job that ``path`` can be created/written (nothing is created yet)."""
    out = Path(path)
    probe = out if out.exists() else next((p for p in out.absolute().parents if p.exists()), Path("/"))
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {path!r} exists and is not a folder")
    if not probe.is_dir() or not os.access(probe, os.W_OK | os.X_OK):
        raise CliError(f"output folder {path!r} is not writable")
    return out


def cmd_baseline(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from glucorl.evaluation import baseline_factory, get_protocol, run_rollouts, test_seeds, write_results

    out = _output_dir(args.out)
    protocol = get_protocol(args.preset, **({"substeps": args.substeps} if args.substeps else {}))
    seeds = test_seeds(args.seed_base, args.rollouts)
    rows_p = [p for p in args.patients for _ in seeds]
    rows_s = [s for _ in args.patients for s in seeds]
    steps = int(round(args.days * 1440 / protocol.sim.control_minutes))
    results = {}
    with tqdm(total=steps * len(args.method) * -(-len(rows_p) // args.batch), unit="step",
              desc="baselines", disable=args.quiet) as bar:
        for method in args.method:
            bar.set_postfix_str(method)
            r = run_rollouts(baseline_factory(method, protocol), rows_p, rows_s, protocol,
                             args.days, max_batch=args.batch, progress=bar.update)
            results[method] = (r, r.metrics())
    meta = {"preset": args.preset, "protocol": protocol.to_dict(), "rollouts": args.rollouts,
            "days": args.days, "seed_base": args.seed_base, "patients": args.patients,
            "seeds": {"pool": "test", "first": seeds[0], "last": seeds[-1]}}
    out.mkdir(parents=True, exist_ok=True)
    summary = write_results(out, results, meta, title=f"Baselines, {args.preset} preset")
    for method, v in summary["methods"].items():
        r = v["risk"]
        print(f"{method:>6}: risk {r['median']:.2f} ({r['q25']:.2f}-{r['q75']:.2f}), "
              f"eu {v['eu']['median']:.1f}%, hypo {v['hypo']['median']:.1f}%, "
              f"failure {v['fail_rate']:.2f}%")
    print(f"wrote {out}/rollouts.csv, summary.json, table.md, risk_by_patient.png")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from glucorl.agents.config import make_config
    from glucorl.agents.train import run_training

    out = _output_dir(args.out)
    overrides = {"device": args.device}
    if args.minutes is not None:
        overrides["minutes"] = args.minutes
    if args.epochs is not None:
        overrides["epochs"] = args.epochs
    cfg = make_config(args.preset, args.method, **overrides)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise CliError("--device cuda: no CUDA device is available")
    summary = run_training(cfg, args.patient, out, restarts=args.restarts,
                           source_checkpoint=args.source_checkpoint, progress=not args.quiet)
    for method, v in summary["methods"].items():
        print(f"{method:>10}: median risk {v['risk']['median']:.2f} "
              f"({v['risk']['q25']:.2f}-{v['risk']['q75']:.2f}), failure {v['fail_rate']:.2f}%")
    print(f"wrote {out}")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    """The main job on a laptop: the baseline table, then a short RL-Scratch training."""
    out = _output_dir(args.out)
    quiet = ["--quiet"] if args.quiet else []
    rc = main(["baseline", "--method", "all", "--patients", "all", "--rollouts", str(args.rollouts),
               "--days", "10", "--out", str(out / "baselines"), *quiet])
    if rc or args.minutes == 0:
        return rc
    run_dir = out / f"rl-scratch-{args.patient.replace('#', '')}"
    return main(["train", "--method", "rl-scratch", "--patient", args.patient, "--preset", "laptop",
                 "--minutes", str(args.minutes), "--out", str(run_dir), *quiet])


def _insulin(text: str) -> str:
    if text == "basal":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected 'basal' or a rate in U/min") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: the insulin rate must be finite and >= 0 U/min")
    return text


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="launch.py", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("simulate", help="simulate one patient and write a CSV trace")
    p.add_argument("--patient", type=_patient, required=True, help="e.g. adult#001")
    p.add_argument("--days", type=_positive(float), default=1.0)
    p.add_argument("--seed", type=int, default=0, help="seed of the CGM noise and meal schedule")
    meals = p.add_mutually_exclusive_group()
    meals.add_argument("--meals", help="MIN:GRAMS,... grams put on the plate at that minute")
    meals.add_argument("--schedule", default="none", choices=MEAL_SOURCES,
                       help="a random meal schedule drawn from the seed (default: no meals)")
    p.add_argument("--bolus", help="MIN:UNITS,... a bolus delivered over that minute")
    p.add_argument("--insulin", type=_insulin, default="basal",
                   help="'basal' (the patient's u2ss*BW/6000) or a rate in U/min")
    p.add_argument("--resolution", type=int, choices=[1, 5], default=5, help="minutes per row")
    p.add_argument("--warmup", action="store_true",
                   help="simulate one day first (not written); minutes count from its end")
    p.add_argument("--controller", choices=["bb", "bb-ideal", "pid", "pidma", "basal"],
                   help="a baseline controller decides the insulin (instead of --insulin)")
    p.add_argument("--out", required=True, help="output CSV: minute,bg,cgm,cho,insulin")
    _add_sim_options(p)
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("baseline", help="evaluate the clinical baselines with the test protocol")
    p.add_argument("--method", type=_methods, default=list(BASELINES),
                   help="bb, pid, pidma, basal, bb-ideal, a comma list, or all (bb,pid,pidma)")
    p.add_argument("--patients", type=_patients, default=patient_table.all_names(),
                   help="all, a group (child/adolescent/adult), or NAME,NAME")
    p.add_argument("--rollouts", type=_positive(int), default=100, help="test rollouts per patient")
    p.add_argument("--days", type=_positive(float), default=10.0, help="days per rollout")
    p.add_argument("--preset", default="paper", choices=["paper", "simglucose"])
    p.add_argument("--seed-base", type=int, default=0, choices=[0, 1, 2])
    p.add_argument("--batch", type=_positive(int), default=3000, help="rollouts per batch")
    p.add_argument("--substeps", type=_positive(int), default=None, help="RK4 steps per minute")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=cmd_baseline)

    p = sub.add_parser("run", help="the main job: baseline table, then a short RL training")
    p.add_argument("--out", default="runs/main")
    p.add_argument("--rollouts", type=_positive(int), default=100)
    p.add_argument("--patient", type=_patient, default="adult#001")
    p.add_argument("--minutes", type=float, default=10.0, help="training budget (0: baselines only)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("train", help="train an RL agent (SAC) on one patient, then test it")
    p.add_argument("--method", required=True, choices=["rl-scratch", "rl-trans", "rl-ma", "oracle"])
    p.add_argument("--patient", type=_patient, required=True)
    p.add_argument("--preset", default="laptop", choices=["paper", "laptop", "smoke"])
    p.add_argument("--source-checkpoint", help="RL-Trans: checkpoint of a trained source patient")
    p.add_argument("--minutes", type=_positive(float), help="wall-time budget of the training")
    p.add_argument("--epochs", type=_positive(int), help="override the preset's epoch count")
    p.add_argument("--restarts", type=_positive(int), default=1)
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=cmd_train)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if hasattr(args, "out") and args.out and Path(args.out).suffix == ".csv":
            parent = Path(args.out).resolve().parent
            if not parent.is_dir():
                raise CliError(f"folder of --out does not exist: {parent}")
        return args.func(args)
    except (CliError, ValueError, OSError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
