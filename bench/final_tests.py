"""Wall time of a job's final tests: the selected policy of each of the 30 patients (laptop
MLP 2×64, fresh networks: the cost does not depend on the weights) and PID and BB, 100 test
rollouts × 10 days each, paper protocol, as the evaluator runs them.

    .venv/bin/python bench/final_tests.py [--patients 30] [--alone 3] [--rollouts 100] [--days 10]

Side by side in the same run: every patient's policies in one simulator batch per method (how
a job tests them now, ``workers.job.FINAL_ROWS`` rows to an evaluator job) and patient by
patient (how it tested them before), the latter on the first ``--alone`` patients only and
scaled to all of them (it takes ~30 s a patient).

Last line: seconds=… alone_seconds_estimate=… speedup=… patients=… rows=…
"""

from __future__ import annotations

import argparse
import time

import torch

import _common
from glucorl import patients as patient_table
from glucorl.agents import stacked
from glucorl.agents.checkpoints import policy_weights
from glucorl.agents.config import make_config
from glucorl.agents.evaluate import results_on_test_seeds
from glucorl.controllers import REFERENCES


def main() -> None:
    _common.worker_environment()
    ap = argparse.ArgumentParser()
    ap.add_argument("--patients", type=int, default=30)
    ap.add_argument("--alone", type=int, default=3, help="patients tested one by one (the old way)")
    ap.add_argument("--rollouts", type=int, default=100)
    ap.add_argument("--days", type=float, default=10.0)
    args = ap.parse_args()
    torch.set_num_threads(1)  # an evaluator actor's thread
    cfg = make_config("laptop", "rl-scratch", test_rollouts=args.rollouts, test_days=args.days)
    names = patient_table.table().all_names()[: args.patients]
    runs = [(p, 0) for p in names]
    weights = policy_weights(*stacked.init_params(cfg.net, cfg.env.obs_shape, list(range(len(runs)))))

    t0 = time.perf_counter()
    for k in range(args.alone):
        results_on_test_seeds(weights[k : k + 1], cfg, runs[k : k + 1], REFERENCES)
    alone = (time.perf_counter() - t0) / max(1, args.alone) * len(runs)
    print(
        f"one patient at a time: {alone / len(runs):.1f} s a patient "
        f"(measured on {args.alone}), {alone:.0f} s for {len(runs)}"
    )

    t0 = time.perf_counter()
    results = results_on_test_seeds(weights, cfg, runs, REFERENCES)
    seconds = time.perf_counter() - t0
    rows = len(runs) * args.rollouts * (1 + len(REFERENCES))
    print(f"one batch per method: {seconds:.1f} s for {len(results)} patients ({rows} rollouts)")
    print(
        f"seconds={seconds:.1f} alone_seconds_estimate={alone:.0f} speedup={alone / seconds:.1f} "
        f"patients={len(runs)} rows={rows}"
    )


if __name__ == "__main__":
    main()
