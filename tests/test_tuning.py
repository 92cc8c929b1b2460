"""PID gains for new patients (issue 22): the batched grid search, the gains file, the gains
lookup of the PID controllers and the `tune` command. Small grids and short rollouts."""

from importlib import resources

import numpy as np
import pytest
import torch

from conftest import assert_one_line_error, run_main
from glucorl import evaluation, tuning
from glucorl import gains as gains_file
from glucorl import patients as patient_table
from glucorl import seeds as seed_pools
from glucorl.controllers import (
    MissingGainsError,
    PIDController,
    PIDMAController,
    make_controller,
    patient_gains,
)
from glucorl.simulation.simulator import Simulator

PROTOCOL = evaluation.get_protocol("paper")
THE_30 = patient_table.builtin_names()
#: 2 candidates, then 2 x 2 x 2 around the best: a tiny search
SMALL = tuning.Grid(iterations=2, points=2, start=((-5.0, -4.0), (-6.0,), (-3.0,)))
DAYS = 0.1


def _patients_file_text(name: str = "adult#901", gains: str | None = None) -> str:
    """A patients file of one patient: adult#001's row of simglucose's table under a new name
    (a steady state, so it passes the file's checks), optionally with PID gain columns."""
    lines = resources.files("glucorl.data").joinpath("vpatient_params.csv").read_text().splitlines()
    row = next(line for line in lines if line.startswith("adult#001,"))
    header, row = lines[0], row.replace("adult#001", name, 1)
    if gains is not None:
        header += "," + ",".join(patient_table.GAIN_COLUMNS[:3])
        row += "," + gains
    return f"{header}\n{row}\n"


@pytest.fixture
def file_patient(tmp_path):
    """The patients file of adult#901 (its path)."""
    path = tmp_path / "mine.csv"
    path.write_text(_patients_file_text())
    return path


@pytest.fixture
def batches(monkeypatch):
    """The rows of every simulator batch the search runs (its warm starts tiled once per
    candidate: :meth:`Simulator.tiled`), and that no batch was built another way."""
    sizes = []
    tiled = Simulator.tiled

    def spy(self, copies, **kwargs):
        out = tiled(self, copies, **kwargs)
        sizes.append(len(out))
        return out

    monkeypatch.setattr(Simulator, "tiled", spy)
    return sizes


# ----------------------------------------------------------------------------- the search
def test_every_candidate_of_every_patient_and_form_is_one_batch(batches):
    seeds = tuning.training_seeds(2)
    r = tuning.tune(["adult#001", "child#001"], tuning.FORMS, seeds, DAYS, PROTOCOL, grid=SMALL)
    # forms x patients x candidates x seeds, one simulator batch per iteration
    assert SMALL.sizes() == [2, 8]
    assert batches == r.batches == [2 * 2 * 2 * 2, 2 * 2 * 8 * 2]
    assert set(r.gains) == {"adult#001", "child#001"}
    assert all(set(g) == {"pid", "pid_ma"} for g in r.gains.values())


def test_max_batch_splits_by_whole_patients(batches):
    seeds = tuning.training_seeds(1)
    grid = tuning.Grid(iterations=1, start=((-5.0, -4.0), (-6.0,), (-3.0,)))
    r = tuning.tune(
        ["adult#001", "child#001", "adolescent#004"], ["pid"], seeds, DAYS, PROTOCOL, grid=grid, max_batch=4
    )
    assert batches == r.batches == [4, 2]


def test_the_best_candidate_minimises_the_objective():
    seeds = tuning.training_seeds(2)
    r = tuning.tune(["child#001"], tuning.FORMS, seeds, DAYS, PROTOCOL, grid=SMALL)
    for form in tuning.FORMS:
        unit = (form, "child#001")
        scored = np.concatenate([s.objective[unit] for s in r.scores])
        logs = np.concatenate([g[unit] for g in r.grids])
        assert r.objective[unit] == pytest.approx(scored.min())
        best = tuning.to_gains(logs[int(np.argmin(scored))])
        assert r.gains["child#001"][tuning.FORM_FIELD[form]] == pytest.approx(tuple(best))
        # the objective is the evaluation's mean Magni risk of the same rollouts
        gains = np.repeat(best[None], len(seeds), 0)
        ro = evaluation.run_rollouts(
            lambda sim: tuning.make_tuned_controller(form, "tuning", sim, gains),
            ["child#001"] * len(seeds),
            seeds,
            PROTOCOL,
            DAYS,
        )
        assert ro.metrics()["risk"].mean() == pytest.approx(r.objective[unit], rel=1e-6)


