"""Throughput of the batched simulator against simglucose 0.2.11, side by side.

Work: every row a patient (the 30 in turn) with its own seed, the paper's meal schedule and
Dexcom noise, basal insulin, stepped in 5-minute control steps (the RL workload) with the
default integration settings (RK4, 3 substeps per minute, the ones that meet the 0.01 mg/dL
fidelity bar). simglucose steps one patient per minute with scipy's dopri5.

    .venv/bin/python bench/sim_throughput.py [--seconds 3]

Every batch size's figure is printed with the OpenMP threads the C kernel ran it on (batches
of fewer than 8 tiles of 64 rows run on one) beside torch's intra-op threads.

    .venv/bin/python bench/sim_throughput.py --device cuda --batches 30000,100000,300000,1000000 \
        --distinct 10000 --dtypes float32,float64 --no-simglucose      # a GPU (bench/gpu.sh)

Last line: patient_minutes_per_s=... ratio_vs_simglucose=... batch=... threads=...
(the first dtype, float64 by default, best batch >= 3,000; threads: the kernel's OpenMP
threads at that batch, 0 off the CPU).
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
    tensors = [
        sim.x,
        sim.eat,
        sim.params,
        sim.t,
        sim.reading,
        sim.basal,
        sim._ptr,
        sim._next_add,
        *sim._hist.values(),
        *vars(sim.plan).values(),
    ]
    total = sum(t.element_size() * t.nelement() for t in tensors)
    noise = getattr(sim.noise, "base", sim.noise)  # a tiled batch's noise: its base rows'
    total += noise._buf.nbytes + 3 * 8 * len(noise._start)
    return total / len(sim)


def measure(
    batch: int, dtype: str, seconds: float, device: str = "cpu", distinct: int | None = None
) -> tuple[float, float]:
    """(patient-minutes/s, bytes per row) of ``batch`` rows stepped for ``seconds``; beyond
    ``distinct`` rows the batch is copies of the first ``distinct`` (Simulator.tiled: the
    copies' CGM noise is drawn once; what a batch of a million rows on a GPU needs, where
    drawing a million meal plans and noise generators would take minutes)."""
    names = patient_table.table().all_names()
    n = batch if distinct is None or batch <= distinct else distinct
    rows = [names[i % 30] for i in range(n)]
    sim = Simulator(
        patient_table.table().rows(rows), list(range(n)), SimConfig(dtype=dtype, device=device), days=3
    )
    if n < batch:
        if batch % n:
            raise SystemExit(f"error: batch {batch} is not a multiple of --distinct {n}")
        sim = sim.tiled(batch // n)
    ins = sim.basal
    sync = torch.cuda.synchronize if sim.device.type == "cuda" else (lambda: None)
    sim.step(ins)  # warm caches
    sync()
    steps, t0 = 0, time.perf_counter()
    while steps < 2 or time.perf_counter() - t0 < seconds:
        sim.step(ins)
        steps += 1
    sync()
    dt = time.perf_counter() - t0
    return steps * 5 * batch / dt, bytes_per_row(sim)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--simglucose-minutes", type=int, default=2000)
    ap.add_argument("--no-simglucose", action="store_true", help="skip simglucose's reference")
    ap.add_argument("--device", default="cpu", help="cpu (the C kernel) or cuda (the torch backend)")
    ap.add_argument("--batches", default="30,3000,30000", help="batch sizes, comma-separated")
    ap.add_argument("--dtypes", default="float64,float32")
    ap.add_argument(
        "--distinct",
        type=int,
        default=None,
        help="rows of distinct (patient, seed); larger batches are copies of them",
    )
    args = ap.parse_args()
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} intra-op threads; C kernel "
        f"{'available' if kernel.available() else 'unavailable (torch backend)'}; device {args.device}"
    )
    ref = None if args.no_simglucose else _common.simglucose_patient_minutes_per_s(args.simglucose_minutes)
    print(
        f"simglucose 0.2.11 (dopri5, 1 patient): {ref:,.0f} patient-minutes/s"
        if ref
        else "simglucose: not measured"
    )
    best = (0.0, 0, 0)
    for dtype in args.dtypes.split(","):
        for batch in (int(b) for b in args.batches.split(",")):
            pm, mem = measure(batch, dtype, args.seconds, args.device, args.distinct)
            threads = kernel.threads(batch) if kernel.available() and args.device == "cpu" else 0
            ratio = f"{pm / ref:,.0f}x simglucose" if ref else ""
            print(
                f"{dtype} batch {batch:>6}: {pm:>13,.0f} patient-minutes/s  {ratio:>20}  "
                f"{mem / 1024:.1f} KiB per rollout  kernel on {threads} OpenMP thread(s)"
            )
            if dtype == args.dtypes.split(",")[0] and batch >= 3000 and pm > best[0]:
                best = (pm, batch, threads)
    ratio = best[0] / ref if ref else float("nan")
    print(
        f"patient_minutes_per_s={best[0]:.0f} ratio_vs_simglucose={ratio:.0f} batch={best[1]} "
        f"threads={best[2]}"
    )


if __name__ == "__main__":
    main()
