"""A real multi-node Ray cluster on loopback (``ray start --head`` and ``ray start --address``,
each node its own processes): a job that joins it with ``--address`` loses the worker node
that runs every one of its actors (SIGKILL to the node's processes, by their ids), a
replacement node joins, and the job heals itself; then the head goes (its whole process
tree), a new head and worker start on the same port, and the launcher resumes the job by
itself (``workers.supervisor``); then the launcher is killed and ``--resume`` finishes it.
The head runs no work (``--num-cpus=0``, as on a production cluster), so the job's learner,
collectors and evaluator are all on the node that dies."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from glucorl.agents.checkpoints import load as load_checkpoint
from ports import ALLOCATOR, PortBlock, free_port, held
from workers.run import RunStateError, load_state

ROOT = Path(__file__).resolve().parents[1]
RAY = str(Path(sys.executable).parent / "ray")
#: node processes: token auth off (set explicitly), and a lost node noticed within seconds
#: (Ray's default health check takes about 15 s to declare a node dead)
NODE_ENV = dict(
    os.environ,
    RAY_AUTH_MODE="disabled",
    RAY_health_check_period_ms="1000",
    RAY_health_check_timeout_ms="1000",
    RAY_health_check_failure_threshold="3",
    RAY_health_check_initial_delay_ms="1000",
    PYTHONWARNINGS="ignore",
    # a driver (and a raylet) whose GCS is gone ends after 3 s, not Ray's 60
    RAY_gcs_rpc_server_reconnect_timeout_s="3",
)


#: `ray start` of a node, tried this many times (each on a fresh block of ports) while it
#: fails on a port collision
START_ATTEMPTS = 3
#: ports of a node's worker port range (one a worker process or driver: tens on these nodes)
WORKER_PORTS = 40
#: seconds a node has to come up (every server of it listening)
NODE_UP_SECONDS = 60
#: Ray's words for a port someone else has (lower case)
COLLISION_WORDS = (
    "is trying to use a port number",
    "address already in use",
    "failed to bind",
    "failed to start the grpc server",
)
log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class NodePorts:
    """Every port a Ray node opens, given explicitly (Ray picks none: a port Ray picks is
    a kernel ``bind(0)`` that can land on a port another node of this host was handed).
    The head's GCS port is the cluster's (a restarted head takes it again); the ``None``
    fields are the head's only."""

    node_manager: int
    object_manager: int
    dashboard_agent_http: int
    dashboard_agent_grpc: int
    runtime_env_agent: int
    metrics_export: int
    min_worker: int
    max_worker: int
    gcs: int | None = None
    client_server: int | None = None
    dashboard: int | None = None
    #: the head's autoscaler monitor and dashboard process serve metrics on fixed ports
    #: (44217, 44227) unless told otherwise by these environment variables
    autoscaler_metrics: int | None = None
    dashboard_metrics: int | None = None

    @classmethod
    def from_block(cls, block: PortBlock, gcs: int | None = None) -> NodePorts:
        """A worker node's ports from ``block`` or, with ``gcs``, a head's."""
        head = gcs is not None
        fixed = {
            name: block.take()
            for name in (
                "node_manager",
                "object_manager",
                "dashboard_agent_http",
                "dashboard_agent_grpc",
                "runtime_env_agent",
                "metrics_export",
            )
        }
        if head:
            fixed |= {
                name: block.take()
                for name in ("client_server", "dashboard", "autoscaler_metrics", "dashboard_metrics")
            }
        low, high = block.take_range(WORKER_PORTS)
        return cls(**fixed, min_worker=low, max_worker=high, gcs=gcs)

    @property
    def head(self) -> bool:
        return self.gcs is not None

    def flags(self) -> list[str]:
        """The ``ray start`` options that give them."""
        flags = [
            f"--node-manager-port={self.node_manager}",
            f"--object-manager-port={self.object_manager}",
            f"--dashboard-agent-listen-port={self.dashboard_agent_http}",
            f"--dashboard-agent-grpc-port={self.dashboard_agent_grpc}",
            f"--runtime-env-agent-port={self.runtime_env_agent}",
            f"--metrics-export-port={self.metrics_export}",
            f"--min-worker-port={self.min_worker}",
            f"--max-worker-port={self.max_worker}",
        ]
        if self.head:
            flags += [
                f"--port={self.gcs}",
                f"--ray-client-server-port={self.client_server}",
                f"--dashboard-port={self.dashboard}",
            ]
        return flags

    def env(self) -> dict[str, str]:
        """The environment variables that give the rest."""
        if not self.head:
            return {}
        return {
            "AUTOSCALER_METRIC_PORT": str(self.autoscaler_metrics),
            "DASHBOARD_METRIC_PORT": str(self.dashboard_metrics),
        }

    def servers(self) -> dict[str, int]:
        """The ports that listen once the node is up (the dashboard's does not: the heads
        here run none; the two metrics ports are Ray's best effort, not waited for)."""
        names = [
            "node_manager",
            "object_manager",
            "dashboard_agent_http",
            "dashboard_agent_grpc",
            "runtime_env_agent",
            "metrics_export",
        ]
        if self.head:
            names = ["gcs", "client_server", *names]
        return {name: getattr(self, name) for name in names}


