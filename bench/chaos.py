"""Chaos soak: a training job for a bounded time while a random collector, evaluator or
learner (with its replay buffer: one actor) is SIGKILLed every N seconds, beside the same
job undisturbed, in one run.

    python bench/chaos.py                          # laptop preset, 10 + 10 minutes, a kill / 30 s
    python bench/chaos.py --minutes 30 --every 45  # the long soak
    python bench/chaos.py --preset smoke --minutes 1 --every 5   # a quick look
    python bench/chaos.py --head-loss 3 --every 40  # the cluster's head killed 3 times

The head-loss mode runs ``launch.py train --address`` on a two-node loopback cluster (the
tests' ``LoopbackCluster``: a head with no CPU, a worker with 2), the same job undisturbed
and then with its head's whole process tree SIGKILLed every ``--every`` seconds (``ray
start``, GCS, raylet), a new head and worker started on the same port 5 s later; the launcher
(``workers.supervisor``) is expected to wait and resume by itself each time. Printed: head
kills, resumes seen, lost or duplicated records, checkpoints that do not load, and the wall
time lost against the undisturbed job.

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

KINDS = {
    "collector": "ray::CollectorWorker",
    "evaluator": "ray::EvaluatorWorker",
    "learner": "ray::LearnerWorker",
}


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


def bad_checkpoints(run, epochs: int) -> int:
    """Checkpoints of epochs 0..epochs-1 of a run folder (``glucorl.jobs.RunFolder``) that are
    missing, do not load, or hold another epoch."""
    from glucorl.agents.checkpoints import CheckpointError
    from glucorl.agents.checkpoints import load as load_checkpoint

    bad = 0
    for e in range(epochs):
        try:
            bad += load_checkpoint(run.checkpoint(e))["record"]["epoch"] != e
        except CheckpointError:
            bad += 1
    return bad


def one_job(preset: str, minutes: float, out: Path, monkey: Monkey | None) -> dict:
    import ray

    from glucorl.agents.config import make_config
    from glucorl.jobs import JobFolder, JobSpec
    from workers import job as jobs
    from workers.run import load_state

    cfg = make_config(
        preset, "rl-scratch", minutes=minutes, epochs=100_000, test_every=0, test_rollouts=4, test_days=1.0
    )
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
    bad_ckpts = bad_checkpoints(run, trained)
    train_min = records[-1]["wall_minutes"]
    kills = monkey.kills if monkey else []
    return {
        "epochs": trained,
        "train_minutes": round(train_min, 2),
        "job_seconds": round(wall, 1),
        "epochs_per_min": round(trained / train_min, 3),
        "updates": records[-1]["updates"],
        "kills": {k: sum(1 for x in kills if x["kind"] == k) for k in KINDS},
        "collector_restarts": res.collector_restarts,
        "evaluator_restarts": res.evaluator_restarts,
        "recoveries": res.recoveries,
        "failed": res.failed,
        "lost_records": len(set(range(trained)) - set(epochs)),
        "duplicate_records": len(epochs) - len(set(epochs)),
        "bad_checkpoints": bad_ckpts,
        "tested": folder.patient_summary("adult#001").exists(),
        "kill_log": kills,
    }


def head_loss(args, out: Path) -> int:
    """The head-loss mode (module docstring)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from glucorl.jobs import JobFolder
    from test_cluster import LoopbackCluster, records_of, state_of

    epochs = args.epochs
    job = [
        "--method",
        "rl-scratch",
        "--patients",
        "adult#001",
        "--preset",
        args.preset,
        "--epochs",
        str(epochs),
        "--set",
        "test_every=0",
        "--collectors",
        "2",
        "--evaluators",
        "1",
    ]
    figures: dict = {
        "mode": "head-loss",
        "preset": args.preset,
        "epochs": epochs,
        "every_s": args.every,
        "head_kills": args.head_loss,
        "cpus": os.cpu_count(),
    }
    for name in ("undisturbed", "head-loss"):
        c = LoopbackCluster()
        try:
            c.head()
            c.worker(2)
            c.wait_for_cpus(2)
            folder = out / name
            t0 = time.monotonic()
            p = c.launcher("--address", c.address, *job, "--out", str(folder), "--reconnect-minutes", "10")
            kills = 0
            group = folder / "groups" / "g000"
            while name == "head-loss" and kills < args.head_loss and p.poll() is None:
                t_kill = time.monotonic() + args.every
                while time.monotonic() < t_kill and p.poll() is None:
                    time.sleep(0.5)
                if p.poll() is not None or not state_of(group):
                    continue
                c.kill(c.nodes[-2])  # the head (the newest head and worker last)
                kills += 1
                time.sleep(5.0)
                c.head()
                c.worker(2)
            _, stderr = p.communicate(timeout=3600)
            wall = time.monotonic() - t0
        finally:
            c.shutdown()
        records = records_of(folder / "adult001" / "restart_0")
        got = [r["epoch"] for r in records]
        bad = bad_checkpoints(JobFolder(folder).run("adult#001", 0), epochs)
        figures[name] = {
            "exit_code": p.returncode,
            "wall_s": round(wall, 1),
            "head_kills": kills,
            "resumes": stderr.count("resuming the job"),
            "lost_records": len(set(range(epochs)) - set(got)),
            "duplicate_records": len(got) - len(set(got)),
            "bad_checkpoints": bad,
            "epochs": state_of(folder / "groups" / "g000").get("epoch", 0),
        }
    h, u = figures["head-loss"], figures["undisturbed"]
    figures["time_lost_s"] = round(h["wall_s"] - u["wall_s"], 1)
    (out / "chaos.json").write_text(json.dumps(figures, indent=1) + "\n")
    for name in ("undisturbed", "head-loss"):
        f = figures[name]
        print(
            f"{name:12s} exit {f['exit_code']}  epochs {f['epochs']}  wall {f['wall_s']} s  head kills "
            f"{f['head_kills']}  resumes {f['resumes']}  lost {f['lost_records']}  dup "
            f"{f['duplicate_records']}  bad ckpt {f['bad_checkpoints']}"
        )
    ok = h["exit_code"] == 0 and h["lost_records"] == h["duplicate_records"] == h["bad_checkpoints"] == 0
    print(
        f"head loss, {args.preset}, {epochs} epochs: {h['head_kills']} head kills, {h['resumes']} "
        f"resumes by the launcher, {h['lost_records']} lost records, {figures['time_lost_s']:+.0f} s "
        f"against undisturbed ({'survived' if ok else 'NOT survived'})"
    )
    return 0 if ok else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="laptop", choices=["laptop", "smoke", "paper"])
    ap.add_argument("--minutes", type=float, default=10.0, help="training budget of each job")
    ap.add_argument("--every", type=float, default=30.0, help="seconds between kills")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/chaos")
    ap.add_argument("--no-baseline", action="store_true", help="only the disturbed job")
    ap.add_argument(
        "--head-loss",
        type=int,
        metavar="N",
        help="the head-loss mode: kill a loopback cluster's head N times (a kill every --every s)",
    )
    ap.add_argument("--epochs", type=int, default=120, help="head-loss mode: epochs of the job")
    args = ap.parse_args()
    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        print(f"error: {out} is not empty; choose a new folder", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    if args.head_loss:
        return head_loss(args, out)
    figures = {"preset": args.preset, "minutes": args.minutes, "every_s": args.every, "cpus": os.cpu_count()}
    if not args.no_baseline:
        figures["undisturbed"] = one_job(args.preset, args.minutes, out / "undisturbed", None)
    figures["chaos"] = one_job(
        args.preset, args.minutes, out / "chaos", Monkey(args.every, args.minutes * 60, args.seed)
    )
    if "undisturbed" in figures:
        figures["slowdown"] = round(
            figures["undisturbed"]["epochs_per_min"] / figures["chaos"]["epochs_per_min"], 3
        )
    (out / "chaos.json").write_text(json.dumps(figures, indent=1) + "\n")

    rows = [
        (
            "job",
            "epochs",
            "train min",
            "epochs/min",
            "kills c/e/l",
            "restarts c/e",
            "recoveries",
            "lost",
            "dup",
            "bad ckpt",
        )
    ]
    for name in ("undisturbed", "chaos"):
        f = figures.get(name)
        if f:
            k = f["kills"]
            rows.append(
                (
                    name,
                    f["epochs"],
                    f["train_minutes"],
                    f["epochs_per_min"],
                    f"{k['collector']}/{k['evaluator']}/{k['learner']}",
                    f"{f['collector_restarts']}/{f['evaluator_restarts']}",
                    f["recoveries"],
                    f["lost_records"],
                    f["duplicate_records"],
                    f["bad_checkpoints"],
                )
            )
    widths = [max(len(str(r[i])) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  ".join(str(v).rjust(w) for v, w in zip(r, widths)))
    c = figures["chaos"]
    kills = sum(c["kills"].values())
    line = (
        f"{args.preset}, {args.minutes:g} min, a kill every {args.every:g} s: {kills} kills, "
        f"{c['recoveries']} recoveries, {c['lost_records']} lost records"
    )
    if "slowdown" in figures:
        line += f", {figures['slowdown']:.2f}x slower than undisturbed"
    print(line)
    ok = (
        c["lost_records"] == 0
        and c["duplicate_records"] == 0
        and c["bad_checkpoints"] == 0
        and not c["failed"]
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
