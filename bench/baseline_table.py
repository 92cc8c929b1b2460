"""Wall time of the whole baseline protocol: BB, PID and PID-MA on 30 patients x 100 test
rollouts x 10 days (3,000 rollouts per method, each from the authors' stored start at
t = 1440 min), paper preset, on this machine. The three methods run as one simulator batch
(rows = methods x patients x seeds, ``glucorl.evaluation.run_methods``); ``seconds`` counts
building it, the rollouts and their metrics, not writing the result files.

``kernel_seconds`` is the simulator kernel alone (``glucorl.simulation.kernel.advance``)
stepping the same rows for the same number of control steps from the stored start, with
each row's basal insulin and the stored warm-up day's meals every day, measured in the same
run right after: ``overhead`` = seconds / kernel_seconds is what the harness costs beyond
the model's arithmetic, a ratio that the machine's hourly speed hardly moves (the load of
other processes changing between the two measurements still does). simglucose's time for
the same work is estimated from its speed measured here.

    .venv/bin/python bench/baseline_table.py [--rollouts 100] [--days 10] [--out DIR]
    .venv/bin/python bench/baseline_table.py --against REV [--repeat 2]

``--against REV`` runs the whole measurement (the table and its kernel alone) in a process of
its own for glucorl as it is at git revision REV (``_common.exported``) and for this
checkout, interleaved (old, new, old, new with ``--repeat 2``; best of each by seconds), and
checks that both wrote the same summary.

``in_run_overhead`` = seconds / the time the table's own run spent inside the kernel
(``kernel.advance`` timed around each call): the same ratio without the load changing between
two measurements.

Last line: seconds=... kernel_seconds=... overhead=...x in_run_overhead=...x rollouts=...
patient_days_per_s=... and, with ``--against``, old_seconds=... old_overhead=...x
old_in_run_overhead=...x speedup=...x same_summary=...
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

import _common
from glucorl import patients as patient_table
from glucorl.evaluation import (
    Protocol,
    baseline_factory,
    get_protocol,
    run_methods,
    seeds_for_test,
    write_results,
)
from glucorl.simulation import kernel
from glucorl.simulation.simulator import init_states, param_matrix

METHODS = ("bb", "pid", "pidma")


def baseline_table(rollouts: int, days: float, out: Path) -> tuple[dict[str, Any], float]:
    """BB, PID and PID-MA on every patient × ``rollouts`` test seeds (base 0) × ``days``,
    paper preset, in one batch; writes the result files into ``out``. Returns the summary
    and the seconds spent on the rollouts and their metrics."""
    protocol = get_protocol("paper")
    seeds = seeds_for_test(0, rollouts)
    rows_p = [p for p in patient_table.table().all_names() for _ in seeds]
    rows_s = [s for _ in patient_table.table().all_names() for s in seeds]
    t0 = time.perf_counter()
    runs = run_methods(
        {m: baseline_factory(m, protocol) for m in METHODS},
        rows_p,
        rows_s,
        protocol,
        days,
        max_batch=len(METHODS) * len(rows_p),
    )
    results = {m: (r, r.metrics()) for m, r in runs.items()}
    seconds = time.perf_counter() - t0
    summary = write_results(
        out,
        results,
        {
            "preset": "paper",
            "bench": True,
            "protocol": protocol.to_dict(),
            "rollouts": rollouts,
            "days": days,
            "seed_base": 0,
        },
    )
    return summary, seconds


def kernel_seconds(names: list[str], protocol: Protocol, steps: int) -> float:
    """Seconds the C kernel alone takes to advance ``names`` (one row each) by ``steps``
    control steps from the stored start, with basal insulin (U/min) and every day the stored
    warm-up day's meals (its CHO, g/min per 5-minute step, put on the plate each minute). A
    run without meals would not do: its empty gut compartments decay into subnormal numbers
    after a week, which makes the CPU's arithmetic several times slower."""
    cfg = protocol.sim
    dtype, M, B = cfg.torch_dtype, cfg.control_minutes, len(names)
    starts = [patient_table.table().stored_start(n) for n in names]
    x = torch.tensor([s.state for s in starts], dtype=dtype).T.contiguous()
    eat = torch.zeros((4, B), dtype=dtype)
    rows = patient_table.table().rows(names)
    init = init_states(rows, dtype)
    eat[2] = init[0] + init[1]  # last_Qsto at the stored start, as Simulator.start_stored
    params = param_matrix(rows, dtype)
    basal = torch.tensor([patient_table.table().get(n).basal for n in names], dtype=dtype)
    insulin = basal.expand(M, B).contiguous()
    day = torch.tensor(np.stack([s.cho[1:] for s in starts]), dtype=dtype).T  # [steps of a day, B]
    meal = torch.empty((M, B), dtype=dtype)
    seconds = 0.0
    for i in range(steps):
        meal.copy_(day[i % len(day)].expand(M, B))
        t0 = time.perf_counter()
        kernel.advance(x, eat, params, meal, insulin, cfg.substeps, cfg.dbar_scale)
        seconds += time.perf_counter() - t0
    return seconds


