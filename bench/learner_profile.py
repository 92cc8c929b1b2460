"""Where the stacked update's time goes, and what a change to it gains: ``torch.profiler`` over
updates of the laptop networks (MLP 2×64, batch 256 per agent, eager, float32) at K = 30
and K = 90, and the update timed against another revision's, side by side.

    .venv/bin/python bench/learner_profile.py                    # the table by op, K = 30 and 90
    .venv/bin/python bench/learner_profile.py --against REV --repeat 3 --no-profile

Everything runs with the environment of glucorl's Ray workers (``_common.worker_environment``:
glibc's malloc keeps freed buffers instead of unmapping them, so a new activation does not
page-fault on its first write). The table (markdown, one per K): the aten ops by self CPU time over ``--updates`` updates
after 5 untimed ones, per update: calls, self time (ms) and its share of the update's CPU
time; ``launches`` is the number of aten ops called per update (every op the profiler saw,
nested ones included).

``--against REV`` times the update of this checkout (or of revision ``--new``) against glucorl
as it is at git revision REV (``_common.exported``): one process each, held open, timing in
turn (``--repeat`` pairs of ``--seconds`` windows per K, old then new and new then old in
turn, so a change of the machine's load between windows moves both sides of a pair alike); the figure is the
median of the pairs' ratios, of agent-updates per second of wall time and (``_cpu``) per
second of the process's own CPU time, which the time spent waiting for a busy core leaves
out. Both start by computing the same update: from the same networks,
20 updates on the same random batches; the largest difference of any parameter is printed
(float32: rounding where a change sums products in another order).

Last line: ``launches_k30=… launches_k90=…`` (with the profile) and, with ``--against``,
``speedup_k30=… speedup_k30_cpu=… speedup_k90=… speedup_k90_cpu=… max_param_diff=…``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common


def make(K: int, preset: str = "laptop", **overrides):
    """(StackedSAC of K fresh agents, a random batch, its noise) of the preset's networks."""
    import torch

    from glucorl.agents import stacked
    from glucorl.agents.config import make_config
    from glucorl.agents.sac import StackedSAC
    from glucorl.calibration import random_batch

    cfg = make_config(preset, "rl-scratch", **{"sac.compile": "off", **overrides})
    params, stats = stacked.init_params(cfg.net, cfg.env.obs_shape, list(range(K)))
    sac = StackedSAC(params, stats, cfg.net, cfg.sac, cfg.device)
    torch.manual_seed(K)
    return sac, *random_batch(K, cfg.batch_size, cfg.env.obs_shape, cfg.device)


def profile_table(K: int, updates: int, overrides: dict) -> tuple[str, float]:
    """(markdown table by op, aten ops per update) of ``updates`` updates at K agents."""
    from torch.profiler import ProfilerActivity, profile

    sac, batch, noise = make(K, **overrides)
    for _ in range(5):
        sac.update(batch, noise)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(updates):
            sac.update(batch, noise)
    ops = [e for e in prof.key_averages() if e.key.startswith("aten::")]
    total = sum(e.self_cpu_time_total for e in prof.key_averages())
    launches = sum(e.count for e in ops) / updates
    lines = [f"| op (K = {K}) | calls per update | self ms per update | share |", "|---|---|---|---|"]
    shown = sorted(ops, key=lambda e: -e.self_cpu_time_total)
    for e in shown[:15]:
        lines.append(
            f"| `{e.key}` | {e.count / updates:g} | {e.self_cpu_time_total / updates / 1e3:.2f} | "
            f"{e.self_cpu_time_total / total:.1%} |"
        )
    rest = sum(e.self_cpu_time_total for e in shown[15:])
    other = total - sum(e.self_cpu_time_total for e in ops)
    lines.append(
        f"| the other {len(shown) - 15} aten ops | {sum(e.count for e in shown[15:]) / updates:g} | "
        f"{rest / updates / 1e3:.2f} | {rest / total:.1%} |"
    )
    lines.append(
        f"| outside aten ops (autograd nodes, optimizer, Python) | | {other / updates / 1e3:.2f} | "
        f"{other / total:.1%} |"
    )
    lines.append(f"| **the update** | {launches:g} aten ops | {total / updates / 1e3:.2f} | |")
    return "\n".join(lines), launches


