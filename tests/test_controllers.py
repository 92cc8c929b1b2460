"""The clinical baselines of protocol §5 on hand-made inputs.

Every test drives a real Simulator (noise-free sensor, explicit meals put on the plate in one
minute) and, where a known CGM is needed, writes it as the newest entry of the CGM history
(what ``sim.last("cgm")`` returns and the controllers read). Expected doses are computed
from the package's CSV tables read independently here.
"""

import csv
import math
from pathlib import Path

import numpy as np
import pytest
import torch

import glucorl
from glucorl import patients as patient_table
from glucorl.controllers import BasalController, BBController, PIDController, PIDMAController, make_controller
from glucorl.simulation.simulator import SimConfig, Simulator

DATA = Path(glucorl.__file__).parent / "data"
M = 5  # control step (min)


def _csv(name):
    with open(DATA / name, newline="") as fh:
        return list(csv.DictReader(fh))


BB = {r["patient"]: (float(r["CR"]), float(r["CF"])) for r in _csv("bb_params.csv")}
PID_GAINS = {r["patient"]: tuple(float(r[k]) for k in ("kp", "ki", "kd")) for r in _csv("pid_gains.csv")}
PIDMA_GAINS = {r["patient"]: tuple(float(r[k]) for k in ("kp", "ki", "kd")) for r in _csv("pid_ma_gains.csv")}
BASAL = {r["Name"]: float(r["u2ss"]) * float(r["BW"]) / 6000.0 for r in _csv("vpatient_params.csv")}


def make_sim(names, meals, seeds=None):
    seeds = list(range(len(names))) if seeds is None else seeds
    return Simulator(
        patient_table.table().rows(names), seeds, SimConfig(sensor="none", meals="none"), days=1, meals=meals
    )


def set_cgm(sim, values):
    """Make sim.last("cgm") equal ``values`` (one per row, or one for all)."""
    v = torch.as_tensor(values, dtype=sim.dtype).expand(len(sim)).reshape(-1, 1).clone()
    sim._set_window(torch.arange(len(sim)), "cgm", v)
    assert torch.equal(sim.last("cgm"), v[:, 0])


def basal(names):
    return np.array([BASAL[n] for n in names])


def close(a, b, tol=1e-12):
    np.testing.assert_allclose(np.asarray(a, dtype=float), np.asarray(b, dtype=float), rtol=tol, atol=tol)


# ---------------------------------------------------------------------------- basal


def test_basal_controller_returns_u2ss_bw_over_6000():
    names = ["adult#001", "child#001", "adolescent#002"]
    sim = make_sim(names, [[(2, 50.0)], [], [(7, 10.0)]])
    c = BasalController(sim)
    eaten = 0.0
    for _ in range(4):  # constant whatever happens
        u = c.act(sim)
        close(u, basal(names))
        eaten += float(sim.step(u).meal.sum())
    assert eaten > 0
    close(BasalController(sim, rate=0.05).act(sim), [0.05] * 3)
    assert 0.005 < BASAL["child#001"] < BASAL["adult#001"] < 0.05  # sane U/min


# ---------------------------------------------------------------------------- BB


def test_bb_doses_basal_plus_bolus_over_5_for_the_meal_of_the_previous_step():
    names = ["adult#001", "child#001"]
    sim = make_sim(names, [[(2, 50.0)], [(4, 30.0)]])
    c = BBController(sim)
    assert c.name == "bb"
    u0 = c.act(sim)  # nothing eaten yet: basal only
    close(u0, basal(names))
    sim.step(u0)
    close(sim.last("meal") * M, [50.0, 30.0])  # the meal was reported in this step
    cgm = sim.last("cgm").numpy().copy()  # the real (noise-free) CGM of the step
    assert cgm[0] < 140 < cgm[1]  # a negative and a positive correction
    u1 = c.act(sim)
    cr, cf = np.array([BB[n] for n in names]).T
    bolus = np.array([50.0, 30.0]) / cr + (cgm - 140) / cf
    assert np.all(bolus > 0)
    close(u1, basal(names) + bolus / M)
    # CR and CF of the table are 500/TDI and 1800/TDI
    tdi = {r["patient"]: float(r["TDI"]) for r in _csv("bb_params.csv")}
    for n in names:
        assert BB[n][0] == pytest.approx(500 / tdi[n], rel=2e-3)
        assert BB[n][1] == pytest.approx(1800 / tdi[n], rel=2e-3)
    sim.step(u1)
    set_cgm(sim, 250.0)  # high, but no meal in this step: basal only
    close(c.act(sim), basal(names))


