"""The paper's claims, one line each, and the rule that gives each a verdict.

A claim compares two sets of test rollouts on the same patients and test seeds (a method
against another, a setting against another). Its verdict is decided by two tests that must
agree, written here as data (:data:`RULE`):

- **pooled**: Mood's median test over the rollouts (the paper's test; it counts every rollout
  as independent, which the rollouts of one patient are not);
- **per patient**: the Wilcoxon signed-rank test of the patients' median differences (the
  patients as the units; :func:`glucorl.metrics.paired_patient_test`), where the claim has at
  least ``RULE.min_patients`` patients — with fewer, the pooled test alone decides and the
  line says so.

``supported``: both show the claimed direction at ``RULE.alpha``; ``not supported``: both
show the opposite direction; ``no difference shown``: neither (or they disagree);
``not tested at this budget``: the job has no rows for one side. A claim of rarity (failures
≤ a bound) compares a failure rate with the paper's bound instead.

Pure functions of per-rollout arrays and patient labels; the report (glucorl.report) hands
them its rows.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from glucorl import metrics

SUPPORTED, NOT_SUPPORTED, NO_DIFFERENCE, NOT_TESTED = (
    "supported",
    "not supported",
    "no difference shown",
    "not tested at this budget",
)


@dataclass(frozen=True)
class Rule:
    alpha: float = 0.05  #: both tests' level
    min_patients: int = 6  #: fewer patients: the pooled test alone (a sign/Wilcoxon test of
    #: 5 patients cannot reach 0.05 two-sided)


RULE = Rule()


@dataclass(frozen=True)
class Claim:
    """One line of the claims table: ``key`` (how the report computes it), the claim in the
    paper's words, the paper's figure (text, as published; empty where the paper gives none)."""

    key: str
    text: str
    paper: str = ""


#: the paper's claims (Fox et al., MLHC 2020) that the paper job tests, in the report's order
CLAIMS: tuple[Claim, ...] = (
    Claim("scratch_vs_pid", "RL-Scratch has a lower risk than PID", "Table 1: RL-Scratch 6.50 against PID"),
    Claim("scratch_vs_bb", "RL-Scratch has a lower risk than BB", "Table 1"),
    Claim(
        "trans_vs_scratch",
        "RL-Trans, with a sixth of RL-Scratch's updates, is not worse than RL-Scratch",
        "Table 1",
    ),
    Claim(
        "transfer_curve",
        "more epochs of the patient's own data help RL-Trans: the share of rollouts "
        "beating PID grows from 0 epochs to the most",
        "0 epochs: 40 % of rollouts beat PID; 10 epochs: 59.6 %",
    ),
    Claim("ma_vs_pidma", "RL-MA has a lower risk than PID-MA", "Table 1"),
    Claim("oracle_bound", "Oracle (the true state) has a lower risk than RL-Scratch", "Table 1"),
    Claim(
        "post_meal_insulin",
        "RL-Scratch gives a larger share of its daily insulin in the hour after meals than PID",
        "54.7 % against PID's 27.5 %",
    ),
    Claim("rl_failures", "RL's catastrophic failures are rare", "0.00–0.22 % of test rollouts per RL method"),
    Claim(
        "selection_vs_last",
        "model selection by the rule fails less often than the last epoch",
        "last epoch ≈ 50 % of rollouts fail, the rule 0.07 %",
    ),
    Claim(
        "selection_vs_lowest",
        "model selection by the rule fails less often than the lowest validation risk",
        "lowest risk ≈ 20 %, the rule 0.07 %",
    ),
    Claim(
        "restarts",
        "picking the restart by validation (Table 2) lowers the risk against every restart (Table 1)",
        "Table 2 against Table 1",
    ),
    Claim("termination", "the termination penalty helps: without it the risk is higher", ""),
    Claim("action", "the action space changes the result (the paper's map against the other)", ""),
    Claim(
        "meals",
        "predictable meals help RL more than PID: RL's margin over PID is larger with a "
        "meal-time SD of 0.1 h than of 10 h",
        "",
    ),
)

PAPER_FAILURE_BOUND = 0.22  #: % of rollouts: the paper's highest RL failure rate


def patient_medians(values: np.ndarray, patients: np.ndarray) -> dict[str, float]:
    """Each patient's median of ``values``."""
    return {p: float(np.median(values[patients == p])) for p in dict.fromkeys(patients.tolist())}


