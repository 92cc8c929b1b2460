"""The cohort generator and the steady-state solver (glucorl.cohort, `glucorl cohort`)."""

import csv
import hashlib
import io
import os
from importlib import resources

import numpy as np
import pytest
import torch

from conftest import assert_one_line_error, run_main
from glucorl import cohort, patients
from glucorl.simulation.simulator import SimConfig, Simulator

N = 3  # patients per sample in these tests (the sample's simulated screen is the slow part)
#: sha256 of cohort.sample("child", N, 0, screen_rule="ideal-bb").text: the file the generator
#: wrote before issue 37 (its one screen then), so the committed cohort's command reproduces
IDEAL_BB_SHA256 = "37e407c9353c63128ae822c4310cff17c92d7790ee8bb4661371781432ffa0a8"


def _fundamental(name):
    p = patients.table().get(name)
    return {k: p.params[k] for k in cohort.FUNDAMENTAL} | {"age": p.age}


def _table_rows():
    with (resources.files("glucorl.data") / "vpatient_params.csv").open() as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def drawn():
    return cohort.sample("child", N, seed=0)


@pytest.fixture(scope="module")
def drawn_bb():
    """The same draws screened by the old rule (a day under ideal BB in 40-400 mg/dL)."""
    return cohort.sample("child", N, seed=0, screen_rule="ideal-bb")


def test_solver_reproduces_the_30_rows():
    """x0 and every derived value of simglucose's 30 rows from their other parameters, both
    ways (at Gb and EGPb; keeping kp1 and Vm0)."""
    for name in patients.builtin_names():
        p = patients.table().get(name)
        ref = p.params | dict(zip(cohort.X0, p.init_state))
        for solve in (cohort.steady_state, cohort.steady_state_kept):
            got = solve(p.params)
            assert set(cohort.DERIVED) | set(cohort.X0) <= set(got)
            for k, v in got.items():
                assert abs(v - ref[k]) <= 1e-9 * max(abs(ref[k]), 1.0), (name, solve.__name__, k, v, ref[k])
        x0 = tuple(cohort.steady_state(p.params)[c] for c in cohort.X0)
        assert patients.steady_state_residual(p.params, x0).max() < 1e-12


def test_insulin_rates_from_clearance():
    """m2, m4, m30 from CL and HEb: 29 rows to 1e-9; adult#004's table m2 and m4 are 5.4 %
    below what its BW of 63 kg gives (the documented exception)."""
    for name in patients.builtin_names():
        p = patients.table().get(name).params
        got = cohort.insulin_rates(p)
        assert got["m30"] == pytest.approx(p["m30"], rel=1e-9)
        ratio = p["m2"] / got["m2"], p["m4"] / got["m4"]
        if name == "adult#004":
            assert ratio == pytest.approx((0.9459, 0.9459), abs=1e-3)
        else:
            assert ratio == pytest.approx((1.0, 1.0), abs=1e-9), name


def test_fit_shrinks_the_correlations():
    for group in patients.GROUPS:
        f = cohort.fit(group)
        assert len(f.names) == 10 and len(f.variables) == len(f.mean) == 27
        assert 0 < f.shrinkage < 1
        assert np.linalg.eigvalsh(f.correlation).min() > 0
        assert np.allclose(np.diag(f.correlation), 1.0)
        assert f.constants == {
            "HEb": 0.6,
            "f": 0.9,
            "ke1": 0.0005,
            "ke2": 339.0,
            "Fsnc": 1.0,
            "dosekempt": 90000.0,
        }


