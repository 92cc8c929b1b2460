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

import pytest

from conftest import run_main
from glucorl import experiments as ex
from glucorl import patients as patient_table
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
    assert [by[f"train-meals-{sd:g}"].overrides["env.sim.meals"] for sd in ex.MEAL_SDS] == [
        "predictable:0.1",
        "predictable:1",
        "predictable:10",
    ]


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
    assert "1,722,240" in out  # 299 epochs × 5,760 steps × utd 1 per RL-Scratch run (epoch 0 collects)
    assert re.search(r"^total: [\d.,]+ hours", out, re.M)
    assert not (tmp_path / "p").exists()
    assert "not this machine's" in out and "measured here" not in out


def test_the_estimate_is_a_function_of_the_rates_given():
    laptop, paper = ex.SCALES["laptop"], ex.SCALES["paper"]
    by = {s.name: s for s in ex.plan(paper)}
    # an epoch budget: 1,722,240 updates for each of 90 runs at 1,000 agent-updates/s (no update
    # in the first epoch), plus 300 epochs × 90 runs of validation rollouts at 1 M patient-minutes/s
    cfg = ex.stage_config(by["train-rl-scratch"], paper)
    val_days = 300 * 90 * cfg.val_rollouts * cfg.val_days
    e = ex.estimate(by["train-rl-scratch"], paper, 8, ex.StageRates(update_rate=1000.0, sim=1e6))
    assert e["updates_per_run"] == 1_722_240 and e["rollout_days"] == val_days and not e["capped"]
    assert e["seconds"] == 1_722_240 * 90 / 1000 + val_days * 1440 / 1e6
    # the baselines: 3 tasks (one per baseline), so 3 processes of the 7 CPUs free
    e = ex.estimate(by["baselines"], paper, 8, ex.StageRates(sim=1e6))
    assert e["rollout_days"] == 90 * 100 * 10 * 3 and e["seconds"] == 270_000 * 1440 / 3e6
    # a test stage: one task per checkpoint (90), on the 7 CPUs free
    e = ex.estimate(by["test-oracle"], paper, 8, ex.StageRates(sim=1e6))
    assert e["seconds"] == 90_000 * 1440 / 7e6
    # an updates budget: the rate decides the time, up to the minutes cap; past the cap the
    # rate decides the updates
    stage = {s.name: s for s in ex.plan(laptop)}["train-rl-scratch"]
    U, cap = laptop.train["updates"], laptop.train["minutes"]
    epochs = ex.stage_config(stage, laptop).budget.epochs_for(U)
    e = ex.estimate(stage, laptop, 2, ex.StageRates(update_rate=600.0))
    assert e["updates_per_run"] == U and e["seconds"] == U * 3 / 600 and not e["capped"]
    lcfg = ex.stage_config(stage, laptop)
    assert e["rollout_days"] == epochs * 3 * lcfg.val_rollouts * lcfg.val_days  # its epochs' validations
    e = ex.estimate(stage, laptop, 2, ex.StageRates(update_rate=10.0))
    assert e["capped"] and e["seconds"] == cap * 60 and e["updates_per_run"] == 10.0 * cap * 60 / 3
    # the reference GRU rate is the eager one (the CPU default), interpolated in K
    assert ex.reference_update_rate("gru", 1) == 0.5 and ex.reference_update_rate("gru", 90) == 0.2


def test_laptop_scale_gives_every_method_its_training_as_updates_per_run(capsys):
    """Equal compute: RL-Scratch, RL-MA and Oracle the same updates per run; RL-Trans and the
    studies their own; the wall minutes only a cap. The dry run prints the updates per stage."""
    laptop = ex.SCALES["laptop"]
    stages = [s for s in ex.plan(laptop) if s.kind == "train"]
    configs = {s.name: ex.stage_config(s, laptop) for s in stages}
    main = {configs[f"train-{m}"].budget.planned() for m in ex.RL_METHODS}
    assert main == {(17, 36_000)}  # 16 epochs of 2,304 updates after the collection-only one
    assert all(c.updates is not None and c.minutes is not None for c in configs.values())
    assert {c.budget.planned()[1] for n, c in configs.items() if n.startswith("train-rl-trans-")} == {6_000}
    assert {configs[s.name].budget.planned()[1] for s in stages if s.study} == {36_000}  # the studies
    rc, out, err = run_main(["paper", "--scale", "laptop", "--dry-run"], capsys)
    assert rc == 0, err
    for s in stages:
        row = re.search(rf"^{re.escape(s.name)}\s.*$", out, re.M).group(0)
        assert f"{configs[s.name].updates:,} " in row, row