def _listeners(ports: set[int]) -> dict[int, set[int | None]]:
    """The processes listening on each of ``ports`` on this host (None: one we may not see)."""
    import psutil

    out: dict[int, set[int | None]] = {}
    for conn in psutil.net_connections("tcp"):
        if conn.status == psutil.CONN_LISTEN and conn.laddr and conn.laddr.port in ports:
            out.setdefault(conn.laddr.port, set()).add(conn.pid)
    return out


def _session(sid: int) -> set[int]:
    """The processes of session ``sid`` (a node's: it starts in a session of its own)."""
    import psutil

    out = set()
    for p in psutil.process_iter():
        try:
            if os.getsid(p.pid) == sid:
                out.add(p.pid)
        except OSError:
            pass
    return out


def collision_in(text: str) -> str | None:
    """The line of a node's output where Ray says a port was taken, if any."""
    for line in text.splitlines():
        if any(w in line.lower() for w in COLLISION_WORDS):
            return line.strip()
    return None


def held_by_others(ports: NodePorts) -> str | None:
    """After a failed start, once its processes are gone: which of its servers' ports another
    process still holds (Ray says so only in the log of the component that failed, e.g. a
    raylet's ``Failed to start the grpc server``, not in ``ray start``'s output)."""
    taken = {name: port for name, port in ports.servers().items() if held(port)}
    if not taken:
        return None
    return f"port {', '.join(f'{n}={p}' for n, p in taken.items())} held by another process"