def test_bb_positive_correction_once_per_180_minutes():
    names = ["adult#001", "child#001"]
    # meals at minute m are reported to the act at the next multiple of 5
    meal_minutes = [2, 7, 12, 172, 187, 197]
    acts = {5: "pos", 10: "neg", 15: "none", 175: "none", 190: "pos", 200: "none"}
    sim = make_sim(names, [[(m, 20.0) for m in meal_minutes]] * 2)
    c = BBController(sim)
    cr, cf = np.array([BB[n] for n in names]).T
    while int(sim.t[0]) <= 205:
        t = int(sim.t[0])
        cgm = 120.0 if t == 10 else 200.0
        set_cgm(sim, cgm)
        u = c.act(sim)
        kind = acts.get(t)
        if kind is None:
            close(u, basal(names))
        else:
            corr = {"pos": (cgm - 140) / cf, "neg": -(140 - cgm) / cf, "none": 0.0}[kind]
            close(u, basal(names) + (20.0 / cr + corr) / M)
        sim.step(u)


def test_bb_correction_cooldown_only_counts_given_boluses():
    """High CGM without a meal gives nothing and does not start the cooldown."""
    names = ["adult#001"]
    sim = make_sim(names, [[(12, 20.0), (22, 20.0)]])
    c = BBController(sim)
    cr, cf = BB["adult#001"]
    for t, expect in [
        (0, 0.0),
        (5, 0.0),
        (10, 0.0),
        (15, 20.0 / cr + 60.0 / cf),  # first correction (no meal before)
        (20, 0.0),
        (25, 20.0 / cr),
    ]:  # in the cooldown
        assert int(sim.t[0]) == t
        set_cgm(sim, 200.0)
        u = c.act(sim)
        close(u, BASAL["adult#001"] + expect / M)
        sim.step(u)


def test_bb_hypo_with_small_meal_gives_no_bolus():
    names = ["adult#001", "child#001"]
    sim = make_sim(names, [[(1, 10.0)]] * 2)
    c = BBController(sim)
    sim.step(c.act(sim))
    set_cgm(sim, 60.0)
    cr, cf = np.array([BB[n] for n in names]).T
    assert np.all(10.0 / cr - 80.0 / cf < 0)  # the rule gives a negative bolus
    close(c.act(sim), basal(names))  # clamped at 0: basal only
    # exactly at target: no correction either way
    sim2 = make_sim(names, [[(1, 10.0)]] * 2)
    c2 = BBController(sim2)
    sim2.step(c2.act(sim2))
    set_cgm(sim2, 140.0)
    close(c2.act(sim2), basal(names) + 10.0 / cr / M)


def _paper_bb_errors(n_rows, meal_steps, seeds=None):
    """Relative carb errors and missed boluses of bb-noisy: [steps, rows]."""
    names = ["adult#001"] * n_rows
    meals = [[(5 * k + 2, 50.0) for k in meal_steps]] * n_rows
    sim = make_sim(names, meals, seeds)
    c = make_controller("bb-noisy", sim)
    assert c.name == "bb-noisy"
    cr = BB["adult#001"][0]
    errs = []
    while int(sim.t[0]) <= 5 * max(meal_steps) + 5:
        set_cgm(sim, 140.0)  # no correction: bolus = carbs·(1+err)/CR
        u = c.act(sim)
        if int(sim.t[0]) // 5 - 1 in meal_steps:
            bolus = ((u - sim.basal) * M).numpy()
            errs.append(np.where(bolus == 0, np.nan, bolus * cr / 50.0 - 1.0))
        else:
            close(u, sim.basal)
        sim.step(u)
    return np.stack(errs)


def test_noisy_bb_carb_errors_and_missed_boluses_have_the_scripts_rates():
    err = _paper_bb_errors(5000, [0, 2, 3, 7])  # 20,000 meal boluses
    missed = np.isnan(err)
    assert missed.mean() == pytest.approx(0.05, abs=0.01)
    e = err[~missed]
    assert e.std() == pytest.approx(0.2, abs=0.01)
    assert abs(e.mean()) < 0.01
    assert np.mean(np.abs(e) < 0.2) == pytest.approx(0.683, abs=0.02)  # Gaussian
    # fresh draws per step: errors of one row at two minutes are uncorrelated
    a, b = err[0], err[1]
    ok = ~np.isnan(a) & ~np.isnan(b)
    assert abs(np.corrcoef(a[ok], b[ok])[0, 1]) < 0.05
    # misses are drawn afresh at every step: two in a row are rare (~0.05²)
    assert np.mean(missed[0] & missed[1]) < 0.01


