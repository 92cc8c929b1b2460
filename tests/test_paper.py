"""``launch.py paper``: the plan, the dry run, and the smoke-scale job end to end (two
patients, every stage) with a kill between stages, a resume, and a stage that fails."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from conftest import run_main

from glucorl import experiments as ex
from glucorl import report
from glucorl.agents import selection

ROOT = Path(__file__).resolve().parents[1]


def test_plan_orders_stages_by_dependency_and_covers_the_paper():
    stages = ex.plan(ex.SCALES["paper"])
    names = [s.name for s in stages]
    assert names[0] == "baselines" and names[-1] == "report"
    for s in stages:  # every dependency comes earlier
        assert all(names.index(d) < names.index(s.name) for d in s.deps)
    by = {s.name: s for s in stages}
    assert by["train-rl-scratch"].restarts == 3 and len(by["train-rl-scratch"].patients) == 30
    assert len(by["baselines"].patients) == 30
    assert {s.source for s in stages if s.method == "rl-trans"} == set(ex.SOURCES.values())
    assert by["train-termination"].patients == ex.TERMINATION_STUDY
    assert by["train-termination"].overrides["env.termination_penalty"] == 0.0
    assert [by[f"train-meals-{sd:g}"].overrides["env.sim.meals"] for sd in ex.MEAL_SDS] == \
        ["predictable:0.1", "predictable:1", "predictable:10"]


def test_laptop_plan_trains_the_sources_and_names_the_studies_it_skips():
    stages = ex.plan(ex.SCALES["laptop"], ["adult#002"])
    by = {s.name: s for s in stages}
    # adult#002's RL-Trans needs adult#001's RL-Scratch model: the source is trained too
    assert by["train-rl-scratch"].patients == ("adult#002", "adult#001")
    assert by["train-rl-trans-adult"].patients == ("adult#002",) and "train-rl-trans-child" not in by
    assert "train-termination" not in by  # no patient of the subset in this run
    skipped = ex.skipped_studies(ex.SCALES["laptop"], ["adult#002"])
    assert any("termination" in s for s in skipped) and any("meals" in s for s in skipped)


def test_dry_run_prints_every_stage_with_an_estimate_and_starts_nothing(tmp_path, capsys):
    rc, out, err = run_main(["paper", "--scale", "paper", "--dry-run", "--out", tmp_path / "p"], capsys)
    assert rc == 0, err
    for s in ex.plan(ex.SCALES["paper"]):
        assert re.search(rf"^{re.escape(s.name)}\s", out, re.M), s.name
    assert "1,728,000" in out  # 300 epochs × 5,760 steps × utd 1 per RL-Scratch run
    assert re.search(r"^total: [\d.,]+ hours", out, re.M)
    assert not (tmp_path / "p").exists()


def test_bad_paper_requests_are_refused(tmp_path, capsys):
    rc, _, err = run_main(["paper", "--scale", "smoke"], capsys)
    assert rc == 2 and "--out" in err
    rc, _, err = run_main(["paper", "--resume", tmp_path], capsys)
    assert rc == 2 and "no paper.json" in err
    (tmp_path / "paper.json").write_text("{")
    rc, _, err = run_main(["paper", "--resume", tmp_path], capsys)
    assert rc == 2 and "corrupt" in err
    rc, _, err = run_main(["paper", "--scale", "smoke", "--address", "127.0.0.1:9", "--out", tmp_path / "x"], capsys)
    assert rc == 2 and "cannot reach" in err and not (tmp_path / "x").exists()


def _launch(*args) -> subprocess.Popen:
    env = dict(os.environ, RAY_AUTH_MODE="disabled", PYTHONWARNINGS="ignore")
    return subprocess.Popen([sys.executable, str(ROOT / "launch.py"), "paper", *map(str, args),
                             "--no-dashboard", "--quiet"], cwd=ROOT, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)


def _status(out: Path) -> dict:
    try:
        return json.loads((out / "paper.json").read_text())["stages"]
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


def test_smoke_paper_job_every_stage_killed_between_stages_resumed_and_a_failed_stage(tmp_path):
    out = tmp_path / "paper"
    p = _launch("--scale", "smoke", "--patients", "child#001,adult#001", "--out", out)
    t0 = time.monotonic()
    while _status(out).get("train-rl-scratch", {}).get("status") != "done":
        assert p.poll() is None, p.communicate()
        assert time.monotonic() - t0 < 600, "train-rl-scratch did not finish"
        time.sleep(0.2)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait(30)
    before = _status(out)
    baselines_csv = out / "baselines" / "rollouts.csv"
    mtime = baselines_csv.stat().st_mtime_ns

    p = _launch("--resume", out)
    stdout, stderr = p.communicate(timeout=900)
    assert p.returncode == 0, stderr[-3000:]
    st = _status(out)
    plan = ex.plan(ex.SCALES["smoke"], ["child#001", "adult#001"])
    assert {s.name for s in plan} == set(st) and all(v["status"] == "done" for v in st.values())
    # what was done before the kill was not done again
    assert st["baselines"]["attempts"] == before["baselines"]["attempts"] == 1
    assert baselines_csv.stat().st_mtime_ns == mtime
    # the test stage tested each restart's selected epoch (SPEC §6's rule)
    items = json.loads((out / "test-rl-scratch" / "items.json").read_text())["items"]
    for it in (i for i in items if i["label"] == "rl-scratch"):
        recs = json.loads((out / "train-rl-scratch" / it["patient"].replace("#", "") / "restart_0" /
                           "epochs.json").read_text())
        rec = selection.select_epoch(recs) or min(recs, key=lambda r: r["val_risk"])
        assert it["epoch"] == rec["epoch"]
    assert {i["label"] for i in items} >= {"rl-scratch", "rl-scratch@last", "rl-scratch@lowest-risk"}

    rep = out / "report"
    tables = json.loads((rep / "tables.json").read_text())
    assert list(tables["table1"]["all"]) == list(ex.BASELINES) + ["rl-scratch", "rl-trans", "rl-ma", "oracle"]
    assert all(v["n_patients"] == 2 for v in tables["table1"]["all"].values())
    assert tables["baselines_all"]["all"]["pid"]["n_patients"] == 30
    assert {"mood_p_vs_pid", "binom_p_vs_bb"} <= set(tables["table1"]["all"]["rl-scratch"])
    assert [c["epochs"] for c in tables["transfer"]] == [0, 1, 2]
    assert {"selection", "termination", "action", "meals", "post_meal_insulin"} <= set(tables)
    figures = sorted((rep / "figures").glob("*.png"))
    names = {f.name for f in figures}
    assert {"risk_by_patient.png", "one_day.png", "transfer.png", "learning_train-rl-scratch.png"} <= names
    md = (rep / "report.md").read_text()
    html = (rep / "report.html").read_text()
    assert all(f"figures/{f.name}" in md for f in figures)
    assert html.count("src='data:image/png;base64,") == len(figures)  # self-contained
    assert "Table 1" in html and "Table 2" in html and "Settings" in html
    if report.browser():  # where a headless Chromium is installed: every figure decodes there
        assert report.check_in_browser(rep / "report.html", tmp_path / "shot.png") == (len(figures),) * 2
        assert (tmp_path / "shot.png").stat().st_size > 10_000

    # a stage that fails twice is recorded; the job goes on and the other results stay
    (out / "train-rl-ma" / "adult001" / "restart_0" / "epochs.json").unlink()
    state = json.loads((out / "paper.json").read_text())
    state["stages"]["test-rl-ma"] = {"attempts": 0, "status": "pending"}
    (out / "paper.json").write_text(json.dumps(state))
    test_scratch = (out / "test-rl-scratch" / "rollouts.csv").read_bytes()
    p = _launch("--resume", out)
    stdout, stderr = p.communicate(timeout=300)
    assert p.returncode == 1 and "test-rl-ma" in stderr
    st = _status(out)["test-rl-ma"]
    assert st["status"] == "failed" and st["attempts"] == 2 and "epochs.json" in st["error"]
    assert (out / "test-rl-ma" / "rollouts.csv").exists()  # the earlier result is kept
    assert "Stage test-rl-ma: failed" in (rep / "report.md").read_text()  # the report says so
    assert (out / "test-rl-scratch" / "rollouts.csv").read_bytes() == test_scratch
