"""The batched simulator against simglucose 0.2.11, its two backends, and its row mechanics."""

import csv
import gzip
import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from glucorl import patients as patient_table
from glucorl.simulation import kernel
from glucorl.simulation.simulator import SimConfig, Simulator

needs_kernel = pytest.mark.skipif(not kernel.available(), reason="no C compiler")


def _noise_free_reference(fixtures):
    plan = json.loads((fixtures / "simglucose_noise_free_plan.json").read_text())
    with gzip.open(fixtures / "simglucose_noise_free.csv.gz", "rt") as fh:
        rows = list(csv.DictReader(fh))
    names = sorted({r["patient"] for r in rows})
    ref = np.stack([[float(r["bg"]) for r in rows if r["patient"] == n] for n in names])
    return plan, names, ref


def _plan_run(plan, names, config, minutes):
    sim = Simulator(
        patient_table.table().rows(names),
        [0] * len(names),
        config,
        days=plan["days"],
        meals=[[tuple(m) for m in plan["meals"]]] * len(names),
    )
    ins = sim.basal[:, None].repeat(1, minutes)
    for m, units in plan["boluses"]:
        if m < minutes:
            ins[:, m] += units
    bg0 = sim.glucose[:, None]
    return torch.cat([bg0, sim.step(ins, minutes=minutes).bg_minutes], 1).numpy()


@needs_kernel
def test_matches_simglucose_noise_free_10_days(fixtures):
    """6 patients of the three groups, 10 days of meals, boluses, a missed bolus and a
    correction: max |dBG| <= 0.01 mg/dL with the default integration settings."""
    plan, names, ref = _noise_free_reference(fixtures)
    assert {n.split("#")[0] for n in names} == {"child", "adolescent", "adult"} and len(names) >= 6
    T = plan["days"] * 1440
    bg = _plan_run(plan, names, SimConfig(sensor="none", meals="none"), T)
    err = np.abs(bg - ref[:, : T + 1]).max(axis=1)
    assert ref.min() < 90 and ref.max() > 200  # the plan makes real excursions
    assert err.max() <= 0.01, dict(zip(names, err))


@needs_kernel
def test_one_rk4_step_per_minute_is_not_enough(fixtures):
    """The fidelity bar is what sets the default of 3 substeps: 1 misses it on children."""
    plan, names, ref = _noise_free_reference(fixtures)
    T = 3 * 1440
    bg = _plan_run(plan, names, SimConfig(sensor="none", meals="none", substeps=1), T)
    assert np.abs(bg - ref[:, : T + 1]).max() > 0.05


@needs_kernel
def test_torch_backend_equals_kernel():
    names = ["child#007", "adolescent#003", "adult#001"]
    meals = [[(5, 60.0), (200, 20.0)]] * 3
    out = {}
    for backend in ("kernel", "torch"):
        sim = Simulator(
            patient_table.table().rows(names), [1, 2, 3], SimConfig(backend=backend), days=1, meals=meals
        )
        ins = sim.basal[:, None].repeat(1, 300)
        ins[:, 5] += 4.0
        r = sim.step(ins, minutes=300)
        out[backend] = (r.bg_minutes, r.cgm_minutes, sim.state.clone())
    for a, b in zip(out["kernel"], out["torch"]):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)


@needs_kernel
def test_float32_stays_close_to_float64():
    names = patient_table.table().resolve("all")
    bgs = []
    for dtype in ("float64", "float32"):
        sim = Simulator(
            patient_table.table().rows(names), list(range(30)), SimConfig(sensor="none", dtype=dtype), days=1
        )
        bgs.append(sim.step(sim.basal.double().to(sim.dtype), minutes=1440).bg_minutes.double())
    assert (bgs[0] - bgs[1]).abs().max() < 0.5


def test_eating_model_and_dbar_units():
    """A 50 g meal is eaten at 5 g/min over 10 minutes; Dbar's units change digestion."""
    bgs = {}
    for units in ("mg", "paper"):
        sim = Simulator(
            patient_table.table().rows(["adult#001"]),
            [0],
            SimConfig(sensor="none", dbar_units=units, backend="torch"),
            days=1,
            meals=[[(3, 50.0)]],
        )
        r = sim.step(sim.basal, minutes=20)
        cho = r.cho_minutes[0]
        assert cho[:3].sum() == 0 and torch.all(cho[3:13] == 5.0) and cho[13:].sum() == 0
        assert float(r.meal[0]) * 20 == 50.0  # the whole meal went on the plate at minute 3
        bgs[units] = torch.cat([r.bg_minutes, sim.step(sim.basal, minutes=100).bg_minutes], 1)[0]
    assert torch.equal(bgs["mg"][:3], bgs["paper"][:3])  # identical before the meal
    assert (bgs["mg"] - bgs["paper"]).abs().max() > 0.1  # and not after


def test_paper_meals_are_spread_over_five_minutes():
    sim = Simulator(patient_table.table().rows(["adult#001"]), [0], SimConfig(sensor="none"), days=1)
    start, grams = int(sim.plan.meal_minute[0, 0]), float(sim.plan.meal_grams[0, 0])
    minutes = sim.plan.add_minute[0, :5].tolist()
    assert minutes == list(range(start, start + 5))
    assert torch.allclose(sim.plan.add_grams[0, :5], torch.full((5,), grams / 5, dtype=torch.float64))


