"""``launch.py simulate``: one patient simulated, its trace written as CSV (minute, BG,
CGM, CHO, insulin) and, with ``--plot``, drawn as a PNG (glucorl.figures.trace_figure)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from glucorl.cli.args import (
    CliError,
    add_patients_file,
    check_device,
    device_name,
    meal_source,
    patients_table,
    positive,
)

#: the command's one-line help
SUMMARY = "simulate one patient and write a CSV trace"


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


def _patient(text: str) -> str:
    from glucorl import patients as patient_table

    try:
        return patients_table().get(text).name
    except patient_table.UnknownPatientError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _add_sim_options(p: argparse.ArgumentParser) -> None:
    from glucorl.simulation.sensor import sensor_names
    from glucorl.simulation.simulator import SimConfig

    p.add_argument(
        "--sensor",
        default="dexcom",
        choices=sensor_names(),
        help="CGM sensor (dexcom: the paper's Dexcom clipped to [40, 400])",
    )
    p.add_argument(
        "--dbar-units",
        default="mg",
        choices=["mg", "paper"],
        help="Dbar of the gut model: simglucose 0.2.11 (mg) or the paper's code",
    )
    p.add_argument(
        "--substeps", type=positive(int), default=SimConfig.substeps, help="RK4 steps per simulator minute"
    )
    p.add_argument(
        "--dtype",
        default="float64",
        choices=["float64", "float32"],
        help="floating-point type of the simulator's state",
    )
    p.add_argument(
        "--device",
        type=device_name,
        default="cpu",
        help="where the simulator runs: cpu (its fused C kernel), cuda or cuda:N (torch)",
    )


def run(args: argparse.Namespace) -> int:
    check_device(args.device)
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
    cfg = SimConfig(
        sensor=args.sensor,
        dbar_units=args.dbar_units,
        substeps=args.substeps,
        **args.schedule,
        dtype=args.dtype,
        device=args.device,
        control_minutes=res,
    )
    sim = Simulator(
        patients_table().rows([args.patient]),
        [args.seed],
        cfg,
        days=(warm + minutes) / 1440 + 1,
        meals=explicit,
    )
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
        step_ins = ins[:, start : start + res]
        if controller is not None:
            step_ins = step_ins - base[:, None] + controller.act(sim)[:, None]
        r = sim.step(step_ins, minutes=res)
        if start >= warm:
            rows.append(
                (start + res - warm, float(r.bg[0]), float(r.cgm[0]), float(r.cho[0]), float(r.insulin[0]))
            )
    atomic_write_csv(
        args.out,
        ["minute", "bg", "cgm", "cho", "insulin"],
        [(m, f"{b:.6f}", f"{c:.6f}", f"{h:.6f}", f"{i:.8f}") for m, b, c, h, i in rows],
    )
    bgs = [r[1] for r in rows]
    print(f"wrote {args.out}: {len(rows)} rows, {args.patient}, BG {min(bgs):.1f}-{max(bgs):.1f} mg/dL")
    if args.plot is not None:
        import numpy as np

        from glucorl.figures import trace_figure

        cols = np.array(rows, dtype=float).T
        trace_figure(
            cols[0] - res,  # each row's start minute: the insulin and meals of its step
            *cols[1:3],
            cols[4],
            cols[3],
            args.plot,
            f"{args.patient}, seed {args.seed}: {args.days:g} day(s), "
            + (f"controller {args.controller}" if args.controller else f"insulin {args.insulin}"),
        )
        print(f"wrote {args.plot}: BG, CGM, insulin (U/h) and meals (g)")
    return 0


def _plot_path(text: str) -> Path:
    """A new PNG's path in an existing folder (checked before the simulation runs)."""
    path = Path(text)
    if path.suffix.lower() != ".png":
        raise argparse.ArgumentTypeError(f"{text!r}: the plot is a PNG (a path ending in .png)")
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a folder, not a PNG file")
    if not path.parent.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r}: no folder {str(path.parent)!r} to write it into")
    return path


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


def add_options(p: argparse.ArgumentParser) -> None:
    add_patients_file(p)
    from glucorl.controllers import CONTROLLERS
    from glucorl.simulation.simulator import MEAL_SOURCES

    p.add_argument("--patient", type=_patient, required=True, help="e.g. adult#001")
    p.add_argument("--days", type=positive(float), default=1.0, help="days to simulate")
    p.add_argument("--seed", type=int, default=0, help="seed of the CGM noise and meal schedule")
    meals = p.add_mutually_exclusive_group()
    meals.add_argument("--meals", help="MIN:GRAMS,... grams put on the plate at that minute")
    meals.add_argument(
        "--schedule",
        default={"meals": "none"},
        type=meal_source,
        metavar="SOURCE",
        help=f"a meal schedule drawn from the seed: {', '.join(MEAL_SOURCES[:-1])}, "
        "or a meals file FILE.csv (docs/patients.md) (default: none)",
    )
    p.add_argument("--bolus", help="MIN:UNITS,... a bolus delivered over that minute")
    p.add_argument(
        "--insulin",
        type=_insulin,
        default="basal",
        help="'basal' (the patient's u2ss*BW/6000) or a rate in U/min",
    )
    p.add_argument("--resolution", type=int, choices=[1, 5], default=5, help="minutes per row")
    p.add_argument(
        "--warmup",
        action="store_true",
        help="simulate one day first (not written); minutes count from its end",
    )
    p.add_argument(
        "--controller",
        choices=list(CONTROLLERS),
        help="a baseline controller decides the insulin (instead of --insulin)",
    )
    p.add_argument("--out", required=True, help="output CSV: minute,bg,cgm,cho,insulin")
    p.add_argument(
        "--plot",
        type=_plot_path,
        metavar="PNG",
        help="also draw the trace as a PNG: BG (true) and CGM (mg/dL), insulin (U/h), meals (g)",
    )
    _add_sim_options(p)