def test_the_search_finds_what_the_search_before_the_tiled_batch_found(tmp_path):
    """Gains and every rollout's risk, lowest BG and out-of-range flag against the search as it
    was before its batch was tiled from the warm starts (each candidate's block loaded row by
    row, its own copy of every noise generator): tests/fixtures/tuning_small.json, written by
    tests/fixtures/make_tuning_fixture.py. A file patient (simulated warm-up) beside one of
    the 30 (stored start), both forms, 2 seeds, 0.3 days (past a CGM noise refill)."""
    import json

    from conftest import FIXTURES

    path = tmp_path / "mine.csv"
    path.write_text(_patients_file_text())
    want = json.loads((FIXTURES / "tuning_small.json").read_text())
    r = tuning.tune(
        ["adult#901", "child#003"],
        tuning.FORMS,
        tuning.training_seeds(2),
        0.3,
        PROTOCOL,
        grid=tuning.Grid(iterations=2, points=2),
        table=patient_table.read_table(path),
    )
    assert {p: {k: list(v) for k, v in g.items()} for p, g in r.gains.items()} == want["gains"]
    assert len(r.scores) == len(want["scores"])
    for sc, ref in zip(r.scores, want["scores"]):
        assert sorted(f"{f}|{p}" for f, p in sc.objective) == sorted(ref)
        for f, p in sc.objective:
            unit = ref[f"{f}|{p}"]
            np.testing.assert_allclose(sc.risk[(f, p)], unit["risk"], rtol=1e-12, atol=0)
            np.testing.assert_allclose(sc.min_bg[(f, p)], unit["min_bg"], rtol=1e-12, atol=0)
            assert sc.terminated[(f, p)].tolist() == unit["terminated"]


def test_a_tiled_batch_is_its_rows_loaded_into_every_block():
    """Simulator.tiled against load_rows of the same start into each block of a new batch:
    the same BG and CGM at every step (different insulin per block, through a noise refill)
    and the same state after; its rows refuse a reset."""
    warm = evaluation.warmed_up(["adult#001", "child#002"], tuning.training_seeds(2), PROTOCOL.sim, 1.2)
    copies = 3
    tiled = warm.tiled(copies)
    loaded = Simulator(
        patient_table.table().rows(warm.names * copies),
        list(warm.seeds) * copies,
        PROTOCOL.sim,
        days=warm.days,
    )
    for c in range(copies):
        loaded.load_rows(range(2 * c, 2 * c + 2), warm)
    insulin = warm.basal.repeat(copies) * torch.tensor([0.0, 0.0, 1.0, 1.0, 2.5, 2.5], dtype=warm.dtype)
    for _ in range(int(1.2 * 288)):
        a, b = tiled.step(insulin), loaded.step(insulin)
        assert torch.equal(a.bg_minutes, b.bg_minutes) and torch.equal(a.cgm_minutes, b.cgm_minutes)
    assert torch.equal(tiled.x, loaded.x) and torch.equal(tiled.t, loaded.t)
    assert torch.equal(tiled.history("cgm"), loaded.history("cgm"))
    assert not torch.equal(a.bg[:2], a.bg[2:4])  # the blocks' insulin told apart
    assert warm.t.tolist() == [1440, 1440]  # the warm start itself did not move
    with pytest.raises(ValueError, match="tiled"):
        tiled.reset_rows([0], [5])
    # moved (no copy of the noise generators): the same copies; the source steps no more
    again = evaluation.warmed_up(["adult#001", "child#002"], tuning.training_seeds(2), PROTOCOL.sim, 1.2)
    copied, moved = again.tiled(copies), again.tiled(copies, move=True)
    for _ in range(3):
        assert torch.equal(moved.step(insulin).cgm_minutes, copied.step(insulin).cgm_minutes)
    with pytest.raises(ValueError, match="moved"):
        again.step(warm.basal)