def test_noisy_bb_draws_depend_only_on_seed_and_minute():
    seeds = [100, 101, 102, 103, 104, 105]
    alone = _paper_bb_errors(6, [0, 3], seeds)
    again = _paper_bb_errors(6, [0, 3], seeds)
    np.testing.assert_array_equal(alone, again)  # reproducible
    assert len(np.unique(np.round(alone[~np.isnan(alone)], 12))) == (~np.isnan(alone)).sum()
    # inside a bigger, shuffled batch with other patients and meals
    big_names = [
        "child#001",
        "adult#001",
        "adult#001",
        "adolescent#003",
        "adult#001",
        "adult#001",
        "child#001",
        "adult#001",
        "adult#001",
    ]
    big_seeds = [105, 103, 100, 7, 105, 101, 100, 104, 102]
    big_meals = [
        [(2, 40.0)],
        [(2, 50.0), (17, 50.0)],
        [(2, 50.0), (17, 50.0)],
        [(9, 30.0)],
        [(2, 50.0), (17, 50.0)],
        [(2, 50.0), (17, 50.0)],
        [(17, 20.0)],
        [(2, 50.0), (17, 50.0)],
        [(2, 50.0), (17, 50.0)],
    ]
    sim = make_sim(big_names, big_meals, big_seeds)
    c = make_controller("bb-noisy", sim)
    cr = BB["adult#001"][0]
    got = []
    while int(sim.t[0]) <= 20:
        set_cgm(sim, 140.0)
        u = c.act(sim)
        if int(sim.t[0]) in (5, 20):
            b = ((u - sim.basal) * M).numpy()
            got.append(np.where(b == 0, np.nan, b * cr / 50.0 - 1.0))
        sim.step(u)
    got = np.stack(got)
    for col, s in zip([1, 2, 4, 5, 7, 8], [103, 100, 105, 101, 104, 102]):
        np.testing.assert_allclose(got[:, col], alone[:, seeds.index(s)], rtol=0, atol=1e-12)


def test_paper_bb_is_the_ideal_bb_without_randomness():
    sim = make_sim(["adult#001"] * 50, [[(2, 50.0)]] * 50, list(range(50)))
    c = make_controller("bb", sim)
    sim.step(c.act(sim))
    set_cgm(sim, 140.0)
    close(c.act(sim), sim.basal + 50.0 / BB["adult#001"][0] / M)


# ---------------------------------------------------------------------------- PID


def _pid_expected(gains, cgms, setpoint=140.0, basal=0.0, floor=True, prev0=0.0):
    """The PID law as the authors' pid.py: previous error 0 at reset, basal added (prev0=None:
    no derivative term at the first step)."""
    kp, ki, kd = gains
    out, total, prev = [], 0.0, prev0
    for g in cgms:
        e = setpoint - g
        total += e
        de = 0.0 if prev is None else e - prev
        prev = e
        u = basal + kp * e + ki * total + kd * de
        out.append(max(0.0, u) if floor else u)
    return out


def test_pid_law_setpoint_140_basal_added_gains_and_clamp():
    names = ["adult#001", "child#001"]
    sim = make_sim(names, [[], []])
    c = PIDController(sim)
    assert c.name == "pid"
    cgms = [200.0, 250.0, 180.0, 100.0, 90.0, 60.0, 300.0, 300.0]
    expect = np.array([_pid_expected(PID_GAINS[n], cgms, basal=BASAL[n]) for n in names]).T
    for k, g in enumerate(cgms):
        set_cgm(sim, g)
        u = c.act(sim)
        close(u, expect[k])
        sim.step(u)
    assert np.any(expect == 0) and np.all(expect[:2] > 0)  # the clamp was exercised
    # at the setpoint on a fresh controller: exactly the basal rate
    sim2 = make_sim(names, [[], []])
    set_cgm(sim2, 140.0)
    close(PIDController(sim2).act(sim2), basal(names))
    # the first step's derivative is kd·e (previous error 0, as the authors' reset)
    kp, ki, kd = PID_GAINS["adult#001"]
    e = 140.0 - 200.0
    assert expect[0, 0] == pytest.approx(BASAL["adult#001"] + kp * e + ki * e + kd * e)


