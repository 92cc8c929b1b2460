"""Your own controller on the test protocol (``glucorl.evaluate_controller``, ``launch.py
evaluate --controller``): beside PID and BB on the same seeds, the same files as the other
evaluations, and bad controllers refused in one line (docs/controllers.md)."""

import json
import os

import numpy as np
import pytest

import glucorl
from conftest import assert_one_line_error, run_main
from glucorl import patients as patient_table
from glucorl.evaluation import RESULT_EXTRAS, RESULT_FILES
from glucorl.user_controller import ControllerError

#: the user's module, as a file on disk (the command line imports it from there)
MODULE = '''
import torch


class ConstantBasal:
    """The patient's basal rate u2ss*BW/6000, always."""

    name = "constant-basal"

    def __init__(self, sim):
        self.rate = sim.basal.clone()

    def reset(self, sim, rows=None):
        pass

    def act(self, sim):
        return self.rate


class Misbehaves:
    """Basal, then after an hour BAD for the last row."""

    BAD = float("nan")

    def __init__(self, sim):
        self.rate = sim.basal.clone()

    def reset(self, sim, rows=None):
        pass

    def act(self, sim):
        u = self.rate.clone()
        if int(sim.t[0]) >= 1500:
            u[-1] = self.BAD
        return u


class Negative(Misbehaves):
    BAD = -0.01


class WrongShape(ConstantBasal):
    def act(self, sim):
        return self.rate[:1]


class Raises(ConstantBasal):
    def act(self, sim):
        raise KeyError("cgm_window")


class NoReset:
    def __init__(self, sim):
        pass

    def act(self, sim):
        return sim.basal


class NamedPid(ConstantBasal):
    name = "pid"


NOT_A_CLASS = 3
'''

ARGS = ["--patients", "adult#001,child#001", "--rollouts", 2, "--days", 0.5, "--quiet"]


@pytest.fixture
def module(tmp_path):
    path = tmp_path / "mine.py"
    path.write_text(MODULE)
    return path


def _rows(path):
    import csv

    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_a_users_controller_is_tested_beside_pid_and_bb_on_the_baselines_seeds(module, tmp_path, capsys):
    """A constant-basal controller of the user's gives, row for row, what the built-in basal
    baseline gives on the same test seeds, and PID and BB beside it what `baseline` gives them."""
    out = tmp_path / "mine"
    rc, stdout, err = run_main(
        ["evaluate", "--controller", f"{module}:ConstantBasal", *ARGS, "--out", out], capsys
    )
    assert rc == 0, err
    assert sorted(os.listdir(out)) == sorted(RESULT_FILES + RESULT_EXTRAS)
    assert [line.split(":")[0].strip() for line in stdout.splitlines()[:3]] == ["constant-basal", "pid", "bb"]
    rc, _, err = run_main(["baseline", "--method", "basal,pid,bb", *ARGS, "--out", tmp_path / "base"], capsys)
    assert rc == 0, err
    mine, base = _rows(out / "rollouts.csv"), _rows(tmp_path / "base" / "rollouts.csv")
    rename = {"constant-basal": "basal"}
    key = lambda r: (r["method"], r["patient"], r["seed"])  # noqa: E731
    assert sorted(({**r, "method": rename.get(r["method"], r["method"])} for r in mine), key=key) == sorted(
        base, key=key
    )
    assert {r["seed"] for r in mine} == {"2000000", "2000001"}  # the test pool, base 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["settings"]["methods"]["constant-basal"].startswith(
        "The patient's basal rate u2ss*BW/6000"
    )
    assert "constant-basal_vs_pid" in summary["comparisons"]
    table = (out / "table.md").read_text()
    assert "| constant-basal |" in table and "## Children" in table and "## Adults" in table
    # again into the same folder: the old set is replaced (one_day.png belongs to it)
    rc, _, err = run_main(
        ["evaluate", "--controller", f"{module}:ConstantBasal", *ARGS, "--name", "flat", "--out", out], capsys
    )
    assert rc == 0, err
    assert "flat" in json.loads((out / "summary.json").read_text())["methods"]


