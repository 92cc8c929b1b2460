"""The claims' verdict rule (glucorl.claims): pooled and per-patient tests must agree."""

from __future__ import annotations

import numpy as np

from glucorl import claims as cl


def _side(medians: list[float], n: int = 100, sd: float = 0.5, seed: int = 0):
    """Rollouts of patients p0, p1, … around the given median risks."""
    rng = np.random.default_rng(seed)
    values = np.concatenate([m + rng.normal(0, sd, n) for m in medians])
    patients = np.repeat([f"p{i}" for i in range(len(medians))], n)
    return values, patients


def test_a_lower_risk_on_every_patient_is_supported_and_the_reverse_is_not():
    base = [8.0, 9.0, 10.0, 11.0, 12.0, 13.0, 9.5, 10.5]
    a, pa = _side([m - 1.0 for m in base], seed=1)
    b, pb = _side(base, seed=2)
    got = cl.compare(a, pa, b, pb)
    assert got["verdict"] == cl.SUPPORTED and got["paired"]["better"] == 8 and got["mood_p"] < 1e-6
    assert cl.compare(b, pb, a, pa)["verdict"] == cl.NOT_SUPPORTED
    assert cl.compare(b, pb, a, pa, lower=False)["verdict"] == cl.SUPPORTED  # "higher" claims


def test_one_patient_carrying_the_pooled_median_is_not_enough():
    """Pooled rollouts can show a difference the patients do not: 7 of 8 patients the same,
    one far better. Mood's test pools 800 rollouts; the patients' Wilcoxon test does not
    reach 0.05, so the tests disagree and the verdict is no difference shown."""
    base = [8.0, 9.0, 10.0, 11.0, 12.0, 13.0, 9.5, 10.5]
    b, pb = _side(base, seed=3)
    a, pa = _side([base[0] - 6.0] + base[1:], seed=4)
    got = cl.compare(a, pa, b, pb)
    assert got["paired"]["wilcoxon_p"] > 0.05 and got["verdict"] == cl.NO_DIFFERENCE


def test_few_patients_are_decided_by_the_pooled_test_alone_and_missing_rows_are_not_tested():
    a, pa = _side([7.0, 8.0], seed=5)
    b, pb = _side([8.0, 9.0], seed=6)
    got = cl.compare(a, pa, b, pb)
    assert got["paired"] is None and got["verdict"] == cl.SUPPORTED
    assert cl.compare(a[:0], pa[:0], b, pb)["verdict"] == cl.NOT_TESTED


def test_failure_claims_use_the_binomial_test_and_the_bound():
    rare, often = np.zeros(1000, bool), np.zeros(1000, bool)
    often[:200] = True
    rare[:1] = True
    assert cl.compare_failures(rare, often)["verdict"] == cl.SUPPORTED
    assert cl.compare_failures(often, rare)["verdict"] == cl.NOT_SUPPORTED
    got = cl.within_bound({"rl-scratch": rare, "rl-ma": often})
    assert got["rates"] == {"rl-scratch": 0.1, "rl-ma": 20.0} and got["verdict"] == cl.NOT_SUPPORTED
    assert cl.within_bound({"rl-scratch": rare})["verdict"] == cl.SUPPORTED  # 0.10 % ≤ 0.22 %
    assert cl.shares_grow((12, 30), (27, 30))["verdict"] == cl.SUPPORTED
    assert cl.shares_grow((12, 30), (13, 30))["verdict"] == cl.NO_DIFFERENCE


def test_every_claim_has_a_key_the_report_computes():
    import inspect

    from glucorl import report

    src = inspect.getsource(report.claim_results)
    assert len({c.key for c in cl.CLAIMS}) == len(cl.CLAIMS)
    assert all(f'"{c.key}"' in src for c in cl.CLAIMS)
