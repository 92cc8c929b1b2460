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

Last line: seconds=... kernel_seconds=... overhead=...x rollouts=... patient_days_per_s=...
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

import _common
from glucorl import patients as patient_table
from glucorl.evaluation import (Protocol, baseline_factory, get_protocol, run_methods, test_seeds,
                                write_results)
from glucorl.simulation import kernel

METHODS = ("bb", "pid", "pidma")


def baseline_table(rollouts: int, days: float, out: Path) -> tuple[dict[str, Any], float]:
    """BB, PID and PID-MA on every patient × ``rollouts`` test seeds (base 0) × ``days``,
    paper preset, in one batch; writes the result files into ``out``. Returns the summary
    and the seconds spent on the rollouts and their metrics."""
    protocol = get_protocol("paper")
    seeds = test_seeds(0, rollouts)
    rows_p = [p for p in patient_table.all_names() for _ in seeds]
    rows_s = [s for _ in patient_table.all_names() for s in seeds]
    t0 = time.perf_counter()
    runs = run_methods({m: baseline_factory(m, protocol) for m in METHODS}, rows_p, rows_s,
                       protocol, days, max_batch=len(METHODS) * len(rows_p))
    results = {m: (r, r.metrics()) for m, r in runs.items()}
    seconds = time.perf_counter() - t0
    summary = write_results(out, results, {"preset": "paper", "bench": True,
                                           "protocol": protocol.to_dict(), "rollouts": rollouts,
                                           "days": days, "seed_base": 0})
    return summary, seconds


def kernel_seconds(names: list[str], protocol: Protocol, steps: int) -> float:
    """Seconds the C kernel alone takes to advance ``names`` (one row each) by ``steps``
    control steps from the stored start, with basal insulin (U/min) and every day the stored
    warm-up day's meals (its CHO, g/min per 5-minute step, put on the plate each minute). A
    run without meals would not do: its empty gut compartments decay into subnormal numbers
    after a week, which makes the CPU's arithmetic several times slower."""
    cfg = protocol.sim
    dtype, M, B = cfg.torch_dtype, cfg.control_minutes, len(names)
    starts = [patient_table.stored_start(n) for n in names]
    x = torch.tensor([s.state for s in starts], dtype=dtype).T.contiguous()
    eat = torch.zeros((4, B), dtype=dtype)
    init = patient_table.init_states(names, dtype)
    eat[2] = init[0] + init[1]  # last_Qsto at the stored start, as Simulator.start_stored
    params = patient_table.param_matrix(names, dtype)
    basal = torch.tensor([patient_table.get(n).basal for n in names], dtype=dtype)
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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rollouts", type=int, default=100)
    ap.add_argument("--days", type=float, default=10.0)
    ap.add_argument("--out", default=None, help="also write the result files here")
    args = ap.parse_args()
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp())
    out.mkdir(parents=True, exist_ok=True)
    summary, seconds = baseline_table(args.rollouts, args.days, out)
    protocol = get_protocol("paper")
    rows = [p for p in patient_table.all_names() for _ in range(args.rollouts)] * len(METHODS)
    n = len(rows)
    steps = int(round(args.days * 1440 / protocol.sim.control_minutes))
    kernel_s = kernel_seconds(rows, protocol, steps)
    print(f"{n} rollouts in one batch: {seconds:.1f} s with their metrics; the kernel alone "
          f"{kernel_s:.1f} s on {kernel.threads(n)} OpenMP threads "
          f"(torch {torch.get_num_threads()} threads)")
    for method, v in summary["methods"].items():
        r = v["risk"]
        print(f"{method:>6}: median risk {r['median']:.2f} ({r['q25']:.2f}-{r['q75']:.2f}) "
              f"failure {v['fail_rate']:.2f}%")
    simulated_days = n * (args.days + (protocol.warmup_days if protocol.warmup == "simulated" else 0))
    ref = _common.simglucose_patient_minutes_per_s()
    if ref:
        est = simulated_days * 1440 / ref
        print(f"simglucose at {ref:,.0f} patient-minutes/s would need {est / 86400:,.1f} CPU-days "
              f"for the same work: {est / seconds:,.0f}x this run")
    print(f"seconds={seconds:.1f} kernel_seconds={kernel_s:.1f} overhead={seconds / kernel_s:.2f}x "
          f"rollouts={n} patient_days_per_s={simulated_days / seconds:.0f}")


if __name__ == "__main__":
    main()
