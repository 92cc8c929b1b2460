"""The cohort generator and the steady-state solver (glucorl.cohort, `glucorl cohort`)."""
import csv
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


def _fundamental(name):
    p = patients.table().get(name)
    return {k: p.params[k] for k in cohort.FUNDAMENTAL} | {"age": p.age}


def _table_rows():
    with (resources.files("glucorl.data") / "vpatient_params.csv").open() as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def drawn():
    return cohort.sample("child", N, seed=0)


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
        assert f.constants == {"HEb": 0.6, "f": 0.9, "ke1": 0.0005, "ke2": 339.0, "Fsnc": 1.0,
                               "dosekempt": 90000.0}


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
    """The CLI writes the file of cohort.sample, byte for byte; another seed another file."""
    out = tmp_path / "c.csv"
    rc, stdout, err = run_main(["cohort", "sample", "--group", "child", "--n", N, "--seed", 0,
                                "--out", out], capsys)
    assert rc == 0, err
    assert out.read_bytes() == drawn.text.encode()
    assert f"{N} child patients" in stdout and str(out) in stdout
    assert [p.name for p in tmp_path.iterdir()] == ["c.csv"]   # no temporary file left
    other = cohort.sample("child", N, seed=1)
    assert other.text != drawn.text
    patients.parse_patients(other.text)


def test_screen_rejects_out_of_range_and_unsafe_draws():
    ok = _fundamental("child#002")
    cases = [
        ok,
        ok | {"Gb": 200.0},                        # fasting BG out of range
        ok | {"BW": 80.0},                         # weight (and basal) out of range
        ok | {"EGPb": 0.9},                        # EGPb < Fsnc: no basal state
        ok | {"kmin": 0.1},                        # kmin > kmax
        ok,                                        # boluses 20x too large under BB: hypo
    ]
    clinical = [{}, {}, {}, {}, {}, {"CR": patients.table().get("child#002").cr / 20}]
    reasons = cohort.screen(cases, "child", [5] * len(cases), clinical=clinical)
    assert reasons[0] == ""
    assert "Gb 200" in reasons[1]
    assert "BW 80" in reasons[2]
    assert reasons[3].startswith("no basal state")
    assert "kmin" in reasons[4]
    assert reasons[5].startswith("BG ") and "under BB" in reasons[5]


def test_sample_counts_a_rejected_draw(monkeypatch):
    """Every draw of the generator goes through the screen; a rejected one is counted and
    replaced by the next draw."""
    calls = []
    real = cohort.screen

    def first_rejected(cands, group, seeds, clinical=None):
        out = real(cands, group, seeds, clinical)
        if not calls:
            out[0] = "range: forced"
        calls.append(len(cands))
        return out

    monkeypatch.setattr(cohort, "screen", first_rejected)
    s = cohort.sample("adult", 1, seed=3)
    assert s.rejected[0] == "range: forced"
    assert s.drawn == 1 + len(s.rejected) and s.reject_counts()["range"] >= 1
    assert len(s.rows) == 1


def test_bad_sample_arguments():
    with pytest.raises(cohort.CohortError, match="unknown group"):
        cohort.sample("elder", 3, 0)
    with pytest.raises(cohort.CohortError, match="n must be"):
        cohort.sample("adult", 0, 0)


def _user_file(tmp_path, rows, drop=()):
    cols = [c for c in rows[0] if c not in drop]
    path = tmp_path / "in.csv"
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, cols, lineterminator="\n", extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    return path


def test_steady_resolves_an_edited_file(tmp_path, capsys):
    rows = _table_rows()[10:12]                    # adult#001, adult#002
    for r in rows:
        r["Name"] = r["Name"].replace("#", "#u")
    rows[1]["Vg"] = "2.2"                           # fasting BG Gs/Vg no longer Gb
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
    assert a.init_state == patients.table().get("adult#001").init_state      # cells kept as written
    assert b.params["Gb"] == patients.table().get("adult#002").params["Gb"]
    assert b.params["Gpb"] == pytest.approx(b.params["Gb"] * 2.2, rel=1e-14)
    assert b.params["u2ss"] == patients.table().get("adult#002").params["u2ss"]
    changed = stdout.splitlines()[1]
    assert changed.startswith("adult#u002: changed")
    for c in ("Gpb", "Gtb", "kp1", "Vm0", "x0_ 4", "x0_ 5", "x0_13"):
        assert c in changed
    assert "u2ss" not in changed


def test_steady_without_basal_targets_keeps_kp1_and_vm0(tmp_path, capsys):
    rows = _table_rows()[12:13]                    # adult#003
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
    rows = _table_rows()[13:14]                    # adult#004
    rows[0]["Name"] = "adult#u004"
    src = _user_file(tmp_path, rows)
    out = tmp_path / "out.csv"
    rc, stdout, err = run_main(["cohort", "steady", "--in", src, "--out", out, "--from-clearance"],
                               capsys)
    assert rc == 0, err
    p = patients.parse_patients(out.read_text())["adult#u004"]
    assert p.params["m2"] == pytest.approx(cohort.insulin_rates(p.params)["m2"], rel=1e-14)
    assert "m2" in stdout and "u2ss" in stdout


@pytest.mark.parametrize("argv, needles", [
    (["--group", "elder"], ("elder", "--group")),
    (["--group", "adult", "--n", "0"], ("--n",)),
    (["--group", "adult", "--out", "afile/x.csv"], ("does not exist",)),
    (["--group", "adult", "--out", "."], ("is a folder",)),
])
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
    rc, _, err = run_main(["cohort", "steady", "--in", tmp_path / "none.csv",
                           "--out", tmp_path / "o.csv"], capsys)
    assert_one_line_error(rc, err, "cannot read")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.csv"]
