"""The Ray layer on a real local Ray (2 CPUs): run groups of collectors, the stacked learner
with its TorchRL replay buffer, and the evaluator pool, end to end; actor deaths; a killed
launcher resuming."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from conftest import run_main
from glucorl import seeds
from glucorl.agents.checkpoints import load as load_checkpoint
from glucorl.agents.config import make_config
from glucorl.jobs import JobError, JobSpec
from workers import job as jobs
from workers.run import collector_first_seeds, load_state, share_rollouts

ROOT = Path(__file__).resolve().parents[1]


def smoke_job(tmp_path: Path, epochs: int, on_epoch=None, **plan_kw) -> jobs.JobResult:
    import ray

    cfg = make_config("smoke", "rl-scratch", epochs=epochs)
    spec = JobSpec(cfg, ["adult#001"], restarts=1)
    # the fault tests hold answers back on purpose, and a loaded machine (make test runs two
    # workers) restarts an actor slowly: the stall watchdog (its own test: test_cluster) stays out
    plan_kw.setdefault("stall_s", 600.0)
    plan = jobs.plan_actors(ray.cluster_resources()["CPU"], collectors=2, evaluators=1, groups=1, **plan_kw)
    return jobs.Job(spec, tmp_path, plan, progress=False, on_epoch=on_epoch).run()


def test_rollouts_split_over_collectors():
    assert (
        share_rollouts(8, 2) == [4, 4]
        and share_rollouts(5, 2) == [3, 2]
        and share_rollouts(3, 3) == [1, 1, 1]
    )


def _logical_cpus(p: jobs.ActorPlan) -> float:
    return (
        p.parallel_groups * (p.resources.learner_cpus + p.collectors * p.resources.collector_cpus)
        + p.evaluators * p.evaluator_cpus
    )


def test_plan_fits_a_two_core_machine_and_scales():
    """A 2-core laptop: the whole shape fits its 2 logical CPUs, and the learner, the one actor
    busy all the time, gets what the others leave (1.25 CPUs) but one thread: a second would
    share a core with the collectors and the evaluator. A big cluster: groups side by side, a
    core per evaluator, light collectors, the learners' whole cores as threads (at most 8)."""
    p = jobs.plan_actors(2, collectors=None, evaluators=None, groups=1)
    assert (p.collectors, p.evaluators, p.parallel_groups) == (2, 1, 1)
    assert _logical_cpus(p) <= 2 + 1e-9 and p.resources.learner_threads == 1
    assert jobs.plan_actors(4, collectors=None, evaluators=None, groups=1).resources.learner_threads == 2
    assert p.resources.learner_cpus > p.resources.collector_cpus
    assert (
        jobs.plan_actors(
            2, collectors=None, evaluators=None, groups=1, learner_threads=2
        ).resources.learner_threads
        == 2
    )
    big = jobs.plan_actors(64, collectors=None, evaluators=None, groups=12)
    assert big.parallel_groups > 1 and big.evaluator_cpus == 1.0
    assert big.resources.collector_cpus == jobs.COLLECTOR_CPUS and _logical_cpus(big) <= 64 + 1e-9
    assert big.resources.learner_threads == min(jobs.MAX_LEARNER_THREADS, int(big.resources.learner_cpus))
    assert big.resources.learner_threads <= (64 - big.evaluators) // big.parallel_groups
    assert big.parallel_groups * (1 + big.collectors) + big.evaluators <= 64
    huge = jobs.plan_actors(256, collectors=None, evaluators=None, groups=1)
    assert huge.resources.learner_threads == jobs.MAX_LEARNER_THREADS


def test_time_left_of_a_minutes_job_fills_the_free_slots_first():
    left = jobs.training_seconds_left
    assert left(600, [100.0], 0, 1) == 500  # one group, 100 s into 600
    assert left(600, [100.0, 550.0], 1, 2) == 650  # the queued one starts at 50 s
    assert left(600, [], 3, 2) == 1200  # waves of 2: 600 + 600
    assert left(600, [700.0], 0, 1) == 0  # over budget: ends at its epoch
    assert left(600, [], 0, 4) == 0


def test_groups_of_a_job():
    cfg = make_config("smoke", "rl-scratch")
    spec = JobSpec(cfg, ["adult#001", "child#001", "adult#002"], restarts=2)
    assert spec.groups() == [spec.runs()] and len(spec.runs()) == 6
    spec.group_size = 4
    assert spec.groups() == [spec.runs()[:4], spec.runs()[4:]]


SMOKE = [
    "train",
    "--method",
    "rl-scratch",
    "--patients",
    "adult#001",
    "--preset",
    "smoke",
    "--epochs",
    "3",
    "--collectors",
    "2",
    "--evaluators",
    "1",
    "--quiet",
]


@pytest.fixture(scope="module")
def smoke_cli_job(ray_local, tmp_path_factory):
    """``launch.py train`` of a smoke job on the local Ray (2 CPUs), in-process."""
    import contextlib
    import io

    from glucorl.cli import main

    out = tmp_path_factory.mktemp("job")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(SMOKE + ["--out", str(out)])
    return out, rc, buf.getvalue()


