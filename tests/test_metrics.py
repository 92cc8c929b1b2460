"""Tests of glucorl.metrics: reward anchors (protocol §3) and evaluation statistics (protocol §7)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from glucorl import metrics
from glucorl.metrics import (
    binomial_failure_test,
    fail_rate,
    kovatchev_risk,
    magni_risk,
    magni_risk_paper_typo,
    median_iqr,
    mood_median_test,
    post_meal_insulin_share,
    rollout_metrics,
    summarize,
)

MAGNI_MIN_BG = math.exp(3.7932 ** (1 / 0.8353))  # ≈ 138.89 mg/dL, where Magni risk is 0
KOVATCHEV_ZERO_BG = math.exp(5.381 ** (1 / 1.084))  # ≈ 112.52 mg/dL, where f(b) = 0


def _kov_by_hand(b: float) -> float:
    """10·f(b)² with f = 1.509·((ln b)^1.084 − 5.381)."""
    return 10.0 * (1.509 * (math.log(b) ** 1.084 - 5.381)) ** 2


# ------------------------------------------------------------------------- risk


def test_magni_anchor_values():
    r = magni_risk(np.array([70.0, 280.0, 140.0]))
    assert r[0] == pytest.approx(25.0048, abs=1e-3)
    assert r[1] == pytest.approx(24.9938, abs=1e-3)
    assert abs(r[0] - 25) < 1 and abs(r[1] - 25) < 1
    assert 0 <= r[2] < 0.5


def test_paper_typo_grouping_gives_553_at_70():
    assert float(magni_risk_paper_typo(70.0)) == pytest.approx(553.39, abs=0.05)
    assert float(magni_risk(70.0)) < 30  # the correct grouping is nowhere near


def test_magni_zero_at_minimum_and_monotone_away_from_it():
    assert float(magni_risk(MAGNI_MIN_BG)) == pytest.approx(0.0, abs=1e-9)
    low = np.linspace(1.0, MAGNI_MIN_BG, 2000)
    high = np.linspace(MAGNI_MIN_BG, 1000.0, 2000)
    assert np.all(np.diff(magni_risk(low)) < 0)
    assert np.all(np.diff(magni_risk(high)) > 0)
    # hypoglycemia is punished much harder than the same distance above the minimum
    assert float(magni_risk(MAGNI_MIN_BG - 60)) > 2 * float(magni_risk(MAGNI_MIN_BG + 60))


def test_magni_clamps_below_one():
    r = magni_risk(np.array([-50.0, 0.0, 0.5, 1.0]))
    assert np.all(np.isfinite(r))
    assert np.allclose(r, r[-1])
    assert r[-1] == pytest.approx(10 * (3.5506 * 3.7932) ** 2)


def test_torch_and_numpy_agree_and_keep_type_and_shape():
    bg = np.random.default_rng(0).uniform(0.0, 600.0, size=(4, 7, 3))
    ref = magni_risk(bg)
    t64 = magni_risk(torch.from_numpy(bg))
    t32 = magni_risk(torch.from_numpy(bg).float())
    assert isinstance(t64, torch.Tensor) and t64.shape == bg.shape
    assert t32.dtype == torch.float32
    np.testing.assert_allclose(t64.numpy(), ref, rtol=1e-12)
    np.testing.assert_allclose(t32.numpy(), ref, rtol=1e-4, atol=1e-4)
    assert magni_risk(torch.tensor([70, 140])).is_floating_point()  # int input


def test_kovatchev_split_at_112_5():
    assert KOVATCHEV_ZERO_BG == pytest.approx(112.5, abs=0.1)
    rl, rh = kovatchev_risk(np.array([60.0, 100.0, 200.0, 300.0]))
    assert rl[0] == pytest.approx(_kov_by_hand(60.0)) and rh[0] == 0
    assert rl[1] == pytest.approx(_kov_by_hand(100.0)) and rh[1] == 0
    assert rl[2] == 0 and rh[2] == pytest.approx(_kov_by_hand(200.0))
    assert rh[3] > rh[2]
    tl, th = kovatchev_risk(torch.tensor([60.0, 200.0], dtype=torch.float64))
    np.testing.assert_allclose(tl.numpy(), [rl[0], 0.0])
    np.testing.assert_allclose(th.numpy(), [0.0, rh[2]])


# -------------------------------------------------------------- rollout metrics


def test_half_hypo_half_hyper_trace():
    bg = np.r_[np.full(50, 60.0), np.full(50, 200.0)][None, :]
    m = rollout_metrics(bg)
    assert m["hypo"][0] == 50 and m["hyper"][0] == 50 and m["eu"][0] == 0
    assert m["tbr70"][0] == 50 and m["tar180"][0] == 50 and m["tir"][0] == 0
    assert m["tbr54"][0] == 0 and m["tar250"][0] == 0
    assert m["min_bg"][0] == 60 and m["max_bg"][0] == 200 and m["mean_bg"][0] == 130
    expected_risk = 0.5 * (float(magni_risk(60.0)) + float(magni_risk(200.0)))
    assert m["risk"][0] == pytest.approx(expected_risk)
    assert m["lbgi"][0] == pytest.approx(0.5 * _kov_by_hand(60.0))
    assert m["hbgi"][0] == pytest.approx(0.5 * _kov_by_hand(200.0))
    assert m["cv"][0] == pytest.approx(100 * 70 * np.sqrt(100 / 99) / 130)  # sample SD (n - 1)
    assert not m["failure"][0]


def test_range_boundaries_are_inclusive_for_eu_only():
    bg = np.array([[53.9, 54.0, 69.9, 70.0, 180.0, 180.1, 250.0, 250.1]])
    m = rollout_metrics(bg)
    assert m["eu"][0] == pytest.approx(100 * 2 / 8)
    assert m["tbr54"][0] == pytest.approx(100 * 1 / 8)
    assert m["hypo"][0] == pytest.approx(100 * 3 / 8)
    assert m["hyper"][0] == pytest.approx(100 * 3 / 8)
    assert m["tar250"][0] == pytest.approx(100 * 1 / 8)


def test_failure_when_dipping_below_5():
    bg = np.full((3, 20), 120.0)
    bg[0, 10] = 4.0
    bg[1, 10] = 5.0  # not < 5
    m = rollout_metrics(bg)
    assert m["failure"].dtype == bool
    assert m["failure"].tolist() == [True, False, False]
    assert m["min_bg"][0] == 4.0


def test_cv_of_a_single_sample_is_undefined_and_masked_samples_are_left_out():
    bg = np.array([[100.0, 300.0, 200.0], [120.0, 50.0, 999.0]])
    valid = np.array([[True, True, True], [True, False, False]])
    m = rollout_metrics(bg, valid=valid)
    assert m["cv"][0] == pytest.approx(100 * 100 / 200)  # sample SD of 100, 300, 200 is 100
    assert np.isnan(m["cv"][1]) and m["mean_bg"][1] == 120


def test_constant_100_trace():
    m = rollout_metrics(np.full((2, 288), 100.0))
    assert m["cv"] == pytest.approx([0.0, 0.0], abs=1e-12)
    assert m["gmi"] == pytest.approx([3.31 + 0.02392 * 100] * 2)
    assert m["gmi"][0] == pytest.approx(5.702)
    assert m["lbgi"][0] == pytest.approx(_kov_by_hand(100.0))
    assert m["lbgi"][0] == pytest.approx(0.4821, abs=1e-3)
    assert m["hbgi"][0] == 0
    assert m["eu"][0] == 100 and m["hypo"][0] == 0 and m["hyper"][0] == 0
    assert m["hours"][0] == pytest.approx(24.0)


def test_batched_rows_are_independent_and_shapes_are_R():
    rng = np.random.default_rng(1)
    bg = rng.uniform(30, 350, size=(7, 50))
    m = rollout_metrics(bg)
    for k, v in m.items():
        assert v.shape == (7,), k
    for r in range(7):
        single = rollout_metrics(bg[r])
        for k in m:
            np.testing.assert_allclose(single[k], m[k][r : r + 1], err_msg=k)


def test_chunking_matches_unchunked():
    # T=2000 -> 524 rollouts per block, so R=1200 spans three blocks
    rng = np.random.default_rng(2)
    bg = rng.uniform(30, 350, size=(1200, 2000))
    m = rollout_metrics(bg)
    assert m["risk"] == pytest.approx(magni_risk(bg).mean(axis=1))
    assert m["mean_bg"] == pytest.approx(bg.mean(axis=1))
    assert m["cv"] == pytest.approx(100 * bg.std(axis=1, ddof=1) / bg.mean(axis=1))


def test_valid_mask_measures_up_to_termination():
    bg = np.full((2, 10), 120.0)
    bg[0, :4] = 60.0
    bg[0, 4:] = np.nan  # after termination: garbage that must be ignored
    bg[1, 5] = 2.0
    valid = np.ones((2, 10), bool)
    valid[0, 4:] = False
    ins = np.full((2, 10), 0.01)
    ins[0, 4:] = 99.0
    m = rollout_metrics(bg, insulin=ins, valid=valid)
    assert m["hypo"][0] == 100 and m["mean_bg"][0] == 60 and m["max_bg"][0] == 60
    assert m["risk"][0] == pytest.approx(float(magni_risk(60.0)))
    assert m["insulin_per_day"][0] == pytest.approx(14.4)
    assert m["n_valid"].tolist() == [4, 10]
    assert m["hours"][0] == pytest.approx(4 * 5 / 60)
    assert m["failure"].tolist() == [False, True]
    # a failure hidden behind the mask is not counted
    valid[1, 5] = False
    assert not rollout_metrics(bg, valid=valid)["failure"][1]


def test_rollout_with_no_valid_sample_is_nan_not_failure():
    m = rollout_metrics(np.full((1, 5), 50.0), valid=np.zeros((1, 5), bool))
    assert np.isnan(m["risk"][0]) and np.isnan(m["min_bg"][0])
    assert not m["failure"][0]


def test_insulin_per_day():
    ins = np.array([[0.0, 0.02, 0.04, 0.02]])  # mean 0.02 U/min
    m = rollout_metrics(np.full((1, 4), 120.0), insulin=ins)
    assert m["insulin_per_day"][0] == pytest.approx(0.02 * 1440)
    assert "insulin_per_day" not in rollout_metrics(np.full((1, 4), 120.0))


def test_cgm_metrics_are_prefixed_and_bg_metrics_stay_on_bg():
    bg = np.full((1, 10), 120.0)
    cgm = np.full((1, 10), 60.0)
    m = rollout_metrics(bg, cgm=cgm)
    assert m["tir"][0] == 100 and m["eu"][0] == 100
    assert m["cgm_tir"][0] == 0 and m["cgm_tbr70"][0] == 100
    assert m["cgm_gmi"][0] == pytest.approx(3.31 + 0.02392 * 60)
    assert {
        f"cgm_{k}" for k in ("tir", "tbr70", "tbr54", "tar180", "tar250", "cv", "gmi", "lbgi", "hbgi")
    } <= set(m)


def test_torch_inputs_accepted():
    bg = np.random.default_rng(3).uniform(40, 300, size=(3, 30))
    m_np = rollout_metrics(bg, valid=np.ones_like(bg, bool))
    m_t = rollout_metrics(torch.from_numpy(bg), valid=torch.ones(3, 30, dtype=torch.bool))
    for k in m_np:
        np.testing.assert_allclose(m_t[k], m_np[k], err_msg=k)


def test_shape_mismatch_rejected():
    with pytest.raises(ValueError):
        rollout_metrics(np.ones((2, 5)), insulin=np.ones((2, 4)))
    with pytest.raises(ValueError):
        rollout_metrics(np.ones((2, 5, 1)))


# ------------------------------------------------------------------- statistics


def test_median_iqr_known_list():
    s = median_iqr([1, 2, 3, 4, 5, 6, 7, 8, 9, 10])
    assert s == {"median": 5.5, "q25": 3.25, "q75": 7.75}
    assert median_iqr([3.0, np.nan, 1.0, 2.0]) == {"median": 2.0, "q25": 1.5, "q75": 2.5}


def test_fail_rate():
    assert fail_rate(np.array([True, False, False, False])) == 25.0
    assert fail_rate(np.zeros(100, bool)) == 0.0


def test_mood_median_test():
    rng = np.random.default_rng(0)
    a = rng.normal(0, 1, 300)
    assert mood_median_test(a, rng.normal(1, 1, 300)) < 1e-6
    assert mood_median_test(a, rng.normal(0, 1, 300)) > 0.2
    assert mood_median_test(np.ones(10), np.ones(10)) == 1.0


def test_binomial_failure_test():
    none_fail = np.zeros(100, bool)
    ten_fail = np.zeros(100, bool)
    ten_fail[:10] = True
    # binomtest(0, 100, p=0.1)
    assert binomial_failure_test(none_fail, ten_fail) < 0.05
    # b's rate is 0: Fisher's exact test on [[10, 90], [0, 100]]
    assert binomial_failure_test(ten_fail, none_fail) < 0.05
    assert binomial_failure_test(ten_fail, none_fail) == pytest.approx(0.001542, rel=1e-3)
    assert binomial_failure_test(ten_fail, ten_fail) == pytest.approx(1.0)
    assert binomial_failure_test(none_fail, none_fail) == pytest.approx(1.0)
    all_fail = np.ones(100, bool)
    assert binomial_failure_test(all_fail, all_fail) == pytest.approx(1.0)
    # one failure in 100 against a 0/100 reference is not significant (Fisher), where a
    # binomial test against p=0 would have said p=0
    one_fail = np.zeros(100, bool)
    one_fail[0] = True
    assert binomial_failure_test(one_fail, none_fail) > 0.5


def test_summarize():
    rng = np.random.default_rng(4)
    bg = rng.uniform(40, 300, size=(20, 100))
    bg[:5, 0] = 3.0
    m = rollout_metrics(bg, insulin=np.full((20, 100), 0.01))
    s = summarize(m)
    assert s["n_rollouts"] == 20
    assert s["fail_rate"] == 25.0
    assert s["risk"] == median_iqr(m["risk"])
    for k in ("risk", "eu", "hypo", "hyper"):
        assert set(s[k]) == {"median", "q25", "q75"}
        assert s[k]["q25"] <= s[k]["median"] <= s[k]["q75"]
        assert k not in s["all"]
    assert "failure" not in s["all"]
    assert s["all"]["insulin_per_day"]["median"] == pytest.approx(14.4)
    assert {"tir", "tbr54", "cv", "gmi", "lbgi", "hbgi", "min_bg"} <= set(s["all"])


def test_post_meal_insulin_share_counts_the_hour_after_each_meal_start():
    T = 288  # one day of 5-minute steps
    insulin = np.ones((2, T))
    cho = np.zeros((2, T))
    cho[0, 100:102] = 10.0  # one meal eaten over two steps: one start
    cho[1, [50, 200]] = 5.0  # two meals
    share = post_meal_insulin_share(insulin, cho, step_minutes=5.0)
    np.testing.assert_allclose(share, [100 * 12 / T, 100 * 24 / T])
    insulin[0, 100:112] = 0.0  # nothing delivered after the meal
    assert post_meal_insulin_share(insulin, cho)[0] == 0.0
    assert np.isnan(post_meal_insulin_share(np.zeros((1, T)), cho[:1]))[0]


def test_paired_patient_test_counts_patients_and_agrees_with_scipy():
    """Patients as units: 9 of 10 patients lower under a (one tie dropped from both tests)."""
    from scipy import stats

    a = {f"p{i}": 5.0 + 0.1 * i for i in range(10)}
    b = {f"p{i}": 6.0 + 0.3 * i for i in range(9)} | {"p9": a["p9"], "only_b": 1.0}
    t = metrics.paired_patient_test(a, b)
    assert (t["n"], t["better"], t["worse"], t["ties"]) == (10, 9, 0, 1)
    assert t["sign_p"] == pytest.approx(2 * 0.5**9)
    d = [a[p] - b[p] for p in a if a[p] != b[p]]
    assert t["wilcoxon_p"] == pytest.approx(stats.wilcoxon(d).pvalue)
    assert t["median_diff"] < 0
    # a pooled-rollout difference driven by one patient is not a per-patient one
    even = metrics.paired_patient_test({"x": 1.0, "y": 9.0, "z": 5.0}, {"x": 2.0, "y": 8.0, "z": 5.0})
    assert (even["better"], even["worse"], even["ties"]) == (1, 1, 1) and even["sign_p"] == 1.0
    assert metrics.paired_patient_test({"x": 1.0}, {"x": 1.0})["wilcoxon_p"] == 1.0
