"""The protocol as the authors ran it (protocol §3-§5): the stored start, the named variants of
the baselines and the predictable-meal schedule."""

import json

import numpy as np
import pytest
import torch

from glucorl import patients as patient_table
from glucorl.controllers import make_controller
from glucorl.envs import EnvConfig, GlucoseEnv, observation
from glucorl.evaluation import baseline_factory, get_protocol, run_rollouts, seeds_for_test
from glucorl.simulation.meals import daily_carbs, predictable_slots
from glucorl.simulation.simulator import SimConfig, Simulator, meal_lists

PATIENTS = ["child#002", "adult#001"]
STATE_COLUMNS = [f"x{i}" for i in range(13)]


def _table_rows(name):
    """The shared tables read independently of glucorl.patients."""
    import csv
    from importlib import resources

    with resources.files("glucorl.data").joinpath("authors_warmup_state.csv").open() as fh:
        state = [float(r[c]) for r in csv.DictReader(fh) if r["patient"] == name for c in STATE_COLUMNS]
    with resources.files("glucorl.data").joinpath("authors_warmup_history.csv").open() as fh:
        hist = [r for r in csv.DictReader(fh) if r["patient"] == name]
    return np.array(state), hist


class _FirstLook:
    """Wraps a baseline; records the state, clock and observation the first act sees."""

    seen: list = []

    def __init__(self, inner, sim):
        self.inner = inner
        self.first = True

    def reset(self, sim, rows=None):
        self.inner.reset(sim, rows)

    def act(self, sim):
        if self.first:
            _FirstLook.seen.append(
                {
                    "state": sim.state.clone(),
                    "t": sim.t.clone(),
                    "obs": observation(sim, EnvConfig()).clone(),
                    "reading": sim.reading.clone(),
                }
            )
            self.first = False
        return self.inner.act(sim)


def _first_look(method, patients, seeds, protocol):
    _FirstLook.seen = []
    inner = baseline_factory(method, protocol)
    run_rollouts(lambda sim: _FirstLook(inner(sim), sim), patients, seeds, protocol, days=0.05)
    return _FirstLook.seen[0]


def test_stored_start_is_the_same_for_every_seed_and_method():
    protocol = get_protocol("paper")
    assert protocol.warmup == "stored"
    looks = [
        _first_look(m, PATIENTS, [s, s], protocol) for m in ("pid", "bb") for s in (2_000_000, 2_000_057)
    ]
    for look in looks:
        assert look["t"].tolist() == [1440, 1440]
        for i, name in enumerate(PATIENTS):
            state, _ = _table_rows(name)
            np.testing.assert_array_equal(look["state"][i].numpy(), state)
    for look in looks[1:]:
        torch.testing.assert_close(look["obs"], looks[0]["obs"], rtol=0, atol=0)
    # the reading shown at t = 1440 is the stored Gsub plus each seed's own noise
    assert not torch.equal(looks[0]["reading"], looks[1]["reading"])


def test_stored_start_first_observation_is_the_tables_last_48_steps():
    look = _first_look("pid", PATIENTS, seeds_for_test(0, 2), get_protocol("paper"))
    for i, name in enumerate(PATIENTS):
        _, hist = _table_rows(name)
        assert len(hist) == 289 and int(hist[-1]["minute"]) == 1440
        last = hist[-48:]
        cgm = np.array([float(r["cgm"]) for r in last])
        ins = np.array([float(r["insulin"]) for r in last])
        basal = patient_table.table().get(name).basal
        expect = np.stack([np.log(cgm / 140.0), np.log1p(ins / basal)]).astype(np.float32)
        np.testing.assert_allclose(look["obs"][i].numpy(), expect, rtol=1e-6, atol=1e-7)


def test_stored_start_eating_model_at_reset_and_day_zero_meals_skipped():
    sim = Simulator(patient_table.table().rows(PATIENTS), [5, 6], SimConfig(dbar_units="paper"), days=3)
    day0 = [[m for m in row if m[0] < 1440] for row in sim._meal_lists]
    assert all(day0)  # the schedule has meals on day 0 ...
    sim.start_stored([patient_table.table().stored_start(n) for n in PATIENTS])
    assert torch.equal(sim.eat, torch.zeros_like(sim.eat))  # plate empty, last_Qsto 0
    res = sim.step(sim.basal)
    assert float(res.meal.sum()) == 0.0  # ... which are not served at 1440
    served = 5 * sum(float(sim.step(sim.basal).meal.sum()) for _ in range(287))  # g/min × 5 min
    first_day = sum(g for row in sim._meal_lists for m, g in row if 1440 <= m < 2880 - 5)
    assert served == pytest.approx(first_day) and served > 0  # day 1's meals are


def test_stored_and_simulated_starts_share_the_seeds_meals():
    """Switching the start changes the state at t = 1440 only: the same meals follow."""
    seeds = seeds_for_test(0, 3)
    names = ["adult#001"] * 3
    served = {}
    for warmup in ("stored", "simulated"):
        protocol = get_protocol("paper", warmup=warmup)
        meals = []

        class Watch:
            def __init__(self, sim):
                self.pid = make_controller("pid", sim)

            def reset(self, sim, rows=None):
                self.pid.reset(sim, rows)

            def act(self, sim):
                meals.append(sim.upcoming_meals().clone())
                return self.pid.act(sim)

        run_rollouts(Watch, names, seeds, protocol, days=1)
        served[warmup] = torch.stack(meals)
    assert float(served["stored"].sum()) > 0
    torch.testing.assert_close(served["stored"], served["simulated"], rtol=0, atol=0)


