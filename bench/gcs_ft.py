"""Is Ray's GCS fault tolerance (an external Redis) worth its Redis for glucorl? (issue 23)

On a loopback cluster (a head with no CPU, one worker node with 2 CPUs, the nodes' and the
driver's GCS reconnect timeout at Ray's 60 s), a driver placed on the worker node (127.0.0.2: a driver joins a raylet of its own
host, the head's where there are several) owns an
actor that counts: one call every 0.2 s (each with a 2 s timeout). The head's whole process
tree is SIGKILLed after ``--before`` seconds and a new head starts on the same port
``--outage`` seconds later. Once without Redis (Ray's default: the GCS's tables die with the
head) and once with ``RAY_REDIS_ADDRESS`` on both heads (a local ``redis-server``, which must
be installed: Debian's redis-server). For each it prints: whether the driver lived, whether
the actor kept its state (the same pid, the counter going on), the gap in answered calls.

    python bench/gcs_ft.py                  # both, 20 s before the kill, 5 s outage
    python bench/gcs_ft.py --json out.json

The figures and what they mean for a training job are in docs/ray.md's survival table.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common  # noqa: F401  (puts the repository on sys.path)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

DRIVER = r"""
import json, os, sys, time
import ray
ray.init(address=sys.argv[1], _node_ip_address="127.0.0.2", logging_level="ERROR")

@ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0)
class Counter:
    def __init__(self):
        self.n = 0
    def tick(self):
        self.n += 1
        return self.n, os.getpid()

a = Counter.remote()
t0 = last_new = time.monotonic()
while time.monotonic() - t0 < float(sys.argv[2]):
    t = time.monotonic() - t0
    try:
        n, pid = ray.get(a.tick.remote(), timeout=2)
        print(json.dumps({"t": round(t, 2), "n": n, "pid": pid}), flush=True)
    except Exception as exc:  # noqa: BLE001
        print(json.dumps({"t": round(t, 2), "error": type(exc).__name__}), flush=True)
    if time.monotonic() - last_new > 5:   # what needs the GCS: a new actor (a restart is one)
        last_new = time.monotonic()
        try:
            b = Counter.options(num_cpus=0).remote()
            ray.get(b.tick.remote(), timeout=10)
            ray.kill(b)
            print(json.dumps({"t": round(t, 2), "new_actor": "ok"}), flush=True)
        except Exception as exc:  # noqa: BLE001
            print(json.dumps({"t": round(t, 2), "new_actor": type(exc).__name__}), flush=True)
    time.sleep(0.2)
print(json.dumps({"end": True}), flush=True)
"""


def one(redis_port: int | None, before: float, outage: float, after: float) -> dict:
    import test_cluster
    from test_cluster import NODE_ENV, LoopbackCluster

    env = dict(
        NODE_ENV, RAY_gcs_rpc_server_reconnect_timeout_s="60", RAY_external_storage_namespace="glucorl-gcs-ft"
    )
    if redis_port:
        env["RAY_REDIS_ADDRESS"] = f"127.0.0.1:{redis_port}"
    test_cluster.NODE_ENV = env  # the helper's nodes start with it
    c = LoopbackCluster()
    lines: list[dict] = []
    try:
        head = c.head()
        c.worker(2, "--node-ip-address=127.0.0.2")
        c.wait_for_cpus(2)
        drv = subprocess.Popen(
            [sys.executable, "-c", DRIVER, c.address, str(before + outage + after)],
            env=env,
            stdout=subprocess.PIPE,
            text=True,
            stderr=open(Path(tempfile.gettempdir()) / f"gcs-ft-driver-redis-{bool(redis_port)}.err", "w"),
        )
        t0 = time.monotonic()
        time.sleep(before)
        c.kill(head)
        kill_t = time.monotonic() - t0
        print(f"{'with' if redis_port else 'without'} Redis: head killed at {kill_t:.1f} s", file=sys.stderr)
        time.sleep(outage)
        # the new head in a temp dir of its own: `ray start --head` refuses a port that a
        # live raylet on this host names as its GCS (the worker node's, waiting for it); on
        # a real cluster the head is another host
        back_t = time.monotonic() - t0  # the new head started (head() returns once it is up)
        c.head(0, f"--temp-dir={tempfile.mkdtemp(prefix='gcs-ft-head-')}")
        out, _ = drv.communicate(timeout=before + outage + after + 120)
        lines = [json.loads(x) for x in out.splitlines() if x.startswith("{")]
    finally:
        c.shutdown()
        test_cluster.NODE_ENV = NODE_ENV
    ok = [x for x in lines if "n" in x]
    pre = [x for x in ok if x["t"] < kill_t - 0.5]
    post = [x for x in ok if x["t"] > kill_t]
    t_first = post[0]["t"] if post else None
    return {
        "redis": bool(redis_port),
        "head_killed_at_s": round(kill_t, 1),
        "new_head_at_s": round(back_t, 1),
        "driver_lived": any(x.get("end") for x in lines),
        "calls_answered_after_kill": len(post),
        "actor_kept_state": bool(
            pre and post and post[0]["pid"] == pre[-1]["pid"] and post[0]["n"] > pre[-1]["n"]
        ),
        "first_answer_after_kill_s": None if t_first is None else round(t_first - kill_t, 1),
        "errors": sorted({x["error"] for x in lines if "error" in x}),
        "last_answer_s": ok[-1]["t"] if ok else None,
        # a new actor (what an actor restart or a new evaluator needs: the GCS) once the new
        # head is up
        "new_actors_after_new_head": [
            x["new_actor"] for x in lines if "new_actor" in x and x["t"] > back_t + 2
        ],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--before", type=float, default=20.0, help="seconds before the head is killed")
    ap.add_argument("--outage", type=float, default=5.0, help="seconds until a new head starts")
    ap.add_argument("--after", type=float, default=90.0, help="seconds the driver goes on after that")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    if not shutil.which("redis-server"):
        print("error: no redis-server on PATH (Debian: apt-get install redis-server)", file=sys.stderr)
        return 2
    from conftest import free_port

    port = free_port()
    tmp = tempfile.mkdtemp(prefix="gcs-ft-redis-")
    redis = subprocess.Popen(
        [
            "redis-server",
            "--port",
            str(port),
            "--bind",
            "127.0.0.1",
            "--save",
            "",
            "--appendonly",
            "no",
            "--dir",
            tmp,
        ],
        stdout=subprocess.DEVNULL,
    )
    try:
        time.sleep(1.0)
        rows = [
            one(None, args.before, args.outage, args.after),
            one(port, args.before, args.outage, args.after),
        ]
    finally:
        redis.terminate()
        redis.wait(10)
        shutil.rmtree(tmp, ignore_errors=True)
    for r in rows:
        print(
            ("with Redis   " if r["redis"] else "without Redis")
            + ": "
            + ", ".join(f"{k}={v}" for k, v in r.items() if k != "redis")
        )
    if args.json:
        args.json.write_text(
            json.dumps({"before_s": args.before, "outage_s": args.outage, "rows": rows}, indent=1)
        )
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONWARNINGS", "ignore")
    sys.exit(main())
