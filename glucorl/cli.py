"""Command line of glucorl (``python launch.py COMMAND --help``).

Every command fails with a one-line ``error: ...`` and a non-zero exit on bad input, and
writes its result files atomically.

Only the command given gets its options built (``build_parser``), and the modules a command
needs (torch, the simulator; Ray and TorchRL for training) are imported where it needs them:
``--help`` imports neither, and ``simulate`` and ``baseline`` import no Ray, TorchRL or
``workers`` (tests/test_cli.py checks it).
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path
from typing import Callable, Sequence

from glucorl import seeds as seed_pools
from glucorl.actor_counts import default_collectors, default_evaluators


class CliError(Exception):
    """Bad input on the command line; printed as one line."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one-line reason, exit 2
        self.exit(2, f"error: {message}\n")


class _HelpFormatter(argparse.HelpFormatter):
    """``--help`` with every option's default (argparse's ArgumentDefaultsHelpFormatter, but
    lists shown as the comma lists the options take, and nothing added where the help text
    names its default itself or there is none: flags, options without a default)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (not action.option_strings or default is None or default is argparse.SUPPRESS
                or action.nargs == 0 or default == [] or "default" in text.lower()):
            return text
        shown = ",".join(map(str, default)) if isinstance(default, (list, tuple)) else str(default)
        return f"{text} (default: {shown.replace('%', '%%')})"


def _device(text: str) -> str:
    """``--device``: cpu, cuda or cuda:N (whether this machine has it: :func:`_check_device`)."""
    kind, colon, index = text.partition(":")
    if text == "cpu" or (kind == "cuda" and (not colon or index.isdigit())):
        return text
    raise argparse.ArgumentTypeError(f"invalid device {text!r}; valid: cpu, cuda or cuda:N")


def _check_device(device: str, option: str = "--device") -> None:
    """One line unless torch can use ``device`` on this machine (a CPU-only torch, no GPU, or
    no GPU of that index), as ``train`` checks its learner's device."""
    if not device.startswith("cuda"):
        return
    import torch

    if not torch.cuda.is_available():
        why = ("this torch is built without CUDA" if torch.version.cuda is None
               else "torch sees no GPU here")
        raise CliError(f"{option} {device}: no CUDA device is available ({why}); use --device cpu")
    index = int(device.partition(":")[2] or 0)
    if index >= torch.cuda.device_count():
        raise CliError(f"{option} {device}: this machine has {torch.cuda.device_count()} CUDA "
                       f"device(s), cuda:0 … cuda:{torch.cuda.device_count() - 1}")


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


def _count(text: str) -> int:
    """An integer >= 0."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return value


def _positive(kind, zero: str | None = None):
    """A finite number > 0 of ``kind``; with ``zero`` (what 0 means), >= 0."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not ((value > 0 or (zero is not None and value == 0)) and math.isfinite(value)):
            raise argparse.ArgumentTypeError(f"{text!r} must be > 0" if zero is None
                                             else f"{text!r} must be >= 0 ({zero})")
        return value
    return parse


