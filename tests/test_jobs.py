"""glucorl.jobs without Ray: the typed request, the folder's layout, one launcher per folder."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import assert_one_line_error, run_main
from glucorl.jobs import LOCK_FILE, JobError, JobFolder, TrainRequest, launcher_lock

ROOT = Path(__file__).resolve().parents[1]


def test_a_request_round_trips_through_job_json_and_refuses_what_is_not_a_job():
    r = TrainRequest("rl-ma", ["adult#001", "child#002"], restarts=2, settings={"utd": 0.5})
    d = r.to_dict()
    assert d["patients"] == ["adult#001", "child#002"] and d["settings"] == {"utd": 0.5}
    assert TrainRequest.from_dict(d) == r
    assert r.config().utd == 0.5 and r.spec().runs() == [
        ("adult#001", 0),
        ("adult#001", 1),
        ("child#002", 0),
        ("child#002", 1),
    ]
    with pytest.raises(JobError, match="unknown request field.*colour"):
        TrainRequest.from_dict(d | {"colour": "red"})
    with pytest.raises(JobError, match="unknown method 'ppo'"):
        TrainRequest("ppo", ["adult#001"])
    with pytest.raises(ValueError, match="adult#099"):
        TrainRequest("rl-scratch", ["adult#099"])
    with pytest.raises(JobError, match="restarts"):
        TrainRequest("rl-scratch", ["adult#001"], restarts=0)
    with pytest.raises(JobError, match="only rl-pop"):
        TrainRequest("rl-scratch", ["adult#001"], train_patients=["adult#002"])
    with pytest.raises(JobError, match="give --source-checkpoint"):
        TrainRequest("rl-trans", ["adult#001"]).spec()
    with pytest.raises(ValueError, match="utd"):  # a setting is checked as the config checks it
        TrainRequest("rl-scratch", ["adult#001"], settings={"utd": "abc"}).config()


def test_the_updates_budget_is_a_typed_field_of_the_request_as_epochs_and_minutes_are():
    from glucorl.jobs import JOB_FORMAT, check_resume, job_record

    r = TrainRequest("rl-scratch", ["adult#001"], preset="smoke", updates=20, minutes=5.0)
    assert r.to_dict()["updates"] == 20 and TrainRequest.from_dict(r.to_dict()) == r
    assert (r.config().updates, r.config().minutes) == (20, 5.0)
    # a config field still: --set updates=N gives the same config
    assert (
        TrainRequest(
            "rl-scratch", ["adult#001"], preset="smoke", minutes=5.0, settings={"updates": 20}
        ).config()
        == r.config()
    )
    with pytest.raises(JobError, match="updates: a budget given twice"):
        TrainRequest("rl-scratch", ["adult#001"], updates=20, settings={"updates": 30})
    for bad in (0, 2.5, "20"):
        with pytest.raises(JobError, match="updates"):
            TrainRequest("rl-scratch", ["adult#001"], updates=bad)
    # a folder made before the field (its budget in the settings) is the same job as it ran
    old = TrainRequest("rl-scratch", ["adult#001"], preset="smoke", settings={"updates": 20})
    saved = job_record(old, old.config())
    del saved["request"]["updates"]
    check_resume(saved, job_record(old, old.config()))
    assert saved["format"] == JOB_FORMAT


def test_a_resume_may_repeat_a_budget_its_folder_keeps_in_the_settings(tmp_path, capsys):
    """``train --resume DIR --updates N`` of a folder whose request holds ``updates`` in its
    settings (made with ``--set updates=N``, or before the field) asks for the same job; another
    N is refused with one line naming the saved one."""
    from glucorl.jobs import job_record

    req = TrainRequest("rl-scratch", ["adult#001"], preset="smoke", settings={"updates": 20})
    JobFolder(tmp_path).job.write_text(__import__("json").dumps(job_record(req, req.config())))
    rc, _, err = run_main(["train", "--resume", tmp_path, "--updates", "30"], capsys)
    assert_one_line_error(rc, err, "--updates 30 (saved: 20)")


def test_the_job_folder_is_the_one_place_that_spells_the_layout(tmp_path):
    f = JobFolder(tmp_path)
    assert f.job == tmp_path / "job.json" and f.summary == tmp_path / "summary.json"
    assert f.run("adult#001", 2).checkpoint(7) == tmp_path / "adult001/restart_2/checkpoints/epoch_0007.pt"
    assert f.run("adult#001", 0).epochs == tmp_path / "adult001/restart_0/epochs.json"
    assert f.group(3).state == tmp_path / "groups/g003/state/state.pt"
    assert f.group(0).shard(12) == tmp_path / "groups/g000/state/buffer_0012.pt"
    assert f.selection("child#010") == tmp_path / "child010/selection.json"
    assert f.run("adult#001", 0).records() == []
    with pytest.raises(JobError, match="no job.json"):
        f.saved()
    f.job.write_text("{trunc")
    with pytest.raises(JobError, match="corrupt"):
        f.saved()


def _try_lock(folder: Path, hold_s: float = 0.0) -> subprocess.Popen:
    code = (
        f"import time; from glucorl.jobs import launcher_lock\n"
        f"with launcher_lock({str(folder)!r}):\n    print('locked', flush=True); time.sleep({hold_s})"
    )
    return subprocess.Popen(
        [sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def test_a_second_launcher_on_a_folder_is_refused_naming_the_holder(tmp_path):
    with launcher_lock(tmp_path):
        p = _try_lock(tmp_path)
        out, err = p.communicate(timeout=120)
        assert p.returncode != 0 and "locked" not in out
        assert f"in use by another launcher (pid {os.getpid()} on " in err
    p = _try_lock(tmp_path)  # released on exit: the next launcher gets it
    assert p.communicate(timeout=120)[0].strip() == "locked" and p.returncode == 0


def test_a_killed_holder_never_blocks_the_folder(tmp_path):
    p = _try_lock(tmp_path, hold_s=600)
    assert p.stdout.readline().strip() == "locked"
    with pytest.raises(JobError, match=f"pid {p.pid} "):
        with launcher_lock(tmp_path):
            pass
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=60)
    time.sleep(0.1)
    with launcher_lock(tmp_path):  # the kernel dropped the dead holder's lock
        assert (tmp_path / LOCK_FILE).read_text().startswith(f"pid {os.getpid()} ")


def test_train_and_paper_on_a_folder_in_use_are_refused_before_anything_starts(tmp_path, capsys):
    train, paper = tmp_path / "train", tmp_path / "paper"
    for d in (train, paper):
        d.mkdir()
    with launcher_lock(train), launcher_lock(paper):
        rc, _, err = run_main(
            [
                "train",
                "--method",
                "rl-scratch",
                "--patients",
                "adult#001",
                "--preset",
                "smoke",
                "--no-dashboard",
                "--out",
                str(train),
            ],
            capsys,
        )
        assert_one_line_error(rc, err, "in use by another launcher")
        rc, _, err = run_main(["paper", "--scale", "smoke", "--no-dashboard", "--out", str(paper)], capsys)
        assert_one_line_error(rc, err, "in use by another launcher")
    assert os.listdir(train) == [LOCK_FILE] and os.listdir(paper) == [LOCK_FILE]  # nothing written


def test_a_folder_made_for_a_job_that_never_started_is_left_as_it_was(tmp_path):
    new = tmp_path / "new"
    with pytest.raises(RuntimeError):
        with launcher_lock(new):
            raise RuntimeError("the cluster is unreachable")
    assert not new.exists()
