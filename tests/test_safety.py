"""The optional safety layer (glucorl.safety): low-glucose suspend, predictive suspend, caps on
the rate and on insulin on board, around any controller or policy; its own row of an
evaluation, the other rows untouched (docs/controllers.md)."""

import json
import math

import numpy as np
import pytest
import torch

import glucorl
from conftest import assert_one_line_error, run_main
from glucorl import patients as patient_table
from glucorl import safety
from glucorl.evaluation import get_protocol, run_rollouts, seeds_for_test


class Overdose:
    """Five times the basal rate, always: it kills a patient within a day."""

    name = "overdose"

    def __init__(self, sim):
        self.rate = 5 * sim.basal

    def reset(self, sim, rows=None):
        pass

    def act(self, sim):
        return self.rate


def _traces(layer, days=1.0, n=4, make=Overdose):
    names = ["adult#001", "child#001"] * (n // 2)
    seeds = seeds_for_test(0, n)
    guarded = run_rollouts(safety.wrap_factory(make, layer), names, seeds, get_protocol("paper"), days)
    bare = run_rollouts(make, names, seeds, get_protocol("paper"), days)
    return guarded, bare


def test_low_glucose_suspend_stops_insulin_below_the_threshold_and_only_there():
    guarded, bare = _traces(safety.get("lgs"))
    before = guarded.cgm[:, :-1]  # what each step's decision read
    act = guarded.insulin[:, 1:]
    basal5 = bare.insulin[:, 1:]
    assert (before < 70).any() and (act[before < 70] == 0).all()
    np.testing.assert_allclose(act[before >= 70], basal5[before >= 70], rtol=1e-6)
    mb, mg = bare.metrics(), guarded.metrics()
    assert mb["failure"].all() and mg["failure"].mean() < mb["failure"].mean()
    assert np.median(mg["risk"]) < np.median(mb["risk"]) / 5


def test_predictive_suspend_acts_on_the_trend_before_the_threshold():
    layer = safety.get("plgs")
    guarded, bare = _traces(layer)
    cgm, act = guarded.cgm.astype(np.float64), guarded.insulin[:, 1:]
    k = int(layer.trend / 5)
    now, past = cgm[:, k:-1], cgm[:, : -1 - k]
    predicted = now + (now - past) / layer.trend * layer.horizon
    stop = (now < 70) | (predicted < 80)
    assert (act[:, k:][stop] == 0).all()
    assert (act[:, k:][~stop] > 0).all()
    assert (stop & (now >= 70)).any()  # suspended on the prediction alone
    assert guarded.metrics()["failure"].sum() <= _traces(safety.get("lgs"))[0].metrics()["failure"].sum()


def test_insulin_on_board_above_basal_never_exceeds_the_cap():
    layer = safety.SafetyLayer("iob", max_iob=1.5)
    guarded, _ = _traces(layer, days=0.5)
    basal = torch.tensor([patient_table.table().get(p).basal for p in guarded.patients], dtype=torch.float64)
    above = (torch.as_tensor(guarded.insulin, dtype=torch.float64) - basal[:, None]) * 5  # U per step
    T = above.shape[1]
    ages = (torch.arange(T, dtype=torch.float64)[:, None] - torch.arange(T)[None, :] + 0.5) * 5
    share = torch.where(ages > 0, safety.iob_fraction(ages, layer.peak, layer.dia), torch.zeros(()))
    iob = above @ share.T  # on board after each step (float32 traces)
    assert iob.max() <= 1.5 * (1 + 1e-4) and iob.max() > 1.4  # the cap held, and it bit


def test_the_insulin_curve_is_one_at_the_dose_and_zero_after_its_duration():
    t = torch.tensor([0.0, 75.0, 180.0, 359.0, 360.0, 600.0], dtype=torch.float64)
    f = safety.iob_fraction(t)
    assert f[0] == pytest.approx(1.0) and f[-2:].tolist() == [0.0, 0.0]
    assert (f[:-1].diff() < 0).all() and 0 < f[3] < 1e-3
    m = torch.arange(0.0, 360.0, 0.5, dtype=torch.float64)
    activity = -safety.iob_fraction(m).diff()
    assert float(m[activity.argmax()]) == pytest.approx(75.0, abs=1.0)  # its activity peaks at `peak`
    assert float(m[(-safety.iob_fraction(m, peak=55.0, dia=300.0).diff()).argmax()]) == pytest.approx(
        55.0, abs=1.0
    )


def test_rate_cap_and_named_layers_and_bad_specs():
    guarded, bare = _traces(safety.get("max_rate=2"), days=0.25, n=2)
    np.testing.assert_allclose(guarded.insulin, bare.insulin * 2 / 5, rtol=1e-6)
    assert safety.get("suspend_below=65, max_iob=off").suspend_below == 65.0
    for bad, needle in [
        ("xyz", "unknown safety layer"),
        ("max_rate=-1", "a number >= 0"),
        ("max_iob=abc", "a number or off"),
        ("max_iob=off", "does nothing"),
        ("peak=200,max_iob=1", "less than half"),
    ]:
        with pytest.raises(ValueError, match=needle):
            safety.get(bad)


def test_evaluate_with_safety_adds_a_row_and_leaves_the_others_as_they_were(tmp_path, capsys):
    argv = [
        "evaluate",
        "--controller",
        "test_safety:Overdose",
        "--patients",
        "adult#001",
        "--rollouts",
        2,
        "--days",
        0.5,
        "--quiet",
    ]
    rc, _, err = run_main(argv + ["--out", tmp_path / "plain"], capsys)
    assert rc == 0, err
    rc, out, err = run_main(argv + ["--safety", "plgs", "--out", tmp_path / "safe"], capsys)
    assert rc == 0, err
    assert [line.split(":")[0].strip() for line in out.splitlines()[:4]] == [
        "overdose",
        "overdose+plgs",
        "pid",
        "bb",
    ]
    plain = (tmp_path / "plain" / "rollouts.csv").read_text().splitlines()
    safe = (tmp_path / "safe" / "rollouts.csv").read_text().splitlines()
    assert [r for r in safe if not r.startswith("overdose+plgs,")] == plain  # never mixed in
    summary = json.loads((tmp_path / "safe" / "summary.json").read_text())
    assert "no insulin while CGM < 70 mg/dL" in summary["settings"]["methods"]["overdose+plgs"]
    assert summary["methods"]["overdose+plgs"]["fail_rate"] < summary["methods"]["overdose"]["fail_rate"]
    rc, _, err = run_main(argv + ["--safety", "lgs,suspend_below=60", "--out", tmp_path / "bad"], capsys)
    assert_one_line_error(rc, err, "--safety", "unknown safety layer")
    assert not (tmp_path / "bad").exists()


def test_a_checkpoint_behind_the_safety_layer(tmp_path, capsys):
    from glucorl.agents import checkpoints, stacked
    from glucorl.agents.config import make_config

    cfg = make_config("smoke", "rl-scratch")
    states = stacked.to_states(
        *stacked.init_params(cfg.net, cfg.env.obs_shape, [0]), cfg.net, cfg.env.obs_shape
    )
    checkpoints.save(tmp_path / "p.pt", cfg, "adult#001", states[0], {"epoch": 0})
    argv = ["evaluate", "--checkpoint", tmp_path / "p.pt", "--rollouts", 2, "--days", 0.5]
    rc, _, err = run_main(argv + ["--out", tmp_path / "plain"], capsys)
    assert rc == 0, err
    rc, _, err = run_main(argv + ["--safety", "cap", "--out", tmp_path / "safe"], capsys)
    assert rc == 0, err
    safe = json.loads((tmp_path / "safe" / "summary.json").read_text())
    assert list(safe["methods"]) == ["rl-scratch", "rl-scratch+cap", "pid", "bb"]
    assert "rate at most 4 x basal" in safe["settings"]["methods"]["rl-scratch+cap"]
    plain = (tmp_path / "plain" / "rollouts.csv").read_text().splitlines()
    rows = (tmp_path / "safe" / "rollouts.csv").read_text().splitlines()
    assert [r for r in rows if not r.startswith("rl-scratch+cap,")] == plain
    # and the Python API takes the loaded policy with a layer of its own
    ev = glucorl.evaluate_controller(
        glucorl.load_policy(tmp_path / "p.pt"),
        patients="adult#001",
        rollouts=1,
        days=0.25,
        baselines=[],
        safety=safety.SafetyLayer("mine", max_rate=1.0),
    )
    r, _ = ev.results["rl-scratch+mine"]
    assert r.insulin.max() <= patient_table.table().get("adult#001").basal * (1 + 1e-6)
    assert math.isfinite(ev.summary["methods"]["rl-scratch+mine"]["risk"]["median"])