def test_smoke_training_end_to_end(smoke_cli_job):
    """2 collector actors, the stacked learner with its buffer and 1 evaluator: checkpoints,
    records, the per-patient test summary with the baselines, TensorBoard logs."""
    tmp_path, rc, stdout = smoke_cli_job
    assert rc == 0 and "adult#001: median test risk rl-scratch" in stdout
    assert "2 collectors per group, 1 evaluators" in stdout
    run = tmp_path / "adult001" / "restart_0"
    group = tmp_path / "groups" / "g000"
    records = json.loads((run / "epochs.json").read_text())
    assert [r["epoch"] for r in records] == [0, 1, 2]
    cfg = make_config("smoke", "rl-scratch")
    for r in records:  # validation and per-checkpoint test figures came back from the pool
        assert {
            "val_risk",
            "val_min_bg",
            "val_steps",
            "val_reward",
            "test_risk",
            "test_fail_rate",
            "train_return",
        } <= set(r)
    # the learner kept to utd updates per transition after the random frames, within one
    # collector call per collector and the learn calls under way
    last = records[-1]
    st = load_state(group / "state" / "state.pt")
    owed = cfg.utd * (last["frames"] - st["learn_from"])
    assert abs(owed - last["updates"]) <= cfg.utd * 2 * cfg.collect_frames + 2 * cfg.learn_chunk
    assert last["updates"] > 0 and last["group_size"] == 1
    ck = load_checkpoint(run / "checkpoints" / "epoch_0002.pt")
    assert ck["patient"] == "adult#001" and ck["record"]["epoch"] == 2
    assert ck["log_alpha"] == st["learner"]["sac"]["log_alpha"][0].item()  # the run's α then
    summary = json.loads((tmp_path / "adult001" / "summary.json").read_text())
    assert set(summary["methods"]) == {"rl-scratch", "pid", "bb"}
    assert summary["methods"]["pid"]["n_rollouts"] == cfg.test_rollouts
    assert json.loads((tmp_path / "summary.json").read_text())["patients"]["adult#001"]
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))
    sel = json.loads((tmp_path / "adult001" / "selection.json").read_text())
    assert set(sel["compared"]) == {"last_epoch", "lowest_risk", "lowest_risk_min_bg_30"}
    # every transition in the buffer shards came from the train seed pool via the collectors
    shards = sorted((group / "state").glob("buffer_*.pt"))
    data = torch.cat([torch.load(s, weights_only=False) for s in shards])
    assert data.shape[0] == sum(st["shard_rows"].values()) == st["learner"]["write_count"]
    assert data.shape[0] == st["frames"]  # the snapshot's transitions, no more, no fewer
    assert data.shape[1] == 1 and data["observation"].shape[2:] == cfg.env.obs_shape
    assert torch.isfinite(data["reward"]).all() and "next_step" in data.keys()
    cursors = [c[0] for c in st["seed_cursors"]]
    assert all(seeds.pool_of(seeds.pool_seed("train", cfg.seed_base, c)) == "train" for c in cursors)
    # the two collectors' ranges are disjoint: each cursor within its own range (on a loaded
    # machine the second collector may start after the first has collected every epoch)
    firsts = collector_first_seeds(0, 2)
    assert firsts[1] == seeds.BLOCK // 2
    assert firsts[0] <= cursors[0] < firsts[1] <= cursors[1]
    assert st["collector_restarts"] == 0
    assert json.loads((tmp_path / "job.json").read_text())["request"]["patients"] == ["adult#001"]


def _cli(args, capsys):
    """(exit code, stderr, seconds) of launch.py's main() in-process."""
    t0 = time.monotonic()
    rc, _, err = run_main(args, capsys)
    return rc, err, time.monotonic() - t0


def test_ray_client_initialization_failure_is_tried_again(monkeypatch):
    """A busy head's Ray Client server can fail to start a client's server ("Initialization
    failure from server"): connect() tries ray:// twice more before it gives up."""
    import socket

    import ray

    calls = []

    def init(**kw):
        calls.append(kw["address"])
        if len(calls) < 3:
            raise ConnectionAbortedError("Initialization failure from server:\nTraceback ...")
        return type("Ctx", (), {"dashboard_url": None})()

    monkeypatch.setattr(ray, "init", init)
    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "cluster_resources", lambda: {"CPU": 3.0})
    monkeypatch.setattr(jobs.time, "sleep", lambda s: None)
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        address = f"ray://127.0.0.1:{server.getsockname()[1]}"
        assert jobs.connect(address)["cpus"] == 3.0 and len(calls) == 3

    def always(**kw):
        calls.append(kw["address"])
        raise ConnectionAbortedError("Initialization failure from server:")

    calls.clear()
    monkeypatch.setattr(ray, "init", always)
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        with pytest.raises(JobError, match="Initialization failure"):  # 3 failures: the job's
            jobs.connect(f"ray://127.0.0.1:{server.getsockname()[1]}")
    assert len(calls) == 3


@pytest.mark.parametrize(
    "address, message",
    [
        ("127.0.0.1:9", "cannot reach a Ray cluster at 127.0.0.1:9"),
        ("no-such-host.invalid:6379", "cannot reach a Ray cluster at no-such-host.invalid:6379"),
        ("nonsense", "expected auto or HOST:PORT"),
    ],
)
def test_unreachable_address_fails_within_seconds(tmp_path, capsys, address, message):
    rc, err, seconds = _cli(SMOKE + ["--address", address, "--out", str(tmp_path / "j")], capsys)
    assert rc == 2 and message in err and err.startswith("error: ")
    assert seconds < 10 and not (tmp_path / "j").exists()


def test_resume_refuses_another_job(smoke_cli_job, tmp_path, capsys):
    out = smoke_cli_job[0]
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    rc, err, _ = _cli(["train", "--resume", str(out), "--epochs", "5"], capsys)
    assert rc == 2 and "--epochs 5 (saved: 3)" in err
    rc, err, _ = _cli(["train", "--resume", str(out), "--method", "rl-ma"], capsys)
    assert rc == 2 and "another job" in err
    # a job.json whose config differs from what its request builds today (edited, or made by
    # another version of the presets)
    tampered = tmp_path / "tampered"
    tampered.mkdir()
    job = json.loads((out / "job.json").read_text())
    job["config"]["utd"] = 7.0
    (tampered / "job.json").write_text(json.dumps(job))
    rc, err, _ = _cli(["train", "--resume", str(tampered)], capsys)
    assert rc == 2 and "config.utd: 7.0 (saved) vs 0.25" in err
    rc, err, _ = _cli(["train", "--resume", str(tmp_path / "empty")], capsys)
    assert rc == 2 and "no job.json" in err
    rc, err, _ = _cli(SMOKE + ["--out", str(out)], capsys)  # a fresh job over a job folder
    assert rc == 2 and "already holds a training job" in err
    after = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before  # refusing wrote nothing


