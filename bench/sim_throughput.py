"""Throughput of the batched simulator against simglucose 0.2.11, side by side.

Work: every row a patient (the 30 in turn) with its own seed, the paper's meal schedule and
Dexcom noise, basal insulin, stepped in 5-minute control steps (the RL workload) with the
default integration settings (RK4, 3 substeps per minute, the ones that meet the 0.01 mg/dL
fidelity bar). simglucose steps one patient per minute with scipy's dopri5.

    .venv/bin/python bench/sim_throughput.py [--seconds 3]

Every batch size's figure is printed with the OpenMP threads the C kernel ran it on (batches
of fewer than 8 tiles of 64 rows run on one) beside torch's intra-op threads.

Last line: patient_minutes_per_s=... ratio_vs_simglucose=... batch=... threads=...
(float64, best batch >= 3,000; threads: the kernel's OpenMP threads at that batch).
"""
from __future__ import annotations

import argparse
import time

import torch

import _common
from glucorl import patients as patient_table
from glucorl.simulation import kernel
from glucorl.simulation.simulator import SimConfig, Simulator


def bytes_per_row(sim: Simulator) -> float:
    """Memory the simulator holds per rollout (tensors and noise buffers), bytes."""
    tensors = [sim.x, sim.eat, sim.params, sim.t, sim.reading, sim.basal, sim._ptr, sim._next_add,
               *sim._hist.values(), *vars(sim.plan).values()]
    total = sum(t.element_size() * t.nelement() for t in tensors)
    total += sim.noise._buf.nbytes + 3 * 8 * len(sim)
    return total / len(sim)


def measure(batch: int, dtype: str, seconds: float) -> tuple[float, float]:
    names = patient_table.all_names()
    rows = [names[i % 30] for i in range(batch)]
    sim = Simulator(rows, list(range(batch)), SimConfig(dtype=dtype), days=3)
    ins = sim.basal
    sim.step(ins)  # warm caches
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        sim.step(ins)
        steps += 1
    dt = time.perf_counter() - t0
    return steps * 5 * batch / dt, bytes_per_row(sim)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--simglucose-minutes", type=int, default=2000)
    args = ap.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} intra-op threads; C kernel "
          f"{'available' if kernel.available() else 'unavailable (torch backend)'}")
    ref = _common.simglucose_patient_minutes_per_s(args.simglucose_minutes)
    print(f"simglucose 0.2.11 (dopri5, 1 patient): {ref:,.0f} patient-minutes/s" if ref else
          "simglucose: not measured")
    best = (0.0, 0, 0)
    for dtype in ("float64", "float32"):
        for batch in (30, 3000, 30000):
            pm, mem = measure(batch, dtype, args.seconds)
            threads = kernel.threads(batch) if kernel.available() else 0
            ratio = f"{pm / ref:,.0f}x simglucose" if ref else ""
            print(f"{dtype} batch {batch:>6}: {pm:>13,.0f} patient-minutes/s  {ratio:>20}  "
                  f"{mem / 1024:.1f} KiB per rollout  kernel on {threads} OpenMP thread(s)")
            if dtype == "float64" and batch >= 3000 and pm > best[0]:
                best = (pm, batch, threads)
    ratio = best[0] / ref if ref else float("nan")
    print(f"patient_minutes_per_s={best[0]:.0f} ratio_vs_simglucose={ratio:.0f} batch={best[1]} "
          f"threads={best[2]}")


if __name__ == "__main__":
    main()