def test_training_env_resets_to_the_stored_start():
    cfg = EnvConfig(episode_days=15 / 1440)  # 3 steps
    env = GlucoseEnv(PATIENTS, cfg, seed_base=0)
    td = env.reset()
    for i, name in enumerate(PATIENTS):
        np.testing.assert_array_equal(env.sim.state[i].numpy(), _table_rows(name)[0])
    first_obs = td["observation"].clone()
    for _ in range(3):  # 3 steps: the episode truncates
        td = env.step(td.set("action", torch.zeros(2, 1)))["next"]
    assert td["truncated"].all()
    # a partial reset of row 1 only: back to the stored state and observation
    td.set("_reset", torch.tensor([[False], [True]]))
    out = env.reset(td)
    np.testing.assert_array_equal(env.sim.state[1].numpy(), _table_rows(PATIENTS[1])[0])
    assert int(env.sim.t[1]) == 1440 and int(env.sim.t[0]) == 1440 + 15
    torch.testing.assert_close(out["observation"][1], first_obs[1], rtol=0, atol=0)


def test_warmup_settings_are_checked():
    for bad in (
        {"warmup": "yesterday"},
        {"warmup": "stored", "warmup_days": 2},
        {"warmup": "simulated", "warmup_controller": "mpc"},
    ):
        with pytest.raises(ValueError, match="warmup"):
            EnvConfig(**bad)
    EnvConfig(warmup="simulated", warmup_days=2)


# ---------------------------------------------------------------------------- variants


def _risks(method, **protocol_args):
    protocol = get_protocol("paper", **protocol_args)
    r = run_rollouts(
        baseline_factory(method, protocol), ["adult#001"] * 2, seeds_for_test(0, 2), protocol, days=1
    )
    return r.metrics()["risk"], r


@pytest.mark.parametrize(
    "variant, default", [("bb-noisy", "bb"), ("pid-tuning", "pid"), ("pidma-tuning", "pidma")]
)
def test_named_baseline_variants_differ_from_the_default(variant, default):
    rv, tv = _risks(variant)
    rd, td = _risks(default)
    assert not np.allclose(tv.insulin, td.insulin)
    assert not np.allclose(rv, rd)


@pytest.mark.parametrize(
    "protocol_args",
    [
        {"warmup": "simulated"},
        {"meals": "predictable:1"},
        {"meals": "predictable-kg:1"},
        {"meals": "paper-real-age"},
    ],
)
def test_protocol_variants_differ_from_the_default(protocol_args):
    rv, tv = _risks("pid", **protocol_args)
    rd, td = _risks("pid")
    assert not np.allclose(tv.bg, td.bg)


def test_predictable_meals_follow_spec_4():
    p = patient_table.table().get("adult#003")
    carbs = daily_carbs(p)
    bounds = [(300, 600), (600, 960), (960, 1320)]
    for sd, spread in ((0.1, 30), (10.0, None)):
        days = meal_lists(f"predictable:{sd}", [p] * 40, list(range(40)), 3)
        for row in days:
            assert len(row) == 9  # 3 meals a day, always
            for i, (minute, grams) in enumerate(row):
                lo, hi = bounds[i % 3]
                assert lo <= minute % 1440 <= hi
                assert grams == round(carbs * (1.1, 1.3, 1.55)[i % 3] / 4.4)
        if spread:  # SD 6 min: within 30 min of 7:30, 13:00, 19:00
            for row in days:
                for i, (minute, _) in enumerate(row):
                    assert abs(minute % 1440 - (450, 780, 1140)[i % 3]) <= spread
    wide = [m % 1440 for row in days for m, _ in row[::3]]
    assert max(wide) - min(wide) > 200  # SD 10 h: spread over the bounds
    per_kg = meal_lists("predictable-kg:1", [p], [0], 1)[0]
    assert [g for _, g in per_kg] == [round(p.bw * k) for k in (0.7, 1.1, 1.25)]
    with pytest.raises(ValueError, match="meals"):
        SimConfig(meals="predictable:-1")
    with pytest.raises(ValueError, match="meals"):
        SimConfig(meals="predictable")
    assert len(predictable_slots(p, 1.0)) == 3


def test_cli_reaches_the_variants(tmp_path):
    from glucorl.cli import main

    out = tmp_path / "b"
    rc = main(
        [
            "baseline",
            "--method",
            "bb-noisy,pid-tuning,pidma",
            "--patients",
            "adult#001",
            "--rollouts",
            "2",
            "--days",
            "0.5",
            "--meals",
            "predictable:0.1",
            "--warmup",
            "simulated",
            "--quiet",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert list(s["methods"]) == ["bb-noisy", "pid-tuning", "pidma"]
    assert s["settings"]["protocol"]["sim"]["meals"] == "predictable:0.1"
    assert s["settings"]["protocol"]["warmup"] == "simulated"
    table = (out / "table.md").read_text()
    assert "meals `predictable:0.1`" in table and "simulated warm-up" in table
    with pytest.raises(SystemExit) as exc:  # argparse: one "error:" line, exit 2
        main(["baseline", "--meals", "predictable:x", "--out", str(tmp_path / "c")])
    assert exc.value.code == 2 and not (tmp_path / "c").exists()