def test_resume_after_training_is_done_trains_no_more(smoke_cli_job, tmp_path, capsys):
    """A job whose training ended (killed during its final test, or finished): resume runs
    the final test of the patients without a summary and trains nothing."""
    import shutil

    out = tmp_path / "done"
    shutil.copytree(smoke_cli_job[0], out)
    (out / "adult001" / "summary.json").unlink()
    records = (out / "adult001" / "restart_0" / "epochs.json").read_bytes()
    rc, err, _ = _cli(["train", "--resume", str(out), "--quiet"], capsys)
    assert rc == 0, err
    assert (out / "adult001" / "summary.json").exists()
    assert (out / "adult001" / "restart_0" / "epochs.json").read_bytes() == records


@pytest.mark.parametrize(
    "name, message",
    [
        ("groups/g000/state/state.pt", "is corrupt"),
        ("adult001/restart_0/epochs.json", "is unreadable"),
        ("groups/g000/state/buffer_0000.pt", "is corrupt"),
    ],
)
def test_a_truncated_file_on_resume_is_refused_in_one_line_and_kept(
    smoke_cli_job, tmp_path, capsys, name, message
):
    """A truncated copy (power loss, a killed cp) of the group's state, a run's records or a
    buffer shard: one ``error:`` line naming the file, exit 2, the file as it was (never read
    as a shorter run or a smaller buffer)."""
    import shutil

    from glucorl.agents.checkpoints import atomic_torch_save

    out = tmp_path / "copy"
    shutil.copytree(smoke_cli_job[0], out)
    (out / "adult001" / "summary.json").unlink()
    state = out / "groups" / "g000" / "state" / "state.pt"
    # as if killed before its last epoch: training goes on, so the shards are read back
    atomic_torch_save(state, load_state(state) | {"training_done": False, "epoch": 2})
    f = out / name
    half = f.read_bytes()[: f.stat().st_size // 2]
    f.write_bytes(half)
    rc, err, _ = _cli(["train", "--resume", str(out)], capsys)
    assert rc == 2 and message in err and str(f) in err and f.read_bytes() == half
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize(
    "setting, message",
    [
        ("bogus=1", "unknown setting(s) ['bogus']"),
        ("env.nope=1", "env: unknown setting(s) ['nope']"),
        ("utd", "expected KEY=VALUE"),
        ("utd=abc", "invalid utd='abc'; valid: a number >= 0"),
        ("utd=-1", "invalid utd=-1; valid: a number >= 0"),
        ("batch_size=0", "invalid batch_size=0; valid: an integer >= 1"),
        ("batch_size=12.5", "invalid batch_size=12.5"),
        ("batch_size=100000", "larger than buffer_size"),
        ("n_envs=-2", "invalid n_envs=-2"),
        ("val_days=0", "invalid val_days=0"),
        ("test_days=nan", "invalid test_days='nan'"),
        ("test_every=true", "invalid test_every=True"),
        ("minutes=-1", "invalid minutes=-1"),
        ("--device tpu", "invalid device 'tpu'"),
        ("env=3", "settings of env are set one by one"),
        ("env.episode_days=0", "env: invalid episode_days=0"),
        ("env.episode_days=0.001", "shorter than one 5-minute control step"),
        ("env.reward_scale=-1", "env: invalid reward_scale=-1"),
        ("env.residual_basal=1", "env: invalid residual_basal=1; valid: true or false"),
        ("env.warmup=cold", "env: invalid warmup='cold'"),
        ("env.sim.sensor=libre", "env: sim: unknown sensor 'libre'"),
        ("env.sim.meals=lots", "env: sim: invalid meals='lots'"),
        ("net.hidden=0", "net: invalid hidden=0"),
        ("net.kind=lstm", "net: unknown network kind 'lstm'"),
        ("sac.gamma=x", "sac: invalid gamma='x'"),
        ("sac.tau=2", "sac: invalid tau=2"),
    ],
)
def test_wrong_config_key_or_value_is_refused(tmp_path, capsys, setting, message):
    """Refused when the config is built: one error line, exit 2, nothing written."""
    extra = setting.split() if setting.startswith("--") else ["--set", setting]
    rc, err, _ = _cli(SMOKE + extra + ["--out", str(tmp_path / "j")], capsys)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], err
    assert not (tmp_path / "j").exists()


def test_integral_floats_are_integers_for_integer_settings():
    cfg = make_config("smoke", "rl-scratch", buffer_size=1e4, epochs=3.0)
    assert cfg.buffer_size == 10_000 and isinstance(cfg.buffer_size, int) and cfg.epochs == 3


def wait_until_alive(actor, timeout: float = 120) -> None:
    import ray
    from ray.exceptions import GetTimeoutError, RayActorError

    t0 = time.monotonic()
    while True:
        try:
            ray.get(actor.__ray_ready__.remote(), timeout=10)
            return
        except (RayActorError, GetTimeoutError):
            assert time.monotonic() - t0 < timeout, "the actor did not come back"
            time.sleep(0.5)


