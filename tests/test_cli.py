"""The command line (``python launch.py ...``): an end-to-end baseline run, ``simulate``, and
bad input (one-line ``error: ...``, non-zero exit, no half-written output)."""

import csv
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import assert_one_line_error, run_main
from glucorl import patients as patient_table
from glucorl.cli import main
from glucorl.cli.run import RUN_RESTARTS

ROOT = Path(__file__).resolve().parents[1]


def launch(*args, timeout=120):
    """Run launch.py with this interpreter (the venv's) from the repository root."""
    return subprocess.run(
        [sys.executable, "launch.py", *map(str, args)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def read_csv(path):
    with open(path, newline="") as fh:
        r = csv.DictReader(fh)
        return r.fieldnames, list(r)


# ---------------------------------------------------------------------------- baseline


def test_baseline_end_to_end(tmp_path):
    out = tmp_path / "deep" / "out"  # created by the command
    p = launch(
        "baseline",
        "--method",
        "all",
        "--patients",
        "adult#001,child#001",
        "--rollouts",
        3,
        "--days",
        1,
        "--out",
        out,
        "--quiet",
    )
    assert p.returncode == 0, p.stderr
    assert "error" not in p.stderr.lower()
    assert sorted(f.name for f in out.iterdir()) == [
        "risk_by_patient.png",
        "rollouts.csv",
        "summary.json",
        "table.md",
    ]
    header, rows = read_csv(out / "rollouts.csv")
    assert header[:4] == ["method", "patient", "seed", "risk"]
    assert len(rows) == 3 * 2 * 3
    assert sorted({r["method"] for r in rows}) == ["bb", "pid", "pidma"]
    assert {(r["patient"], r["seed"]) for r in rows} == {
        (p_, str(2_000_000 + k)) for p_ in ("adult#001", "child#001") for k in range(3)
    }
    for r in rows:
        assert 0 <= float(r["eu"]) <= 100 and float(r["risk"]) >= 0
    summary = json.loads((out / "summary.json").read_text())
    assert list(summary["methods"]) == ["bb", "pid", "pidma"]
    s = summary["settings"]
    assert s["rollouts"] == 3 and s["days"] == 1 and s["patients"] == ["adult#001", "child#001"]
    assert s["seeds"] == {"pool": "test", "first": 2_000_000, "last": 2_000_002}
    assert s["protocol"]["warmup"] == "stored" and s["protocol"]["sim"]["meals"] == "paper"
    assert set(s["methods"]) == {"bb", "pid", "pidma"}
    table = (out / "table.md").read_text()
    assert "stored state at t = 1440" in table and "setpoint 140" in table
    for label in ("| BB |", "| PID |", "| PID-MA |"):
        assert label in table
    assert (out / "risk_by_patient.png").read_bytes()[:4] == b"\x89PNG"
    assert "bb:" in p.stdout and "wrote" in p.stdout


def test_bad_input_through_the_real_entry_point(tmp_path):
    csv_out = tmp_path / "trace.csv"
    p = launch("simulate", "--patient", "adult#001", "--meals", "60:-5", "--out", csv_out)
    assert_one_line_error(p.returncode, p.stderr, "60:-5")
    assert not csv_out.exists()


# ---------------------------------------------------------------------------- simulate


@pytest.mark.parametrize("res", [1, 5])
def test_simulate_writes_the_trace(tmp_path, capsys, res):
    out = tmp_path / "trace.csv"
    rc, stdout, err = run_main(
        [
            "simulate",
            "--patient",
            "adult#001",
            "--days",
            1,
            "--meals",
            "60:50",
            "--resolution",
            res,
            "--out",
            out,
        ],
        capsys,
    )
    assert rc == 0, err
    header, rows = read_csv(out)
    assert header == ["minute", "bg", "cgm", "cho", "insulin"]
    assert len(rows) == 1440 // res
    assert [int(r["minute"]) for r in rows] == list(range(res, 1441, res))
    cho = np.array([float(r["cho"]) for r in rows])
    assert cho.sum() * res == pytest.approx(50.0, abs=1e-3)  # the whole meal, g/min × min
    assert cho[: 60 // res].sum() == 0  # nothing before minute 60
    ins = np.array([float(r["insulin"]) for r in rows])
    np.testing.assert_allclose(ins, patient_table.table().get("adult#001").basal, rtol=1e-6)
    bg = np.array([float(r["bg"]) for r in rows])
    cgm = np.array([float(r["cgm"]) for r in rows])
    assert bg.max() > bg[0] + 30  # the meal raises BG
    assert cgm.min() >= 40 and cgm.max() <= 400  # the paper's Dexcom
    assert sorted(os.listdir(tmp_path)) == ["trace.csv"]  # no temporary files left
    assert "288" in stdout or "1440" in stdout


def test_simulate_with_pid_controller(tmp_path, capsys):
    out = tmp_path / "pid.csv"
    rc, _, err = run_main(
        ["simulate", "--patient", "child#001", "--meals", "420:60", "--controller", "pid", "--out", out],
        capsys,
    )
    assert rc == 0, err
    _, rows = read_csv(out)
    assert len(rows) == 288
    ins = np.array([float(r["insulin"]) for r in rows])
    assert (ins >= 0).all() and np.isfinite(ins).all()
    bg = np.array([float(r["bg"]) for r in rows])
    cgm = np.array([float(r["cgm"]) for r in rows])
    # the PID law on the step's CGM: more insulin while CGM rises after the meal at 420
    assert ins[84:120].mean() > 1.5 * ins[:84].mean()
    # each row's insulin is the PID law on the CGM of the rows before it (gains of
    # pid_gains.csv for child#001, setpoint 140, basal added; the first step sees the
    # initial reading, and its derivative term is kd·e as the previous error starts at 0)
    kp, ki, kd = -3.49e-05, -1.00e-07, -1.00e-03
    basal = patient_table.table().get("child#001").basal
    assert ins[0] > 0
    e = np.concatenate([[(ins[0] - basal) / (kp + ki + kd)], 140.0 - cgm[:-1]])
    expect = np.maximum(0.0, basal + kp * e + ki * np.cumsum(e) + kd * np.diff(e, prepend=0.0))
    np.testing.assert_allclose(ins, expect, atol=2e-7)
    assert bg.max() > 250


def test_simulate_insulin_rate(tmp_path, capsys):
    out = tmp_path / "zero.csv"
    rc, _, err = run_main(["simulate", "--patient", "adult#001", "--insulin", "0", "--out", out], capsys)
    assert rc == 0, err
    _, rows = read_csv(out)
    assert all(float(r["insulin"]) == 0 for r in rows)
    assert float(rows[-1]["bg"]) > float(rows[0]["bg"]) + 20  # no insulin: BG climbs


def test_simulate_plot(tmp_path, capsys):
    """--plot draws the trace (BG, CGM, insulin, meals) beside the CSV, nothing else left."""
    out, png = tmp_path / "trace.csv", tmp_path / "trace.png"
    rc, stdout, err = run_main(
        [
            "simulate",
            "--patient",
            "child#001",
            "--meals",
            "420:40",
            "--controller",
            "pid",
            "--out",
            out,
            "--plot",
            png,
        ],
        capsys,
    )
    assert rc == 0, err
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    assert f"wrote {png}" in stdout and "insulin (U/h)" in stdout
    assert sorted(os.listdir(tmp_path)) == ["trace.csv", "trace.png"]


@pytest.mark.parametrize("case", ["not a png", "no folder", "a folder", "under a file"])
def test_simulate_plot_bad_path(case, tmp_path, capsys):
    """A bad --plot path is refused in one line before anything is simulated or written."""
    (tmp_path / "afile").write_text("x")
    (tmp_path / "dir.png").mkdir()
    png = {
        "not a png": tmp_path / "trace.jpg",
        "no folder": tmp_path / "missing" / "trace.png",
        "a folder": tmp_path / "dir.png",
        "under a file": tmp_path / "afile" / "trace.png",
    }[case]
    rc, _, err = run_main(SIMULATE + ["--out", tmp_path / "trace.csv", "--plot", png], capsys)
    assert_one_line_error(rc, err, "--plot")
    assert sorted(os.listdir(tmp_path)) == ["afile", "dir.png"]


# ---------------------------------------------------------------------------- bad input

BASELINE = ["baseline", "--patients", "adult#001", "--rollouts", 1, "--days", 0.1]


def _replace(argv, flag, value):
    argv = list(argv)
    argv[argv.index(flag) + 1] = value
    return argv


BAD_BASELINE = {
    "unknown method": (
        ["baseline", "--method", "bb,mpc", "--patients", "adult#001"],
        ["unknown method 'mpc'", "pidma"],
    ),
    "unknown patient": (
        _replace(BASELINE, "--patients", "adult#011"),
        ["adult#011", "adult#001", "child#010", "adolescent#005"],
    ),
    "zero rollouts": (_replace(BASELINE, "--rollouts", 0), ["--rollouts"]),
    "negative rollouts": (_replace(BASELINE, "--rollouts", -3), ["--rollouts"]),
    "fractional rollouts": (_replace(BASELINE, "--rollouts", 1.5), ["--rollouts"]),
    "zero days": (_replace(BASELINE, "--days", 0), ["--days"]),
    "negative days": (_replace(BASELINE, "--days", -1), ["--days"]),
    "nan days": (_replace(BASELINE, "--days", "nan"), ["--days"]),
    "unknown seed base": (BASELINE + ["--seed-base", 10], ["--seed-base"]),
}


@pytest.mark.parametrize("case", list(BAD_BASELINE))
def test_baseline_bad_input(case, tmp_path, capsys):
    argv, needles = BAD_BASELINE[case]
    out = tmp_path / "out"
    rc, _, err = run_main(argv + ["--out", out], capsys)
    assert_one_line_error(rc, err, *needles)
    assert not out.exists()


def test_baseline_unwritable_output(tmp_path, capsys, monkeypatch):
    """Refused before any simulation (a 10-day run must not fail at its end)."""
    import glucorl.evaluation

    def never(*a, **k):
        raise AssertionError("the rollouts ran before the output folder was checked")

    monkeypatch.setattr(glucorl.evaluation, "run_rollouts", never)
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    script = tmp_path / "script"  # an executable file passes os.access(W_OK | X_OK)
    script.write_text("x")
    script.chmod(0o755)
    for out in (blocker / "out", script / "out", blocker / "a" / "b", blocker):
        rc, _, err = run_main(BASELINE + ["--out", out], capsys)
        assert_one_line_error(rc, err, str(out))
    assert blocker.read_text() == "x" and script.read_text() == "x"
    assert sorted(os.listdir(tmp_path)) == ["afile", "script"]


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root writes into read-only folders")
def test_baseline_read_only_folder(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        rc, _, err = run_main(BASELINE + ["--out", ro / "out"], capsys)
        assert_one_line_error(rc, err, "not writable")
        assert os.listdir(ro) == []
    finally:
        ro.chmod(0o700)


def test_baseline_results_replace_the_folder_as_a_set(tmp_path, capsys, monkeypatch):
    import glucorl.evaluation
    from glucorl.evaluation import RESULT_FILES

    out = tmp_path / "out"
    rc, _, _ = run_main(BASELINE + ["--out", out, "--quiet"], capsys)
    assert rc == 0 and sorted(os.listdir(out)) == sorted(RESULT_FILES)
    first = {f: (out / f).read_bytes() for f in RESULT_FILES}

    def disk_full(*a, **k):  # the last file of the set fails
        raise OSError("No space left on device")

    monkeypatch.setattr(glucorl.evaluation, "risk_figure", disk_full)
    rc, _, err = run_main(_replace(BASELINE, "--days", 0.05) + ["--out", out, "--quiet"], capsys)
    assert_one_line_error(rc, err, "No space left")
    assert {f: (out / f).read_bytes() for f in RESULT_FILES} == first  # the old set, whole
    assert os.listdir(tmp_path) == ["out"]  # no temporary folder
    monkeypatch.undo()
    rc, _, _ = run_main(_replace(BASELINE, "--days", 0.05) + ["--out", out, "--quiet"], capsys)
    assert rc == 0 and json.loads((out / "summary.json").read_text())["settings"]["days"] == 0.05
    assert sorted(os.listdir(out)) == sorted(RESULT_FILES) and os.listdir(tmp_path) == ["out"]

    mine = tmp_path / "mine"  # a folder holding other things is never replaced
    mine.mkdir()
    (mine / "notes.txt").write_text("x")
    rc, _, err = run_main(BASELINE + ["--out", mine], capsys)
    assert_one_line_error(rc, err, "notes.txt", "new or empty folder")
    assert os.listdir(mine) == ["notes.txt"]


SIMULATE = ["simulate", "--patient", "adult#001", "--days", 0.125]
BAD_SIMULATE = {
    "unknown patient": (_replace(SIMULATE, "--patient", "adult#0"), ["adult#0", "adult#001", "child#010"]),
    "nan insulin": (SIMULATE + ["--insulin", "nan"], ["--insulin"]),
    "inf insulin": (SIMULATE + ["--insulin", "inf"], ["--insulin"]),
    "negative insulin": (SIMULATE + ["--insulin", "-0.01"], ["--insulin"]),
    "word insulin": (SIMULATE + ["--insulin", "lots"], ["--insulin"]),
    "negative meal": (SIMULATE + ["--meals", "60:-5"], ["60:-5"]),
    "nan meal": (SIMULATE + ["--meals", "60:nan"], ["60:nan"]),
    "negative meal minute": (SIMULATE + ["--meals=-5:20"], ["-5:20"]),
    "malformed meal": (SIMULATE + ["--meals", "60-20"], ["60-20"]),
    "negative bolus": (SIMULATE + ["--bolus", "60:-1"], ["60:-1"]),
    "zero days": (_replace(SIMULATE, "--days", 0), ["--days"]),
    "negative days": (_replace(SIMULATE, "--days", -2), ["--days"]),
    "controller at 1-minute resolution": (
        SIMULATE + ["--controller", "pid", "--resolution", 1],
        ["--resolution 5"],
    ),
}


@pytest.mark.parametrize("case", list(BAD_SIMULATE))
def test_simulate_bad_input(case, tmp_path, capsys):
    argv, needles = BAD_SIMULATE[case]
    out = tmp_path / "trace.csv"
    rc, _, err = run_main(argv + ["--out", out], capsys)
    assert_one_line_error(rc, err, *needles)
    assert os.listdir(tmp_path) == []


def test_simulate_unwritable_output(tmp_path, capsys):
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    folder = tmp_path / "folder"
    folder.mkdir()
    for out in (blocker / "trace.csv", tmp_path / "missing" / "trace.csv", folder):
        rc, _, err = run_main(SIMULATE + ["--out", out], capsys)
        assert_one_line_error(rc, err)
    assert blocker.read_text() == "x" and os.listdir(folder) == []
    assert sorted(os.listdir(tmp_path)) == ["afile", "folder"]


# ---------------------------------------------------------------------------- light CLI
def _modules_after(code: str) -> set[str]:
    """The modules a fresh interpreter (from the repository root) holds after running ``code``."""
    probe = f"{code}\nimport json, sys\nprint(json.dumps(sorted(sys.modules)))"
    p = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    return set(json.loads(p.stdout.splitlines()[-1]))


def _training_stack(modules: set[str]) -> list[str]:
    return sorted(m for m in modules if m.split(".")[0] in ("ray", "torchrl", "workers"))


def test_help_imports_neither_torch_nor_the_training_stack():
    modules = _modules_after(
        "from glucorl.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass"
    )
    assert _training_stack(modules) == [] and "torch" not in modules


def test_simulate_and_baseline_run_without_ray_torchrl_or_workers(tmp_path):
    modules = _modules_after(
        "from glucorl.cli import main\n"
        f"assert main(['simulate', '--patient', 'adult#001', '--days', '0.25', "
        f"'--out', {str(tmp_path / 't.csv')!r}]) == 0\n"
        f"assert main(['baseline', '--method', 'pid', '--patients', 'adult#001', '--rollouts', '1', "
        f"'--days', '0.25', '--quiet', '--out', {str(tmp_path / 'b')!r}]) == 0"
    )
    assert (tmp_path / "t.csv").exists() and (tmp_path / "b" / "summary.json").exists()
    assert _training_stack(modules) == []


def test_run_command_trains_the_three_sources_in_one_learner_and_prints_the_margin(
    ray_local, tmp_path, capsys, monkeypatch
):
    """`make run`'s job, shrunk (smoke-sized through the preset override): RL-Scratch on the
    three source patients, RUN_RESTARTS runs each, as one stacked group; each patient's restart
    selected by validation and tested beside PID and BB, then the summary
    with the median over patients and the margin over PID; run again, it goes on (done)."""
    import glucorl.agents.config as config

    real = config.make_config
    monkeypatch.setattr(config, "make_config", lambda preset, method, **kw: real("smoke", method))
    rc = main(["run", "--out", str(tmp_path), "--rollouts", "1", "--minutes", "0.05", "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0
    for patient in ("child001", "adolescent004", "adult001"):
        trained = json.loads((tmp_path / patient / "summary.json").read_text())
        assert set(trained["methods"]) == {"rl-scratch", "pid", "bb"}
        for restart in range(RUN_RESTARTS):  # every restart trained
            assert (tmp_path / patient / f"restart_{restart}" / "learning_curve.png").exists()
        assert (tmp_path / patient / "one_day.png").exists()  # its first test day
        assert json.loads((tmp_path / patient / "selection.json").read_text())["restart"] in range(
            RUN_RESTARTS
        )
    assert len(list((tmp_path / "groups").iterdir())) == 1  # one stacked learner
    assert f"{RUN_RESTARTS} restarts each (the one with the best validation tested)" in out
    assert "median over patients of the median test risk: RL-Scratch" in out
    # the margin's sign is the smoke run's outcome (seconds of training on a busy machine)
    assert re.search(r"RL \d+ % (below|above) PID", out) and "report: " in out and "next: " in out
    assert main(["run", "--out", str(tmp_path), "--quiet"]) == 0  # finished: nothing to do


@pytest.mark.ray
@pytest.mark.slow
def test_a_train_job_off_a_terminal_logs_every_scalar_to_csv_and_prints_no_traceback(tmp_path):
    """A smoke ``train`` in its own process (its own embedded Ray), its output to pipes as in
    a log file: TorchRL's CSV logger gets every epoch's scalars (the records' figures), the
    screen one plain line per epoch (no progress-bar redraws) and no traceback."""
    import shutil
    import tempfile

    out = tmp_path / "job"
    ray_tmp = tempfile.mkdtemp(prefix="ray-", dir="/tmp")  # short: Ray's socket paths
    try:
        p = subprocess.run(
            [
                sys.executable,
                str(ROOT / "launch.py"),
                "train",
                "--method",
                "rl-scratch",
                "--patients",
                "adult#001",
                "--preset",
                "smoke",
                "--logger",
                "csv",
                "--no-dashboard",
                "--out",
                str(out),
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=900,
            env=os.environ | {"RAY_TMPDIR": ray_tmp},
        )
        # the actors' own stderr too (what Ray forwards to the screen while the driver runs)
        workers = {f.name: f.read_text(errors="replace") for f in Path(ray_tmp).glob("**/logs/worker-*.err")}
    finally:
        shutil.rmtree(ray_tmp, ignore_errors=True)
    assert p.returncode == 0, p.stderr[-4000:]
    assert workers, "no worker logs under RAY_TMPDIR"
    assert "Traceback" not in p.stdout + p.stderr, p.stderr[-4000:]
    assert {f: t for f, t in workers.items() if "Traceback" in t} == {}
    run = out / "adult001" / "restart_0"
    recs = json.loads((run / "epochs.json").read_text())
    scalars = run / "csv" / "scalars"

    def logged(name):
        rows = [line.split(",") for line in (scalars / f"{name}.csv").read_text().splitlines()]
        return {int(e): float(v) for e, v in rows}

    assert logged("val_risk") == pytest.approx({r["epoch"]: r["val_risk"] for r in recs})
    assert logged("updates_per_s") == pytest.approx({r["epoch"]: r["updates_per_s"] for r in recs})
    trained = [r for r in recs if "alpha" in r]
    assert trained, recs
    for name in ("loss_actor", "loss_qvalue", "loss_value", "alpha"):
        assert logged(name) == pytest.approx({r["epoch"]: r[name] for r in trained}), name
    assert not (run / "tensorboard").exists()
    assert p.stderr.count("validation risk") == len(recs) and "\r" not in p.stderr


# ------------------------------------------------------- every subcommand, bad values
def _checkpoint(path: Path, preset: str, method: str) -> Path:
    """A real checkpoint file of ``method`` under ``preset`` (fresh networks)."""
    from glucorl.agents import checkpoints, stacked
    from glucorl.agents.config import make_config

    cfg = make_config(preset, method)
    states = stacked.to_states(
        *stacked.init_params(cfg.net, cfg.env.obs_shape, [0]), cfg.net, cfg.env.obs_shape
    )
    checkpoints.save(path, cfg, "adult#001", states[0], {"epoch": 0})
    return path


TRAIN = ["train", "--method", "rl-trans", "--patients", "adult#001", "--preset", "smoke"]

#: (argv with {d} for the test's folder, what the one error line must name); the folder must
#: hold the same files afterwards, and nothing may raise past main()
BAD_EVERYWHERE = {
    "simulate: negative days": (
        ["simulate", "--patient", "adult#001", "--days", "-1", "--out", "{d}/t.csv"],
        ["--days"],
    ),
    "baseline: unknown method": (["baseline", "--method", "mpc", "--out", "{d}/b"], ["mpc"]),
    "baseline: into a folder of other files": (
        ["baseline", "--patients", "adult#001", "--rollouts", "1", "--days", "0.1", "--out", "{d}"],
        ["new or empty"],
    ),
    "run: negative minutes": (["run", "--minutes", "-1", "--out", "{d}/r"], ["--minutes"]),
    "run: nan minutes": (["run", "--minutes", "nan", "--out", "{d}/r"], ["--minutes"]),
    "run: unknown patient": (["run", "--patients", "adult#999", "--out", "{d}/r"], ["adult#999"]),
    "run: zero rollouts": (["run", "--rollouts", "0", "--out", "{d}/r"], ["--rollouts"]),
    "run: a file as the folder": (["run", "--out", "{d}/scratch.ckpt"], ["not a folder"]),
    "train: source of another method's action map": (
        TRAIN + ["--source-checkpoint", "{d}/ma.pt", "--out", "{d}/t"],
        ["variant='ma'"],
    ),
    "train: source of another network": (
        TRAIN + ["--source-checkpoint", "{d}/laptop.pt", "--out", "{d}/t"],
        ["does not match"],
    ),
    "train: source for a method from scratch": (
        [
            "train",
            "--method",
            "rl-scratch",
            "--patients",
            "adult#001",
            "--preset",
            "smoke",
            "--source-checkpoint",
            "{d}/scratch.ckpt",
            "--out",
            "{d}/t",
        ],
        ["only rl-trans"],
    ),
    "train: corrupt source": (
        TRAIN + ["--source-checkpoint", "{d}/corrupt.pt", "--out", "{d}/t"],
        ["corrupt"],
    ),
    "train: type of a setting": (TRAIN + ["--set", "utd=abc", "--out", "{d}/t"], ["utd"]),
    "train: resume of no job": (["train", "--resume", "{d}"], ["job.json"]),
    "paper: unknown scale": (["paper", "--scale", "huge", "--out", "{d}/p"], ["huge"]),
    "paper: resume of no job": (["paper", "--resume", "{d}"], ["paper.json"]),
    "evaluate: corrupt checkpoint": (
        ["evaluate", "--checkpoint", "{d}/corrupt.pt", "--out", "{d}/e"],
        ["corrupt"],
    ),
    "evaluate: unknown baseline": (
        [
            "evaluate",
            "--checkpoint",
            "{d}/scratch.ckpt",
            "--baselines",
            "mpc",
            "--rollouts",
            "1",
            "--days",
            "0.1",
            "--out",
            "{d}/e",
        ],
        ["mpc"],
    ),
    "evaluate: unknown patient": (
        ["evaluate", "--checkpoint", "{d}/scratch.ckpt", "--patient", "adult#999", "--out", "{d}/e"],
        ["adult#999"],
    ),
    "report: no folder": (["report", "{d}/missing"], ["not a folder"]),
    "report: not a job folder": (["report", "{d}"], ["summary.json"]),
}


@pytest.mark.parametrize("case", list(BAD_EVERYWHERE))
def test_every_subcommand_refuses_bad_values_with_one_line_and_writes_nothing(case, tmp_path, capsys):
    (tmp_path / "corrupt.pt").write_bytes(b"not a checkpoint")
    _checkpoint(tmp_path / "ma.pt", "smoke", "rl-ma")
    _checkpoint(tmp_path / "laptop.pt", "laptop", "rl-scratch")
    _checkpoint(tmp_path / "scratch.ckpt", "smoke", "rl-scratch")

    def files():
        return {p: p.is_file() and p.read_bytes() for p in tmp_path.rglob("*")}

    before = files()
    argv, needles = BAD_EVERYWHERE[case]
    rc, _, err = run_main([a.format(d=tmp_path) for a in argv], capsys)
    assert_one_line_error(rc, err, *needles)
    assert files() == before


# ------------------------------------------------------- help, usage, --device
def _commands():
    """{command (``cohort sample`` for a sub-command): its parser}, every option built."""
    import argparse

    from glucorl.cli import build_parser

    out = {}

    def walk(parser, path):
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sp in a.choices.items():
                    out[" ".join(path + [name])] = sp
                    walk(sp, path + [name])

    walk(build_parser(), [])
    return out


def test_every_option_has_help_and_help_shows_every_default():
    import argparse

    from glucorl.cli.args import HelpFormatter

    fmt = HelpFormatter("launch.py")
    by_hand = set()
    for command, parser in _commands().items():
        for a in parser._actions:
            if isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)):
                continue
            name = "/".join(a.option_strings) or a.dest
            assert a.help, f"{command} {name} has no help"
            if a.option_strings and a.default not in (None, []) and a.nargs != 0:
                assert "default" in fmt._get_help_string(a).lower(), f"{command} {name} hides its default"
                if "default" in a.help.lower():
                    by_hand.add(f"{command} {a.option_strings[0]}")
    # the formatter shows a default; by hand only where the value would say less than words
    # (a dict of simulator settings; the 30 patients' names for "all")
    assert by_hand == {"simulate --schedule", "baseline --patients"}


def test_version_is_the_installed_package_version():
    from importlib.metadata import version

    p = launch("--version")
    assert p.returncode == 0 and p.stdout.strip() == f"launch.py (glucorl) {version('glucorl')}", p


def test_help_shows_defaults_and_usage_lines_show_what_is_required(capsys):
    rc, out, _ = run_main(["baseline", "--help"], capsys)
    assert rc == 0
    flat = " ".join(out.split())
    assert "test rollouts per patient (default: 100)" in flat and "(default: bb,pid,pidma)" in flat
    assert "(default: all)" in flat and "(default: 3000)" in flat
    rc, out, _ = run_main(["train", "--help"], capsys)
    usage = out.split("\n\n")[0]
    assert "train --method METHOD --patients NAMES --out DIR [options]" in usage
    assert "train --resume DIR [options]" in usage and "[--method" not in usage
    rc, out, _ = run_main(["simulate", "--help"], capsys)
    usage = " ".join(out.split("\n\n")[0].split())
    assert " --patient PATIENT " in usage and " --out OUT " in usage and "[--device DEVICE]" in usage
    assert "where the simulator runs" in out and "(default: cpu)" in out
    rc, out, _ = run_main(["evaluate", "--help"], capsys)
    assert "(--checkpoint PT | --controller MODULE:CLASS)" in " ".join(out.split())
    rc, out, _ = run_main(["paper", "--help"], capsys)
    assert "paper --dry-run" in out.split("\n\n")[0]


#: the least each command that takes --device needs beside it ({d}: the test's folder)
DEVICE_COMMANDS = {
    "simulate": ["--patient", "adult#001", "--days", "0.1", "--out", "{d}/t.csv"],
    "train": [
        "--method",
        "rl-scratch",
        "--patients",
        "adult#001",
        "--preset",
        "smoke",
        "--no-dashboard",
        "--out",
        "{d}/job",
    ],
}


def test_the_commands_with_a_device_are_the_ones_checked_here():
    assert sorted(
        c for c, p in _commands().items() if any("--device" in a.option_strings for a in p._actions)
    ) == sorted(DEVICE_COMMANDS)


@pytest.mark.parametrize("command", list(DEVICE_COMMANDS))
@pytest.mark.parametrize(
    "device, needles",
    [
        ("gpu", ["invalid device 'gpu'", "cpu, cuda or cuda:N"]),
        ("cuda:x", ["invalid device 'cuda:x'"]),
        ("cuda:99", ["--device cuda:99"]),  # no machine has 100 GPUs
    ],
)
def test_every_command_with_a_device_checks_it_in_one_line(command, device, needles, tmp_path, capsys):
    argv = [command, *(a.format(d=tmp_path) for a in DEVICE_COMMANDS[command]), "--device", device]
    rc, _, err = run_main(argv, capsys)
    assert_one_line_error(rc, err, *needles)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="this torch has a GPU")
@pytest.mark.parametrize("command", list(DEVICE_COMMANDS))
def test_cuda_on_a_cpu_only_torch_is_one_error_line(command, tmp_path, capsys):
    argv = [command, *(a.format(d=tmp_path) for a in DEVICE_COMMANDS[command]), "--device", "cuda"]
    rc, _, err = run_main(argv, capsys)
    assert_one_line_error(rc, err, "--device cuda", "no CUDA device is available")
    assert list(tmp_path.iterdir()) == []


def test_refilling_a_lost_buffer_is_a_resumes_option(tmp_path, capsys):
    for argv in (
        [
            "train",
            "--method",
            "rl-scratch",
            "--patients",
            "adult#001",
            "--preset",
            "smoke",
            "--out",
            tmp_path / "t",
            "--refill-lost-buffer",
        ],
        ["paper", "--scale", "smoke", "--out", tmp_path / "p", "--refill-lost-buffer"],
    ):
        rc, _, err = run_main(argv, capsys)
        assert rc == 2 and "--refill-lost-buffer is a resume's" in err
        assert not (tmp_path / "t").exists() and not (tmp_path / "p").exists()