def measure(rollouts: int, days: float, out: Path) -> dict[str, Any]:
    """The table (:func:`baseline_table`) and its kernel alone (:func:`kernel_seconds`) on the
    same rows and steps, measured right after; ``in_run_kernel_seconds``: the time the table
    itself spent inside the kernel (``kernel.advance`` timed around each call)."""
    with _common.time_in_kernel() as spent:
        summary, seconds = baseline_table(rollouts, days, out)
    protocol = get_protocol("paper")
    rows = [p for p in patient_table.table().all_names() for _ in range(rollouts)] * len(METHODS)
    steps = int(round(days * 1440 / protocol.sim.control_minutes))
    simulated_days = len(rows) * (days + (protocol.warmup_days if protocol.warmup == "simulated" else 0))
    return {
        "seconds": seconds,
        "kernel_seconds": kernel_seconds(rows, protocol, steps),
        "in_run_kernel_seconds": spent[0],
        "rollouts": len(rows),
        "kernel_threads": kernel.threads(len(rows)),
        "torch_threads": torch.get_num_threads(),
        "simulated_days": simulated_days,
        "summary": json.loads(json.dumps(summary)),
    }


def child(tree: Path | None, args) -> dict[str, Any]:
    """:func:`measure` in a process of its own, glucorl from ``tree`` (None: this checkout)."""
    env = {k: v for k, v in os.environ.items() if k != _common.TREE_VAR}
    if tree is not None:
        env[_common.TREE_VAR] = str(tree)
    cmd = [sys.executable, __file__, "--worker", "--rollouts", str(args.rollouts), "--days", str(args.days)]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=_common.ROOT)
    if done.returncode:
        raise SystemExit(f"error: the run of {tree or 'this checkout'} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rollouts", type=int, default=100)
    ap.add_argument("--days", type=float, default=10.0)
    ap.add_argument("--out", default=None, help="also write the result files here")
    ap.add_argument("--against", default=None, help="git revision of the old code to time beside")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each with --against (interleaved)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp())
    out.mkdir(parents=True, exist_ok=True)
    if args.worker:
        _common.check_tree()
        print(json.dumps(measure(args.rollouts, args.days, out)))
        return
    old: list[dict[str, Any]] = []
    if args.against:
        new = []
        with _common.exported(args.against) as tree:
            for _ in range(args.repeat):
                for name, runs, where in (("old", old, tree), ("new", new, None)):
                    runs.append(child(where, args))
                    print(
                        f"{name}: {runs[-1]['seconds']:.1f} s, kernel alone {runs[-1]['kernel_seconds']:.1f} s",
                        flush=True,
                    )
        m = min(new, key=lambda r: r["seconds"])
    else:
        m = measure(args.rollouts, args.days, out)
    seconds, kernel_s, n = m["seconds"], m["kernel_seconds"], m["rollouts"]
    print(
        f"{n} rollouts in one batch: {seconds:.1f} s with their metrics ({m['in_run_kernel_seconds']:.1f} s "
        f"of it in the kernel); the kernel alone {kernel_s:.1f} s on {m['kernel_threads']} OpenMP threads "
        f"(torch {m['torch_threads']} threads)"
    )
    for method, v in m["summary"]["methods"].items():
        r = v["risk"]
        print(
            f"{method:>6}: median risk {r['median']:.2f} ({r['q25']:.2f}-{r['q75']:.2f}) "
            f"failure {v['fail_rate']:.2f}%"
        )
    ref = None if args.against else _common.simglucose_patient_minutes_per_s()
    if ref:
        est = m["simulated_days"] * 1440 / ref
        print(
            f"simglucose at {ref:,.0f} patient-minutes/s would need {est / 86400:,.1f} CPU-days "
            f"for the same work: {est / seconds:,.0f}x this run"
        )
    line = (
        f"seconds={seconds:.1f} kernel_seconds={kernel_s:.1f} overhead={seconds / kernel_s:.2f}x "
        f"in_run_overhead={seconds / m['in_run_kernel_seconds']:.2f}x "
        f"rollouts={n} patient_days_per_s={m['simulated_days'] / seconds:.0f}"
    )
    if old:
        o = min(old, key=lambda r: r["seconds"])
        line += (
            f" old_seconds={o['seconds']:.1f} old_overhead={o['seconds'] / o['kernel_seconds']:.2f}x "
            f"old_in_run_overhead={o['seconds'] / o['in_run_kernel_seconds']:.2f}x "
            f"speedup={o['seconds'] / seconds:.2f}x same_summary={o['summary'] == m['summary']}"
        )
    print(line)


if __name__ == "__main__":
    main()