def kill_a_collector(monkeypatch, settled, restarts: bool) -> dict:
    """SIGKILL a collector from the driver's own callbacks, while training, once every
    collector has answered (an epoch's record comes back only after its evaluation: on a slow
    machine, when training is over). Until ``settled(driver)``, the other collectors' answers
    are put back on the loop (a timer) instead of being taken, so training waits for what
    becomes of the killed one (Ray's restart, the driver's 1 s retry, its answer) on a fast
    machine as on a slow one. With ``restarts``, the driver first waits for Ray to have the
    actor back (a restart, a new process importing torch, takes seconds).
    Returns ``{"c": index, "pid": pid}`` of the killed one."""
    from workers.run import GroupDriver

    killed: dict = {}
    collected = GroupDriver._collected

    def _collected(driver, c, ref, data):
        c0 = killed.get("c")
        if c0 is not None and c != c0 and not settled(driver):
            driver.loop.later(0.1, lambda: _collected(driver, c, ref, data))
            return
        collected(driver, c, ref, data)
        pids = driver.health.pids
        if not killed and len(pids) == driver.n_collectors:
            killed["c"], killed["pid"] = c, pids[c]
            os.kill(pids[c], signal.SIGKILL)
            if restarts:
                wait_until_alive(driver.collectors[c])

    monkeypatch.setattr(GroupDriver, "_collected", _collected)
    return killed


def kill_the_learner_after(monkeypatch, epoch: int, when=lambda driver: True) -> list[int]:
    """SIGKILL a group's learner (with its replay buffer), once, when the state of ``epoch``
    or a later one is written and ``when(driver)``. Returns the killed pid."""
    import ray

    from workers.run import GroupDriver

    killed: list[int] = []
    snapshot = GroupDriver._snapshot

    def _snapshot(driver, ref):
        snapshot(driver, ref)
        if driver.epoch > epoch and driver.learner is not None and not killed and when(driver):
            killed.append(ray.get(driver.learner.pid.remote()))
            os.kill(killed[-1], signal.SIGKILL)

    monkeypatch.setattr(GroupDriver, "_snapshot", _snapshot)
    return killed


def kill_the_rebuilt_learner_in_its_refill(monkeypatch) -> list[int]:
    """SIGKILL the learner of a group's first rebuild, once, while its buffer is refilled
    from the shards (before the first shard goes in). Returns the killed pid."""
    import ray

    from workers.run import GroupDriver

    killed: list[int] = []
    refill = GroupDriver._refill

    def _refill(driver):
        if driver.recoveries == 1 and not killed:
            assert driver.shard_rows, "no shard to refill from: the kill would not be in the refill"
            killed.append(ray.get(driver.learner.pid.remote()))
            os.kill(killed[-1], signal.SIGKILL)
        refill(driver)

    monkeypatch.setattr(GroupDriver, "_refill", _refill)
    return killed


@pytest.mark.slow
def test_killed_collector_evaluator_and_learner_come_back_and_training_goes_on(
    ray_local, tmp_path, monkeypatch
):
    killed = kill_a_collector(monkeypatch, lambda d: d.collector_restarts > 0, restarts=True)
    # the learner after the collector's restart is counted (a rebuild starts new collectors),
    # then the new learner while it refills its buffer: a second rebuild
    learners = kill_the_learner_after(monkeypatch, epoch=2, when=lambda d: d.collector_restarts > 0)
    rebuilt = kill_the_rebuilt_learner_in_its_refill(monkeypatch)

    def on_epoch(driver, k, record):
        if record["epoch"] == 1:  # the evaluator: epochs 2.. are evaluated after it is back
            killed["evaluator"] = driver.pool.health.pids[0]
            os.kill(driver.pool.health.pids[0], signal.SIGKILL)
            wait_until_alive(driver.pool.actors[0])

    res = smoke_job(tmp_path, epochs=8, on_epoch=on_epoch)
    (d,) = res.groups
    records = d.records[0]
    assert [r["epoch"] for r in records] == list(range(8))  # each epoch's record once
    # the killed process answers no more (the pids are those seen since the last rebuild: a
    # collector that has not answered since is not in them)
    assert d.collector_restarts == 1 and killed["pid"] not in d.health.pids.values()
    assert records[-1]["collector_restarts"] == 1
    assert d.pool.health.pids[0] != killed["evaluator"]
    # the learner: rebuilt in the job from the last epoch's state, the epoch under way redone;
    # the rebuilt one killed in its refill: rebuilt again
    assert len(learners) == len(rebuilt) == 1 and learners != rebuilt
    assert d.recoveries == res.recoveries == 2 and not res.failed
    rec = [r["recoveries"] for r in records]
    assert rec[:3] == [0, 0, 0] and rec[-1] == 2 and rec == sorted(rec)
    assert all(a["updates"] < b["updates"] for a, b in zip(records, records[1:]))
    run = tmp_path / "adult001" / "restart_0"
    for e in range(8):
        assert load_checkpoint(run / "checkpoints" / f"epoch_{e:04d}.pt")["record"]["epoch"] == e
    assert load_state(tmp_path / "groups" / "g000" / "state" / "state.pt")["recoveries"] == 2
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["runs"]["adult001 restart_0"] == {"epochs": 8, "collector_restarts": 1, "recoveries": 2}
    assert (tmp_path / "adult001" / "summary.json").exists()


