"""Chaos soak: a training job for a bounded time while a random collector, evaluator or
learner (with its replay buffer: one actor) is SIGKILLed every N seconds, beside the same
job undisturbed, in one run.

    python bench/chaos.py                          # laptop preset, 10 + 10 minutes, a kill / 30 s
    python bench/chaos.py --minutes 30 --every 45  # the long soak
    python bench/chaos.py --preset smoke --minutes 1 --every 5   # a quick look

The victims are found the way an outside tool would find them: among this process's
descendants (the embedded Ray's worker processes), by their process titles
(``ray::CollectorWorker…``), and killed by pid; the job is not told. Printed per job: epochs
trained, kills by kind, the job's own count of collector and evaluator restarts and learner
recoveries, lost or duplicated epoch records (must be 0), checkpoints that do not load (must
be 0), and the slowdown in epochs per wall-clock minute against the undisturbed job.
Figures land in ``OUT/chaos.json``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import random
import signal
import sys
import threading
import time
from pathlib import Path

import _common  # noqa: F401  (puts the repository on sys.path)

KINDS = {"collector": "ray::CollectorWorker", "evaluator": "ray::EvaluatorWorker",
         "learner": "ray::LearnerWorker"}


def actor_pids() -> dict[str, list[int]]:
    """Pids of the job's actor processes by kind (this process's descendants only)."""
    import psutil

    found: dict[str, list[int]] = {k: [] for k in KINDS}
    for p in psutil.Process().children(recursive=True):
        try:
            title = " ".join(p.cmdline())
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            continue
        for kind, prefix in KINDS.items():
            if title.startswith(prefix):
                found[kind].append(p.pid)
    return found


class Monkey(threading.Thread):
    """Every ``every`` seconds for ``seconds``, SIGKILL one random actor process."""

    def __init__(self, every: float, seconds: float, seed: int) -> None:
        super().__init__(daemon=True)
        self.every, self.seconds, self.rng = every, seconds, random.Random(seed)
        self.kills: list[dict] = []
        self.stop = threading.Event()

    def run(self) -> None:
        t0 = time.monotonic()
        while not self.stop.wait(self.every) and time.monotonic() - t0 < self.seconds:
            alive = {k: v for k, v in actor_pids().items() if v}
            if not alive:
                continue
            kind = self.rng.choice(sorted(alive))
            pid = self.rng.choice(alive[kind])
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                continue
            self.kills.append({"t_s": round(time.monotonic() - t0, 1), "kind": kind, "pid": pid})


def one_job(preset: str, minutes: float, out: Path, monkey: Monkey | None) -> dict:
    import ray

    from glucorl.agents.checkpoints import CheckpointError
    from glucorl.agents.checkpoints import load as load_checkpoint
    from glucorl.agents.config import make_config
    from glucorl.jobs import JobFolder, JobSpec
    from workers import job as jobs
    from workers.run import load_state

    cfg = make_config(preset, "rl-scratch", minutes=minutes, epochs=100_000, test_every=0,
                      test_rollouts=4, test_days=1.0)
    spec = JobSpec(cfg, ["adult#001"], restarts=1)
    info = jobs.connect(None, dashboard=False)
    plan = jobs.plan_actors(info["cpus"], collectors=None, evaluators=None, groups=1, max_recoveries=10**6)
    plan = dataclasses.replace(plan, resources=dataclasses.replace(plan.resources, max_restarts=10**6))
    t0 = time.monotonic()
    if monkey is not None:
        monkey.start()
    try:
        res = jobs.Job(spec, out, plan, progress=False, logger="none").run()
    finally:
        if monkey is not None:
            monkey.stop.set()
        ray.shutdown()
    wall = time.monotonic() - t0
    folder = JobFolder(out)
    run = folder.run("adult#001", 0)
    records = run.records()
    trained = load_state(folder.group(0).state)["epoch"]
    epochs = [r["epoch"] for r in records]
    bad_ckpts = 0
    for e in range(trained):
        try:
            bad_ckpts += load_checkpoint(run.checkpoint(e))["record"]["epoch"] != e
        except CheckpointError:
            bad_ckpts += 1
    train_min = records[-1]["wall_minutes"]
    kills = monkey.kills if monkey else []
    return {
        "epochs": trained, "train_minutes": round(train_min, 2), "job_seconds": round(wall, 1),
        "epochs_per_min": round(trained / train_min, 3), "updates": records[-1]["updates"],
        "kills": {k: sum(1 for x in kills if x["kind"] == k) for k in KINDS},
        "collector_restarts": res.collector_restarts, "evaluator_restarts": res.evaluator_restarts,
        "recoveries": res.recoveries, "failed": res.failed,
        "lost_records": len(set(range(trained)) - set(epochs)),
        "duplicate_records": len(epochs) - len(set(epochs)),
        "bad_checkpoints": bad_ckpts, "tested": folder.patient_summary("adult#001").exists(),
        "kill_log": kills,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="laptop", choices=["laptop", "smoke", "paper"])
    ap.add_argument("--minutes", type=float, default=10.0, help="training budget of each job")
    ap.add_argument("--every", type=float, default=30.0, help="seconds between kills")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/chaos")
    ap.add_argument("--no-baseline", action="store_true", help="only the disturbed job")
    args = ap.parse_args()
    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        print(f"error: {out} is not empty; choose a new folder", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    figures = {"preset": args.preset, "minutes": args.minutes, "every_s": args.every,
               "cpus": os.cpu_count()}
    if not args.no_baseline:
        figures["undisturbed"] = one_job(args.preset, args.minutes, out / "undisturbed", None)
    figures["chaos"] = one_job(args.preset, args.minutes, out / "chaos",
                               Monkey(args.every, args.minutes * 60, args.seed))
    if "undisturbed" in figures:
        figures["slowdown"] = round(figures["undisturbed"]["epochs_per_min"] /
                                    figures["chaos"]["epochs_per_min"], 3)
    (out / "chaos.json").write_text(json.dumps(figures, indent=1) + "\n")

    rows = [("job", "epochs", "train min", "epochs/min", "kills c/e/l", "restarts c/e", "recoveries",
             "lost", "dup", "bad ckpt")]
    for name in ("undisturbed", "chaos"):
        f = figures.get(name)
        if f:
            k = f["kills"]
            rows.append((name, f["epochs"], f["train_minutes"], f["epochs_per_min"],
                         f"{k['collector']}/{k['evaluator']}/{k['learner']}",
                         f"{f['collector_restarts']}/{f['evaluator_restarts']}", f["recoveries"],
                         f["lost_records"], f["duplicate_records"], f["bad_checkpoints"]))
    widths = [max(len(str(r[i])) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  ".join(str(v).rjust(w) for v, w in zip(r, widths)))
    c = figures["chaos"]
    kills = sum(c["kills"].values())
    line = (f"{args.preset}, {args.minutes:g} min, a kill every {args.every:g} s: {kills} kills, "
            f"{c['recoveries']} recoveries, {c['lost_records']} lost records")
    if "slowdown" in figures:
        line += f", {figures['slowdown']:.2f}x slower than undisturbed"
    print(line)
    ok = c["lost_records"] == 0 and c["duplicate_records"] == 0 and c["bad_checkpoints"] == 0 and not c["failed"]
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