def test_pid_tuning_form_has_setpoint_120_no_basal_and_no_first_derivative():
    names = ["adult#001", "child#001"]
    sim = make_sim(names, [[], []])
    c = make_controller("pid-tuning", sim)
    assert c.name == "pid-tuning"
    cgms = [200.0, 250.0, 100.0, 130.0]
    expect = np.array([_pid_expected(PID_GAINS[n], cgms, setpoint=120.0, prev0=None) for n in names]).T
    paper = np.array([_pid_expected(PID_GAINS[n], cgms, basal=BASAL[n]) for n in names]).T
    for k, g in enumerate(cgms):
        set_cgm(sim, g)
        u = c.act(sim)
        close(u, expect[k])
        sim.step(u)
    assert not np.allclose(expect, paper)


def test_pid_reads_the_real_cgm():
    sim = make_sim(["adult#001"], [[]])
    sim.step(sim.basal)
    sim.step(sim.basal)
    cgm = float(sim.last("cgm")[0])
    u = PIDController(sim).act(sim)
    close(u, _pid_expected(PID_GAINS["adult#001"], [cgm], basal=BASAL["adult#001"]))


def test_pid_reset_clears_integral_and_derivative():
    names = ["adult#001", "child#001"]
    sim = make_sim(names, [[], []])
    c = PIDController(sim)
    for g in (250.0, 300.0, 280.0):
        set_cgm(sim, g)
        sim.step(c.act(sim))
    set_cgm(sim, 200.0)
    first = np.array([_pid_expected(PID_GAINS[n], [200.0], basal=BASAL[n]) for n in names])[:, 0]
    cont = np.array(
        [_pid_expected(PID_GAINS[n], [250.0, 300.0, 280.0, 200.0], basal=BASAL[n])[-1] for n in names]
    )
    c.reset(sim, torch.tensor([1]))  # row 1 starts afresh, row 0 goes on
    close(c.act(sim), [cont[0], first[1]])
    c.reset(sim)
    close(c.act(sim), first)
    assert not np.allclose(first, cont)


# ---------------------------------------------------------------------------- PID-MA


def _pidma_run(names, meals, cgm_of_t, steps):
    """Run PIDMAController over ``steps`` steps with CGM set per step; returns (t, u) per step
    and the unfloored PID part the authors' law gives for the same CGMs."""
    sim = make_sim(names, meals)
    c = PIDMAController(sim)
    us, ts, cgms = [], [], []
    for _ in range(steps):
        t = int(sim.t[0])
        cgm = cgm_of_t(t)
        set_cgm(sim, cgm)
        u = c.act(sim)
        ts.append(t)
        cgms.append(cgm)
        us.append(u.numpy().copy())
        sim.step(u)
    pid = np.array([_pid_expected(PIDMA_GAINS[n], cgms, basal=BASAL[n], floor=False) for n in names]).T
    return ts, np.array(us), pid


def test_pidma_announces_the_bolus_in_the_step_that_ends_at_the_meal():
    names = ["adult#001", "child#001", "adult#001", "child#001"]
    meals = [
        [(23, 40.0)],  # step (20,25]: announced at t=20
        [(20, 30.0)],  # starts at 20: announced in (15,20], i.e. at t=15
        [(25, 40.0)],  # at t=20
        [(26, 30.0)],
    ]  # at t=25
    at = {0: 20, 1: 15, 2: 20, 3: 25}
    grams = {0: 40.0, 1: 30.0, 2: 40.0, 3: 30.0}
    sim = make_sim(names, meals)
    assert PIDMAController(sim).name == "pidma" and make_controller("pidma", sim).name == "pidma"
    ts, us, pid = _pidma_run(names, meals, lambda t: 150.0, 8)
    for r, n in enumerate(names):
        cr, cf = BB[n]
        for k, t in enumerate(ts):
            bolus = grams[r] / cr + 10.0 / cf if t == at[r] else 0.0  # first meal corrects
            close(us[k, r], max(0.0, pid[k, r] + bolus / M))
    # the PID part uses pid_ma_gains.csv, not pid_gains.csv
    assert PIDMA_GAINS["child#001"] != PID_GAINS["child#001"]
    assert not math.isclose(
        pid[0, 1], _pid_expected(PID_GAINS["child#001"], [150.0], basal=BASAL["child#001"])[0]
    )


