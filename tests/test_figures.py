"""glucorl.figures on small inputs: each writes a real PNG, risk per patient puts every patient
in its age group's panel, the time-in-range shares add up, and bad input (no rows, NaN, a
patient with no age group) is refused with a message that names it."""

from __future__ import annotations

import numpy as np
import pytest

from glucorl import figures, metrics
from glucorl.evaluation import LABELS, Rollouts

GROUPS = {"child#001": "child", "child#002": "child", "adolescent#001": "adolescent", "adult#001": "adult"}


def _png(path) -> None:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, (path, len(data))


def _series(rng):
    names = np.repeat(list(GROUPS), 5)
    return {
        "pid": (names, rng.lognormal(1.0, 0.3, len(names))),
        "rl-scratch": (names, rng.lognormal(0.5, 0.3, len(names))),
    }


def test_risk_by_patient_faceted_by_age_group(tmp_path):
    rng = np.random.default_rng(0)
    series = _series(rng)
    # child#002 has the lower PID median: it comes first in its panel
    names, risk = series["pid"]
    risk[names == "child#002"] = 0.5
    panels = figures.risk_by_patient_figure(series, GROUPS, tmp_path / "r.png", LABELS)
    _png(tmp_path / "r.png")
    assert list(panels) == ["child", "adolescent", "adult"]
    assert panels == {
        "child": ["child#002", "child#001"],
        "adolescent": ["adolescent#001"],
        "adult": ["adult#001"],
    }
    for g, ps in panels.items():
        assert all(GROUPS[p] == g for p in ps)


def test_risk_by_patient_leaves_out_an_empty_group_and_stays_a_fixed_width(tmp_path):
    """300 patients: three panels, the width of 30 (14 in), names thinned."""
    groups = {f"{g}#{i:03d}": g for g in figures.AGE_GROUPS for i in range(1, 101)}
    names = np.repeat(list(groups), 3)
    series = {
        m: (names, np.random.default_rng(k).lognormal(1, 0.5, len(names)))
        for k, m in enumerate(("pid", "bb"))
    }
    panels = figures.risk_by_patient_figure(series, groups, tmp_path / "big.png", LABELS)
    assert [len(v) for v in panels.values()] == [100, 100, 100]
    from PIL import Image

    w, h = Image.open(tmp_path / "big.png").size
    assert w < 2000 and h < 1400, (w, h)
    adults = {p: g for p, g in groups.items() if g == "adult"}
    keep = np.isin(names, list(adults))
    panels = figures.risk_by_patient_figure(
        {m: (n[keep], r[keep]) for m, (n, r) in series.items()}, adults, tmp_path / "a.png", LABELS
    )
    assert list(panels) == ["adult"]


@pytest.mark.parametrize(
    "case, needle",
    [
        ("empty", "no rollouts"),
        ("nan", "non-finite risk"),
        ("no group", "no age group"),
        ("length", "patients for"),
    ],
)
def test_risk_by_patient_refuses_bad_input(tmp_path, case, needle):
    series = _series(np.random.default_rng(1))
    groups = dict(GROUPS)
    if case == "empty":
        series = {"pid": ([], np.array([]))}
    elif case == "nan":
        series["pid"][1][3] = np.nan
    elif case == "no group":
        del groups["adult#001"]
    else:
        series["pid"] = (series["pid"][0][:-1], series["pid"][1])
    with pytest.raises(ValueError, match=needle):
        figures.risk_by_patient_figure(series, groups, tmp_path / "r.png", LABELS)
    assert not (tmp_path / "r.png").exists()


def _records(n=12, shift=0.0):
    return [
        {
            "epoch": e,
            "train_return": -50 + e,
            "val_risk": 5 * np.exp(-e / 4) + 1 + shift,
            "val_min_bg": 60 + e,
        }
        for e in range(n)
    ]


def test_learning_curves_mark_the_selected_epoch_and_pid(tmp_path):
    curves = {"adult#001": [_records(), _records(shift=0.3)], "child#001": [_records(), []]}
    assert figures.learning_curves_figure(
        curves, tmp_path / "lc.png", "t", {"adult#001": (1, 8)}, {"adult#001": 2.0, "child#001": float("nan")}
    )
    _png(tmp_path / "lc.png")
    figures.learning_curve(_records(), tmp_path / "one.png", "run", 70.0, selected_epoch=5, pid_risk=1.5)
    _png(tmp_path / "one.png")
    with pytest.raises(ValueError, match="no epoch records"):
        figures.learning_curve([], tmp_path / "none.png", "run", 70.0)
    with pytest.raises(ValueError, match="no patient"):
        figures.learning_curves_figure({}, tmp_path / "none.png", "t")
    assert not figures.learning_curves_figure({"adult#001": [[]]}, tmp_path / "empty.png", "t")


