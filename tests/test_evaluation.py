"""Seed pools (protocol §3) and the evaluation harness and its outputs (protocol §7)."""

import csv
import json

import numpy as np
import pytest
import torch

from glucorl import patients as patient_table
from glucorl import seeds as pools
from glucorl.controllers import DESCRIPTIONS, make_controller
from glucorl.evaluation import (
    ROLLOUT_COLUMNS,
    Rollouts,
    baseline_factory,
    get_protocol,
    run_rollouts,
    seeds_for_test,
    write_results,
)
from glucorl.simulation.simulator import Simulator

PATIENTS = ["adult#001", "child#001"]
STEPS_PER_DAY = 288


# ---------------------------------------------------------------------------- seeds


def test_seed_pools_never_overlap():
    n = 20_000  # resets of a long training run
    train = {pools.train_seed(b, i) for b in (0, 1, 2) for i in range(n)}
    val = {pools.validation_seed(b, i) for b in (0, 1, 2) for i in range(n)}
    test = {pools.seed_for_test(b, k) for b in (0, 1, 2) for k in range(100)}
    assert not (train & test) and not (val & test) and not (train & val)
    assert test == {2_000_000 + b * pools.BLOCK + k for b in (0, 1, 2) for k in range(100)}
    assert (
        pools.validation_seed(2, 5) == 1_000_005 + 2 * pools.BLOCK
        and pools.train_seed(1, 3) == pools.BLOCK + 3
    )
    assert seeds_for_test(1, 3) == [2_000_000 + pools.BLOCK + k for k in range(3)]
    assert {pools.pool_of(s) for s in train} == {"train"}
    assert {pools.pool_of(s) for s in val} == {"validation"}
    assert {pools.pool_of(s) for s in test} == {"test"}


def test_check_pool_refuses_a_test_seed_in_training():
    pools.check_pool([0, 1, 999_999], "train")
    pools.check_pool([3_000_000], "screen")
    pools.check_pool(seeds_for_test(0, 100), "test")
    for bad in (2_000_000, 2_000_099 + 2, 1_000_000):
        with pytest.raises(pools.SeedPoolError, match="not train"):
            pools.check_pool([3, bad], "train")
    with pytest.raises(pools.SeedPoolError):
        pools.check_pool([-1], "train")
    with pytest.raises(pools.SeedPoolError):
        pools.check_pool([3_000_000], "test")
    with pytest.raises(pools.SeedPoolError):
        pools.check_pool([4_000_000], "screen")
    # a training counter can never run into the validation/test pools
    with pytest.raises(pools.SeedPoolError):
        pools.train_seed(2, pools.BLOCK)
    assert issubclass(pools.SeedPoolError, ValueError)


# ---------------------------------------------------------------------------- rollouts


@pytest.fixture(scope="module")
def protocol():
    return get_protocol("paper")


@pytest.fixture(scope="module")
def small(protocol):
    """2 patients × 3 test seeds × 1 day for bb (random carb errors) and pid."""
    seeds = seeds_for_test(0, 3)
    names = [p for p in PATIENTS for _ in seeds]
    rows_s = [s for _ in PATIENTS for s in seeds]
    out = {}
    for method in ("bb", "pid"):
        r = run_rollouts(baseline_factory(method, protocol), names, rows_s, protocol, days=1)
        out[method] = (r, r.metrics())
    return out


def test_rollout_shapes(small):
    r, m = small["bb"]
    assert r.patients == ["adult#001"] * 3 + ["child#001"] * 3
    assert r.seeds == [2_000_000, 2_000_001, 2_000_002] * 2
    for k in ("bg", "cgm", "insulin", "cho"):
        a = getattr(r, k)
        assert a.shape == (6, STEPS_PER_DAY) and np.isfinite(a).all()
    assert (r.cho > 0).any(1).all()  # every rollout has meals
    for k in ("risk", "eu", "hypo", "hyper", "failure", "terminated"):
        assert m[k].shape == (6,)
    np.testing.assert_allclose(m["eu"] + m["hypo"] + m["hyper"], 100.0, atol=1e-6)
    # the seeds matter: different CGM noise and meals per rollout of one patient
    assert not np.allclose(r.bg[0], r.bg[1])
    # the two methods share the warm-up but not the control
    assert not np.allclose(small["pid"][0].insulin, r.insulin)