def test_a_budget_in_updates_trains_every_stage_to_it_with_no_minutes_cap_and_studies_restarts(
    tmp_path, capsys
):
    """``paper --updates N`` (the budget a learning curve chose): RL-Scratch, RL-MA, Oracle and
    the studies N updates per run, RL-Trans N/6, no wall cap (a job over several sittings must
    not depend on the machine's speed); the studies train the job's restarts; the budget is
    part of the folder's request, so a resume at another budget is refused."""
    scale = ex.SCALES["laptop"].with_updates(60_000)
    stages = ex.plan(scale, patient_table.table().all_names(), 3)
    train = [s for s in stages if s.kind == "train"]
    budgets = {s.name: ex.stage_config(s, scale).budget.planned()[1] for s in train}
    assert {b for n, b in budgets.items() if "rl-trans" not in n} == {60_000}
    assert {b for n, b in budgets.items() if "rl-trans" in n} == {10_000}
    assert all(ex.stage_config(s, scale).minutes is None for s in train)
    assert {s.restarts for s in stages if s.study in ("termination", "action", "meals")} == {3}
    assert ex.SCALES["laptop"].train["minutes"] == 90.0  # the scale itself unchanged
    rc, out, err = run_main(
        [
            "paper",
            "--scale",
            "laptop",
            "--patients",
            "adult#001",
            "--restarts",
            "3",
            "--updates",
            "60000",
            "--dry-run",
        ],
        capsys,
    )
    assert rc == 0, err
    assert re.search(r"^train-rl-scratch\s.*\s60,000\s", out, re.M) and re.search(
        r"^train-rl-trans-adult\s.*\s10,000\s", out, re.M
    )
    # a folder's request holds its budget: another one on --resume is refused before anything runs
    from workers.paper import PaperJob

    job = PaperJob(scale, tmp_path, ["adult#001"], 3, updates=60_000)
    (tmp_path / "paper.json").write_text(json.dumps(job._load()))
    rc, _, err = run_main(["paper", "--resume", tmp_path, "--updates", "90000"], capsys)
    assert rc == 2 and "--updates 90000" in err and "60000" in err


def test_the_report_states_the_updates_per_run_of_every_training_stage(tmp_path):
    laptop = ex.SCALES["laptop"]
    stages = ex.plan(laptop)
    for name, updates in (("train-rl-scratch", 120_000), ("train-oracle", 80_000)):
        for r, p in enumerate(laptop.patients):
            run = tmp_path / name / p.replace("#", "") / "restart_0"
            run.mkdir(parents=True)
            recs = [
                {"epoch": e, "updates": min(updates - r, 2400 * e), "wall_minutes": 0.5 * e}
                for e in range(53)
            ]
            (run / "epochs.json").write_text(json.dumps(recs))
    rows = report.training_compute(tmp_path, stages, laptop)
    assert [(r["stage"], r["runs"], r["updates_min"], r["updates_max"], r["epochs"]) for r in rows] == [
        ("train-rl-scratch", 3, 119_998, 120_000, 53),
        ("train-oracle", 3, 79_998, 80_000, 53),
    ]
    cells = report._compute_rows(rows)
    assert cells[0][3:] == ["36,000 updates, ≤ 90 min", "119,998–120,000", "53", "26.0"]
    assert cells[1][1] == "Oracle" and cells[1][4] == "79,998–80,000"


