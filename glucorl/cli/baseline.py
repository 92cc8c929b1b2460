"""``launch.py baseline``: the clinical baselines (BB, PID, PID-MA) on the test protocol."""

from __future__ import annotations

import argparse

from glucorl import seeds as seed_pools
from glucorl.cli.args import (
    add_patients_file,
    add_pid_gains,
    add_protocol_options,
    patient_names,
    patients_table,
    pid_gains_for,
    positive,
    results_dir,
)

#: the command's one-line help
SUMMARY = "evaluate the clinical baselines with the test protocol"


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
            raise argparse.ArgumentTypeError(f"unknown method {m!r}; valid: all, {', '.join(CONTROLLERS)}")
    if not out:
        raise argparse.ArgumentTypeError("no method given")
    return out


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from glucorl.evaluation import (
        baseline_factory,
        get_protocol,
        run_rollouts,
        seeds_for_test,
        write_results,
    )
    from glucorl.io import folder_as_a_set

    out = results_dir(args.out)
    pid_gains_for(args.pid_gains, args.method, args.patients)
    sim_overrides = ({"substeps": args.substeps} if args.substeps else {}) | (args.meals or {})
    protocol = get_protocol(args.preset, args.warmup, **sim_overrides)
    seeds = seeds_for_test(args.seed_base, args.rollouts)
    rows_p = [p for p in args.patients for _ in seeds]
    rows_s = [s for _ in args.patients for s in seeds]
    steps = int(round(args.days * 1440 / protocol.sim.control_minutes))
    results = {}
    with tqdm(
        total=steps * len(args.method) * -(-len(rows_p) // args.batch),
        unit="step",
        desc="baselines",
        disable=args.quiet,
    ) as bar:
        for method in args.method:
            bar.set_postfix_str(method)
            r = run_rollouts(
                baseline_factory(method, protocol),
                rows_p,
                rows_s,
                protocol,
                args.days,
                max_batch=args.batch,
                progress=bar.update,
                table=patients_table(),
            )
            results[method] = (r, r.metrics())
    meta = {
        "preset": args.preset,
        "protocol": protocol.to_dict(),
        "rollouts": args.rollouts,
        "days": args.days,
        "seed_base": args.seed_base,
        "patients": args.patients,
        "seeds": {"pool": "test", "first": seeds[0], "last": seeds[-1]},
    }
    with folder_as_a_set(out) as tmp:
        summary = write_results(tmp, results, meta, title=f"Baselines, {args.preset} preset")
    for method, v in summary["methods"].items():
        r = v["risk"]
        print(
            f"{method:>6}: risk {r['median']:.2f} ({r['q25']:.2f}-{r['q75']:.2f}), "
            f"eu {v['eu']['median']:.1f}%, hypo {v['hypo']['median']:.1f}%, "
            f"failure {v['fail_rate']:.2f}%"
        )
    print(f"wrote {out}/rollouts.csv, summary.json, table.md, risk_by_patient.png")
    return 0


def add_options(p: argparse.ArgumentParser) -> None:
    add_patients_file(p)
    from glucorl.controllers import BASELINES, CONTROLLERS

    p.add_argument(
        "--method",
        type=_methods,
        default=list(BASELINES),
        help=f"{', '.join(CONTROLLERS)}, a comma list, or all (bb,pid,pidma)",
    )
    p.add_argument(
        "--patients",
        type=patient_names,
        default=patients_table().all_names(),
        help="all, a group (child/adolescent/adult), or NAME,NAME (default: all)",
    )
    p.add_argument("--rollouts", type=positive(int), default=100, help="test rollouts per patient")
    p.add_argument("--days", type=positive(float), default=10.0, help="days per rollout")
    p.add_argument(
        "--preset",
        default="paper",
        choices=["paper", "simglucose"],
        help="the test protocol: paper (protocol §3-§5: the authors' gut Dbar and sensor) or "
        "simglucose (simglucose 0.2.11's gut equation and sensor limits)",
    )
    add_protocol_options(p)
    p.add_argument(
        "--seed-base",
        type=int,
        default=0,
        choices=range(seed_pools.BASES),
        metavar="0..9",
        help="the test seeds' block, a restart's (glucorl.seeds: 2,000,000 + base·100,000 + k)",
    )
    p.add_argument("--batch", type=positive(int), default=3000, help="rollouts per batch")
    p.add_argument("--substeps", type=positive(int), default=None, help="RK4 steps per minute")
    add_pid_gains(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--out", required=True, help="output folder")