@pytest.mark.slow
def test_a_group_out_of_recoveries_fails_and_the_job_goes_on(ray_local, tmp_path, monkeypatch):
    import ray

    learners = kill_the_learner_after(monkeypatch, epoch=0)
    cfg = make_config("smoke", "rl-scratch", epochs=3)
    spec = JobSpec(cfg, ["adult#001", "child#001"], restarts=1, group_size=1)
    plan = jobs.plan_actors(
        ray.cluster_resources()["CPU"],
        collectors=1,
        evaluators=1,
        groups=2,
        parallel_groups=1,
        max_recoveries=0,
    )
    res = jobs.Job(spec, tmp_path, plan, progress=False, logger="none").run()
    assert len(learners) == 1 and res.recoveries == 1
    assert len(res.failed) == 1 and "adult#001" in res.failed[0] and "max_recoveries=0" in res.failed[0]
    assert not (tmp_path / "adult001" / "summary.json").exists()  # stopped: no test results
    assert not load_state(tmp_path / "groups" / "g000" / "state" / "state.pt")["training_done"]
    child = json.loads((tmp_path / "child001" / "restart_0" / "epochs.json").read_text())
    assert [r["epoch"] for r in child] == [0, 1, 2] and (tmp_path / "child001" / "summary.json").exists()


def test_a_collector_out_of_restarts_is_dropped_and_the_others_go_on(ray_local, tmp_path, monkeypatch):
    import dataclasses

    import ray

    killed = kill_a_collector(monkeypatch, lambda d: killed["c"] not in d.health.alive, restarts=False)
    cfg = make_config("smoke", "rl-scratch", epochs=10)
    spec = JobSpec(cfg, ["adult#001"], restarts=1)
    plan = jobs.plan_actors(ray.cluster_resources()["CPU"], collectors=2, evaluators=1, groups=1)
    plan = dataclasses.replace(plan, resources=dataclasses.replace(plan.resources, max_restarts=0))
    res = jobs.Job(spec, tmp_path, plan, progress=False, logger="none").run()
    (d,) = res.groups
    assert [r["epoch"] for r in d.records[0]] == list(range(10))
    assert d.health.alive == {1 - killed["c"]} and d.collector_restarts == 0


def _launcher(out: Path, *args: str) -> subprocess.Popen:
    """``launch.py train ARGS`` in its own process group (with its own embedded Ray)."""
    env = dict(os.environ, RAY_AUTH_MODE="disabled", PYTHONWARNINGS="ignore")
    # SIGINT at its default, as for a launcher started from a terminal: a pytest-xdist worker
    # ignores SIGINT, a child inherits that, and Python then installs no KeyboardInterrupt
    return subprocess.Popen(
        [sys.executable, str(ROOT / "launch.py"), "train", *args, "--no-dashboard", "--quiet"],
        cwd=ROOT,
        env=env,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )


def _wait_for_records(run: Path, n: int, proc: subprocess.Popen, timeout: float = 240) -> None:
    """Until the run's ``epochs.json`` holds ``n`` records (an epoch's record lands once its
    evaluation is back, after its state: on a slow machine, several epochs later)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        assert proc.poll() is None, proc.communicate()
        try:
            if len(json.loads((run / "epochs.json").read_text())) >= n:
                return
        except FileNotFoundError:
            pass
        time.sleep(0.2)
    raise AssertionError(f"no {n} records within {timeout} s")


@pytest.mark.ray
@pytest.mark.slow
def test_killed_launcher_resumes_with_the_same_epochs_and_no_lost_records(tmp_path):
    """SIGKILL the launcher and its embedded Ray, resume; Ctrl-C (SIGINT to the process
    group) that run, resume; ``docker stop`` (SIGTERM to the launcher alone, once its Ray
    runs) that one, resume again: the run ends with every epoch's record and checkpoint."""
    out = tmp_path / "job"
    epochs = 12  # on a loaded machine records lag training by the evaluations: room for the signals
    p = _launcher(
        out,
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
        "--set",
        "buffer_size=200",
        "--out",
        str(out),
    )
    run = out / "adult001" / "restart_0"
    _wait_for_records(run, 2, p)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait(30)
    records_before = json.loads((run / "epochs.json").read_text())

    p = _launcher(out, "--resume", str(out))
    _wait_for_records(run, 4, p)
    os.killpg(p.pid, signal.SIGINT)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 130, stderr[-2000:]
    assert "--resume" in stderr

    p = _launcher(out, "--resume", str(out))
    _wait_for_records(run, 6, p)
    p.send_signal(signal.SIGTERM)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 130 and "interrupted" in stderr and "--resume" in stderr, stderr[-2000:]
    assert "SIGTERM received" not in stderr  # Ray's own handler did not end it

    p = _launcher(out, "--resume", str(out))
    stdout, stderr = p.communicate(timeout=300)
    assert p.returncode == 0, stderr[-3000:]
    records = json.loads((run / "epochs.json").read_text())
    assert [r["epoch"] for r in records] == list(range(epochs))
    assert records[: len(records_before)] == records_before  # nothing written was lost or changed
    assert sorted(c.name for c in (run / "checkpoints").glob("*.pt")) == [
        f"epoch_{e:04d}.pt" for e in range(epochs)
    ]
    frames = [r["frames"] for r in records]
    assert frames == sorted(frames) and len(set(frames)) == epochs  # counters went on, not over
    updates = [r["updates"] for r in records]
    assert updates == sorted(updates)
    assert (out / "adult001" / "summary.json").exists()
    assert "adult#001: median test risk" in stdout
    # the buffer's shards: those older than the newest 200 transitions were deleted; the
    # kept ones (what a resume refills the buffer from) are exactly those the state lists
    group = out / "groups" / "g000"
    st = load_state(group / "state" / "state.pt")
    kept = sorted(group.glob("state/buffer_*.pt"))
    assert [int(f.stem.split("_")[1]) for f in kept] == sorted(st["shard_rows"])
    sizes = [torch.load(f, weights_only=False).shape[0] for f in kept]
    assert sizes == [st["shard_rows"][i] for i in sorted(st["shard_rows"])]
    assert sum(sizes) >= 200 and sum(sizes) - sizes[0] < 200 and st["shards"] > len(kept)