def compare(
    a: np.ndarray,
    a_patients: np.ndarray,
    b: np.ndarray,
    b_patients: np.ndarray,
    lower: bool = True,
    rule: Rule = RULE,
) -> dict[str, Any]:
    """Claim "a is lower than b" (``lower=False``: higher) on one figure per rollout.

    Args:
        a, b: the figure per rollout (e.g. risk) of each side, on the same patients and seeds.
        a_patients, b_patients: the patient of each rollout.
    Returns:
        ``a``, ``b`` (pooled medians), ``mood_p``, ``paired`` (paired_patient_test of the
        patients' medians, or None with fewer than ``rule.min_patients``), ``verdict``."""
    if not len(a) or not len(b):
        return {"verdict": NOT_TESTED}
    ma, mb = float(np.median(a)), float(np.median(b))
    mood = metrics.mood_median_test(a, b)
    sign = 1.0 if lower else -1.0
    pooled = _direction(sign * (ma - mb), mood, rule.alpha)
    paired = None
    verdicts = [pooled]
    pa, pb = patient_medians(a, a_patients), patient_medians(b, b_patients)
    if len(set(pa) & set(pb)) >= rule.min_patients:
        paired = metrics.paired_patient_test(pa, pb)
        verdicts.append(_direction(sign * paired["median_diff"], paired["wilcoxon_p"], rule.alpha))
    return {"a": ma, "b": mb, "mood_p": mood, "paired": paired, "verdict": _agree(verdicts)}


def compare_failures(a: np.ndarray, b: np.ndarray, rule: Rule = RULE) -> dict[str, Any]:
    """Claim "a fails less often than b" (failure flags per rollout): failure rates (% of
    rollouts, as metrics.fail_rate) and the binomial test (the paper's)."""
    if not len(a) or not len(b):
        return {"verdict": NOT_TESTED}
    fa, fb = metrics.fail_rate(a), metrics.fail_rate(b)
    p = metrics.binomial_failure_test(a, b)
    return {"a": fa, "b": fb, "binom_p": p, "paired": None, "verdict": _direction(fa - fb, p, rule.alpha)}


def within_bound(failures: Mapping[str, np.ndarray], bound: float = PAPER_FAILURE_BOUND) -> dict[str, Any]:
    """Claim "every method's failure rate ≤ bound" (% of rollouts): per method its rate;
    supported when all are."""
    rates = {m: metrics.fail_rate(f) for m, f in failures.items() if len(f)}
    if not rates:
        return {"verdict": NOT_TESTED}
    return {
        "rates": rates,
        "bound": bound,
        "verdict": SUPPORTED if all(r <= bound for r in rates.values()) else NOT_SUPPORTED,
    }


def shares_grow(first: tuple[int, int], last: tuple[int, int], rule: Rule = RULE) -> dict[str, Any]:
    """Claim "the share grows": (successes, trials) at the first and the last point; Fisher's
    exact test of the two proportions."""
    from scipy import stats

    (s0, n0), (s1, n1) = first, last
    if not n0 or not n1:
        return {"verdict": NOT_TESTED}
    p = float(stats.fisher_exact([[s1, n1 - s1], [s0, n0 - s0]]).pvalue)
    return {
        "a": s1 / n1,
        "b": s0 / n0,
        "fisher_p": p,
        "paired": None,
        "verdict": _direction(s0 / n0 - s1 / n1, p, rule.alpha),
    }


def _direction(diff: float, p: float, alpha: float) -> str:
    """diff < 0: the claimed direction."""
    if p < alpha and diff < 0:
        return SUPPORTED
    if p < alpha and diff > 0:
        return NOT_SUPPORTED
    return NO_DIFFERENCE


def _agree(verdicts: Sequence[str]) -> str:
    return verdicts[0] if len(set(verdicts)) == 1 else NO_DIFFERENCE