def worker(args) -> None:
    """A child (glucorl from _common.TREE) that answers on stdin/stdout: first the parameters
    after 20 updates from the same start on the same random batches (saved to
    ``args.params``), then, for every line ``K SECONDS`` it reads, the agent-updates/s of
    updates at K agents for about that long (its networks kept from one request to the next),
    until the input ends."""
    import torch
    from tensordict import TensorDict

    _common.check_tree()
    if args.cpus:  # both sides on the same cores: neither gets the less busy one
        os.sched_setaffinity(0, {int(c) for c in args.cpus.split(",")})
    torch.set_num_threads(args.threads)
    overrides = json.loads(args.set)
    sac, batch, _ = make(4, **overrides)
    g = torch.Generator().manual_seed(0)
    obs_shape, B = tuple(batch["observation"].shape[2:]), batch.shape[1]
    for _ in range(20):
        b = TensorDict(
            {
                "observation": torch.randn(4, B, *obs_shape, generator=g),
                "action": torch.rand(4, B, 1, generator=g) * 2 - 1,
                "reward": -torch.rand(4, B, 1, generator=g),
                "terminated": torch.rand(4, B, 1, generator=g) < 0.05,
                "next_observation": torch.randn(4, B, *obs_shape, generator=g),
            },
            [4, B],
        )
        sac.update(b, torch.randn(4, B, 1, generator=g))
    torch.save({k: v.detach().clone() for k, v in sac.params.flatten_keys().items()}, args.params)
    print("ready", flush=True)
    learners = {}
    for request in sys.stdin:
        K, seconds = int(request.split()[0]), float(request.split()[1])
        if K not in learners:
            learners[K] = make(K, **overrides)
            learners[K][0].update(*learners[K][1:])
        sac, batch, noise = learners[K]
        n, t0, c0 = 0, time.perf_counter(), time.process_time()
        while n < 2 or time.perf_counter() - t0 < seconds:
            sac.update(batch, noise)
            n += 1
        print(K * n / (time.perf_counter() - t0), K * n / (time.process_time() - c0), flush=True)


class Child:
    """A :func:`worker` process, glucorl from ``tree`` (None: this checkout)."""

    def __init__(self, tree: Path | None, args, params: Path):
        env = {k: v for k, v in os.environ.items() if k != _common.TREE_VAR}
        if tree is not None:
            env[_common.TREE_VAR] = str(tree)
        cmd = [
            sys.executable,
            __file__,
            "--worker",
            "--threads",
            str(args.threads),
            "--set",
            args.set,
            "--params",
            str(params),
            "--cpus",
            args.cpus,
        ]
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env, cwd=_common.ROOT
        )
        if self.proc.stdout.readline().strip() != "ready":
            raise SystemExit(f"error: the worker of {tree or 'this checkout'} failed")

    def rate(self, K: int, seconds: float) -> tuple[float, float]:
        """(agent-updates per second of wall time, per second of this process's CPU time)."""
        self.proc.stdin.write(f"{K} {seconds}\n")
        self.proc.stdin.flush()
        wall, cpu = self.proc.stdout.readline().split()
        return float(wall), float(cpu)

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait()


def main() -> None:
    _common.worker_environment()  # a Ray worker's malloc settings (its children inherit them)
    ap = argparse.ArgumentParser()
    ap.add_argument("--k", type=lambda s: [int(x) for x in s.split(",")], default=[30, 90])
    ap.add_argument("--updates", type=int, default=20, help="updates profiled per K")
    ap.add_argument("--seconds", type=float, default=1.0, help="seconds per timing window with --against")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1: the learner's)")
    ap.add_argument("--against", default=None, help="git revision of the old code to time beside")
    ap.add_argument(
        "--new", default=None, help="with --against: git revision of the new code (default: this checkout)"
    )
    ap.add_argument("--repeat", type=int, default=15, help="paired timing windows per K with --against")
    ap.add_argument("--no-profile", action="store_true", help="skip the table by op")
    ap.add_argument("--set", default="{}", help="config overrides as JSON (e.g. '{\"net.hidden\": 128}')")
    ap.add_argument(
        "--cpus",
        default="0",
        help="with --against: the cores both sides run on (comma-separated; '' for no pinning)",
    )
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--params", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args)
        return
    import torch

    torch.set_num_threads(args.threads)
    last = []
    if not args.no_profile:
        for K in args.k:
            table, launches = profile_table(K, args.updates, json.loads(args.set))
            print(table + "\n", flush=True)
            last.append(f"launches_k{K}={launches:g}")
    if args.against:
        with (
            _common.exported(args.against) as tree,
            tempfile.TemporaryDirectory() as tmp,
            _common.exported(args.new) if args.new else contextlib.nullcontext() as new_tree,
        ):
            old = Child(tree, args, Path(tmp) / "old.pt")
            new = Child(new_tree, args, Path(tmp) / "new.pt")
            try:
                for K in args.k:
                    old.rate(K, 0.2), new.rate(K, 0.2)  # each builds its learner at K
                    ratios: dict[str, list[float]] = {"wall": [], "cpu": []}
                    for i in range(args.repeat):  # paired windows, in turn old first and new first
                        if i % 2:
                            b, a = new.rate(K, args.seconds), old.rate(K, args.seconds)
                        else:
                            a, b = old.rate(K, args.seconds), new.rate(K, args.seconds)
                        ratios["wall"].append(b[0] / a[0])
                        ratios["cpu"].append(b[1] / a[1])
                    for clock, r in ratios.items():
                        r.sort()
                        med = r[len(r) // 2]
                        print(
                            f"K={K}: new/old agent-updates per {clock} second over {len(r)} paired "
                            f"windows of {args.seconds:g} s: median {med:.3f} (from {r[0]:.3f} to {r[-1]:.3f})",
                            flush=True,
                        )
                        last.append(f"speedup_k{K}{'' if clock == 'wall' else '_cpu'}={med:.3f}")
            finally:
                old.close()
                new.close()
            a, b = torch.load(Path(tmp) / "old.pt"), torch.load(Path(tmp) / "new.pt")
            diff = max((a[k] - b[k]).abs().max().item() for k in a)
        last.append(f"max_param_diff={diff:.2g}")
    print(" ".join(last), flush=True)


if __name__ == "__main__":
    main()