class LoopbackCluster:
    """Ray nodes on 127.0.0.1, each a ``ray start --block`` process in its own session, with
    its own ports (several raylets share this host): every port from a block of its own
    (``tests/ports.py``: outside the ephemeral range, no other process of this host is
    handed it), and a start that collides on a port all the same (a process that does not
    use the allocator took one) is tried again on a fresh block, the reason logged.

    ``next_ports``: the ports the next start takes before fresh blocks (a test's way to
    force a collision). ``logs``: each start's output, ``node<i>-<role>-try<k>.log``."""

    def __init__(self) -> None:
        self.nodes: list[subprocess.Popen] = []
        self.drivers: list[subprocess.Popen] = []
        self.blocks: list[PortBlock] = []
        self.next_ports: list[NodePorts] = []
        #: (role, try, the reason it was tried again) of each start that collided
        self.collisions: list[tuple[str, int, str]] = []
        self.logs = Path(tempfile.mkdtemp(prefix="loopback-cluster-"))
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        self._had_head = False

    def fresh_ports(self, head: bool) -> NodePorts:
        """A node's ports from a block of its own (the cluster gives it back at shutdown)."""
        block = ALLOCATOR.block()
        self.blocks.append(block)
        return NodePorts.from_block(block, gcs=self.port if head else None)

    def _start(self, role: str, *args: str, timeout: float = NODE_UP_SECONDS) -> subprocess.Popen:
        """``ray start --block ARGS`` (a ``head`` or a ``worker``), once it is up: every
        server of it listening (``NodePorts.servers``), ``Ray runtime started.`` said."""
        for attempt in range(1, START_ATTEMPTS + 1):
            ports = self.next_ports.pop(0) if self.next_ports else self.fresh_ports(role == "head")
            out = self.logs / f"node{len(self.nodes)}-{role}-try{attempt}.log"
            with out.open("w") as f:
                proc = subprocess.Popen(
                    [
                        RAY,
                        "start",
                        "--block",
                        "--node-ip-address=127.0.0.1",
                        "--disable-usage-stats",
                        *ports.flags(),
                        *args,
                    ],
                    env=dict(NODE_ENV, **ports.env()),
                    cwd=ROOT,
                    start_new_session=True,
                    stdout=f,
                    stderr=subprocess.STDOUT,
                    text=True,
                )
            failure = self._wait_up(proc, ports, out, timeout)
            if failure is None:
                self.nodes.append(proc)
                if role == "head":
                    self._had_head = True
                return proc
            self._kill_session(proc)
            text = out.read_text(errors="replace")
            collision = (
                failure if failure.startswith("port ") else collision_in(text) or held_by_others(ports)
            )
            if collision is None:
                raise AssertionError(
                    f"`ray start` ({role}) {failure}; its output ({out.name}):\n{text[-6000:]}"
                )
            reason = (
                f"`ray start` ({role}, try {attempt} of {START_ATTEMPTS}) collided on a port: {collision}"
            )
            self.collisions.append((role, attempt, collision))
            log.warning("%s; trying again on fresh ports", reason)
            print(f"loopback cluster: {reason}; trying again on fresh ports", file=sys.stderr, flush=True)
            if role == "head" and not self._had_head:  # no one knows the address yet: a new one
                self.port = free_port()
                self.address = f"127.0.0.1:{self.port}"
        raise AssertionError(
            f"`ray start` ({role}) collided on a port {START_ATTEMPTS} times in a row, on fresh blocks "
            f"each time: other processes of this host keep taking ports handed to this test (a race "
            f"this test does not control, not a fault of the job): {self.collisions[-START_ATTEMPTS:]}"
        )

    @staticmethod
    def _wait_up(proc: subprocess.Popen, ports: NodePorts, out: Path, timeout: float) -> str | None:
        """None once the node is up, or why it is not: ``port …`` where another process
        listens on one of its ports (it cannot come up: Ray would say so only after its
        own startup timeout), else ``exited N`` or ``not up within …``."""
        servers = ports.servers()
        t0, seen_foreign = time.monotonic(), 0
        while True:
            exited = proc.poll()
            mine = _session(proc.pid)
            listening = _listeners(set(servers.values()))
            foreign = {name: port for name, port in servers.items() if listening.get(port, set()) - mine}
            seen_foreign = seen_foreign + 1 if foreign else 0
            if seen_foreign >= 2:  # twice in a row: not a process of the node just born
                who = {name: sorted(listening[port] - mine, key=str) for name, port in foreign.items()}
                return (
                    f"port {', '.join(f'{n}={p}' for n, p in foreign.items())} already listened on by "
                    f"another process (pid {who})"
                )
            if exited is not None:
                return f"exited {exited}"
            up = all(listening.get(port, set()) & mine for port in servers.values())
            if up and "Ray runtime started." in out.read_text(errors="replace"):
                return None
            if time.monotonic() - t0 > timeout:
                missing = sorted(n for n, p in servers.items() if not listening.get(p, set()) & mine)
                return f"was not up within {timeout:.0f} s (not listening: {missing})"
            time.sleep(0.25)

    @staticmethod
    def _kill_session(proc: subprocess.Popen) -> None:
        """SIGKILL a failed start's processes (its session: ``ray start`` may be gone)."""
        for pid in _session(proc.pid):
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
        proc.wait(30)

    def head(self, cpus: int = 0, *args: str) -> subprocess.Popen:
        """A head on the cluster's GCS port, with no dashboard, once it is up."""
        return self._start("head", "--head", f"--num-cpus={cpus}", "--include-dashboard=false", *args)

    def worker(self, cpus: int, *args: str) -> subprocess.Popen:
        """A worker node of the cluster, once it is up."""
        return self._start("worker", f"--address={self.address}", f"--num-cpus={cpus}", *args)

    def wait_for_cpus(self, cpus: float, timeout: float = 90) -> None:
        """Until the cluster's alive nodes offer ``cpus`` CPUs (asked by a driver of its own)."""
        code = (
            "import ray, sys, time\n"
            f"ray.init(address='{self.address}', logging_level='ERROR')\n"
            f"t0 = time.monotonic()\n"
            f"while ray.cluster_resources().get('CPU', 0) != {cpus}:\n"
            f"    assert time.monotonic() - t0 < {timeout}, ray.cluster_resources()\n"
            "    time.sleep(0.5)\n"
        )
        subprocess.run(
            [sys.executable, "-c", code], env=NODE_ENV, check=True, timeout=timeout + 30, capture_output=True
        )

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
        proc = subprocess.Popen(
            [sys.executable, str(ROOT / "launch.py"), "train", *args, "--no-dashboard", "--quiet"],
            cwd=ROOT,
            env=NODE_ENV,
            text=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            start_new_session=True,
        )
        self.drivers.append(proc)
        return proc

    def shutdown(self) -> None:
        for proc in self.drivers:  # a launcher left by a failed test first
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(30)
        for proc in reversed(self.nodes):
            self.kill(proc)
        for block in self.blocks:
            block.release()
        shutil.rmtree(self.logs, ignore_errors=True)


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