def test_sample_is_a_valid_steady_patients_file(drawn):
    parsed = patients.parse_patients(drawn.text)
    assert list(parsed) == [f"child#s{i:04d}" for i in range(1, N + 1)]
    lim = cohort.limits("child")
    for p in parsed.values():
        assert p.group == "child" and p.name not in patients.builtin_names()
        cr, cf, tdi = patients.clinical_rule(p.basal)
        assert (p.cr, p.cf, p.tdi) == pytest.approx((cr, cf, tdi), rel=1e-12)
        assert lim["Gb"][0] <= p.params["Gb"] <= lim["Gb"][1]
        assert lim["BW"][0] <= p.bw <= lim["BW"][1]
        assert lim["basal"][0] <= p.basal <= lim["basal"][1]
        assert cohort.fit("child").ranges["age"][0] <= p.age <= cohort.fit("child").ranges["age"][1]
    header = next(csv.reader(io.StringIO(drawn.text)))
    assert tuple(header) == cohort.SAMPLE_COLUMNS
    assert drawn.drawn == N + len(drawn.rejected)


def test_sampled_patients_hold_their_fasting_bg(drawn):
    """BG at the basal rate, no meals, drifts < 1 mg/dL from Gb over 2 simulated days."""
    table = patients.table(drawn.text)
    names = table.all_names()
    sim = Simulator(table.rows(names), [0] * len(names), SimConfig(meals="none", cohort=drawn.text), days=3)
    gb = torch.tensor([table.get(n).params["Gb"] for n in names], dtype=torch.float64)
    assert torch.allclose(sim.glucose, gb, rtol=1e-12)
    worst = torch.zeros(len(names), dtype=torch.float64)
    for _ in range(2 * 1440 // 5):
        r = sim.step(sim.basal)
        worst = torch.maximum(worst, (r.bg_minutes - gb[:, None]).abs().max(1).values)
    assert worst.max() < 1.0, worst
    assert worst.max() < 1e-6  # it is a steady state, not just close


def test_same_seed_same_file_other_seed_other_file(drawn, tmp_path, capsys):
    """The CLI writes the file of cohort.sample, byte for byte, and the record of its rejected
    draws beside it; another seed another file."""
    out = tmp_path / "c.csv"
    rc, stdout, err = run_main(
        ["cohort", "sample", "--group", "child", "--n", N, "--seed", 0, "--out", out], capsys
    )
    assert rc == 0, err
    assert out.read_bytes() == drawn.text.encode()
    rejected = tmp_path / "c.rejected.csv"
    assert rejected.read_bytes() == drawn.rejected_csv().encode()
    assert next(csv.reader(io.StringIO(rejected.read_text()))) == list(cohort.REJECTED_COLUMNS)
    assert f"{N} child patients" in stdout and str(out) in stdout and str(rejected) in stdout
    assert f"{drawn.drawn} drawn, {N} kept, {len(drawn.rejected)} rejected" in stdout
    assert len(stdout.splitlines()) == 1
    # no temporary file left
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.csv", "c.rejected.csv"]
    other = cohort.sample("child", N, seed=1)
    assert other.text != drawn.text
    patients.parse_patients(other.text)


def test_a_draw_bb_fails_is_kept(drawn, drawn_bb):
    """The default screen uses no controller under test: a draw whose day under ideal BB
    leaves 40-400 mg/dL (the old screen rejects it) is kept when it meets the ranges, the
    steady state and its basal-only days. The same draws and seeds in both samples."""
    bb_failed = {r.draw: r for r in drawn_bb.rejected if r.check == "ideal-BB day"}
    assert bb_failed, drawn_bb.rejected
    kept_anyway = sorted(set(bb_failed) & set(drawn.kept))
    assert kept_anyway, (drawn.kept, bb_failed)
    for k in kept_anyway:
        f = bb_failed[k].failures[0]
        assert f.quantity in ("BG min", "BG max")
        assert f.value < 40.0 if f.quantity == "BG min" else f.value > 400.0
    assert not [r for r in drawn.rejected if r.check == "ideal-BB day"]
    # the old screen's file is the generator's output before issue 37, byte for byte
    assert hashlib.sha256(drawn_bb.text.encode()).hexdigest() == IDEAL_BB_SHA256
    patients.parse_patients(drawn_bb.text)


def test_cli_writes_the_rejected_record(drawn_bb, tmp_path, capsys):
    """--screen ideal-bb gives the old screen's file; the record has one line per rejected
    draw (its number, seed, check, figure, bound) and with the kept draws numbers 1..drawn."""
    out, rec = tmp_path / "c.csv", tmp_path / "why.csv"
    rc, stdout, err = run_main(
        [
            "cohort",
            "sample",
            "--group",
            "child",
            "--n",
            N,
            "--seed",
            0,
            "--screen",
            "ideal-bb",
            "--rejected",
            rec,
            "--out",
            out,
        ],
        capsys,
    )
    assert rc == 0, err
    assert out.read_bytes() == drawn_bb.text.encode()
    lines = list(csv.DictReader(io.StringIO(rec.read_text())))
    assert len(lines) == len(drawn_bb.rejected) >= 1
    numbers = [int(line["draw"]) for line in lines]
    assert sorted(numbers + drawn_bb.kept) == list(range(1, drawn_bb.drawn + 1))
    for line in lines:
        assert line["check"] == "ideal-BB day" and line["quantity"] in ("BG min", "BG max")
        assert (float(line["value"]) < 40.0) == (line["quantity"] == "BG min")
        assert line["bound"] in (">= 40 mg/dL", "<= 400 mg/dL") and "under BB" in line["reason"]
        assert int(line["seed"]) >= 0
    assert f"{len(lines)} rejected: {len(lines)} ideal-BB day (" in stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.csv", "why.csv"]


def test_the_30_pass_the_basal_screen():
    """Every one of simglucose's 30 meets the default rule (its bounds are what a T1D patient
    on basal insulin alone meets), among them child#008, whose day under ideal BB fails
    for every seed."""
    assert cohort.SCREENS["basal"] == cohort.ScreenBounds()
    for group in patients.GROUPS:
        names = [n for n in patients.builtin_names() if n.startswith(group + "#")]
        assert cohort.screen([_fundamental(n) for n in names], group, [1] * len(names)) == [[]] * 10
    bb = cohort.screen([_fundamental("child#008")], "child", [1], cohort.SCREENS["ideal-bb"])
    assert bb[0] and bb[0][0].check == "ideal-BB day"


def test_screen_rejects_out_of_range_draws_with_the_reason():
    ok = _fundamental("child#002")
    cases = [
        ok,
        ok | {"Gb": 200.0},  # fasting BG out of range
        ok | {"BW": 80.0},  # weight (and basal) out of range
        ok | {"EGPb": 0.9},  # EGPb < Fsnc: no basal state
        ok | {"kmin": 0.1},  # kmin > kmax
    ]
    got = cohort.screen(cases, "child", [5] * len(cases))
    assert got[0] == []
    assert [(f.check, f.quantity) for f in got[1]] == [("range", "renal"), ("range", "Gb")]
    gb = got[1][1]  # (at 200 mg/dL, Gpb = Gb·Vg > ke2 too)
    assert gb.value == 200.0 and "Gb 200" in gb.text
    lo, hi = cohort.limits("child")["Gb"]
    assert gb.bound == f"[{lo:.4g}, {hi:.4g}] mg/dL"
    assert {f.quantity for f in got[2]} >= {"BW"} and all(f.check == "range" for f in got[2])
    assert [(f.check, f.quantity, f.value) for f in got[3]] == [("steady state", "EGPb", 0.9)]
    assert got[3][0].text.startswith("no basal state")
    assert [(f.check, f.quantity) for f in got[4]] == [("range", "kmin")]


def test_screen_bg_floor_and_ceiling_under_basal():
    """The basal-only day's bounds reject a draw (both named, with its figure), and a steady
    state looser than the tolerance is a steady-state failure."""
    ok = _fundamental("child#002")
    gb = patients.table().get("child#002").params["Gb"]
    tight = cohort.ScreenBounds(days=1, bg_floor=gb + 1.0, bg_ceiling=gb + 20.0)
    (fails,) = cohort.screen([ok], "child", [5], tight)
    assert [(f.check, f.quantity) for f in fails] == [
        ("basal-only day", "BG min"),
        ("basal-only day", "BG max"),
    ]
    assert fails[0].value == pytest.approx(gb, abs=1e-6)  # the fasting BG at midnight
    assert fails[1].value > gb + 20.0 and "basal rate only" in fails[1].text
    assert cohort.screen([ok], "child", [5], cohort.ScreenBounds(days=1)) == [[]]
    assert cohort.steady_failures(ok)[1] == []


def test_screen_rejects_an_x0_that_is_not_steady(monkeypatch):
    """The steady-state check runs the model at x0: a solved state off the fixed point (here
    x0's Gp moved by 1 %, as a wrong solver would give) is rejected with its residual."""
    real = cohort.screening.complete

    def off(c):
        return real(c) | {"x0_ 4": real(c)["x0_ 4"] * 1.01}

    monkeypatch.setattr(cohort.screening, "complete", off)
    (fails,) = cohort.screen([_fundamental("child#002")], "child", [5])
    assert [(f.check, f.quantity) for f in fails] == [("steady state", "residual")]
    assert fails[0].value > cohort.ScreenBounds().steady_tolerance
    from glucorl.evaluation import TERMINATION_HIGH

    assert cohort.ScreenBounds().bg_ceiling == TERMINATION_HIGH
    with pytest.raises(cohort.CohortError, match="checked_from"):
        cohort.ScreenBounds(days=1, checked_from=1)
    with pytest.raises(cohort.CohortError, match="screen day"):
        cohort.ScreenBounds(day="pid")


def test_sample_counts_a_rejected_draw(monkeypatch):
    """Every draw of the generator goes through the screen; a rejected one is recorded (its
    number, seed, failure) and replaced by the next draw."""
    calls = []
    real = cohort.screen
    forced = cohort.Failure("range", "Gb", 200.0, "[1, 2] mg/dL", "forced")

    def first_rejected(cands, group, seeds, bounds):
        out = real(cands, group, seeds, bounds)
        if not calls:
            out[0] = [forced]
            calls.append(int(seeds[0]))
        return out

    monkeypatch.setattr(cohort.sampling, "screen", first_rejected)  # the name the generator calls
    s = cohort.sample("adult", 1, seed=3)
    assert s.rejected[0] == cohort.Rejection(1, calls[0], (forced,))
    assert s.drawn == 1 + len(s.rejected) and s.reject_counts()["range"]["Gb"] >= 1
    assert len(s.rows) == 1 and s.kept == [s.drawn]
    assert list(csv.reader(io.StringIO(s.rejected_csv())))[1] == [
        "1",
        str(calls[0]),
        "range",
        "Gb",
        "200",
        "[1, 2] mg/dL",
        "forced",
    ]


def test_bad_sample_arguments():
    with pytest.raises(cohort.CohortError, match="unknown group"):
        cohort.sample("elder", 3, 0)
    with pytest.raises(cohort.CohortError, match="n must be"):
        cohort.sample("adult", 0, 0)
    with pytest.raises(cohort.CohortError, match="unknown screen"):
        cohort.sample("adult", 3, 0, screen_rule="bb")


def test_cli_screen_choices_are_the_named_rules(capsys):
    rc, out, _ = run_main(["cohort", "sample", "--help"], capsys)
    assert rc == 0 and "{" + ",".join(cohort.SCREENS) + "}" in out and "(default: basal)" in out


def _user_file(tmp_path, rows, drop=()):
    cols = [c for c in rows[0] if c not in drop]
    path = tmp_path / "in.csv"
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, cols, lineterminator="\n", extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    return path


def test_steady_resolves_an_edited_file(tmp_path, capsys):
    rows = _table_rows()[10:12]  # adult#001, adult#002
    for r in rows:
        r["Name"] = r["Name"].replace("#", "#u")
    rows[1]["Vg"] = "2.2"  # fasting BG Gs/Vg no longer Gb
    rows[1]["k1"] = str(1.2 * float(rows[1]["k1"]))  # x0 no longer steady
    src = _user_file(tmp_path, rows)
    with pytest.raises(patients.PatientFileError, match="cohort steady"):
        patients.parse_patients(src.read_text())
    out = tmp_path / "out.csv"
    rc, stdout, err = run_main(["cohort", "steady", "--in", src, "--out", out], capsys)
    assert rc == 0, err
    got = patients.parse_patients(out.read_text())
    a, b = got["adult#u001"], got["adult#u002"]
    assert "adult#u001: already steady" in stdout
    assert a.init_state == patients.table().get("adult#001").init_state  # cells kept as written
    assert b.params["Gb"] == patients.table().get("adult#002").params["Gb"]
    assert b.params["Gpb"] == pytest.approx(b.params["Gb"] * 2.2, rel=1e-14)
    assert b.params["u2ss"] == patients.table().get("adult#002").params["u2ss"]
    changed = stdout.splitlines()[1]
    assert changed.startswith("adult#u002: changed")
    for c in ("Gpb", "Gtb", "kp1", "Vm0", "x0_ 4", "x0_ 5", "x0_13"):
        assert c in changed
    assert "u2ss" not in changed


def test_steady_without_basal_targets_keeps_kp1_and_vm0(tmp_path, capsys):
    rows = _table_rows()[12:13]  # adult#003
    rows[0]["Name"] = "mine"
    rows[0]["group"] = "adult"
    rows[0]["kp1"] = str(float(rows[0]["kp1"]) * 1.1)
    for c in cohort.X0:
        rows[0].pop(c)
    src = _user_file(tmp_path, rows, drop=("Gb", "EGPb", "i", "patient_history"))
    out = tmp_path / "out.csv"
    rc, stdout, err = run_main(["cohort", "steady", "--in", src, "--out", out], capsys)
    assert rc == 0, err
    p = patients.parse_patients(out.read_text())["mine"]
    assert p.params["kp1"] == float(rows[0]["kp1"])
    assert p.params["Gpb"] / p.params["Vg"] > patients.table().get("adult#003").params["Gb"]  # more EGP


def test_steady_from_clearance(tmp_path, capsys):
    rows = _table_rows()[13:14]  # adult#004
    rows[0]["Name"] = "adult#u004"
    src = _user_file(tmp_path, rows)
    out = tmp_path / "out.csv"
    rc, stdout, err = run_main(["cohort", "steady", "--in", src, "--out", out, "--from-clearance"], capsys)
    assert rc == 0, err
    p = patients.parse_patients(out.read_text())["adult#u004"]
    assert p.params["m2"] == pytest.approx(cohort.insulin_rates(p.params)["m2"], rel=1e-14)
    assert "m2" in stdout and "u2ss" in stdout


@pytest.mark.parametrize(
    "argv, needles",
    [
        (["--group", "elder"], ("elder", "--group")),
        (["--group", "adult", "--n", "0"], ("--n",)),
        (["--group", "adult", "--out", "afile/x.csv"], ("does not exist",)),
        (["--group", "adult", "--out", "."], ("is a folder",)),
        (["--group", "adult", "--screen", "bb"], ("--screen", "ideal-bb")),
        (["--group", "adult", "--rejected", "."], ("is a folder",)),
        (["--group", "adult", "--rejected", "c.csv"], ("--rejected", "is the --out file")),
    ],
)
def test_cli_bad_input_one_line(argv, needles, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("x")
    full = ["cohort", "sample", *argv] + ([] if "--out" in argv else ["--out", "c.csv"])
    rc, _, err = run_main(full, capsys)
    assert rc == 2
    assert_one_line_error(rc, err, *needles)
    assert sorted(os.listdir(tmp_path)) == ["afile"]


def test_cli_steady_bad_input(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("Name,BW\nx,1\n")
    rc, _, err = run_main(["cohort", "steady", "--in", bad, "--out", tmp_path / "o.csv"], capsys)
    assert_one_line_error(rc, err, "missing column")
    rc, _, err = run_main(
        ["cohort", "steady", "--in", tmp_path / "none.csv", "--out", tmp_path / "o.csv"], capsys
    )
    assert_one_line_error(rc, err, "cannot read")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.csv"]