def test_the_grid_refines_around_the_best():
    grid = tuning.Grid()
    assert len(grid.first()) == 27 and grid.sizes() == [27, 125, 125]
    assert sorted(set(tuning.to_gains(grid.first())[:, 0])) == [-1e-3, -1e-4, -1e-5]
    g1 = grid.refined(np.array([-4.0, -6.0, -3.0]), 1)
    assert sorted(set(g1[:, 0])) == [-5.0, -4.5, -4.0, -3.5, -3.0]  # half a decade, to the old neighbours
    g2 = grid.refined(np.array([-3.0, -6.0, -3.0]), 2)
    assert sorted(set(g2[:, 0])) == [-3.5, -3.25, -3.0, -2.75, -2.5]  # a best at the edge moves outward


def test_the_tuning_law_is_the_authors_and_pidma_gets_the_announced_bolus():
    sim = Simulator(patient_table.table().rows(["adult#001"]), [0], PROTOCOL.sim, days=1)
    c = tuning.make_tuned_controller("pidma", "tuning", sim, [[-1e-4, -1e-6, -1e-3]])
    assert isinstance(c, PIDMAController) and c.bolus_rule == "announced"
    assert (c.form.setpoint, c.form.add_basal, c.form.prev_error_zero) == (120.0, False, True)
    assert tuning.make_tuned_controller("pid", "paper", sim, [[-1e-4, -1e-6, -1e-3]]).form.setpoint == 140.0
    with pytest.raises(ValueError, match="law"):
        tuning.make_tuned_controller("pid", "other", sim, [[-1e-4, -1e-6, -1e-3]])


@pytest.mark.parametrize(
    "seed",
    [seed_pools.seed_for_test(0, 0), seed_pools.seed_for_test(2, 99), seed_pools.validation_seed(0, 0)],
)
def test_test_and_validation_seeds_are_refused(seed, batches):
    with pytest.raises(seed_pools.SeedPoolError, match="not train"):
        tuning.tune(["adult#001"], ["pid"], [0, seed], DAYS, PROTOCOL, grid=SMALL)
    cands = {("pid", "adult#001"): np.array([[-1e-4, -1e-6, -1e-3]])}
    with pytest.raises(seed_pools.SeedPoolError):
        tuning.score(cands, [seed], PROTOCOL, DAYS)
    assert batches == []  # refused before anything was simulated


def test_a_file_patient_is_tuned_from_a_simulated_warm_up(file_patient, batches):
    seeds = tuning.training_seeds(2)
    grid = tuning.Grid(iterations=1, start=((-4.0,), (-6.0,), (-3.0, -2.0)))
    table = patient_table.read_table(file_patient)
    r = tuning.tune(["adult#901", "adult#001"], ["pid"], seeds, DAYS, PROTOCOL, grid=grid, table=table)
    assert batches == [2 * 2 * 2]
    for name, warmup in (("adult#901", "simulated"), ("adult#001", "stored")):
        unit = ("pid", name)
        gains = np.repeat(tuning.to_gains(grid.first()), len(seeds), 0)
        ro = evaluation.run_rollouts(
            lambda sim: tuning.make_tuned_controller("pid", "tuning", sim, gains),
            [name] * len(gains),
            seeds * 2,
            evaluation.get_protocol("paper", warmup),
            DAYS,
            table=table,
        )
        assert ro.metrics()["risk"].reshape(2, 2) == pytest.approx(r.scores[0].risk[unit], rel=1e-6)


# ----------------------------------------------------------------------------- gains lookup
def test_a_file_patient_without_gains_gets_the_clear_error(file_patient):
    sim = Simulator(patient_table.read_table(file_patient).rows(["adult#901"]), [0], PROTOCOL.sim, days=1)
    with pytest.raises(MissingGainsError) as exc:
        make_controller("pid", sim)
    msg = str(exc.value)
    assert "\n" not in msg
    assert msg == (
        f"no PID gains for adult#901: tune them with `glucorl tune pid --patients-file "
        f"{file_patient} --out gains.csv` and pass --pid-gains gains.csv"
    )
    with pytest.raises(MissingGainsError, match="no PID-MA gains for adult#901"):
        make_controller("pidma", sim)
    make_controller("bb", sim)  # no gains needed