def test_the_python_api_writes_nothing_without_out_and_takes_a_policy(tmp_path, monkeypatch):
    from glucorl.agents import checkpoints, stacked
    from glucorl.agents.config import make_config

    monkeypatch.syspath_prepend(str(tmp_path))
    (tmp_path / "mine.py").write_text(MODULE)
    import mine

    monkeypatch.chdir(tmp_path)
    ev = glucorl.evaluate_controller(
        mine.ConstantBasal, patients="adult#001", rollouts=2, days=0.25, baselines=["pid"]
    )
    assert ev.out is None and set(os.listdir(tmp_path)) <= {"mine.py", "__pycache__"}  # nothing written
    assert list(ev.summary["methods"]) == ["constant-basal", "pid"] and ev.name == "constant-basal"
    r, m = ev.results["constant-basal"]
    assert r.insulin.shape == (2, 72) and np.allclose(r.insulin, r.insulin[:, :1])  # constant
    assert "| constant-basal |" in ev.table
    cfg = make_config("smoke", "rl-scratch")
    states = stacked.to_states(
        *stacked.init_params(cfg.net, cfg.env.obs_shape, [0]), cfg.net, cfg.env.obs_shape
    )
    checkpoints.save(tmp_path / "p.pt", cfg, "adult#001", states[0], {"epoch": 0})
    ev = glucorl.evaluate_controller(
        glucorl.load_policy(tmp_path / "p.pt"), patients="adult#001", rollouts=1, days=0.25, baselines=[]
    )
    assert list(ev.summary["methods"]) == ["rl-scratch"]
    assert "policy of checkpoint" in ev.summary["settings"]["methods"]["rl-scratch"]
    with pytest.raises(ControllerError, match="is an instance"):
        glucorl.evaluate_controller(mine.ConstantBasal(_sim()), patients="adult#001", rollouts=1, days=0.1)
    with pytest.raises(ValueError, match="a baseline's"):
        glucorl.evaluate_controller(mine.NamedPid, patients="adult#001", rollouts=1, days=0.1)
    with pytest.raises(ValueError, match="rollouts must be an integer"):
        glucorl.evaluate_controller(mine.ConstantBasal, patients="adult#001", rollouts=0, days=0.1)


def _sim():
    from glucorl.simulation.simulator import Simulator

    return Simulator(patient_table.table().rows(["adult#001"]), [0])


#: (what --controller names, what the one error line must say)
BAD = {
    "unknown module": ("no_such_module_36:X", ["cannot import module 'no_such_module_36'"]),
    "no such file": ("{d}/nowhere.py:X", ["no file"]),
    "not there": ("{m}:Missing", ["has no 'Missing'"]),
    "not module:Class": ("ConstantBasal", ["expected module:Class"]),
    "no reset": ("{m}:NoReset", ["has no reset()"]),
    "not a class": ("{m}:NOT_A_CLASS", ["not a class or a function"]),
    "a baseline's name": ("{m}:NamedPid", ["a baseline's"]),
    "NaN insulin": ("{m}:Misbehaves", ["gave insulin nan U/min", "child#001", "seed 2000001", "minute 1500"]),
    "negative insulin": ("{m}:Negative", ["gave insulin -0.01 U/min", "finite and >= 0"]),
    "wrong shape": ("{m}:WrongShape", ["shape [1] for 4 rows", "expected [4]"]),
    "act raises": ("{m}:Raises", ["act(sim) raised KeyError", "cgm_window"]),
}


@pytest.mark.parametrize("case", list(BAD))
def test_a_bad_controller_is_refused_in_one_line_and_nothing_is_written(case, module, tmp_path, capsys):
    spec, needles = BAD[case]
    before = sorted(os.listdir(tmp_path))
    rc, _, err = run_main(
        ["evaluate", "--controller", spec.format(m=module, d=tmp_path), *ARGS, "--out", tmp_path / "out"],
        capsys,
    )
    assert_one_line_error(rc, err, *needles)
    assert sorted(os.listdir(tmp_path)) == before


@pytest.mark.parametrize(
    "extra, needles",
    [
        (["--checkpoint", "{d}/p.pt", "--name", "x"], ["--name: only with --controller"]),
        (["--checkpoint", "{d}/p.pt", "--preset", "paper", "--seed-base", "1"], ["--preset, --seed-base"]),
        (["--controller", "{m}:ConstantBasal", "--trust-checkpoint"], ["only with --checkpoint"]),
        (["--controller", "{m}:ConstantBasal", "--checkpoint", "{d}/p.pt"], ["not allowed with argument"]),
        ([], ["one of the arguments --checkpoint --controller is required"]),
        (["--controller", "{m}:ConstantBasal", "--baselines", "pid,mpc"], ["unknown baseline 'mpc'"]),
    ],
)
def test_evaluate_refuses_options_of_the_other_kind(extra, needles, module, tmp_path, capsys):
    (tmp_path / "p.pt").write_bytes(b"")
    argv = [a.format(m=module, d=tmp_path) for a in extra]
    rc, _, err = run_main(["evaluate", *argv, "--out", tmp_path / "out"], capsys)
    assert_one_line_error(rc, err, *needles)
    assert not (tmp_path / "out").exists()