def test_rollouts_do_not_depend_on_the_batch(small, protocol):
    """The same (patient, seed) gives the same rollout alone or in a bigger, shuffled batch
    split over several simulator batches (CGM noise, meals and BB errors are per row)."""
    r, _ = small["bb"]
    pairs = list(zip(r.patients, r.seeds))
    big = [
        ("child#001", 2_000_002),
        ("adolescent#003", 2_000_000),
        ("adult#001", 2_000_001),
        ("adult#002", 2_000_000),
        ("adult#001", 2_000_000),
        ("child#001", 2_000_000),
        ("adult#001", 2_000_002),
        ("child#001", 7),
        ("child#001", 2_000_001),
    ]
    rb = run_rollouts(
        baseline_factory("bb", protocol),
        [p for p, _ in big],
        [s for _, s in big],
        protocol,
        days=1,
        max_batch=4,
    )
    assert rb.bg.shape == (len(big), STEPS_PER_DAY)
    for i, pair in enumerate(pairs):
        j = big.index(pair)
        for k in ("bg", "cgm", "insulin", "cho"):
            np.testing.assert_allclose(
                getattr(rb, k)[j], getattr(r, k)[i], rtol=1e-6, atol=1e-6, err_msg=f"{pair} {k}"
            )
    # and a row that differs only in its seed differs
    assert not np.allclose(rb.bg[big.index(("child#001", 7))], rb.bg[0])


class _Recorder:
    """Basal insulin; records the clock and the previous step's mean BG at every act."""

    def __init__(self, sim):
        self.t, self.last_bg, self.resets = [], [], 0

    def reset(self, sim, rows=None):
        self.resets += 1

    def act(self, sim):
        self.t.append(sim.t.clone())
        self.last_bg.append(sim.last("bg").clone())
        return sim.basal


@pytest.mark.parametrize("warmup", ["stored", "simulated"])
def test_warm_up_day_is_excluded(warmup):
    protocol = get_protocol("paper", warmup=warmup)
    made = []

    def make(sim):
        made.append(_Recorder(sim))
        return made[-1]

    names, seeds = PATIENTS, seeds_for_test(0, 2)
    r = run_rollouts(make, names, seeds, protocol, days=0.5)
    (c,) = made
    assert c.resets == 1
    assert len(c.t) == STEPS_PER_DAY // 2
    for i, t in enumerate(c.t):  # the controller starts at minute 1440
        assert t.tolist() == [1440 + 5 * i] * 2
    # trace column i is the step (1440 + 5i, 1440 + 5i + 5]
    got = torch.stack(c.last_bg[1:], 1).numpy()
    np.testing.assert_allclose(r.bg[:, :-1], got, rtol=1e-6)
    basal = np.array([[patient_table.table().get(n).basal] for n in names])
    np.testing.assert_allclose(r.insulin, np.broadcast_to(basal, r.insulin.shape), rtol=1e-6)
    # a fresh simulator started the same way (the stored state, or a warm-up day under the
    # ideal BB) reaches the state the first trace step started from
    sim = Simulator(
        patient_table.table().rows(names), seeds, protocol.sim, days=protocol.warmup_days + 0.5 + 1
    )
    if warmup == "stored":
        starts = [patient_table.table().stored_start(n) for n in names]
        sim.start_stored(starts)
        table = [s.bg[-1] for s in starts]
        np.testing.assert_allclose(c.last_bg[0].numpy(), table, rtol=1e-12)
    else:
        sim.warm_up(make_controller("bb", sim), 1440)
    np.testing.assert_allclose(c.last_bg[0].numpy(), sim.last("bg").numpy(), rtol=1e-9)
    first = sim.step(sim.basal)
    np.testing.assert_allclose(r.bg[:, 0], first.bg.numpy(), rtol=1e-6)
    np.testing.assert_allclose(r.cho[:, 0], first.cho.numpy(), rtol=1e-6, atol=1e-7)


class _Overdose:
    """30 U/min for adults (BG crashes below 10 mg/dL), basal for the others."""

    def __init__(self, sim):
        self.adult = torch.tensor([n.startswith("adult") for n in sim.names])

    def reset(self, sim, rows=None):
        pass

    def act(self, sim):
        return torch.where(self.adult, torch.full_like(sim.basal, 30.0), sim.basal)