@pytest.mark.ray
@pytest.mark.slow
def test_a_job_survives_the_loss_of_its_worker_node_its_head_and_its_launcher(cluster, tmp_path):
    out, epochs = tmp_path / "job", 24
    cluster.worker(3)
    cluster.wait_for_cpus(3)
    p = cluster.launcher(
        "--address",
        cluster.address,
        "--method",
        "rl-scratch",
        "--patients",
        "adult#001",
        "--preset",
        "smoke",
        "--epochs",
        str(epochs),
        "--set",
        "test_every=0",
        "--collectors",
        "2",
        "--evaluators",
        "1",
        "--out",
        str(out),
        "--reconnect-minutes",
        "3",
    )
    run, group = out / "adult001" / "restart_0", out / "groups" / "g000"
    lost_at = wait_for("two epochs trained", lambda: (e := state_of(group).get("epoch", 0)) >= 2 and e, p)

    # the node with the learner (and its replay buffer), both collectors and the evaluator
    killed = cluster.kill(cluster.nodes[1])
    assert len(killed) >= 5  # ray start, raylet, agents, the job's actors
    time.sleep(3)  # lost for a while; then a replacement joins
    cluster.worker(3)
    healed = wait_for(
        "an epoch trained after the rebuild",
        lambda: (
            (st := state_of(group)).get("recoveries", 0) >= 1 and st["epoch"] >= lost_at + 2 and st["epoch"]
        ),
        p,
    )

    # the head goes, its whole process tree (GCS, its raylet); the worker node's raylet and
    # the launcher's driver end when their GCS has been gone 3 s; a new head and a new worker
    # on the same port, and the launcher goes on by itself
    assert healed < epochs - 6, "the job ran too fast to lose its head mid-run"
    cluster.kill(cluster.nodes[0])
    time.sleep(8)
    assert p.poll() is None  # the launcher waits for its cluster
    cluster.head()
    cluster.worker(3)
    wait_for(
        "two epochs trained after the new head",
        lambda: len(records_of(run)) >= healed + 2 and state_of(group)["epoch"] >= healed + 2,
        p,
    )

    # the launcher dies (the cluster goes on): --resume finishes the job
    os.killpg(p.pid, signal.SIGKILL)
    p.wait(30)
    before = records_of(run)
    p = cluster.launcher("--resume", str(out), "--address", cluster.address)
    stdout, stderr = p.communicate(timeout=300)
    assert p.returncode == 0, stderr[-3000:]

    records = records_of(run)
    assert [r["epoch"] for r in records] == list(range(epochs))  # every epoch once
    assert records[: len(before)] == before  # nothing written was changed
    updates = [r["updates"] for r in records]
    assert updates == sorted(updates) and updates[0] > 0
    for e in range(epochs):  # checkpoints intact
        ckpt = load_checkpoint(run / "checkpoints" / f"epoch_{e:04d}.pt")
        assert ckpt["record"]["epoch"] == e
    assert sorted(f.name for f in (run / "checkpoints").iterdir()) == [
        f"epoch_{e:04d}.pt" for e in range(epochs)
    ]
    recoveries = state_of(group)["recoveries"]
    assert recoveries >= 1 and records[-1]["recoveries"] == recoveries
    assert all(r["recoveries"] >= 1 for r in records[lost_at + 1 :])  # trained after the loss
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"]["adult001 restart_0"]["recoveries"] == recoveries
    assert (out / "adult001" / "summary.json").exists()  # tested after training


