"""A real multi-node Ray cluster on loopback (``ray start --head`` and ``ray start --address``,
each node its own processes): a job that joins it with ``--address`` loses the worker node
that runs every one of its actors (SIGKILL to the node's processes, by their ids), a
replacement node joins, and the job heals itself; then the head goes (its whole process
tree), a new head and worker start on the same port, and the launcher resumes the job by
itself (``workers.supervisor``); then the launcher is killed and ``--resume`` finishes it.
The head runs no work (``--num-cpus=0``, as on a production cluster), so the job's learner,
collectors and evaluator are all on the node that dies."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import free_port

from glucorl.agents.checkpoints import load as load_checkpoint
from workers.run import RunStateError, load_state

ROOT = Path(__file__).resolve().parents[1]
RAY = str(Path(sys.executable).parent / "ray")
#: node processes: token auth off (set explicitly), and a lost node noticed within seconds
#: (Ray's default health check takes about 15 s to declare a node dead)
NODE_ENV = dict(os.environ, RAY_AUTH_MODE="disabled", RAY_health_check_period_ms="1000",
                RAY_health_check_timeout_ms="1000", RAY_health_check_failure_threshold="3",
                RAY_health_check_initial_delay_ms="1000", PYTHONWARNINGS="ignore",
                # a driver (and a raylet) whose GCS is gone ends after 3 s, not Ray's 60
                RAY_gcs_rpc_server_reconnect_timeout_s="3")


class LoopbackCluster:
    """Ray nodes on 127.0.0.1, each a ``ray start --block`` process in its own session, with
    its own ports (several raylets share this host)."""

    def __init__(self) -> None:
        self.nodes: list[subprocess.Popen] = []
        self.drivers: list[subprocess.Popen] = []
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"

    def _start(self, *args: str) -> subprocess.Popen:
        ports = [f"--{name}={free_port()}" for name in (
            "node-manager-port", "object-manager-port", "dashboard-agent-listen-port",
            "dashboard-agent-grpc-port", "runtime-env-agent-port", "metrics-export-port")]
        proc = subprocess.Popen([RAY, "start", "--block", "--node-ip-address=127.0.0.1",
                                 "--disable-usage-stats", *ports, *args],
                                env=NODE_ENV, cwd=ROOT, start_new_session=True,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.nodes.append(proc)
        return proc

    def head(self, cpus: int = 0) -> subprocess.Popen:
        proc = self._start("--head", f"--port={self.port}", f"--num-cpus={cpus}",
                           "--include-dashboard=false", f"--ray-client-server-port={free_port()}")
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60:
            assert proc.poll() is None, proc.stderr.read()
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=1).close()
                return proc
            except OSError:
                time.sleep(0.2)
        raise AssertionError("the head did not open its port within 60 s")

    def worker(self, cpus: int) -> subprocess.Popen:
        return self._start(f"--address={self.address}", f"--num-cpus={cpus}")

    def wait_for_cpus(self, cpus: float, timeout: float = 90) -> None:
        """Until the cluster's alive nodes offer ``cpus`` CPUs (asked by a driver of its own)."""
        code = ("import ray, sys, time\n"
                f"ray.init(address='{self.address}', logging_level='ERROR')\n"
                f"t0 = time.monotonic()\n"
                f"while ray.cluster_resources().get('CPU', 0) != {cpus}:\n"
                f"    assert time.monotonic() - t0 < {timeout}, ray.cluster_resources()\n"
                "    time.sleep(0.5)\n")
        subprocess.run([sys.executable, "-c", code], env=NODE_ENV, check=True, timeout=timeout + 30,
                       capture_output=True)

    @staticmethod
    def kill(proc: subprocess.Popen) -> list[int]:
        """SIGKILL a node: its ``ray start`` process and every process under it (raylet,
        agents, the actors' workers), by their ids, listed before any of them dies."""
        import psutil

        try:
            root = psutil.Process(proc.pid)
            procs = [root, *root.children(recursive=True)]
        except psutil.NoSuchProcess:
            return []
        for p in procs:
            try:
                p.send_signal(signal.SIGKILL)
            except psutil.NoSuchProcess:
                pass
        proc.wait(30)
        return [p.pid for p in procs]

    def launcher(self, *args: str) -> subprocess.Popen:
        """``launch.py train ARGS`` in its own process group (a driver of this cluster)."""
        proc = subprocess.Popen([sys.executable, str(ROOT / "launch.py"), "train", *args,
                                 "--no-dashboard", "--quiet"], cwd=ROOT, env=NODE_ENV, text=True,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
        self.drivers.append(proc)
        return proc

    def shutdown(self) -> None:
        for proc in self.drivers:   # a launcher left by a failed test first
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(30)
        for proc in reversed(self.nodes):
            self.kill(proc)


@pytest.fixture
def cluster():
    c = LoopbackCluster()
    try:
        c.head()
        yield c
    finally:
        c.shutdown()


def records_of(run: Path) -> list[dict]:
    try:
        return json.loads((run / "epochs.json").read_text())
    except FileNotFoundError:
        return []


def state_of(group: Path) -> dict:
    """The group's last epoch state (written atomically), or {} before the first."""
    try:
        return load_state(group / "state" / "state.pt")
    except RunStateError:
        return {}


def wait_for(what: str, ready, proc: subprocess.Popen, timeout: float = 240):
    """Until ``ready()`` is true, while the launcher runs. Waits on the group's state, not on
    the records: a record lands after its evaluation, several epochs late on a slow machine."""
    t0 = time.monotonic()
    while not (got := ready()):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < timeout, f"{what}: not within {timeout} s"
        time.sleep(0.2)
    return got


def test_a_job_survives_the_loss_of_its_worker_node_its_head_and_its_launcher(cluster, tmp_path):
    out, epochs = tmp_path / "job", 24
    cluster.worker(3)
    cluster.wait_for_cpus(3)
    p = cluster.launcher("--address", cluster.address, "--method", "rl-scratch", "--patients", "adult#001",
                 "--preset", "smoke", "--epochs", str(epochs), "--set", "test_every=0",
                 "--collectors", "2", "--evaluators", "1", "--out", str(out), "--reconnect-minutes", "3")
    run, group = out / "adult001" / "restart_0", out / "groups" / "g000"
    lost_at = wait_for("two epochs trained", lambda: (e := state_of(group).get("epoch", 0)) >= 2 and e, p)

    # the node with the learner (and its replay buffer), both collectors and the evaluator
    killed = cluster.kill(cluster.nodes[1])
    assert len(killed) >= 5                # ray start, raylet, agents, the job's actors
    time.sleep(3)                          # lost for a while; then a replacement joins
    cluster.worker(3)
    healed = wait_for("an epoch trained after the rebuild",
                      lambda: (st := state_of(group)).get("recoveries", 0) >= 1 and st["epoch"] >= lost_at + 2
                      and st["epoch"], p)

    # the head goes, its whole process tree (GCS, its raylet); the worker node's raylet and
    # the launcher's driver end when their GCS has been gone 3 s; a new head and a new worker
    # on the same port, and the launcher goes on by itself
    assert healed < epochs - 6, "the job ran too fast to lose its head mid-run"
    cluster.kill(cluster.nodes[0])
    time.sleep(8)
    assert p.poll() is None                # the launcher waits for its cluster
    cluster.head()
    cluster.worker(3)
    wait_for("two epochs trained after the new head",
             lambda: len(records_of(run)) >= healed + 2 and state_of(group)["epoch"] >= healed + 2, p)

    # the launcher dies (the cluster goes on): --resume finishes the job
    os.killpg(p.pid, signal.SIGKILL)
    p.wait(30)
    before = records_of(run)
    p = cluster.launcher("--resume", str(out), "--address", cluster.address)
    stdout, stderr = p.communicate(timeout=300)
    assert p.returncode == 0, stderr[-3000:]

    records = records_of(run)
    assert [r["epoch"] for r in records] == list(range(epochs))      # every epoch once
    assert records[:len(before)] == before                          # nothing written was changed
    updates = [r["updates"] for r in records]
    assert updates == sorted(updates) and updates[0] > 0
    for e in range(epochs):                                          # checkpoints intact
        ckpt = load_checkpoint(run / "checkpoints" / f"epoch_{e:04d}.pt")
        assert ckpt["record"]["epoch"] == e
    assert sorted(f.name for f in (run / "checkpoints").iterdir()) == \
        [f"epoch_{e:04d}.pt" for e in range(epochs)]
    recoveries = state_of(group)["recoveries"]
    assert recoveries >= 1 and records[-1]["recoveries"] == recoveries
    assert all(r["recoveries"] >= 1 for r in records[lost_at + 1:])  # trained after the loss
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"]["adult001 restart_0"]["recoveries"] == recoveries
    assert (out / "adult001" / "summary.json").exists()            # tested after training


def test_a_launcher_gives_up_on_a_cluster_that_does_not_come_back(cluster, tmp_path):
    """The head goes and no cluster comes back within --reconnect-minutes: one line saying
    how to go on, exit 1, the job's state kept (a resume would find it)."""
    out = tmp_path / "job"
    cluster.worker(2)
    cluster.wait_for_cpus(2)
    p = cluster.launcher("--address", cluster.address, "--method", "rl-scratch", "--patients", "adult#001",
                 "--preset", "smoke", "--epochs", "200", "--set", "test_every=0", "--collectors", "1",
                 "--evaluators", "1", "--out", str(out), "--reconnect-minutes", "0.2")
    group = out / "groups" / "g000"
    wait_for("an epoch trained", lambda: state_of(group).get("epoch", 0) >= 1, p)
    cluster.kill(cluster.nodes[0])
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 1, stderr[-3000:]
    assert "waiting up to 0.2 min for a Ray cluster" in stderr
    last = stderr.strip().splitlines()[-1]
    assert last.startswith("error: no Ray cluster at") and f"--resume {out}" in last
    assert "Traceback" not in stderr
    assert state_of(group)["epoch"] >= 1 and len(records_of(out / "adult001" / "restart_0")) >= 1
    assert (out / "job.json").exists() and not (out / ".launcher.lock").read_text()   # lock released


def test_a_job_that_loses_capacity_fits_itself_to_the_node_left(tmp_path):
    """Head with 1 CPU and a worker with 1 CPU; the worker goes after the first checkpoint
    and no node replaces it: the group is rebuilt on fractions of the head's one CPU
    (whichever of its actors were on the worker: the learner's death, or collectors that
    cannot restart, seen as a stall) and all 12 epochs finish there."""
    c = LoopbackCluster()
    try:
        c.head(cpus=1)
        c.worker(1)
        c.wait_for_cpus(2)
        out, epochs = tmp_path / "job", 12
        p = c.launcher("--address", c.address, "--method", "rl-scratch", "--patients", "adult#001",
                       "--preset", "smoke", "--epochs", str(epochs), "--set", "test_every=0",
                       "--collectors", "2", "--evaluators", "1", "--out", str(out),
                       "--stall-seconds", "20", "--wait-minutes", "2")
        run, group = out / "adult001" / "restart_0", out / "groups" / "g000"
        wait_for("the first checkpoint", lambda: state_of(group).get("epoch", 0) >= 1, p)
        c.kill(c.nodes[1])
        stdout, stderr = p.communicate(timeout=600)
        assert p.returncode == 0, stderr[-3000:]
        records = records_of(run)
        assert [r["epoch"] for r in records] == list(range(epochs))
        assert "re-planned to the cluster left" in stderr
        last = records[-1]
        assert last["replans"] >= 1 and last["learner_cpus"] < 1.0 and last["recoveries"] >= 1
        assert state_of(group)["replans"] == last["replans"]
        assert (out / "adult001" / "summary.json").exists()
    finally:
        c.shutdown()