@pytest.mark.parametrize("gap, corrects", [(180, False), (185, True)])
def test_pidma_correction_needs_more_than_180_minutes_since_the_last_meal_bolus(gap, corrects):
    """Meal boluses at t = 20 and 20 + gap: the second corrects only after > 180 minutes."""
    name = "adult#001"
    meals = [[(25, 40.0), (25 + gap, 30.0)]]
    ts, us, pid = _pidma_run([name], meals, lambda t: 200.0, (25 + gap) // 5 + 2)
    cr, cf = BB[name]
    k1, k2 = ts.index(20), ts.index(20 + gap)
    close(us[k1, 0], pid[k1, 0] + (40.0 / cr + 60.0 / cf) / M)
    close(us[k2, 0], pid[k2, 0] + (30.0 / cr + (60.0 / cf if corrects else 0.0)) / M)
    for k in set(range(len(ts))) - {k1, k2}:
        close(us[k, 0], max(0.0, pid[k, 0]))


def test_pidma_every_meal_bolus_restarts_the_timer():
    """Three meals 120 minutes apart: the second and third are within 180 minutes of the
    previous bolus, so only the first corrects, though the third is 240 min after the first."""
    name = "adult#001"
    meals = [[(10, 30.0), (130, 30.0), (250, 30.0), (435, 30.0)]]
    ts, us, pid = _pidma_run([name], meals, lambda t: 220.0, 90)
    cr, cf = BB[name]
    corr = 80.0 / cf
    for t, with_corr in ((5, True), (125, False), (245, False), (430, True)):
        k = ts.index(t)
        close(us[k, 0], pid[k, 0] + (30.0 / cr + (corr if with_corr else 0.0)) / M)


def test_pidma_negative_correction_lowers_the_total_but_never_below_zero():
    """CGM 130 (correction −10/CF) and meals announced at t = 15, once the PID part has
    settled near the basal rate: a big meal raises the rate, a 2.5 g meal gives a small
    negative bolus that lowers it, a 1 g meal a negative bolus larger than the PID part,
    which the pump floors at 0."""
    names = ["adult#001"] * 3
    cr, cf = BB["adult#001"]
    meals = [[(17, 60.0)], [(17, 2.5)], [(17, 1.0)]]
    ts, us, pid = _pidma_run(names, meals, lambda t: 130.0, 5)
    k = ts.index(15)
    bolus = np.array([60.0, 2.5, 1.0]) / cr - 10.0 / cf
    total = pid[k] + bolus / M
    close(us[k], np.maximum(total, 0.0))
    assert bolus[0] > 0 > bolus[1] > bolus[2]
    assert 0.0 < us[k, 1] < pid[k, 1]  # the negative bolus lowered the rate...
    assert total[2] < 0 and us[k, 2] == 0.0  # ...and the total is floored at 0
    close(us[k + 1], np.maximum(pid[k + 1], 0.0))  # the next step: the PID alone


def test_pidma_tuning_is_pidma_before_the_fix():
    """pidma-tuning: setpoint 120, no basal, the BB rule (bolus floored, positive correction
    cooldown, negative correction always)."""
    name = "adult#001"
    sim = make_sim([name], [[(4, 60.0)]])
    c = make_controller("pidma-tuning", sim)
    assert c.name == "pidma-tuning"
    set_cgm(sim, 100.0)
    cr, cf = BB[name]
    pid = _pid_expected(PIDMA_GAINS[name], [100.0], setpoint=120.0, prev0=None)[0]
    close(c.act(sim), pid + max(0.0, 60.0 / cr - 40.0 / cf) / M)


def test_make_controller_names():
    sim = make_sim(["adult#001"], [[]])
    for name, cls in [
        ("basal", BasalController),
        ("bb", BBController),
        ("bb-noisy", BBController),
        ("pid", PIDController),
        ("pid-tuning", PIDController),
        ("pidma", PIDMAController),
        ("pidma-tuning", PIDMAController),
    ]:
        c = make_controller(name, sim)
        assert isinstance(c, cls) and c.name == name
    with pytest.raises(ValueError, match="valid: .*pidma"):
        make_controller("mpc", sim)