def test_calibrated_dry_run_prints_the_rates_measured_here_beside_the_reference(capsys):
    rc, out, err = run_main(
        [
            "paper",
            "--scale",
            "smoke",
            "--patients",
            "adult#001,child#001",
            "--dry-run",
            "--calibrate",
            "0.0001",
        ],
        capsys,
    )
    assert rc == 0, err
    assert "calibrating" in err
    assert "reference rates" in out and "measured here" in out
    assert re.search(r"^total: [\d.,]+ hours \(reference rates\), [\d.,]+ hours \(measured here\)", out, re.M)
    # one update of the two runs takes longer than 0.1 ms: measured at K=1, and said so
    assert re.search(r"train-rl-scratch: learner measured at K=1, not 2", out)
    row = re.search(r"^baselines\s.*$", out, re.M).group(0).split()
    assert float(row[-3]) > 0  # the baselines' patient-minutes/s measured here


def test_calibration_times_set_up_and_steps_apart():
    from glucorl.calibration import patient_minutes_per_s

    def evaluate(progress, setup=0.05, chunks=10):  # 320 steps of 10 ms per 32 after a set-up
        time.sleep(setup)
        for _ in range(chunks):
            time.sleep(0.01)
            progress(32)

    whole = 320 * 5 / (0.05 + 10 * 0.01)  # one row of 320 five-minute steps in 0.15 s
    stopped = patient_minutes_per_s(evaluate, 1, 320, 5, seconds=0.03)  # stopped after ~4 chunks
    finished = patient_minutes_per_s(evaluate, 1, 320, 5, seconds=10.0)
    assert 0.6 * whole < stopped < 1.2 * whole and 0.6 * whole < finished < 1.05 * whole


def test_bad_paper_requests_are_refused(tmp_path, capsys):
    rc, _, err = run_main(["paper", "--scale", "smoke"], capsys)
    assert rc == 2 and "--out" in err
    rc, _, err = run_main(["paper", "--resume", tmp_path], capsys)
    assert rc == 2 and "no paper.json" in err
    (tmp_path / "paper.json").write_text("{")
    rc, _, err = run_main(["paper", "--resume", tmp_path], capsys)
    assert rc == 2 and "corrupt" in err
    rc, _, err = run_main(
        ["paper", "--scale", "smoke", "--address", "127.0.0.1:9", "--out", tmp_path / "x"], capsys
    )
    assert rc == 2 and "cannot reach" in err and not (tmp_path / "x").exists()
    rc, _, err = run_main(["paper", "--scale", "smoke", "--calibrate", "--out", tmp_path / "x"], capsys)
    assert rc == 2 and "--dry-run" in err and not (tmp_path / "x").exists()
    rc, _, err = run_main(["paper", "--dry-run", "--calibrate", "--updates-per-s", "1000"], capsys)
    assert rc == 2 and "not both" in err


def _launch(*args) -> subprocess.Popen:
    env = dict(os.environ, RAY_AUTH_MODE="disabled", PYTHONWARNINGS="ignore")
    return subprocess.Popen(
        [sys.executable, str(ROOT / "launch.py"), "paper", *map(str, args), "--no-dashboard", "--quiet"],
        cwd=ROOT,
        env=env,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )


def _status(out: Path) -> dict:
    try:
        return json.loads((out / "paper.json").read_text())["stages"]
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