def test_two_patients_with_two_restarts_in_groups(ray_local, tmp_path):
    """Four runs in two groups of two, side by side (parallel_groups=2) sharing the evaluator
    pool; restart r trains and is evaluated on seed base r; per patient the best restart is
    selected and tested; the job's report lists both patients."""
    import ray

    cfg = make_config("smoke", "rl-scratch", epochs=2, test_every=0)
    spec = JobSpec(cfg, ["adult#001", "child#001"], restarts=2, group_size=2)
    plan = jobs.plan_actors(
        ray.cluster_resources()["CPU"], collectors=1, evaluators=1, groups=2, parallel_groups=2
    )
    assert plan.parallel_groups == 2 and plan.resources.collector_cpus < 0.5
    res = jobs.Job(spec, tmp_path, plan, progress=False, logger="none").run()
    assert [[(r.patient, r.restart) for r in d.runs] for d in res.groups] == [
        [("adult#001", 0), ("adult#001", 1)],
        [("child#001", 0), ("child#001", 1)],
    ]
    for d in res.groups:  # each run's collectors took seeds of its own base
        st = load_state(d.folder.state)
        assert [json.loads(r.folder.config.read_text())["seed_base"] for r in d.runs] == [0, 1]
        assert len(st["seed_cursors"][0]) == 2
    for slug, patient in (("adult001", "adult#001"), ("child001", "child#001")):
        sel = json.loads((tmp_path / slug / "selection.json").read_text())
        recs = [json.loads((tmp_path / slug / f"restart_{r}" / "epochs.json").read_text()) for r in (0, 1)]
        assert all(len(r) == 2 for r in recs)
        assert "test_risk" not in recs[0][0]  # test_every=0: only the selected policy is tested
        best = min(
            (r for rs in recs for r in rs if not r["val_terminated"] and r["val_min_bg"] >= 30),
            key=lambda r: r["val_risk"],
        )
        screened = sel["screen"]["candidates"]  # the smoke preset screens: the rule's pick first
        assert (
            screened[0]["val_risk"]
            == best["val_risk"]
            == sel["compared"]["lowest_risk_min_bg_30"]["val_risk"]
            or sel["restart"] != screened[0]["restart"]
        )
        passed = [c for c in screened if c["passed"]]
        pick = passed[0] if passed else screened[0]
        assert sel["safe"] == bool(passed) and (sel["restart"], sel["epoch"]) == (
            pick["restart"],
            pick["epoch"],
        )
        assert sel["record"]["val_risk"] == pick["val_risk"]
        summary = json.loads((tmp_path / slug / "summary.json").read_text())
        assert summary["settings"]["patient"] == patient
        assert summary["settings"]["seed_base"] == sel["restart"]
        first = seeds.seed_for_test(
            sel["restart"], 0
        )  # the selected restart's test seeds, PID and BB on them too
        rows = (tmp_path / slug / "rollouts.csv").read_text().splitlines()[1:]
        assert {int(r.split(",")[2]) for r in rows} == set(range(first, first + cfg.test_rollouts))
    report = (tmp_path / "report.md").read_text()
    assert "adult#001" in report and "child#001" in report
    # restarts differ (their networks start from different seeds)
    w0 = load_checkpoint(tmp_path / "adult001" / "restart_0" / "checkpoints" / "epoch_0000.pt")["actor"]
    w1 = load_checkpoint(tmp_path / "adult001" / "restart_1" / "checkpoints" / "epoch_0000.pt")["actor"]
    assert any(not torch.equal(w0[k], w1[k]) for k in w0)


def test_a_patient_whose_every_candidate_fails_the_screen_is_marked_unsafe_end_to_end(
    ray_local, tmp_path, capsys
):
    """RL-Trans from a crafted source that always gives 11 × basal (a = 1 of the smoke
    preset's residual map), one epoch and no update in it (the authors' warm start): the only
    candidate is the source, which a one-day screen sees below 30 mg/dL. It is tested anyway
    and marked unsafe in selection.json, the patient's and the job's summary, report.md and
    the printed table."""
    from glucorl.agents import checkpoints, stacked
    from test_selection import crafted_weights

    cfg = make_config("smoke", "rl-scratch")
    w = crafted_weights(cfg, [1.0])
    params, stats = stacked.init_params(cfg.net, cfg.env.obs_shape, [0])
    params["actor"] = w["params"]
    source = tmp_path / "overdose.pt"
    rec = {"epoch": 0, "val_risk": 1.0}
    torch.save(checkpoints.per_run(params, stats, cfg, ["adult#001"], [rec], torch.zeros(1))[0], source)
    out = tmp_path / "job"
    rc, stdout, err = run_main(
        [
            "train",
            "--method",
            "rl-trans",
            "--patients",
            "adult#002",
            "--preset",
            "smoke",
            "--source-checkpoint",
            str(source),
            "--collectors",
            "1",
            "--evaluators",
            "1",
            "--epochs",
            "1",
            "--set",
            "test_every=0",
            "--set",
            "screen_days=1",
            "--quiet",
            "--out",
            str(out),
        ],
        capsys,
    )
    assert rc == 0, err
    assert "adult#002: UNSAFE (no checkpoint passed the safety screen) median test risk" in stdout
    sel = json.loads((out / "adult002" / "selection.json").read_text())
    assert sel["safe"] is False and "UNSAFE" in sel["rule"] and sel["epoch"] == 0
    (cand,) = sel["screen"]["candidates"]
    assert not cand["passed"] and cand["min_bg"] < 30 and cand["rollouts"] == cfg.screen_rollouts
    patient = json.loads((out / "adult002" / "summary.json").read_text())
    assert patient["settings"]["selection"]["safe"] is False
    assert json.loads((out / "summary.json").read_text())["unsafe"] == ["adult#002"]
    assert "adult#002 (UNSAFE)" in (out / "report.md").read_text()


