"""The launcher that outlives its cluster (``workers.supervisor``), without a cluster: what it
does with each way its job can end, the command line of a relaunch, the lock its child runs
under, and a paper stage whose cluster went away (interrupted, not failed). The real head
loss is in tests/test_cluster.py."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import free_port
from glucorl import experiments
from glucorl.jobs import SUPERVISED, ClusterUnreachable, JobError, launcher_lock
from workers import supervisor
from workers.cluster import cluster_endpoint
from workers.supervisor import Supervisor, resume_argv

ROOT = Path(__file__).resolve().parents[1]


def test_a_relaunch_resumes_the_folder_with_the_same_options():
    argv = ["--method", "rl-scratch", "--out", "/r/j", "--address", "h:1", "--quiet"]
    assert resume_argv(argv, Path("/r/j")) == [
        "--method",
        "rl-scratch",
        "--address",
        "h:1",
        "--quiet",
        "--resume",
        "/r/j",
    ]
    assert resume_argv(["--out=/r/j", "--resume", "/r/j"], Path("/r/j")) == ["--resume", "/r/j"]


def test_cluster_addresses_name_the_port_a_launcher_reaches(monkeypatch):
    import workers.cluster

    assert cluster_endpoint("10.0.0.5:6379") == ("10.0.0.5", 6379)
    assert cluster_endpoint("ray://ray-head:10001") == ("ray-head", 10001)
    monkeypatch.setenv("RAY_ADDRESS", "10.0.0.7:6380")  # auto: as Ray finds it
    assert cluster_endpoint("auto") == ("10.0.0.7", 6380)
    monkeypatch.delenv("RAY_ADDRESS")
    monkeypatch.setattr(workers.cluster, "_current_cluster", lambda: None)
    assert cluster_endpoint(None) is None and cluster_endpoint("auto") is None
    with pytest.raises(JobError, match="expected auto or HOST:PORT"):
        cluster_endpoint("ray-head")


class Scripted(Supervisor):
    """A supervisor whose children are scripted: (exit code, status, files written)."""

    def __init__(self, tmp_path: Path, children, reachable=True, comes_back=True):
        super().__init__(
            "train", ["--method", "rl-scratch", "--out", str(tmp_path)], tmp_path, "127.0.0.1:1", 1.0
        )
        self.children, self.argvs, self.waits = list(children), [], 0
        self.reachable, self.comes_back = reachable, comes_back

    def _child(self, argv):
        self.argvs.append(list(argv))
        rc, status, writes = self.children.pop(0)
        if writes:
            f = self.out / f"epoch_{len(self.argvs)}.json"
            f.write_text("{}")
            os.utime(f, (2e9 + len(self.argvs),) * 2)  # newer than anything before
        return rc, status

    def _wait_for_cluster(self):
        self.waits += 1
        return self.comes_back


@pytest.fixture
def reachable(monkeypatch):
    state = {"up": True}
    monkeypatch.setattr(supervisor, "cluster_reachable", lambda address, timeout_s=3.0: state["up"])
    return state


def test_a_job_that_ends_by_itself_is_not_run_again(tmp_path, reachable):
    for end in [
        (0, (0, False), True),
        (1, (1, False), True),
        (2, (2, False), False),
        (130, (130, False), True),
    ]:
        s = Scripted(tmp_path, [end])
        assert s._run() == end[0] and len(s.argvs) == 1 and s.waits == 0


def test_a_lost_cluster_is_waited_for_and_the_job_resumed(tmp_path, reachable, capsys):
    # Ray ends the driver without a word (no status) once its GCS is gone; then a lost
    # Ray Client connection (status "lost"); then the job finishes
    s = Scripted(tmp_path, [(1, None, True), (2, (2, True), True), (0, (0, False), True)])
    reachable["up"] = False
    assert s._run() == 0 and s.waits == 2
    assert s.argvs[0][-2:] == ["--out", str(tmp_path)]
    assert s.argvs[1][-2:] == s.argvs[2][-2:] == ["--resume", str(tmp_path)]
    assert "lost its Ray cluster" in capsys.readouterr().err


def test_a_cluster_that_never_answered_or_does_not_come_back_ends_the_launcher(tmp_path, reachable):
    reachable["up"] = False
    s = Scripted(tmp_path, [(2, (2, True), False)])  # the first launch never joined it
    assert s._run() == 2 and s.waits == 0
    s = Scripted(tmp_path, [(1, None, True)], comes_back=False)
    assert s._run() == 1 and s.waits == 1


def test_a_job_that_keeps_ending_without_progress_is_given_up(tmp_path, reachable, capsys):
    s = Scripted(tmp_path, [(1, None, True)] + [(1, None, False)] * 3)
    assert s._run() == 1 and len(s.argvs) == 4
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("error: the job ended 3 times in a row without writing anything")
    assert f"--resume {tmp_path}" in err


def test_the_supervised_child_runs_under_its_supervisors_lock(tmp_path):
    code = (
        "from glucorl.jobs import launcher_lock\n"
        f"with launcher_lock({str(tmp_path)!r}):\n    print('locked', flush=True)"
    )
    with launcher_lock(tmp_path):

        def run(env):
            return subprocess.run(
                [sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
            )

        child = run(dict(os.environ, **{SUPERVISED: str(tmp_path.resolve())}))
        assert child.returncode == 0 and child.stdout.strip() == "locked"
        other = run(dict(os.environ, **{SUPERVISED: str(tmp_path / "elsewhere")}))
        assert other.returncode != 0 and "in use by another launcher" in other.stderr


def test_a_paper_stage_whose_cluster_went_away_is_interrupted_not_failed(tmp_path):
    from workers.paper import PaperJob

    port = free_port()  # nothing listens there: the cluster is gone
    job = PaperJob(experiments.SCALES["smoke"], tmp_path, None, None, address=f"127.0.0.1:{port}")
    job.state = job._load()
    stage = next(s for s in job.stages if s.kind == "train")

    def lost(stage):
        raise ConnectionError("Ray client has already been disconnected")

    job._stage_train = lost
    with pytest.raises(
        ClusterUnreachable, match=f"lost the Ray cluster at 127.0.0.1:{port} during {stage.name}"
    ):
        job._run_stage(stage)
    st = job.state["stages"][stage.name]
    assert st["status"] == "interrupted" and st["attempts"] == 1 and "error" not in st
    # the same error while the cluster answers is the stage's own failure, retried
    with socket.socket() as server:
        server.bind(("127.0.0.1", port))
        server.listen()
        job._run_stage(stage)
    assert job.state["stages"][stage.name]["status"] == "failed"