def test_cgm_is_sampled_every_three_minutes_and_clipped():
    sim = Simulator(patient_table.table().rows(["adult#001"]), [7], SimConfig(sensor="dexcom"), days=1)
    r = sim.step(sim.basal, minutes=30)
    cgm = r.cgm_minutes[0]
    # minute k (1-based) shows the reading taken at the last multiple of 3 <= k
    for k in range(3, 31):
        assert cgm[k - 1] == cgm[(k // 3) * 3 - 1]
    assert len(torch.unique(cgm[2:])) == 10
    hi = Simulator(
        patient_table.table().rows(["adult#001"]),
        [7],
        SimConfig(sensor="dexcom"),
        days=1,
        meals=[[(0, 400.0)]],
    )
    r = hi.step(torch.zeros(1), minutes=1440)
    assert r.bg_minutes.max() > 400 and r.cgm_minutes.max() == 400.0 and r.cgm_minutes.min() >= 40.0


def test_same_seed_same_rollout_and_seeds_differ():
    a = Simulator(patient_table.table().rows(["adult#001", "adult#001"]), [5, 6], SimConfig(), days=2)
    b = Simulator(patient_table.table().rows(["adult#001"]), [5], SimConfig(), days=2)
    ra = a.step(a.basal.repeat(1440, 1).T, minutes=1440)
    rb = b.step(b.basal.repeat(1440, 1).T, minutes=1440)
    cgm_a, cgm_b = ra.cgm_minutes, rb.cgm_minutes
    # a row does not depend on the rest of the batch (up to vector-vs-scalar rounding)
    torch.testing.assert_close(cgm_a[0], cgm_b[0], rtol=0, atol=1e-9)
    assert not torch.equal(cgm_a[0], cgm_a[1])


def test_reset_row_restarts_it_alone():
    sim = Simulator(patient_table.table().rows(["adult#001", "child#001"]), [1, 2], SimConfig(), days=2)
    for _ in range(100):
        sim.step(sim.basal)
    keep = sim.state[0].clone()
    sim.reset_rows([1], [9])
    assert sim.t.tolist() == [500, 0] and torch.equal(sim.state[0], keep)
    fresh = Simulator(patient_table.table().rows(["child#001"]), [9], SimConfig(), days=2)
    got = torch.stack([sim.step(sim.basal).cgm[1] for _ in range(50)])
    want = torch.stack([fresh.step(fresh.basal).cgm[0] for _ in range(50)])
    torch.testing.assert_close(got, want, rtol=0, atol=1e-12)


def test_load_rows_moves_a_warmed_up_row():
    sim = Simulator(patient_table.table().rows(["adult#001", "child#001"]), [1, 2], SimConfig(), days=3)
    side = Simulator(patient_table.table().rows(["child#001"]), [4], SimConfig(), days=3)
    side.run(type("B", (), {"act": lambda self, s: s.basal})(), 288)
    sim.load_rows([1], side)
    assert sim.t.tolist() == [0, 1440]
    a = torch.stack([sim.step(sim.basal).cgm[1] for _ in range(20)])
    b = torch.stack([side.step(side.basal).cgm[0] for _ in range(20)])
    torch.testing.assert_close(a, b, rtol=0, atol=1e-12)


def test_bad_input_is_refused():
    with pytest.raises(patient_table.UnknownPatientError, match="valid: child#001"):
        Simulator(patient_table.table().rows(["adult#011"]), [0])
    sim = Simulator(patient_table.table().rows(["adult#001"]), [0], SimConfig(), days=1)
    for bad in (float("nan"), float("inf"), -0.01):
        with pytest.raises(ValueError, match="insulin"):
            sim.step(torch.tensor([bad]))
    with pytest.raises(ValueError, match="shape"):
        sim.step(torch.zeros(3))
    with pytest.raises(ValueError, match="meal"):
        Simulator(patient_table.table().rows(["adult#001"]), [0], meals=[[(10, -5.0)]])
    with pytest.raises(ValueError, match="unknown simulator setting"):
        SimConfig.from_dict({"substep": 2})
    with pytest.raises(ValueError, match="dbar_units"):
        SimConfig(dbar_units="g")
    with pytest.raises(ValueError, match="unknown sensor"):
        SimConfig(sensor="libre")


def test_pump_caps_the_rate():
    sim = Simulator(patient_table.table().rows(["adult#001"]), [0], SimConfig(sensor="none"), days=1)
    assert float(sim.step(torch.tensor([100.0])).insulin[0]) == 30.0


@needs_kernel
@settings(max_examples=15, deadline=None)
@given(
    st.lists(st.tuples(st.integers(1, 1440), st.floats(0.0, 30.0)), min_size=1, max_size=12),
    st.sampled_from(["float64", "float32"]),
)
def test_any_insulin_in_pump_range_keeps_states_finite(segments, dtype):
    """Piecewise-constant insulin anywhere in 0-30 U/min over 10 days, with paper meals, on all
    30 patients: every state stays finite (the guard keeps states >= 0 from going negative)."""
    names = patient_table.table().resolve("all")
    T = 10 * 1440
    rates = np.zeros(T)
    pos = 0
    while pos < T:
        for length, rate in segments:
            rates[pos : pos + length] = rate
            pos += length
    sim = Simulator(patient_table.table().rows(names), list(range(30)), SimConfig(dtype=dtype), days=10)
    ins = torch.as_tensor(rates, dtype=sim.dtype)[None].expand(30, T).contiguous()
    for start in range(0, T, 1440):
        r = sim.step(ins[:, start : start + 1440], minutes=1440)
        assert torch.isfinite(r.bg_minutes).all()
    assert torch.isfinite(sim.state).all()