def _meal_source(text: str) -> dict[str, str]:
    """The simulator settings of ``--meals``: a named source, or a meals file (a path ending
    in .csv: its CSV text, checked; docs/patients.md)."""
    from glucorl.simulation.meals import parse_meal_table
    from glucorl.simulation.simulator import parse_meals

    try:
        if text.endswith(".csv"):
            try:
                table = Path(text).read_text()
            except (OSError, UnicodeDecodeError) as exc:
                raise ValueError(f"cannot read meals file {text!r}: "
                                 f"{exc.strerror if isinstance(exc, OSError) else exc}") from None
            parse_meal_table(table, text)
            return {"meals": "file", "meal_table": table}
        parse_meals(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return {"meals": text}


def _patient(text: str) -> str:
    from glucorl import patients as patient_table

    try:
        return _table().get(text).name
    except patient_table.UnknownPatientError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _add_sim_options(p: argparse.ArgumentParser) -> None:
    from glucorl.simulation.sensor import sensor_names
    from glucorl.simulation.simulator import SimConfig

    p.add_argument("--sensor", default="dexcom", choices=sensor_names(),
                   help="CGM sensor (default: the paper's Dexcom clipped to [40, 400])")
    p.add_argument("--dbar-units", default="mg", choices=["mg", "paper"],
                   help="Dbar of the gut model: simglucose 0.2.11 (mg) or the paper's code")
    p.add_argument("--substeps", type=_positive(int), default=SimConfig.substeps,
                   help="RK4 steps per simulator minute")
    p.add_argument("--dtype", default="float64", choices=["float64", "float32"],
                   help="floating-point type of the simulator's state")
    p.add_argument("--device", type=_device, default="cpu",
                   help="where the simulator runs: cpu (its fused C kernel), cuda or cuda:N (torch)")


def _add_protocol_options(p: argparse.ArgumentParser) -> None:
    from glucorl.simulation.simulator import MEAL_SOURCES

    p.add_argument("--meals", type=_meal_source, metavar="SOURCE",
                   help=f"meal schedule: {', '.join(MEAL_SOURCES[:-1])}, or a meals file FILE.csv "
                        "(docs/patients.md); predictable:H is the paper's "
                        "predictable-meal experiment with a meal-time SD of H hours "
                        "(default: the preset's, paper)")
    p.add_argument("--warmup", choices=["stored", "simulated"],
                   help="start of every rollout: the authors' stored state at t = 1440 min "
                        "(stored, the paper preset) or a warm-up day simulated per seed")


def cmd_simulate(args: argparse.Namespace) -> int:
    _check_device(args.device)
    import torch

    from glucorl.io import atomic_write_csv
    from glucorl.simulation.simulator import SimConfig, Simulator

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
                    **args.schedule, dtype=args.dtype, device=args.device,
                    control_minutes=res)
    sim = Simulator(_table().rows([args.patient]), [args.seed], cfg, days=(warm + minutes) / 1440 + 1,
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


def _methods(text: str) -> list[str]:
    from glucorl.controllers import BASELINES, CONTROLLERS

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
    from glucorl import patients as patient_table

    try:
        return _table().resolve(text)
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


def _results_dir(path: str) -> Path:
    """``_output_dir`` for a folder written as one result set (it replaces the folder)."""
    from glucorl.evaluation import check_results_folder

    out = _output_dir(path)
    try:
        check_results_folder(out)
    except ValueError as exc:
        raise CliError(f"--out: {exc}") from None
    return out


def cmd_baseline(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from glucorl.evaluation import (baseline_factory, get_protocol, run_rollouts, test_seeds,
                                    write_results)
    from glucorl.io import folder_as_a_set

    out = _results_dir(args.out)
    _pid_gains_for(args.pid_gains, args.method, args.patients)
    sim_overrides = ({"substeps": args.substeps} if args.substeps else {}) | (args.meals or {})
    protocol = get_protocol(args.preset, args.warmup, **sim_overrides)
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
                             args.days, max_batch=args.batch, progress=bar.update, table=_table())
            results[method] = (r, r.metrics())
    meta = {"preset": args.preset, "protocol": protocol.to_dict(), "rollouts": args.rollouts,
            "days": args.days, "seed_base": args.seed_base, "patients": args.patients,
            "seeds": {"pool": "test", "first": seeds[0], "last": seeds[-1]}}
    with folder_as_a_set(out) as tmp:
        summary = write_results(tmp, results, meta, title=f"Baselines, {args.preset} preset")
    for method, v in summary["methods"].items():
        r = v["risk"]
        print(f"{method:>6}: risk {r['median']:.2f} ({r['q25']:.2f}-{r['q75']:.2f}), "
              f"eu {v['eu']['median']:.1f}%, hypo {v['hypo']['median']:.1f}%, "
              f"failure {v['fail_rate']:.2f}%")
    print(f"wrote {out}/rollouts.csv, summary.json, table.md, risk_by_patient.png")
    return 0


def _setting(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` of ``--set``; VALUE is read as JSON (numbers, true/false, null) or a string."""
    import json

    key, eq, value = text.partition("=")
    if not eq or not key.strip():
        raise argparse.ArgumentTypeError(f"{text!r}: expected KEY=VALUE, e.g. utd=0.5 or env.reward_scale=0.1")
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        parsed = value
    return key.strip(), parsed


#: train options that define the job (a resume may repeat them, never change them): the
#: fields of :class:`glucorl.jobs.TrainRequest` (rl-pop's --test-patients are its patients)
JOB_OPTIONS = ("method", "patients", "preset", "restarts", "epochs", "minutes", "settings",
               "source_checkpoint", "collectors", "device", "group_size", "train_patients",
               "test_patients")


def _population_patients(given: dict, method: str | None) -> None:
    """rl-pop's --train-patients / --test-patients (default all 30 each) into the request's
    ``train_patients`` and ``patients`` (its test patients); refused for other methods."""
    if method != "rl-pop":
        for k in ("train_patients", "test_patients"):
            if k in given:
                raise CliError(f"--{k.replace('_', '-')}: only rl-pop trains on one set of patients "
                               f"and tests on another (use --patients)")
        return
    if "patients" in given:
        raise CliError("rl-pop trains one policy for a set of patients: give --train-patients and "
                       "--test-patients (default: all 30 each), not --patients")
    given["patients"] = given.pop("test_patients", None) or _table().all_names()
    given.setdefault("train_patients", _table().all_names())


def _disk_full_or(exc: OSError, command: str, out: Path) -> Exception:
    """A full disk as one line saying what to do (the job's last complete state is on disk:
    every file is written atomically); any other OSError as it is."""
    from glucorl.io import disk_full

    if not disk_full(exc):
        return exc
    where = exc.strerror if exc.strerror and exc.strerror.startswith("disk full") else f"disk full ({exc})"
    return CliError(f"{where}; the job's last complete state is kept: free space, then go on with "
                    f"`python launch.py {command} --resume {out}`")


def _builtin(name: str) -> bool:
    from glucorl import patients as patient_table

    return patient_table.has_stored_start(name)


def _cohort_of(names: Sequence[str]) -> str:
    """The CSV text of the command line's patients file if any of ``names`` is one of its patients."""
    from glucorl import patients as patient_table

    return _table().text if any(not patient_table.has_stored_start(n) for n in names) else ""


def _train_request(args: argparse.Namespace, saved: dict | None):
    """The :class:`~glucorl.jobs.TrainRequest` of the command line, or the saved one of a
    resume (which the options given must repeat)."""
    from glucorl.jobs import TrainRequest

    given = {k: getattr(args, k) for k in JOB_OPTIONS if getattr(args, k, None) not in (None, [])}
    if "settings" in given:
        given["settings"] = dict(given["settings"])
    if saved is not None and saved["request"].get("method") == "rl-pop" and "test_patients" in given:
        given["patients"] = given.pop("test_patients")
    elif saved is None:
        _population_patients(given, given.get("method"))
    if saved is not None:
        req = saved["request"]
        changed = [f"--{k.replace('_', '-')} {v!r} (saved: {req.get(k)!r})" for k, v in given.items()
                   if req.get(k) != v]
        if changed:
            raise CliError("the resume folder was made by another job: " + ", ".join(changed))
        return TrainRequest.from_dict(req)
    if "method" not in given or "patients" not in given:
        raise CliError("train needs --method and --patients (or --resume DIR)")
    return TrainRequest(**given, cohort=_cohort_of(given["patients"] + given.get("train_patients", [])))


def cmd_train(args: argparse.Namespace) -> int:
    """Train on Ray: collectors, replay buffer, learner per run; a shared evaluator pool
    (``workers.job.train``)."""
    import warnings

    from glucorl.agents.checkpoints import TrustedCheckpointWarning
    from glucorl.jobs import JobError, JobFolder
    from workers import job as jobs

    try:
        if args.resume:
            out = Path(args.resume)
            saved = JobFolder(out).saved()
        else:
            if not args.out:
                raise CliError("train needs --out DIR (or --resume DIR)")
            out = _output_dir(args.out)
            saved = None
        source = args.source_checkpoint or (saved or {}).get("request", {}).get("source_checkpoint")
        if source:   # refused (or trusted, with a warning line) before Ray starts
            _read_checkpoint(source, args.trust_checkpoint)
        if args.pid_gains or saved is None:   # the test compares with PID on the same seeds
            names = list(args.patients or []) + list(args.train_patients or []) + list(args.test_patients or [])
            _pid_gains_for(args.pid_gains, ["pid"], [n for n in names if not _builtin(n)])
        # --meals and --warmup are shorthands of --set env.sim.meals=… and --set env.warmup=…
        args.settings += [(f"env.sim.{k}", v) for k, v in (args.meals or {}).items()]
        args.settings += [("env.warmup", args.warmup)] if args.warmup else []
        request = _train_request(args, saved)
        with warnings.catch_warnings():   # a trusted source was said above, in one line
            warnings.filterwarnings("ignore", category=TrustedCheckpointWarning)
            result = jobs.train(request, out, resume=saved is not None, address=args.address,
                                dashboard=not args.no_dashboard, progress=not args.quiet,
                                evaluators=args.evaluators, parallel_groups=args.parallel_groups,
                                learner_threads=args.learner_threads, gpus_per_group=args.gpus_per_group,
                                max_recoveries=args.max_recoveries, logger=args.logger,
                                reconnect_minutes=args.reconnect_minutes, stall_s=args.stall_seconds,
                                wait_s=args.wait_minutes * 60, trust_checkpoint=args.trust_checkpoint)
    except KeyboardInterrupt:   # Ctrl-C, or `docker stop` (SIGTERM: workers.job.sigterm_as_interrupt)
        print(f"interrupted: the run state is saved at every epoch; go on with "
              f"`python launch.py train --resume {out}`", file=sys.stderr)
        return 130
    except JobError as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise _disk_full_or(exc, "train", out) from None
    print("\n".join(jobs.result_lines(result)))
    for line in result.failed:
        print(f"error: {line}", file=sys.stderr)
    return 1 if result.failed else 0


def _read_checkpoint(path: str, trust: bool) -> dict:
    """A checkpoint, read safely (``weights_only=True``); an old or foreign one that holds
    more only with ``--trust-checkpoint``, after a one-line ``warning:``. One ``error:`` line
    otherwise."""
    import warnings

    from glucorl.agents.checkpoints import CheckpointError, TrustedCheckpointWarning, load

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", TrustedCheckpointWarning)
        try:
            state = load(path, trust=trust)
        except CheckpointError as exc:
            raise CliError(str(exc)) from None
    for w in caught:
        if issubclass(w.category, TrustedCheckpointWarning):
            print(f"warning: {w.message}", file=sys.stderr)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return state


def _add_trust(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--trust-checkpoint", action="store_true",
                   help=f"read {what} even if it holds Python objects besides tensors and plain data "
                        "(a checkpoint of an older glucorl, or from elsewhere): with the full pickle, "
                        "which runs code from the file; only for files you trust (default: refused)")


#: evaluate's options of a --controller only (a checkpoint is tested on its own run's protocol)
CONTROLLER_ONLY = ("name", "preset", "seed_base", "warmup", "batch")


def cmd_evaluate(args: argparse.Namespace) -> int:
    """A checkpoint (``--checkpoint``) or the user's controller (``--controller``) on the
    test seeds, with PID and BB on the same seeds."""
    if args.controller:
        return _evaluate_controller(args)
    given = [f"--{k.replace('_', '-')}" for k in CONTROLLER_ONLY if getattr(args, k) is not None]
    if given:
        raise CliError(f"{', '.join(given)}: only with --controller (a checkpoint is tested on its own "
                       "run's protocol and test seeds)")
    if args.patients and len(args.patients) > 1:
        raise CliError(f"--patient: a checkpoint is tested on one patient (got {len(args.patients)})")
    import dataclasses as dc

    from glucorl import patients as patient_table
    from glucorl.agents.config import make_config
    from glucorl.agents.evaluate import test_evaluation
    from glucorl.io import folder_as_a_set

    out = _results_dir(args.out)
    state = _read_checkpoint(args.checkpoint, args.trust_checkpoint)
    from glucorl.agents.networks import NetConfig
    from glucorl.envs import EnvConfig

    env = EnvConfig.from_saved(state["env"])
    table = _table()
    if table.text:                       # --patients-file: the policy tested on its patients
        env = dc.replace(env, sim=dc.replace(env.sim, cohort=table.text))
    elif env.sim.cohort:                 # trained on a patients file: its patients are in it
        table = patient_table.table(env.sim.cohort, f"{args.checkpoint}'s patients file")
    cfg = dc.replace(make_config("laptop", state["method"]), env=env, net=NetConfig(**state["net"]),
                     test_rollouts=args.rollouts, test_days=args.days, preset="checkpoint")
    patient = args.patients[0] if args.patients else state["patient"]
    if patient not in table.known_names():
        raise CliError(f"the checkpoint is a population policy (trained on "
                       f"{len(state.get('train_patients') or [])} patients): give --patient")
    with folder_as_a_set(out) as tmp:
        summary = test_evaluation(cfg, patient, Path(args.checkpoint), tmp, baselines=tuple(args.baselines),
                                  state=state, safety=args.safety)
    _print_methods(summary)
    print(f"wrote {out}")
    return 0


def _print_methods(summary: dict) -> None:
    for method, v in summary["methods"].items():
        print(f"{method:>10}: median risk {v['risk']['median']:.2f} "
              f"({v['risk']['q25']:.2f}-{v['risk']['q75']:.2f}), failure {v['fail_rate']:.2f}%")


def _evaluate_controller(args: argparse.Namespace) -> int:
    """``evaluate --controller module:Class``: the user's controller on the test protocol
    (``glucorl.evaluate_controller``), PID and BB beside it on the same seeds."""
    from tqdm import tqdm

    from glucorl.evaluation import get_protocol
    from glucorl.user_controller import evaluate_controller, load_controller

    if args.trust_checkpoint:
        raise CliError("--trust-checkpoint: only with --checkpoint")
    make = load_controller(args.controller)      # one line if it is not there or no controller
    out = _results_dir(args.out)
    patients = args.patients or _table().all_names()
    _pid_gains_for(args.pid_gains, args.baselines, patients)
    preset = args.preset or "paper"
    protocol = get_protocol(preset, args.warmup)
    batch = args.batch or 3000
    methods = 1 + len(args.baselines) + (args.safety is not None)
    steps = int(round(args.days * 1440 / protocol.sim.control_minutes))
    rows = len(patients) * args.rollouts
    with tqdm(total=steps * -(-rows // max(1, batch // methods)), unit="step", desc="evaluate",
              disable=args.quiet) as bar:
        ev = evaluate_controller(make, patients=patients, rollouts=args.rollouts, days=args.days,
                                 baselines=tuple(args.baselines), name=args.name, preset=preset,
                                 warmup=args.warmup, seed_base=args.seed_base or 0, out=out,
                                 max_batch=batch, safety=args.safety, progress=bar.update,
                                 table=_table())
    _print_methods(ev.summary)
    print(f"wrote {out}/rollouts.csv, summary.json, table.md, risk_by_patient.png, one_day.png")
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


def cmd_report(args: argparse.Namespace) -> int:
    from glucorl.report import write_job_report

    folder = Path(args.folder)
    if not folder.is_dir():
        raise CliError(f"{args.folder!r} is not a folder")
    summary = write_job_report(folder)
    if not summary:
        raise CliError(f"no patient results (PATIENT/summary.json) under {args.folder!r}")
    print((folder / "report.md").read_text(), end="")
    return 0


#: the main job's patients: the paper's three source (and PID tuning) patients, one per age
#: group (protocol §6), stacked in one learner
RUN_PATIENTS = ("child#001", "adolescent#004", "adult#001")
#: the main job's budget per run: the laptop scale's for RL-Scratch (glucorl.experiments), so
#: its figures are those the 30-patient laptop run gives these three
RUN_UPDATES = 36_000
#: the main job's training runs per patient (restarts, protocol §3's seed bases), stacked in its
#: one learner; the selection rule picks each patient's restart by validation. Two, not one:
#: a single run's spread (up to 3.6 risk points, docs/results/paper-laptop-30) is larger than
#: adult#001's margin over PID, and K = 6 stacked runs cost less than twice K = 3 (365 against
#: 283 agent-updates/s here, 21 December 2026: README, first section)
RUN_RESTARTS = 2


def cmd_run(args: argparse.Namespace) -> int:
    """The main job on a laptop: RL-Scratch on three patients (:data:`RUN_PATIENTS`),
    :data:`RUN_RESTARTS` runs each, in one stacked learner for :data:`RUN_UPDATES` updates per
    run (``--minutes`` caps the training); each patient's run picked by validation (protocol §6's
    rule) and tested beside PID and BB on the same test seeds; then the table and where to look."""
    import json
    import statistics

    from glucorl.jobs import JobError, JobFolder

    out = _output_dir(args.out)
    folder = JobFolder(out)
    quiet = ["--quiet"] if args.quiet else []
    job = ["--resume", str(out)] if folder.job.exists() else [
        "--method", "rl-scratch", "--patients", ",".join(args.patients), "--preset", "laptop",
        "--restarts", str(args.restarts), "--minutes", str(args.minutes), "--set", f"updates={args.updates}",
        "--set", f"test_rollouts={args.rollouts}", "--out", str(out)]
    rc = main(["train", *job, "--logger", args.logger, *quiet])
    if rc or not folder.summary.exists():
        return rc
    try:  # the job's own request: a resumed job's restarts and budget, not this command line's
        request = folder.saved()["request"]
    except JobError as exc:
        raise CliError(str(exc)) from None
    summary = json.loads(folder.summary.read_text())
    per_patient, unsafe = summary.get("patients", {}), summary.get("unsafe", [])
    records = [json.loads(f.read_text()) for f in folder.run_records()]
    updates = min((r[-1].get("updates", 0) for r in records if r), default=0)
    medians = {m: statistics.median(v[m]["risk_median"] for v in per_patient.values())
               for m in ("rl-scratch", "pid", "bb") if all(m in v for v in per_patient.values())}
    print()
    restarts, budget = request["restarts"], request["settings"].get("updates", args.updates)
    print(f"main job: RL-Scratch on {', '.join(per_patient)}, "
          + (f"{restarts} restarts each (the one with the best validation tested), " if restarts > 1 else "")
          + f"{updates:,} updates per run"
          + (" (stopped by the --minutes cap)" if updates < budget else ""))
    if len(medians) == 3:
        rl, pid, bb = medians["rl-scratch"], medians["pid"], medians["bb"]
        fails = max(v["rl-scratch"]["fail_rate"] for v in per_patient.values())
        print(f"median over patients of the median test risk: RL-Scratch {rl:.2f}, PID {pid:.2f}, "
              f"BB {bb:.2f}: RL {abs(100 * (1 - rl / pid)):.0f} % {'below' if rl < pid else 'above'} PID; RL failures: "
              + ("none" if fails == 0 else f"up to {fails:.1f} % of a patient's rollouts"))
    if unsafe:
        print(f"UNSAFE: no checkpoint of {', '.join(unsafe)} passed the safety screen; its row is the rule's "
              f"first candidate (selection.json → screen)")
    first = next(iter(per_patient), None)
    selected = json.loads(folder.selection(first).read_text())["checkpoint"] if first else "CKPT"
    print(f"report: {folder.report} (risk per patient: {out / 'risk_by_patient.png'}; per "
          f"patient: {out}/PATIENT/one_day.png (its first test day), risk_by_patient.png, "
          f"learning_curve.png, rollouts.csv)")
    print("next: python launch.py paper --dry-run  (the paper's experiments and their cost) | "
          f"python launch.py evaluate --checkpoint {selected} --out runs/eval  (a policy, "
          f"tested again) | tensorboard --logdir {out}")
    return 0


def cmd_paper(args: argparse.Namespace) -> int:
    """The paper's experiments (protocol §6-§7) as one resumable job; see workers/paper.py."""
    import json

    from glucorl import experiments, patients as patient_table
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
        for k in ("scale", "patients", "restarts"):
            given = getattr(args, k)
            if given is not None and given != req[k]:
                raise CliError(f"--{k} {given!r}: the folder's job has {req[k]!r}")
        scale, patients, restarts = experiments.SCALES[req["scale"]], req["patients"], req["restarts"]
        cohort = req.get("cohort", "")
        if cohort and _table().text not in ("", cohort):
            raise CliError("--patients-file: the folder's job ran on another patients file")
        table = patient_table.table(cohort, "the paper job's patients file")
    else:
        scale = experiments.SCALES[args.scale or "laptop"]
        patients, restarts = args.patients, args.restarts
        _pid_gains_for(args.pid_gains, ["pid", "pidma"], [n for n in patients or [] if not _builtin(n)])
        cohort = _cohort_of(patients or [])
        table = _table()
        if not args.out and not args.dry_run:
            raise CliError("paper needs --out DIR (or --resume DIR, or --dry-run)")
        out = _output_dir(args.out) if args.out else None
        if out is not None and not args.dry_run and (out / "paper.json").exists():
            raise CliError(f"{out} already holds a paper job: go on with --resume {out}")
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

            threads = jobs.plan_actors(cpus, collectors=None, evaluators=None, groups=1).resources.learner_threads
            print(f"calibrating the plan's learners and evaluations on this machine "
                  f"({args.calibrate:g} s each) ...", file=sys.stderr, flush=True)
            measured = calibrate(experiments.plan(scale, patients, restarts, table), scale, args.calibrate, threads)
        if args.address:
            try:
                cpus = jobs.connect(args.address, dashboard=False)["cpus"]
            except jobs.JobError as exc:
                raise CliError(str(exc)) from None
        print(paper.dry_run(scale, patients, restarts, cpus, args.updates_per_s, measured, table))
        return 0
    job = paper.PaperJob(scale, out, patients, restarts, address=args.address, quiet=args.quiet,
                         dashboard=not args.no_dashboard, logger=args.logger, cohort=cohort,
                         reconnect_minutes=args.reconnect_minutes)
    try:
        return job.run()
    except KeyboardInterrupt:   # Ctrl-C, or `docker stop` (SIGTERM: workers.job.sigterm_as_interrupt)
        print(f"interrupted: finished stages are kept; go on with `python launch.py paper --resume {out}`",
              file=sys.stderr)
        return 130
    except paper.PaperError as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise _disk_full_or(exc, "paper", out) from None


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


def _simulate_options(p: argparse.ArgumentParser) -> None:
    _add_patients_file(p)
    from glucorl.controllers import CONTROLLERS
    from glucorl.simulation.simulator import MEAL_SOURCES

    p.add_argument("--patient", type=_patient, required=True, help="e.g. adult#001")
    p.add_argument("--days", type=_positive(float), default=1.0, help="days to simulate")
    p.add_argument("--seed", type=int, default=0, help="seed of the CGM noise and meal schedule")
    meals = p.add_mutually_exclusive_group()
    meals.add_argument("--meals", help="MIN:GRAMS,... grams put on the plate at that minute")
    meals.add_argument("--schedule", default={"meals": "none"}, type=_meal_source, metavar="SOURCE",
                       help=f"a meal schedule drawn from the seed: {', '.join(MEAL_SOURCES[:-1])}, "
                            "or a meals file FILE.csv (docs/patients.md) (default: none)")
    p.add_argument("--bolus", help="MIN:UNITS,... a bolus delivered over that minute")
    p.add_argument("--insulin", type=_insulin, default="basal",
                   help="'basal' (the patient's u2ss*BW/6000) or a rate in U/min")
    p.add_argument("--resolution", type=int, choices=[1, 5], default=5, help="minutes per row")
    p.add_argument("--warmup", action="store_true",
                   help="simulate one day first (not written); minutes count from its end")
    p.add_argument("--controller", choices=list(CONTROLLERS),
                   help="a baseline controller decides the insulin (instead of --insulin)")
    p.add_argument("--out", required=True, help="output CSV: minute,bg,cgm,cho,insulin")
    _add_sim_options(p)
    p.set_defaults(func=cmd_simulate)


def _baseline_options(p: argparse.ArgumentParser) -> None:
    _add_patients_file(p)
    from glucorl.controllers import BASELINES, CONTROLLERS

    p.add_argument("--method", type=_methods, default=list(BASELINES),
                   help=f"{', '.join(CONTROLLERS)}, a comma list, or all (bb,pid,pidma)")
    p.add_argument("--patients", type=_patients, default=_table().all_names(),
                   help="all, a group (child/adolescent/adult), or NAME,NAME (default: all)")
    p.add_argument("--rollouts", type=_positive(int), default=100, help="test rollouts per patient")
    p.add_argument("--days", type=_positive(float), default=10.0, help="days per rollout")
    p.add_argument("--preset", default="paper", choices=["paper", "simglucose"],
                   help="the test protocol: paper (protocol §3-§5: the authors' gut Dbar and sensor) or "
                        "simglucose (simglucose 0.2.11's gut equation and sensor limits)")
    _add_protocol_options(p)
    p.add_argument("--seed-base", type=int, default=0, choices=range(seed_pools.BASES), metavar="0..9",
                   help="the test seeds' block, a restart's (glucorl.seeds: 2,000,000 + base·100,000 + k)")
    p.add_argument("--batch", type=_positive(int), default=3000, help="rollouts per batch")
    p.add_argument("--substeps", type=_positive(int), default=None, help="RK4 steps per minute")
    _add_pid_gains(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=cmd_baseline)


def _run_options(p: argparse.ArgumentParser) -> None:
    from glucorl.loggers import LOGGERS

    p.add_argument("--out", default="runs/main", help="job folder (an unfinished one goes on)")
    p.add_argument("--rollouts", type=_positive(int), default=100, help="test rollouts per patient")
    p.add_argument("--patients", type=_patients, default=list(RUN_PATIENTS),
                   help=f"default: {','.join(RUN_PATIENTS)} (the paper's source patients)")
    p.add_argument("--updates", type=_positive(int), default=RUN_UPDATES,
                   help=f"gradient updates per run (default {RUN_UPDATES:,}: the laptop scale's)")
    p.add_argument("--restarts", type=_positive(int), default=RUN_RESTARTS,
                   help=f"training runs per patient, one learner for all; each patient's best by "
                        f"validation (protocol §6's rule) is tested (default {RUN_RESTARTS})")
    p.add_argument("--minutes", type=_positive(float), default=12.0,
                   help="cap on the training's wall time (minutes)")
    p.add_argument("--logger", default="tensorboard", choices=LOGGERS,
                   help="experiment logger of every run (TorchRL's)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_run)


def _train_options(p: argparse.ArgumentParser) -> None:
    _add_patients_file(p)
    _add_pid_gains(p)
    from glucorl import patients as patient_table
    from glucorl.loggers import LOGGERS

    cpus = os.cpu_count() or 1
    p.add_argument("--method", choices=["rl-scratch", "rl-trans", "rl-ma", "oracle", "rl-pop"],
                   help="required for a new job: what to train (protocol §6; rl-pop: one policy for a "
                        "set of patients)")
    p.add_argument("--patients", "--patient", dest="patients", type=_patients,
                   help="all, a group (child/adolescent/adult), or NAME,NAME: one run per patient")
    p.add_argument("--train-patients", type=_patients,
                   help="rl-pop: the patients its one policy trains on (default all; heldin: the "
                        "21 of the held-out study)")
    p.add_argument("--test-patients", type=_patients,
                   help="rl-pop: the patients it is tested on, each apart (default all; heldout: "
                        "%s)" % ", ".join(patient_table.HELD_OUT))
    p.add_argument("--preset", choices=["paper", "laptop", "smoke"], help="default: laptop")
    p.add_argument("--restarts", type=_positive(int), help="random restarts per patient (default 1)")
    p.add_argument("--epochs", type=_positive(int), help="override the preset's epoch count")
    p.add_argument("--minutes", type=_positive(float), help="wall-time budget of each run's training")
    p.add_argument("--set", dest="settings", action="append", type=_setting, default=[],
                   metavar="KEY=VALUE", help="any config field, e.g. utd=0.5, env.reward_scale=0.1")
    _add_protocol_options(p)
    p.add_argument("--source-checkpoint", help="RL-Trans: checkpoint of a trained source patient")
    _add_trust(p, "--source-checkpoint")
    p.add_argument("--collectors", type=_positive(int),
                   help="collector actors per group (default from the CPUs: %d here)"
                        % default_collectors(cpus))
    p.add_argument("--group-size", type=_positive(int),
                   help="runs trained together by one stacked learner (default: all runs of the job)")
    p.add_argument("--evaluators", type=_positive(int),
                   help="evaluator actors (default from the CPUs: %d here)" % default_evaluators(cpus))
    p.add_argument("--parallel-groups", type=_positive(int), help="groups at once (default: what fits)")
    p.add_argument("--learner-threads", type=_positive(int),
                   help="torch threads of each group's learner (default: the cores of its share of the "
                        "cluster that no evaluator holds whole, at most 8)")
    p.add_argument("--gpus-per-group", type=_positive(float), default=1.0,
                   help="with --device cuda: the GPU share of each group's learner (e.g. 0.25: "
                        "four groups share one GPU)")
    p.add_argument("--max-recoveries", type=_count, default=3,
                   help="rebuilds of a group's dead learner from its last epoch before the group "
                        "fails and the job goes on without it (default 3)")
    p.add_argument("--stall-seconds", type=_positive(float), default=120.0, metavar="S",
                   help="a group whose actors give no answer for S seconds (one waits for a CPU that "
                        "went with a lost node) is rebuilt to fit the cluster left (default 120)")
    p.add_argument("--wait-minutes", type=_positive(float), default=5.0, metavar="MIN",
                   help="how long a rebuilt group waits for a node that can host its learner, even at "
                        "the smallest plan, before the recovery fails (default 5)")
    p.add_argument("--address", help="join a Ray cluster: auto or HOST:PORT (default: embedded local Ray)")
    _add_reconnect(p)
    p.add_argument("--resume", metavar="DIR", help="go on with the job in DIR from its last epoch")
    p.add_argument("--device", type=_device,
                   help="learner device: cpu (default), cuda or cuda:N (checked here unless --address)")
    p.add_argument("--no-dashboard", action="store_true", help="embedded Ray without its dashboard")
    p.add_argument("--logger", default="tensorboard", choices=LOGGERS,
                   help="experiment logger of every run (TorchRL's; default tensorboard; mlflow and "
                        "wandb need their extras: pip install 'glucorl[mlflow]')")
    p.add_argument("--quiet", action="store_true", help="no progress bar (one line per epoch)")
    p.add_argument("--out", help="required for a new job: its output folder")
    p.set_defaults(func=cmd_train)


def _paper_options(p: argparse.ArgumentParser) -> None:
    _add_patients_file(p)
    _add_pid_gains(p)
    from glucorl.loggers import LOGGERS

    p.add_argument("--scale", choices=["smoke", "laptop", "paper"], help="default: laptop")
    p.add_argument("--patients", type=_patients, help="default: the scale's (laptop: the three sources)")
    p.add_argument("--restarts", type=_positive(int), help="default: the scale's (paper: 3)")
    p.add_argument("--address", help="join a Ray cluster: auto or HOST:PORT (default: embedded local Ray)")
    _add_reconnect(p)
    p.add_argument("--resume", metavar="DIR", help="go on with the paper job in DIR")
    p.add_argument("--dry-run", action="store_true", help="print the plan and its estimated cost")
    p.add_argument("--updates-per-s", type=_positive(float),
                   help="dry run: every learner's agent-updates/s (bench/learner_throughput.py on its "
                        "device); default: the reference rates, measured once in December 2026 on a "
                        "2-core machine (glucorl/experiments.py), not this machine's")
    p.add_argument("--calibrate", type=_positive(float), nargs="?", const=3.0, metavar="SECONDS",
                   help="dry run: also measure the rates on this machine (the plan's learners and "
                        "evaluations, about SECONDS each, default 3: about a minute for the laptop scale, "
                        "a few for the paper's) and "
                        "print the estimate at them beside the reference one")
    p.add_argument("--no-dashboard", action="store_true", help="embedded Ray without its dashboard")
    p.add_argument("--logger", default="tensorboard", choices=LOGGERS,
                   help="experiment logger of every run (TorchRL's; default tensorboard; mlflow and "
                        "wandb need their extras: pip install 'glucorl[mlflow]')")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--out", help="required for a new job (not with --dry-run): its output folder")
    p.set_defaults(func=cmd_paper)


def _evaluate_options(p: argparse.ArgumentParser) -> None:
    _add_patients_file(p)
    _add_pid_gains(p)
    from glucorl.controllers import REFERENCES

    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--checkpoint", metavar="PT",
                      help="a trained policy's checkpoint (runs/JOB/PATIENT/restart_R/checkpoints/"
                           "epoch_EEEE.pt), tested on its run's protocol and test seeds")
    what.add_argument("--controller", metavar="MODULE:CLASS",
                      help="your controller: a class with act(sim) -> insulin [B] (U/min) and "
                           "reset(sim, rows), as module:Class or path/to/file.py:Class, tested on the "
                           "test protocol (docs/controllers.md)")
    _add_trust(p, "--checkpoint")
    p.add_argument("--patients", "--patient", dest="patients", type=_patients,
                   help="--controller: all (default), a group (child/adolescent/adult) or NAME,NAME; "
                        "--checkpoint: one patient (default: the checkpoint's; required for a "
                        "population policy)")
    p.add_argument("--rollouts", type=_positive(int), default=100, help="test rollouts per patient")
    p.add_argument("--days", type=_positive(float), default=10.0, help="days per rollout")
    p.add_argument("--baselines", type=_baselines, default=list(REFERENCES), metavar="LIST",
                   help=f"comma list of baselines beside it, on the same seeds ('' for none; default "
                        f"{','.join(REFERENCES)})")
    p.add_argument("--name", help="--controller: its row in the tables (default: the class's `name` "
                                  "attribute, else the class's name)")
    p.add_argument("--safety", type=_safety, metavar="LAYER",
                   help="also the policy or controller behind a pump's safety layer, as a row of its own "
                        "(NAME+LAYER) on the same seeds: lgs (no insulin while CGM < 70 mg/dL), plgs (also "
                        "on a low predicted 30 min ahead, < 80 mg/dL), cap (rate <= 4 x basal, insulin on "
                        "board above basal <= 3 U), or KEY=VALUE,... (docs/controllers.md; default: none)")
    p.add_argument("--preset", choices=["paper", "simglucose"],
                   help="--controller: the test protocol (default: paper, protocol §3-§5)")
    p.add_argument("--warmup", choices=["stored", "simulated"],
                   help="--controller: start of every rollout: the authors' stored state at t = 1440 "
                        "min (stored, the paper preset's) or a warm-up day simulated per seed")
    p.add_argument("--seed-base", type=int, choices=range(seed_pools.BASES), metavar="0..9",
                   help="--controller: the test seeds' block (default 0: seeds 2,000,000 + k)")
    p.add_argument("--batch", type=_positive(int), help="--controller: rollouts per simulator batch "
                                                         "(default 3000)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--out", required=True, help="output folder (replaced whole by the result set)")
    p.set_defaults(func=cmd_evaluate)


def _report_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("folder", help="a training job's folder (train --out)")
    p.set_defaults(func=cmd_report)


def _pid_gains_for(path: str | None, methods: Sequence[str], patients: Sequence[str]) -> None:
    """``--pid-gains``: check the gains file and merge it into the command line's patients
    (:data:`PATIENTS`); then, before any rollout, that every PID-law method has gains for every
    patient."""
    from glucorl.controllers import MissingGainsError, patient_gains

    global PATIENTS
    if path:
        PATIENTS = _table().with_gains(path)  # one-line refusal naming the line and column
    for method in methods:
        kind = "pidma" if method.startswith("pidma") else "pid" if method.startswith("pid") else None
        if kind:
            try:
                patient_gains(_table().rows(patients), kind)
            except MissingGainsError as exc:
                raise CliError(str(exc)) from None


def cmd_tune(args: argparse.Namespace) -> int:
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
    total = tuning.steps_of(len(args.patients), len(forms), grid, args.days,
                            protocol.sim.control_minutes, args.max_batch, len(seeds))
    sizes = grid.sizes()
    print(f"tuning {', '.join(tuning.FORM_LABEL[f] for f in forms)} gains of {len(args.patients)} "
          f"patient(s): {len(sizes)} iteration(s) of {'/'.join(map(str, sizes))} candidates x "
          f"{len(seeds)} training seeds x {args.days:g} days (rows per batch: "
          f"{'/'.join(str(len(forms) * len(args.patients) * c * len(seeds)) for c in sizes)}), "
          f"{args.law} form", file=sys.stderr)
    with tqdm(total=total, unit="step", desc="tune", disable=args.quiet) as bar:
        result = tuning.tune(args.patients, forms, seeds, args.days, protocol, args.law, grid,
                             args.max_batch, progress=bar.update, table=_table())
    write_gains(out, result.gains)
    print(tuning.table(result))
    print(f"wrote {out}: gains of {len(result.gains)} patient(s) (risk: mean Magni risk over "
          f"training seeds {seeds[0]}..{seeds[-1]}, {args.days:g} days, {args.law} form; "
          f"{result.seconds:.0f} s)")
    return 0


def _tune_options(p: argparse.ArgumentParser) -> None:
    _add_patients_file(p)
    p.add_argument("controller", choices=["pid"], help="what to tune: pid (PID and PID-MA gains)")
    p.add_argument("--patients", type=_patients, required=True,
                   help="all (the patients file's, else the 30), a group, or NAME,NAME")
    p.add_argument("--form", choices=["both", "pid", "pid-ma"], default="both",
                   help="gains to tune: PID, PID-MA, or both in one batch (default)")
    p.add_argument("--law", choices=["tuning", "paper"], default="tuning",
                   help="PID law scored: the authors' tuning form, setpoint 120 without basal "
                        "(default, protocol §5), or the paper form that runs (setpoint 140 + basal)")
    p.add_argument("--iterations", type=_positive(int), default=3,
                   help="grid iterations (the authors': 3); the first is their 3x3x3 decade grid")
    p.add_argument("--points", type=_positive(int), default=5,
                   help="values per gain of each refined grid, at half the previous spacing "
                        "(the authors': 5)")
    p.add_argument("--seeds", type=_positive(int), default=3,
                   help="training seeds per candidate (the authors': 3)")
    p.add_argument("--first-seed", type=_count, default=0, help="first training seed")
    p.add_argument("--days", type=_positive(float), default=10.0,
                   help="days per rollout (default: the authors' 10, the test rollouts' length: "
                        "the integral term makes gains depend on it)")
    p.add_argument("--preset", default="paper", choices=["paper", "simglucose"],
                   help="the protocol the candidates are scored on (see baseline --preset)")
    _add_protocol_options(p)  # --meals, --warmup (a patients file's patients: simulated warm-up)
    p.add_argument("--substeps", type=_positive(int), default=None, help="RK4 steps per minute")
    p.add_argument("--max-batch", type=_positive(int),
                   help="at most this many rows per simulator batch (default: one batch)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--out", required=True, help="the gains file to write (CSV)")
    p.set_defaults(func=cmd_tune)


def _csv_out(path: str) -> Path:
    """--out of a CSV file: its folder must exist and be writable, and it must not be a folder."""
    out = Path(path)
    if out.is_dir():
        raise CliError(f"--out {path!r} is a folder: give the CSV file to write")
    parent = out.resolve().parent
    if not parent.is_dir():
        raise CliError(f"folder of --out does not exist: {parent}")
    import tempfile

    try:   # a probe file (access() says yes to root on a read-only file system)
        with tempfile.TemporaryFile(dir=parent, prefix=f".{out.name}.", suffix=".probe"):
            pass
    except OSError as exc:
        raise CliError(f"--out {path!r}: cannot write in {parent}: {exc.strerror}") from None
    return out


def cmd_cohort(args: argparse.Namespace) -> int:
    """``cohort sample``: new virtual patients drawn from simglucose's 30; ``cohort steady``:
    re-solve the steady state of a patients file's rows (glucorl.cohort, docs/patients.md)."""
    import time

    from glucorl import cohort
    from glucorl.io import atomic_write_text

    out = _csv_out(args.out)
    if args.cohort_command == "sample":
        start = time.monotonic()
        s = cohort.sample(args.group, args.n, args.seed)
        atomic_write_text(out, s.text)
        kinds = ", ".join(f"{v} {k}" for k, v in s.reject_counts().items() if v)
        print(f"wrote {out}: {args.n} {args.group} patients ({s.rows[0]['Name']} … "
              f"{s.rows[-1]['Name']}) from {s.drawn} draws, {len(s.rejected)} rejected"
              f"{f' ({kinds})' if kinds else ''}; seed {args.seed}, "
              f"{time.monotonic() - start:.0f} s")
        return 0
    try:
        text = Path(args.inp).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise CliError(f"cannot read --in {args.inp!r}: "
                       f"{exc.strerror if isinstance(exc, OSError) else exc}") from None
    r = cohort.resteady(text, args.inp, from_clearance=args.from_clearance)
    atomic_write_text(out, r.text)
    how = ("at the file's Gb and EGPb (kp1, Vm0 and the rest follow)" if r.mode == "targets"
           else "keeping kp1 and Vm0 (no Gb and EGPb columns: fasting BG solved)")
    for name, cols in r.changed.items():
        print(f"{name}: {'changed ' + ', '.join(cols) if cols else 'already steady'}")
    print(f"wrote {out}: the steady state of {len(r.changed)} patient(s), {how}")
    return 0


def _cohort_options(p: argparse.ArgumentParser) -> None:
    from glucorl.patients import GROUPS

    sub = p.add_subparsers(dest="cohort_command", required=True, parser_class=_Parser,
                           metavar="{sample,steady}")
    s = sub.add_parser("sample", formatter_class=_HelpFormatter, help="draw new virtual patients of an age group into a "
                                      "patients file")
    s.add_argument("--group", required=True, choices=GROUPS, help="age group to draw from")
    s.add_argument("--n", type=_positive(int), default=100, help="patients to write (default 100)")
    s.add_argument("--seed", type=_count, default=0,
                   help="seed (the same call writes the same file; default 0)")
    s.add_argument("--out", required=True, help="the patients file to write (CSV)")
    t = sub.add_parser("steady", formatter_class=_HelpFormatter, help="re-solve x0 and the derived steady-state values of a "
                                      "patients file")
    t.add_argument("--in", dest="inp", required=True, metavar="CSV", help="the patients file")
    t.add_argument("--from-clearance", action="store_true",
                   help="also derive m2, m4, m30 from CL and HEb (Dalla Man 2007) instead of "
                        "keeping them")
    t.add_argument("--out", required=True, help="the patients file to write (CSV)")
    p.set_defaults(func=cmd_cohort)


#: name: (one-line help, what adds its options and its function)
COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None]]] = {
    "simulate": ("simulate one patient and write a CSV trace", _simulate_options),
    "baseline": ("evaluate the clinical baselines with the test protocol", _baseline_options),
    "run": (f"the main job: RL-Scratch on the three source patients ({RUN_RESTARTS} runs each, one "
            "learner), tested beside PID and BB", _run_options),
    "train": ("train RL agents on Ray (collectors, learner, evaluator pool)", _train_options),
    "paper": ("the paper's experiments: Table 1, Table 2, figures, analyses", _paper_options),
    "evaluate": ("test a checkpoint or your own controller (module:Class), with PID and BB on the "
                 "same seeds", _evaluate_options),
    "report": ("report.md and summary.json of a training job folder", _report_options),
    "tune": ("tune PID / PID-MA gains of any patient (the authors' grid search)", _tune_options),
    "cohort": ("new virtual patients (sample) and steady states of a patients file (steady)",
               _cohort_options),
}


#: usage lines of the commands whose required options depend on each other (argparse would
#: show them all in brackets); the others' usage argparse makes, required options unbracketed
USAGES = {
    "train": ("%(prog)s --method METHOD --patients NAMES --out DIR [options]\n"
              "       %(prog)s --method rl-pop [--train-patients NAMES] [--test-patients NAMES] --out DIR [options]\n"
              "       %(prog)s --resume DIR [options]"),
    "paper": ("%(prog)s --out DIR [--scale SCALE] [options]\n"
              "       %(prog)s --dry-run [--scale SCALE] [--calibrate [SECONDS]] [options]\n"
              "       %(prog)s --resume DIR [options]"),
}


def build_parser(commands: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The command line; only the ``commands`` named (default: all) get their options (the
    others are listed with their help line), since building a command's options imports what
    its checks need (the patients, the simulator's settings: torch)."""
    parser = _Parser(prog="launch.py", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, (summary, add_options) in COMMANDS.items():
        p = sub.add_parser(name, help=summary, description=summary, usage=USAGES.get(name),
                           formatter_class=_HelpFormatter)
        if commands is None or name in commands:
            add_options(p)
    return parser


#: the commands that take the user's patients (--patients-file), docs/patients.md
PATIENT_FILE_COMMANDS = ("simulate", "baseline", "train", "evaluate", "paper", "tune")


def _add_patients_file(p: argparse.ArgumentParser) -> None:
    p.add_argument("--patients-file", metavar="CSV",
                   help="the user's virtual patients (docs/patients.md): their names then work "
                        "wherever patient names do, and `all` means the file's patients")


def _add_reconnect(p: argparse.ArgumentParser) -> None:
    p.add_argument("--reconnect-minutes", type=_positive(float, zero="end with the cluster"),
                   default=30.0, metavar="MIN",
                   help="with --address HOST:PORT or ray://: when the cluster is lost (its head gone), "
                        "wait up to MIN minutes for one at the same address and resume by itself "
                        "(default 30; 0: end with the cluster, as a plain Ray driver does)")


def _add_pid_gains(p: argparse.ArgumentParser) -> None:
    p.add_argument("--pid-gains", metavar="CSV",
                   help="PID / PID-MA gains of the patients file's patients (a gains file: "
                        "patient,kp,ki,kd[,kp_ma,ki_ma,kd_ma], from `tune pid`)")


#: the command line's patients: the :class:`~glucorl.patients.PatientTable` of its
#: ``--patients-file`` (with ``--pid-gains``' gains), set by :func:`_main` before the options are
#: parsed so its names check like the 30's; None: simglucose's 30. The library is handed it.
PATIENTS = None


def _table():
    """The command line's patients (:data:`PATIENTS`, else simglucose's 30)."""
    from glucorl import patients as patient_table

    return PATIENTS or patient_table.table()


def _use_patients_file(argv: list[str], command: str | None) -> None:
    """Load ``--patients-file`` before the options are parsed, so its names check like the 30's."""
    global PATIENTS
    PATIENTS = None
    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    pre.add_argument("--patients-file")
    known, _ = pre.parse_known_args(argv)
    if known.patients_file is None:
        return
    from glucorl import patients as patient_table  # torch: only when a file is given

    if command not in PATIENT_FILE_COMMANDS:
        raise CliError(f"--patients-file: {command} does not take the user's patients "
                       f"(commands that do: {', '.join(PATIENT_FILE_COMMANDS)})")
    PATIENTS = patient_table.read_table(known.patients_file)
    names = PATIENTS.all_names()
    print(f"patients file {known.patients_file}: {len(names)} patients ({', '.join(names[:5])}"
          f"{', …' if len(names) > 5 else ''}); they start with a simulated warm-up day (the "
          "authors' stored start exists for the 30 only)")


def main(argv: list[str] | None = None) -> int:
    """``launch.py``: the command's exit code (0 done, 1 a job with failed parts, 2 bad input or
    a job that cannot run, 130 interrupted). A launcher that outlives its cluster
    (``workers.supervisor``) runs the job as its child; the child says how it ended."""
    from glucorl.jobs import ClusterUnreachable

    def lost(exc: BaseException | None) -> bool:   # the error, or one it was raised from
        while exc is not None:
            if isinstance(exc, (ClusterUnreachable, ConnectionError)):
                return True
            exc = exc.__cause__ or exc.__context__
        return False

    global LAST_ERROR
    rc, error, LAST_ERROR = 1, None, None
    try:
        rc = _main(sys.argv[1:] if argv is None else argv)
        return rc
    except BaseException as exc:   # the status line below, then the exception as it was
        error = exc
        raise
    finally:
        if os.environ.get("GLUCORL_STATUS_FILE"):
            from workers.supervisor import write_status

            write_status(rc, lost(error or LAST_ERROR))


#: the error the last command ended with (its ``error:`` line), for a supervised child's status
LAST_ERROR: BaseException | None = None


def _supervised(args: argparse.Namespace) -> bool:
    """Whether this train/paper launch runs its job under a supervisor (``workers.supervisor``)."""
    from workers.supervisor import supervises

    return supervises(args.command, args.address, args.reconnect_minutes, getattr(args, "dry_run", False))


def _main(argv: list[str]) -> int:
    global LAST_ERROR
    command = next((a for a in argv if not a.startswith("-")), None)  # the top level has -h only
    try:
        _use_patients_file(argv, command)
    except (CliError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    args = build_parser([command] if command else []).parse_args(argv)
    try:
        if hasattr(args, "out") and args.out and Path(args.out).suffix == ".csv":
            parent = Path(args.out).resolve().parent
            if not parent.is_dir():
                raise CliError(f"folder of --out does not exist: {parent}")
        folder = getattr(args, "resume", None) or getattr(args, "out", None)
        if command in ("train", "paper") and folder and _supervised(args):
            from workers.supervisor import Supervisor

            _output_dir(folder)
            rest = list(argv)
            rest.remove(command)
            return Supervisor(command, rest, Path(folder), args.address, args.reconnect_minutes).run()
        return args.func(args)
    except (CliError, ValueError, OSError, RuntimeError) as exc:
        LAST_ERROR = exc
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