def test_rl_trans_starts_from_the_source_without_random_frames(smoke_cli_job, tmp_path, capsys):
    """RL-Trans as the authors' warm start (protocol §6): every run starts from the source's
    networks, collects with them (random frames are refused) and makes no update before one
    epoch of its own transitions: epoch 0's checkpoint is the source and its record has 0
    updates; learning starts at that epoch's frames and goes on at utd per frame."""
    source = smoke_cli_job[0] / "adult001" / "restart_0" / "checkpoints" / "epoch_0002.pt"
    common = [
        "train",
        "--method",
        "rl-trans",
        "--patients",
        "adult#002,child#001",
        "--preset",
        "smoke",
        "--source-checkpoint",
        str(source),
        "--collectors",
        "1",
        "--evaluators",
        "1",
        "--quiet",
        "--set",
        "test_every=0",
    ]
    rc, err, _ = _cli(common + ["--epochs", "1", "--set", "utd=0", "--out", str(tmp_path / "frozen")], capsys)
    assert rc == 0, err
    src = load_checkpoint(source)
    for slug in ("adult002", "child001"):
        ck = load_checkpoint(tmp_path / "frozen" / slug / "restart_0" / "checkpoints" / "epoch_0000.pt")
        assert all(torch.equal(ck[n][k], src[n][k]) for n in ("actor", "qvalue", "value") for k in src[n])
    rc, err, _ = _cli(
        common + ["--epochs", "1", "--set", "random_frames=8", "--out", str(tmp_path / "r")], capsys
    )
    assert rc == 2 and "invalid random_frames=8 for rl-trans" in err
    rc, err, _ = _cli(common + ["--epochs", "2", "--out", str(tmp_path / "learns")], capsys)
    assert rc == 0, err
    cfg = make_config("smoke", "rl-trans")
    assert cfg.random_frames == 0 and cfg.learn_after == cfg.epoch_frames
    st = load_state(tmp_path / "learns" / "groups" / "g000" / "state" / "state.pt")
    for slug in ("adult002", "child001"):
        recs = json.loads((tmp_path / "learns" / slug / "restart_0" / "epochs.json").read_text())
        first, last = recs
        assert (
            first["updates"] == 0
            and cfg.epoch_frames <= first["frames"] < cfg.epoch_frames + cfg.collect_frames
        )
        assert st["learn_from"] == first["frames"]  # the first update came after epoch 0's frames
        assert last["updates"] > 0
        ck = load_checkpoint(tmp_path / "learns" / slug / "restart_0" / "checkpoints" / "epoch_0000.pt")
        assert all(torch.equal(ck[n][k], src[n][k]) for n in ("actor", "qvalue", "value") for k in src[n])


def test_an_updates_budget_ends_training_at_the_first_epoch_end_past_it(ray_local, tmp_path, capsys):
    """``updates``: the learner stops at the budget, and training at the first epoch end where
    every run has done it (long before ``epochs``); validation on a new seed every epoch
    (``val_seeds=per-epoch``) on the way."""
    cfg = make_config("smoke", "rl-scratch", updates=20)
    rc, err, _ = _cli(
        [
            "train",
            "--method",
            "rl-scratch",
            "--patients",
            "adult#001,child#001",
            "--preset",
            "smoke",
            "--epochs",
            "50",
            "--collectors",
            "1",
            "--evaluators",
            "1",
            "--quiet",
            "--updates",
            "20",
            "--set",
            "val_seeds=per-epoch",
            "--set",
            "test_every=0",
            "--out",
            str(tmp_path),
        ],
        capsys,
    )
    assert rc == 0, err
    for slug in ("adult001", "child001"):
        recs = json.loads((tmp_path / slug / "restart_0" / "epochs.json").read_text())
        assert recs[-1]["updates"] == cfg.updates and all(r["updates"] < cfg.updates for r in recs[:-1])
        assert len(recs) <= cfg.budget.planned()[0] + 1 < 50
    assert json.loads((tmp_path / "job.json").read_text())["config"]["val_seeds"] == "per-epoch"


def test_oracle_with_batchnorm_collects_with_one_rollout_per_collector(ray_local, tmp_path):
    """Oracle with the BatchNorm option (``net.batch_norm``; no preset has it) acts in eval
    mode when collecting, so one rollout per collector works once the random frames end."""
    import ray

    cfg = make_config("smoke", "oracle", epochs=2, n_envs=1, test_every=0, **{"net.batch_norm": True})
    assert cfg.net.batch_norm
    spec = JobSpec(cfg, ["adult#001"], restarts=1)
    plan = jobs.plan_actors(ray.cluster_resources()["CPU"], collectors=1, evaluators=1, groups=1)
    res = jobs.Job(spec, tmp_path, plan, progress=False, logger="none").run()
    records = res.groups[0].records[0]
    assert len(records) == 2 and records[-1]["updates"] > 0
    assert records[-1]["frames"] > cfg.random_frames