def test_a_patients_own_gains_come_before_the_table(tmp_path):
    path = tmp_path / "mine.csv"
    path.write_text(_patients_file_text(gains="-2e-4,-3e-7,-4e-3"))
    table = patient_table.read_table(path)
    assert patient_gains(table.rows(["adult#901", "adult#001"])) == [
        (-2e-4, -3e-7, -4e-3),
        (-1.58e-4, -1e-7, -1e-2),
    ]  # the second from pid_gains.csv
    sim = Simulator(table.rows(["adult#901"]), [0], PROTOCOL.sim, days=1)
    c = PIDController(sim)
    assert (float(c.kp[0]), float(c.ki[0]), float(c.kd[0])) == (-2e-4, -3e-7, -4e-3)
    with pytest.raises(MissingGainsError, match="no PID-MA gains for adult#901"):
        PIDMAController(sim)


# ----------------------------------------------------------------------------- gains file
def test_the_gains_file_round_trips(tmp_path):
    gains = {
        "adult#001": {"pid": (-1.58e-4, -1e-7, -1e-2), "pid_ma": (-3.1623e-05, -1e-06, -0.0031623)},
        "child#001": {"pid": (-9.999999999999999e-06, -0.0, -1e-3)},
    }
    path = gains_file.write_gains(tmp_path / "gains.csv", gains)
    assert path.read_text().splitlines()[0] == "patient,kp,ki,kd,kp_ma,ki_ma,kd_ma"
    assert gains_file.read_gains(path, THE_30) == gains
    only_pid = {"adult#001": {"pid": (-1e-4, -1e-6, -1e-3)}}
    gains_file.write_gains(tmp_path / "pid.csv", only_pid)
    assert (tmp_path / "pid.csv").read_text().splitlines()[0] == "patient,kp,ki,kd"
    assert gains_file.read_gains(tmp_path / "pid.csv", THE_30) == only_pid
    # the packaged tables are gains files
    packaged = resources.files("glucorl.data").joinpath("pid_gains.csv")
    assert len(gains_file.parse_gains(packaged.read_text(), THE_30)) == 30


def test_tuned_gains_read_back_exactly(tmp_path):
    r = tuning.tune(
        ["adult#001"],
        tuning.FORMS,
        tuning.training_seeds(1),
        0.05,
        PROTOCOL,
        grid=tuning.Grid(iterations=1, start=((-4.5,), (-6.0,), (-3.0,))),
    )
    gains_file.write_gains(tmp_path / "g.csv", r.gains)
    assert gains_file.read_gains(tmp_path / "g.csv", THE_30) == r.gains
    assert r.gains["adult#001"]["pid"] == (-3.162e-05, -1e-06, -0.001)  # 4 significant digits


BAD_GAINS = {
    "unknown patient": (
        "patient,kp,ki,kd\nadult#099,-1e-4,-1e-6,-1e-3\n",
        "line 2",
        "'patient'",
        "adult#099",
    ),
    "not a number": ("patient,kp,ki,kd\nadult#001,-1e-4,abc,-1e-3\n", "line 2", "'ki'", "not a number"),
    "positive gain": (
        "patient,kp,ki,kd\nadult#001,-1e-4,-1e-6,-1e-3\nchild#001,1e-4,-1e-6,-1e-3\n",
        "line 3",
        "'kp'",
        "> 0",
    ),
    "infinite": ("patient,kp,ki,kd\nadult#001,-inf,-1e-6,-1e-3\n", "line 2", "'kp'", "not finite"),
    "part of a triple": (
        "patient,kp,ki,kd,kp_ma,ki_ma,kd_ma\nadult#001,-1e-4,-1e-6,-1e-3,-1e-4,,-1e-3\n",
        "line 2",
        "'ki_ma'",
    ),
    "missing column": ("patient,kp,kd\nadult#001,-1e-4,-1e-3\n", "line 1", "'ki'"),
    "unknown column": ("patient,kp,ki,kd,kx\nadult#001,-1e-4,-1e-6,-1e-3,0\n", "line 1", "'kx'"),
    "twice": (
        "patient,kp,ki,kd\nadult#001,-1e-4,-1e-6,-1e-3\nadult#001,-1e-4,-1e-6,-1e-3\n",
        "line 3",
        "twice",
    ),
    "cells": ("patient,kp,ki,kd\nadult#001,-1e-4,-1e-6\n", "line 2", "3 values"),
    "no rows": ("patient,kp,ki,kd\n", "no patient rows"),
    "empty": ("", "empty"),
    "first column": ("kp,ki,kd,patient\n", "line 1", "patient"),
}