def test_terminated_flags_rollouts_leaving_10_1000(protocol):
    r = run_rollouts(
        _Overdose, ["adult#001", "child#001", "adult#003"], seeds_for_test(1, 3), protocol, days=0.5
    )
    m = r.metrics()
    assert m["terminated"].tolist() == [True, False, True]
    assert m["failure"].tolist() == [True, False, True]
    assert r.bg[0].min() < 10 and r.bg[1].min() > 10
    # the thresholds: BG < 10 or > 1000 mg/dL, on any step
    T = 12
    bg = np.full((5, T), 120.0, np.float32)
    bg[1, 3], bg[2, 7], bg[3, 0], bg[4, -1] = 9.9, 1000.5, 10.0, 1000.0
    hand = Rollouts(["adult#001"] * 5, list(range(5)), bg, bg.copy(), np.zeros_like(bg), np.zeros_like(bg))
    assert hand.metrics()["terminated"].tolist() == [False, True, True, False, False]


# ---------------------------------------------------------------------------- outputs


def test_write_results_files(small, tmp_path):
    meta = {
        "preset": "paper",
        "rollouts": 3,
        "days": 1,
        "patients": PATIENTS,
        "seed_base": 0,
        "protocol": get_protocol("paper").to_dict(),
        "seeds": {"pool": "test", "first": 2_000_000, "last": 2_000_002},
    }
    out = tmp_path / "res"
    out.mkdir()
    summary = write_results(out, small, meta, title="Test evaluation")
    assert sorted(p.name for p in out.iterdir()) == [
        "risk_by_patient.png",
        "rollouts.csv",
        "summary.json",
        "table.md",
    ]  # no temp files
    data = json.loads((out / "summary.json").read_text())
    assert data == json.loads(json.dumps(summary))
    assert data["settings"] == json.loads(json.dumps(meta)) | {
        "methods": {"bb": DESCRIPTIONS["bb"], "pid": DESCRIPTIONS["pid"]}
    }
    assert set(data["methods"]) == {"bb", "pid"}
    for method, (_, m) in small.items():
        s = data["methods"][method]
        for k in ("risk", "eu", "hypo", "hyper"):
            q25, med, q75 = np.percentile(m[k], [25, 50, 75])
            assert s[k] == pytest.approx({"median": med, "q25": q25, "q75": q75})
        assert s["fail_rate"] == pytest.approx(100.0 * m["failure"].mean())
        assert 0.0 <= s["fail_rate"] <= 100.0
        assert set(data["by_group"][method]) == {"child", "adult"}
    assert "bb_vs_pid" in data["comparisons"]

    table = (out / "table.md").read_text()
    # the caption names the protocol that produced the table
    caption = table.split("## All patients")[0]
    for words in (
        "stored state at t = 1440",
        "meals `paper`",
        "sensor `dexcom`",
        "Dbar `paper`",
        "setpoint 140",
        "3 test rollouts × 1 days",
    ):
        assert words in caption, words
    rows = [line for line in table.splitlines() if line.startswith("| BB |")]
    assert len(rows) == 3  # all patients, children, adults
    bb_risk = data["methods"]["bb"]["risk"]
    assert f"| BB | {bb_risk['median']:.2f} ({bb_risk['q25']:.2f}" in table
    assert any(line.startswith("| PID |") for line in table.splitlines())

    with open(out / "rollouts.csv", newline="") as fh:
        reader = csv.DictReader(fh)
        header = reader.fieldnames
        lines = list(reader)
    metric_keys = set(small["bb"][1]) - {"n_valid", "hours"}
    assert header[:3] == ["method", "patient", "seed"]
    assert metric_keys <= set(header) and set(ROLLOUT_COLUMNS) <= set(header)
    assert len(lines) == 2 * 6
    assert [(row["method"], row["patient"], int(row["seed"])) for row in lines] == [
        (meth, p, s) for meth in ("bb", "pid") for p, s in zip(small[meth][0].patients, small[meth][0].seeds)
    ]
    for i, line in enumerate(lines[:6]):
        m = small["bb"][1]
        assert float(line["risk"]) == pytest.approx(m["risk"][i], rel=1e-5)
        assert float(line["min_bg"]) == pytest.approx(m["min_bg"][i], rel=1e-5)
        assert int(line["terminated"]) == int(m["terminated"][i])
        assert all(line[k] != "" for k in header)

    png = (out / "risk_by_patient.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