def test_evaluate_and_report_commands(smoke_cli_job, tmp_path, capsys):
    out = smoke_cli_job[0]
    ckpt = out / "adult001" / "restart_0" / "checkpoints" / "epoch_0001.pt"
    rc, err, _ = _cli(
        [
            "evaluate",
            "--checkpoint",
            str(ckpt),
            "--rollouts",
            "3",
            "--days",
            "0.2",
            "--out",
            str(tmp_path / "ev"),
        ],
        capsys,
    )
    assert rc == 0, err
    summary = json.loads((tmp_path / "ev" / "summary.json").read_text())
    assert set(summary["methods"]) == {"rl-scratch", "pid", "bb"}
    assert summary["methods"]["rl-scratch"]["n_rollouts"] == 3
    assert summary["settings"]["patient"] == "adult#001"  # from the checkpoint
    assert (tmp_path / "ev" / "one_day.png").read_bytes()[:4] == b"\x89PNG"  # the first test day
    assert not (tmp_path / ".ev.tmp").exists()  # written as a set, then renamed
    (tmp_path / "junk.pt").write_bytes(b"junk")
    rc, err, _ = _cli(
        ["evaluate", "--checkpoint", str(tmp_path / "junk.pt"), "--out", str(tmp_path / "e2")], capsys
    )
    assert rc == 2 and "corrupt" in err and not (tmp_path / "e2").exists()
    (out / "report.md").unlink()
    rc, err, _ = _cli(["report", str(out)], capsys)
    assert rc == 0 and "| adult#001 |" in (out / "report.md").read_text()
    (tmp_path / "empty").mkdir()
    rc, err, _ = _cli(["report", str(tmp_path / "empty")], capsys)
    assert rc == 2 and "no patient results" in err


@pytest.fixture
def small_disk(tmp_path):
    """A real file system that fills: a 448 KiB tmpfs (root's ``mount``; skipped without it),
    and a function that grows it (the user freeing space)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    if subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=448k", "tmpfs", str(mnt)], capture_output=True
    ).returncode:
        pytest.skip("needs a tmpfs mount (root)")

    def grow():
        subprocess.run(["mount", "-o", "remount,size=8m", str(mnt)], check=True)

    yield mnt, grow
    subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_a_full_disk_stops_the_job_in_one_line_and_resume_finishes_it_with_nothing_lost(
    ray_local, small_disk, capsys
):
    """The disk fills mid-run (a checkpoint, a shard, the group's state or a log): one
    ``error:`` line saying so and how to go on, exit 2, the last complete state intact; after
    space is freed, ``--resume`` finishes every epoch, each recorded once."""
    mnt, grow = small_disk
    out = mnt / "job"
    args = [
        "train",
        "--method",
        "rl-scratch",
        "--preset",
        "smoke",
        "--patients",
        "adult#001",
        "--epochs",
        "6",
        "--logger",
        "csv",
        "--quiet",
        "--out",
        str(out),
    ]
    rc, err, _ = _cli(args, capsys)
    lines = [line for line in err.strip().splitlines() if line.startswith("error:")]
    assert rc == 2 and len(lines) == 1, err
    assert "disk full" in lines[0] and f"--resume {out}" in lines[0], lines[0]
    assert "Traceback" not in err
    run = out / "adult001" / "restart_0"
    before = json.loads((run / "epochs.json").read_text()) if (run / "epochs.json").exists() else []
    assert len(before) < 6, "the disk did not fill"
    assert not list(out.rglob(".*.tmp")), "a partial temporary file was left on the full disk"
    grow()
    rc, err, _ = _cli(["train", "--resume", str(out), "--quiet"], capsys)
    assert rc == 0, err
    records = json.loads((run / "epochs.json").read_text())
    assert [r["epoch"] for r in records] == list(range(6))
    assert records[: len(before)] == before  # what was written stays as it was
    assert (out / "adult001" / "summary.json").exists()


def test_a_resume_without_its_replay_shards_is_refused_or_refills_the_buffer_by_collection(
    ray_local, tmp_path
):
    """A job folder moved to another machine without its replay shards (the bulk of it):
    a resume names the missing shards and the way on; with ``refill_lost_buffer`` the runs
    collect before they learn again (one epoch's frames: no update in the first epoch after),
    then the updates go on at utd from where they stopped, and the records count the refill."""
    import ray

    from workers.run import RunStateError

    cfg = make_config("smoke", "rl-scratch", epochs=2, test_every=0)
    spec = JobSpec(cfg, ["adult#001"])
    plan = jobs.plan_actors(ray.cluster_resources()["CPU"], collectors=1, evaluators=1, groups=1)
    jobs.Job(spec, tmp_path, plan, progress=False, logger="none").run()
    # the state of a run stopped after epoch 1 of 5 (what an interrupted job leaves), shards gone
    state_file = tmp_path / "groups" / "g000" / "state" / "state.pt"
    state = load_state(state_file)
    state["training_done"] = False
    torch.save(state, state_file)
    shards = sorted(state_file.parent.glob("buffer_*.pt"))
    assert shards
    for f in shards:
        f.unlink()
    longer = JobSpec(make_config("smoke", "rl-scratch", epochs=5, test_every=0), ["adult#001"])
    with pytest.raises(RunStateError, match=r"replay-buffer shards are missing .*--refill-lost-buffer"):
        jobs.Job(longer, tmp_path, plan, progress=False, logger="none").run()
    jobs.Job(longer, tmp_path, plan, progress=False, logger="none", refill_lost_buffer=True).run()
    recs = json.loads((tmp_path / "adult001" / "restart_0" / "epochs.json").read_text())
    assert [r["epoch"] for r in recs] == [0, 1, 2, 3, 4]
    assert [r.get("buffer_refills", 0) for r in recs] == [0, 0, 1, 1, 1]
    per_epoch = round(longer.config.utd * longer.config.epoch_frames)
    u = [r["updates"] for r in recs]
    # the epoch after the refill only collects (but for a collector call's overshoot)
    assert u[2] - u[1] <= longer.config.utd * longer.config.collect_frames < per_epoch
    assert u[4] - u[2] >= per_epoch  # then learning catches up at utd
    assert load_state(state_file)["buffer_refills"] == 1