@pytest.mark.parametrize("case", sorted(BAD_GAINS))
def test_bad_gains_files_are_refused_with_one_line(case, tmp_path):
    text, *needles = BAD_GAINS[case]
    path = tmp_path / "gains.csv"
    path.write_text(text)
    with pytest.raises(gains_file.GainsFileError) as exc:
        gains_file.read_gains(path, THE_30)
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith(str(path))
    for n in needles:
        assert n in msg, msg


def test_an_unreadable_gains_file(tmp_path):
    with pytest.raises(gains_file.GainsFileError, match="cannot read gains file"):
        gains_file.read_gains(tmp_path / "absent.csv", THE_30)


# ----------------------------------------------------------------------------- the command
TUNE = ["tune", "pid", "--iterations", 1, "--seeds", 1, "--days", 0.05, "--quiet"]


def test_tune_writes_a_gains_file(tmp_path, capsys):
    out = tmp_path / "gains.csv"
    rc, stdout, err = run_main(TUNE + ["--patients", "adult#001", "--form", "pid", "--out", out], capsys)
    assert rc == 0, err
    gains = gains_file.read_gains(out, THE_30)
    assert set(gains) == {"adult#001"} and set(gains["adult#001"]) == {"pid"}
    assert "adult#001" in stdout and f"wrote {out}" in stdout
    assert "27 candidates x 1 training seeds" in err and "(rows per batch: 27)" in err


def test_tune_a_file_patient_then_use_the_file(tmp_path, capsys):
    mine = tmp_path / "mine.csv"
    mine.write_text(_patients_file_text())
    out = tmp_path / "gains.csv"
    rc, _, err = run_main(TUNE + ["--patients-file", mine, "--patients", "all", "--out", out], capsys)
    assert rc == 0, err
    gains = gains_file.read_gains(out, patient_table.read_table(mine).known_names())
    assert set(gains) == {"adult#901"} and set(gains["adult#901"]) == {"pid", "pid_ma"}
    # without gains, the baseline refuses before any rollout, in one line
    rc, _, err = run_main(
        [
            "baseline",
            "--patients-file",
            mine,
            "--patients",
            "all",
            "--method",
            "pid",
            "--rollouts",
            1,
            "--days",
            0.05,
            "--out",
            tmp_path / "res",
        ],
        capsys,
    )
    rest = [line for line in err.strip().splitlines() if not line.startswith("patients file")]
    assert_one_line_error(
        rc,
        "\n".join(rest),
        "no PID gains for adult#901",
        f"glucorl tune pid --patients-file {mine}",
        "--pid-gains gains.csv",
    )
    assert rc == 2 and not (tmp_path / "res").exists()


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["--patients", "nobody"], "unknown patient 'nobody'"),
        (["--patients", "adult#001", "--form", "pidma"], "invalid choice"),
        (["--patients", "adult#001", "--first-seed", 999_999, "--seeds", 2], "leaves its pool"),
    ],
)
def test_tune_bad_input(argv, needle, tmp_path, capsys):
    rc, _, err = run_main(TUNE + argv + ["--out", tmp_path / "g.csv"], capsys)
    assert rc == 2
    assert_one_line_error(rc, err, needle)
    assert not (tmp_path / "g.csv").exists()


def test_tune_refuses_another_controller(tmp_path, capsys):
    rc, _, err = run_main(["tune", "bb", "--patients", "adult#001", "--out", tmp_path / "g.csv"], capsys)
    assert rc == 2
    assert_one_line_error(rc, err, "invalid choice")


def test_baseline_refuses_a_bad_gains_file(tmp_path, capsys):
    bad = tmp_path / "gains.csv"
    bad.write_text("patient,kp,ki,kd\nadult#001,-1e-4,oops,-1e-3\n")
    rc, _, err = run_main(
        [
            "baseline",
            "--patients",
            "adult#001",
            "--method",
            "pid",
            "--rollouts",
            1,
            "--days",
            0.05,
            "--pid-gains",
            bad,
            "--out",
            tmp_path / "res",
        ],
        capsys,
    )
    assert rc == 2
    assert_one_line_error(rc, err, "line 2", "'ki'", "not a number")