@pytest.mark.ray
@pytest.mark.slow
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
    # the test stage tested each restart's selected epoch (protocol §6's rule)
    items = json.loads((out / "test-rl-scratch" / "items.json").read_text())["items"]
    for it in (i for i in items if i["label"] == "rl-scratch"):
        recs = json.loads(
            (
                out / "train-rl-scratch" / it["patient"].replace("#", "") / "restart_0" / "epochs.json"
            ).read_text()
        )
        rec = selection.select_epoch(recs) or selection.fallback_epoch(recs)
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
    # the dry run's estimate kept at the start beside every stage's hours (over both launches)
    hours = {r["stage"]: r for r in tables["stage_hours"]}
    assert set(hours) == set(st) and all(r["estimate_hours"] > 0 for r in hours.values())
    assert all(r["hours"] > 0 for n, r in hours.items() if n != "report")  # the report: while it is written
    assert st["baselines"]["wall_seconds"] == before["baselines"]["wall_seconds"]  # not run again
    assert "## Hours per stage" in (rep / "report.md").read_text()
    # every claim of the paper has a line; the smoke job tests those of Table 1 and the studies
    from glucorl import claims

    verdicts = {c["key"]: c["verdict"] for c in tables["claims"]}
    assert list(verdicts) == [c.key for c in claims.CLAIMS]
    assert set(verdicts.values()) <= {
        claims.SUPPORTED,
        claims.NOT_SUPPORTED,
        claims.NO_DIFFERENCE,
        claims.NOT_TESTED,
    }
    tested = {k for k, v in verdicts.items() if v != claims.NOT_TESTED}
    assert {
        "scratch_vs_pid",
        "scratch_vs_bb",
        "ma_vs_pidma",
        "oracle_bound",
        "rl_failures",
        "transfer_curve",
        "selection_vs_last",
        "termination",
        "action",
        "meals",
    } <= tested
    assert "restarts" not in tested  # one restart: Table 2 is Table 1
    assert "## The paper's claims" in (rep / "report.md").read_text()
    figures = sorted((rep / "figures").glob("*.png"))
    names = {f.name for f in figures}
    assert {
        "risk_by_patient.png",
        "time_in_range.png",
        "one_day.png",
        "agp.png",
        "transfer.png",
        "learning_train-rl-scratch.png",
    } <= names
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


def test_laptop_scale_studies_restarts_in_a_stage_of_their_own_outside_table_1():
    """One restart per patient at laptop scale, so protocol §6's restarts study (3 restarts on its
    7 patients) is a stage of its own; its rows are not in Table 1 (every patient once), and
    model selection three ways is tested there, not in test-rl-scratch."""
    laptop = ex.SCALES["laptop"]
    by = {s.name: s for s in ex.plan(laptop, patient_table.table().all_names())}
    tr, te = by["train-restarts"], by["test-restarts"]
    assert tr.patients == ex.RESTARTS_STUDY and tr.restarts == te.restarts == 3 and tr.runs == 21
    assert tr.overrides == by["train-rl-scratch"].overrides  # RL-Scratch's budget
    assert by["test-rl-scratch"].study is None and te.study == "restarts"
    assert by["train-rl-scratch"].restarts == 1
    # the paper scale studies its restarts in RL-Scratch's own stage (3 restarts for all)
    paper = {s.name: s for s in ex.plan(ex.SCALES["paper"])}
    assert "train-restarts" not in paper and paper["test-rl-scratch"].study == "selection"
    # three restarts of the 7, each with its selected, last, lowest-risk and other-rule
    # (unscreened: the laptop stage screens) checkpoints
    e = ex.estimate(te, laptop, 2, ex.StageRates(sim=1e6))
    assert e["rollout_days"] == 4 * 21 * 100 * 10


def test_hours_per_stage_put_the_kept_estimate_beside_the_attempts_hours():
    stages = ex.plan(ex.SCALES["smoke"], ["adult#001"])
    state = {
        "estimate": {"cpus": 2, "seconds": {"baselines": 360.0, "train-rl-scratch": 1800.0}},
        "stages": {
            "baselines": {"status": "done", "wall_seconds": 720.0},
            "train-rl-scratch": {"status": "interrupted", "wall_seconds": 900.0},
            "test-rl-scratch": {"status": "done", "seconds": 36.0},
        },
    }  # a folder from before
    rows = {r["stage"]: r for r in report.stage_hours(stages, state)}
    assert rows["baselines"]["ratio"] == 2.0 and rows["train-rl-scratch"]["hours"] == 0.25
    assert rows["test-rl-scratch"]["hours"] == 0.01 and rows["test-rl-scratch"]["ratio"] is None
    assert rows["report"]["status"] == "not run" and rows["report"]["hours"] is None