@pytest.mark.ray
@pytest.mark.slow
def test_a_launcher_gives_up_on_a_cluster_that_does_not_come_back(cluster, tmp_path):
    """The head goes and no cluster comes back within --reconnect-minutes: one line saying
    how to go on, exit 1, the job's state kept (a resume would find it)."""
    out = tmp_path / "job"
    cluster.worker(2)
    cluster.wait_for_cpus(2)
    p = cluster.launcher(
        "--address",
        cluster.address,
        "--method",
        "rl-scratch",
        "--patients",
        "adult#001",
        "--preset",
        "smoke",
        "--epochs",
        "200",
        "--set",
        "test_every=0",
        "--collectors",
        "1",
        "--evaluators",
        "1",
        "--out",
        str(out),
        "--reconnect-minutes",
        "0.2",
    )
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
    assert (out / "job.json").exists() and not (out / ".launcher.lock").read_text()  # lock released


@pytest.mark.ray
@pytest.mark.slow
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
        p = c.launcher(
            "--address",
            c.address,
            "--method",
            "rl-scratch",
            "--patients",
            "adult#001",
            "--preset",
            "smoke",
            "--epochs",
            str(epochs),
            "--set",
            "test_every=0",
            "--collectors",
            "2",
            "--evaluators",
            "1",
            "--out",
            str(out),
            "--stall-seconds",
            "20",
            "--wait-minutes",
            "2",
        )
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


def test_a_start_that_collides_on_a_port_is_tried_again_on_fresh_ports(caplog):
    """Issue 38's race, forced. The head's first start is handed ports where two of Ray's
    components share a number (the client server and the dashboard agent's http port, as in
    that failure: Ray refuses them), the worker's first start a node manager port this test
    listens on. Each is tried again on a fresh block, the reason logged, and comes up; a start
    that fails otherwise fails at once, with the node's output."""
    c = LoopbackCluster()
    try:
        dup = c.fresh_ports(head=True)
        taken = c.fresh_ports(head=False)
        with socket.socket() as intruder, caplog.at_level(logging.WARNING):
            intruder.bind(("127.0.0.1", taken.node_manager))
            intruder.listen()
            c.next_ports.append(dataclasses.replace(dup, client_server=dup.dashboard_agent_http))
            c.head()
            c.next_ports.append(taken)
            c.worker(1)
        c.wait_for_cpus(1)
        assert [(role, k) for role, k, _ in c.collisions] == [("head", 1), ("worker", 1)], c.collisions
        (_, _, head_why), (_, _, worker_why) = c.collisions
        assert "is trying to use a port number" in head_why and str(dup.dashboard_agent_http) in head_why
        assert f"node_manager={taken.node_manager}" in worker_why and str(os.getpid()) in worker_why
        logged = [r.getMessage() for r in caplog.records if "collided on a port" in r.getMessage()]
        assert len(logged) == 2 and head_why in logged[0] and worker_why in logged[1], logged
        assert "try 1 of 3" in logged[0] and "trying again on fresh ports" in logged[0]

        with pytest.raises(AssertionError, match="No such option"):  # not a collision
            c.worker(1, "--no-such-option")
        assert len(c.collisions) == 2
    finally:
        c.shutdown()


def test_a_collision_is_told_from_another_failure():
    """Ray's words for a port taken (as in issue 38's failure) and, where its output has
    none, a port of the failed node that another process still holds."""
    bug = (
        "ValueError: Ray component dashboard_agent_http is trying to use a port number 37109 that is "
        "used by other components."
    )
    assert collision_in(f"Traceback (most recent call last):\n  ...\n{bug}\n") == bug
    assert collision_in("Exception: The current node timed out during startup.") is None
    block = ALLOCATOR.block()
    try:
        ports = NodePorts.from_block(block)
        assert held_by_others(ports) is None
        with socket.socket() as s:  # bound, not listening: no listener to see, but held
            s.bind(("127.0.0.1", ports.object_manager))
            assert (
                held_by_others(ports) == f"port object_manager={ports.object_manager} held by another process"
            )
    finally:
        block.release()
