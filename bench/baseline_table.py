"""Wall time of the whole baseline protocol: BB, PID and PID-MA on 30 patients x 100 test
rollouts x 10 days (9,000 rollouts per method, each from the authors' stored start at
t = 1440 min), paper preset, on this machine.
simglucose's time for the same work is estimated from its speed measured here.

    .venv/bin/python bench/baseline_table.py [--rollouts 100] [--days 10] [--out DIR]

Last line: seconds=... rollouts=... patient_days_per_s=...
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import _common
from glucorl import patients as patient_table
from glucorl.evaluation import baseline_factory, get_protocol, run_rollouts, test_seeds, write_results


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rollouts", type=int, default=100)
    ap.add_argument("--days", type=float, default=10.0)
    ap.add_argument("--out", default=None, help="also write the result files here")
    args = ap.parse_args()
    protocol = get_protocol("paper")
    names = patient_table.all_names()
    seeds = test_seeds(0, args.rollouts)
    rows_p = [p for p in names for _ in seeds]
    rows_s = [s for _ in names for s in seeds]
    results = {}
    t0 = time.perf_counter()
    for method in ("bb", "pid", "pidma"):
        t = time.perf_counter()
        r = run_rollouts(baseline_factory(method, protocol), rows_p, rows_s, protocol, args.days)
        results[method] = (r, r.metrics())
        print(f"{method:>6}: {time.perf_counter() - t:6.1f} s for {len(rows_p)} rollouts")
    seconds = time.perf_counter() - t0
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp())
    out.mkdir(parents=True, exist_ok=True)
    summary = write_results(out, results, {"preset": "paper", "bench": True,
                                           "protocol": protocol.to_dict(), "rollouts": args.rollouts,
                                           "days": args.days, "seed_base": 0})
    for method, v in summary["methods"].items():
        r = v["risk"]
        print(f"{method:>6}: median risk {r['median']:.2f} ({r['q25']:.2f}-{r['q75']:.2f}) "
              f"failure {v['fail_rate']:.2f}%")
    n = 3 * len(rows_p)
    simulated_days = n * (args.days + (protocol.warmup_days if protocol.warmup == "simulated" else 0))
    ref = _common.simglucose_patient_minutes_per_s()
    if ref:
        est = simulated_days * 1440 / ref
        print(f"simglucose at {ref:,.0f} patient-minutes/s would need {est / 86400:,.1f} CPU-days "
              f"for the same work: {est / seconds:,.0f}x this run")
    print(f"seconds={seconds:.1f} rollouts={n} patient_days_per_s={simulated_days / seconds:.0f}")


if __name__ == "__main__":
    main()
