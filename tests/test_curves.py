"""The learning-curve budget rule (glucorl.curves): a median over runs, a moving median, and
the first epoch within 5 % of the curve's whole drop of its minimum."""

from __future__ import annotations

import numpy as np
import pytest

from glucorl import curves


def _runs(values: np.ndarray, per_epoch: int = 2304) -> list[list[dict]]:
    """Epoch records of runs whose ``val_risk`` rows are ``values`` [runs, epochs]."""
    return [
        [{"epoch": e, "updates": e * per_epoch, "val_risk": float(v)} for e, v in enumerate(row)]
        for row in values
    ]


def test_an_exponential_curve_flattens_where_95_percent_of_its_drop_is_reached():
    e = np.arange(101)
    # risk 30 → 7 with time constant 10 epochs. Noise-free: s(first) = the window's median
    # over epochs 1–5 (epoch 3's 24.04), min s ≈ 7.00, so the bar 7 + 0.05·17.04 is crossed at
    # e ≥ 10·ln(23 / 0.852) = 32.96: epoch 33
    clean = 7 + 23 * np.exp(-e / 10)
    exact = curves.flattened_at(_runs(np.tile(clean, (3, 1))))
    assert exact["epoch"] == 33 and exact["updates"] == 33 * 2304 and exact["flat"]
    rng = np.random.default_rng(0)
    values = clean + rng.normal(0, 0.8, (9, e.size))  # nine runs of noisy validation
    got = curves.flattened_at(_runs(values))
    # the noisy minimum lies below the plateau, so the bar is crossed later, not sooner
    assert 33 <= got["epoch"] <= 45
    assert got["flat"] and got["left"] <= 0.05 * got["drop"] + 1e-9
    # a run that is far off (a failed restart) moves a median little: the same budget ± 3 epochs
    values[0] += 40
    assert abs(curves.flattened_at(_runs(values))["epoch"] - got["epoch"]) <= 3


def test_a_curve_still_falling_at_its_end_is_not_flat():
    e = np.arange(60)
    got = curves.flattened_at(_runs(np.tile(30 - 0.3 * e, (3, 1))))
    assert not got["flat"] and got["best_epoch"] == 59 and got["epoch"] >= 55


def test_sparse_figures_give_a_curve_at_their_epochs_only_and_a_missing_one_is_refused():
    recs = [
        [
            {"epoch": e, "updates": 100 * e, "val_risk": 9.0}
            | ({"test_risk": 10.0 - e / 10} if e % 5 == 4 else {})
            for e in range(20)
        ]
        for _ in range(3)
    ]
    c = curves.median_curve(recs, "test_risk", window=1)
    assert c.epochs.tolist() == [4, 9, 14, 19] and c.median.tolist() == pytest.approx([9.6, 9.1, 8.6, 8.1])
    assert curves.value_at(c, 1450, smooth=False) == pytest.approx(8.6) and np.isnan(curves.value_at(c, 100))
    with pytest.raises(ValueError, match="no record has 'screen_risk'"):
        curves.median_curve(recs, "screen_risk")
    with pytest.raises(ValueError, match="odd"):
        curves.moving_median(np.ones(3), 4)


def test_the_bench_reads_a_training_folder_and_writes_the_budget_and_its_cost(tmp_path):
    """bench/learning_curve.py on a job folder (a real request, synthetic epoch records): the
    budget of the rule, the table's cost at it from the paper job's dry run, the files."""
    import importlib.util
    import json
    import sys
    from pathlib import Path

    from glucorl.io import atomic_write_json
    from glucorl.jobs import JobFolder, TrainRequest, job_record

    root = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root / "bench"))
    spec = importlib.util.spec_from_file_location("learning_curve", root / "bench/learning_curve.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)

    request = TrainRequest("rl-scratch", ["child#001", "adult#001"], preset="laptop", restarts=2)
    folder = JobFolder(tmp_path / "curve")
    folder.path.mkdir()
    atomic_write_json(folder.job, job_record(request, request.config()))
    e = np.arange(61)
    for k, (p, r) in enumerate(request.spec().runs()):
        recs = [
            {"epoch": int(i), "updates": int(i) * 2304, "val_risk": float(7 + k + 23 * np.exp(-i / 10))}
            | ({"test_risk": 8.0 + k, "test_fail_rate": 0.0} if i % 5 == 4 else {})
            for i in e
        ]
        run = folder.run(p, r)
        run.path.mkdir(parents=True)
        atomic_write_json(run.epochs, recs)
    out = tmp_path / "out"
    assert bench.main([str(folder.path), "--out", str(out), "--hours", "3"]) == 0
    got = json.loads((out / "budget.json").read_text())
    assert got["budget"]["updates"] == 33 * 2304 and got["budget"]["flat"]
    t = got["table"]
    assert t["affordable_updates"] % 2304 == 0 and bench.plan_hours(t["affordable_updates"], 3, None) <= 3
    assert bench.plan_hours(t["affordable_updates"] + 2304, 3, None) > 3
    assert t["hours_at_flat"] == pytest.approx(bench.plan_hours(33 * 2304, 3, None))
    assert t["affordable_updates"] < 33 * 2304 and t["val_lost"] > 0  # 3 hours cannot afford it
    assert (out / "curve.png").stat().st_size > 10_000
    assert "within 3 hours it affords" in (out / "README.md").read_text()
    assert (out / "curve.csv").read_text().count("\n") == 61  # header + epochs 1–60