def test_trace_figure(tmp_path):
    t = np.arange(0, 1440, 5.0)
    bg = 120 + 40 * np.sin(t / 300)
    cho = np.where((t >= 420) & (t < 440), 2.5, 0.0)
    figures.trace_figure(t, bg, bg + 5, np.full_like(t, 0.02), cho, tmp_path / "t.png", "trace")
    _png(tmp_path / "t.png")
    with pytest.raises(ValueError, match="empty"):
        figures.trace_figure(t[:0], bg[:0], bg[:0], bg[:0], bg[:0], tmp_path / "x.png", "x")
    with pytest.raises(ValueError, match="differ in length"):
        figures.trace_figure(t, bg[:-1], bg, bg, bg, tmp_path / "x.png", "x")


def test_tir_bars_add_up_and_match_the_metrics(tmp_path):
    rng = np.random.default_rng(2)
    bg = {"pid": rng.normal(160, 50, (20, 288)), "bb": rng.normal(120, 30, (20, 288))}
    m = {k: metrics.rollout_metrics(v) for k, v in bg.items()}
    shares = figures.tir_bars_figure(m, tmp_path / "tir.png", LABELS)
    _png(tmp_path / "tir.png")
    for k, v in bg.items():
        assert shares[k].sum() == pytest.approx(100.0, abs=1e-6)
        want = [np.mean(v < 54), np.mean((v >= 54) & (v < 70)), np.mean((v >= 70) & (v <= 180))]
        np.testing.assert_allclose(shares[k][:3], 100 * np.array(want), atol=1e-6)
        assert shares[k][4] == pytest.approx(100 * np.mean(v > 250), abs=1e-6)
    with pytest.raises(ValueError, match="no method"):
        figures.tir_bars_figure({}, tmp_path / "x.png", LABELS)
    with pytest.raises(ValueError, match="no finite mean"):
        figures.tir_bars_figure(
            {"pid": {k: np.array([]) for k in figures.TIR_KEYS}}, tmp_path / "x.png", LABELS
        )
    with pytest.raises(ValueError, match="no \\['tbr54'\\] column"):
        figures.tir_bars_figure(
            {"pid": {k: m["pid"][k] for k in figures.TIR_KEYS[1:]}}, tmp_path / "x.png", LABELS
        )


def test_agp_figure(tmp_path):
    rng = np.random.default_rng(3)
    traces = {}
    for k in ("pid", "bb"):
        bg = rng.normal(140, 30, (6, 288)).astype(np.float32)
        z = np.zeros_like(bg)
        traces[k] = Rollouts(["adult#001"] * 6, list(range(6)), bg, bg, z, z)
    assert figures.agp_figure(traces, tmp_path / "agp.png", LABELS, "AGP") == 6
    _png(tmp_path / "agp.png")
    with pytest.raises(ValueError, match="no method"):
        figures.agp_figure({}, tmp_path / "x.png", LABELS, "AGP")


def test_the_paper_report_hands_the_selected_epoch_and_pid_on_that_restart(tmp_path):
    """report._selected_and_pid: each patient's (restart, epoch) from the training stage's
    selection.json, PID's median test risk on that restart's rows only; a patient without a
    selection gets neither."""
    import json

    from glucorl import experiments as ex
    from glucorl import report
    from glucorl.jobs import JobFolder

    stage = next(
        s for s in ex.plan(ex.SCALES["smoke"], ["child#001", "adult#001"]) if s.name == "train-rl-scratch"
    )
    folder = JobFolder(tmp_path / stage.name)
    folder.patient("adult#001").mkdir(parents=True)
    folder.selection("adult#001").write_text(json.dumps({"restart": 1, "epoch": 7}))
    pid = report.Rows(
        np.array(["adult#001"] * 4 + ["child#001"] * 2),
        np.array([0, 0, 1, 1, 0, 1]),
        {"risk": np.array([1.0, 1.0, 3.0, 5.0, 2.0, 2.0])},
    )
    ctx = report._Context(
        tmp_path, [stage], ex.SCALES["smoke"], {}, {}, {"pid": pid}, ["adult#001"], 2, tmp_path
    )
    assert report._selected_and_pid(ctx, stage) == ({"adult#001": (1, 7)}, {"adult#001": 4.0})


def test_agp_cuts_multi_day_rollouts_into_days(tmp_path):
    """A 3-day row at 5 min is three days of 288 steps, in order; a row shorter than a day is
    one partial day; the figure counts the days of every row."""
    bg = np.arange(2 * 3 * 288, dtype=float).reshape(2, 864)
    days = figures.agp_days(bg, 5.0)
    assert days.shape == (6, 288)
    np.testing.assert_array_equal(days[1], bg[0, 288:576])
    np.testing.assert_array_equal(days[3], bg[1, :288])
    assert figures.agp_days(bg[:, :100], 5.0).shape == (2, 100)
    z = np.zeros((2, 864), np.float32)
    r = Rollouts(["adult#001"] * 2, [0, 1], (100 + bg % 200).astype(np.float32), z, z, z)
    assert figures.agp_figure({"pid": r}, tmp_path / "agp.png", LABELS, "AGP") == 6
    _png(tmp_path / "agp.png")
