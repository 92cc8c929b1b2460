"""Reward and evaluation metrics (protocol §3 reward, §7 evaluation).

Units: blood glucose (BG) and CGM in mg/dL; insulin rates in U/min; percentages in %
(0-100). Every per-rollout metric is computed on the samples of one control step each
(the per-step means of protocol §3), batched over rollouts with vectorised numpy.

* :func:`magni_risk` -- the Magni risk, whose negative is the RL reward (numpy or torch).
* :func:`rollout_metrics` -- per-rollout metrics of the paper's tables plus the consensus
  CGM metrics (Battelino et al. 2019; Kovatchev LBGI/HBGI) and insulin per day.
* :func:`median_iqr`, :func:`fail_rate`, :func:`mood_median_test`,
  :func:`binomial_failure_test`, :func:`summarize` -- the tables' statistics;
  :func:`paired_patient_test` -- a method against another over patients (sign, Wilcoxon).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, TypeVar

import numpy as np
import torch

ArrayOrTensor = TypeVar("ArrayOrTensor", np.ndarray, torch.Tensor)
ArrayLike = np.ndarray | torch.Tensor | float | int | list

EU_LOW, EU_HIGH = 70.0, 180.0  # euglycemic range, mg/dL, inclusive
HYPO_L2, HYPER_L2 = 54.0, 250.0  # consensus level-2 thresholds, mg/dL
FAILURE_BG = 5.0  # catastrophic failure: minimum BG below this, mg/dL
MINUTES_PER_DAY = 1440.0

HEADLINE = ("risk", "eu", "hypo", "hyper")
# consensus metric names; with cgm= also reported as cgm_<name>
CONSENSUS = ("tir", "tbr70", "tbr54", "tar180", "tar250", "cv", "gmi", "lbgi", "hbgi")


# --------------------------------------------------------------------------- risk


def _log_clamped(bg: Any) -> Any:
    """ln(max(bg, 1)) for a tensor (float kept, ints -> float32) or anything numpy takes."""
    if isinstance(bg, torch.Tensor):
        if not bg.is_floating_point():
            bg = bg.float()
        return torch.log(torch.clamp(bg, min=1.0))
    arr = np.asarray(bg)
    if not np.issubdtype(arr.dtype, np.floating):
        arr = arr.astype(np.float64)
    return np.log(np.maximum(arr, 1.0))


def magni_risk(bg: ArrayOrTensor) -> ArrayOrTensor:
    """Magni risk 10·(3.5506·((ln b)^0.8353 − 3.7932))², b = max(bg, 1).

    ``bg`` in mg/dL, any shape, numpy (or scalar/list) or torch; the result has the same
    type, shape and (float) dtype. Dimensionless; 0 at b ≈ 138.9 mg/dL, ≈ 25 at 70 and
    at 280 mg/dL (exactly 25.0048 and 24.9938). The RL reward is ``-magni_risk(bg)``.
    """
    lb = _log_clamped(bg)
    return 10.0 * (3.5506 * (lb**0.8353 - 3.7932)) ** 2


def magni_risk_paper_typo(bg: ArrayOrTensor) -> ArrayOrTensor:
    """The grouping printed in Fox et al. 2020: 10·(3.35506·(ln b)^0.8353 − 3.7932)².

    Kept only to document the typo (risk(70) ≈ 553.4 instead of ≈ 25); never use it as
    the reward. Same types and units as :func:`magni_risk`.
    """
    lb = _log_clamped(bg)
    return 10.0 * (3.35506 * lb**0.8353 - 3.7932) ** 2


def kovatchev_risk(bg: ArrayOrTensor) -> tuple[ArrayOrTensor, ArrayOrTensor]:
    """Kovatchev low/high BG risk (rl, rh) per sample; LBGI/HBGI are their means.

    f(b) = 1.509·((ln b)^1.084 − 5.381), r = 10·f², rl = r where f < 0 (b < ≈ 112.5 mg/dL)
    else 0, rh = r where f > 0 else 0; b = max(bg, 1) mg/dL. numpy or torch, any shape.
    """
    lb = _log_clamped(bg)
    f = 1.509 * (lb**1.084 - 5.381)
    r = 10.0 * f**2
    if isinstance(r, torch.Tensor):
        zero = torch.zeros_like(r)
        return torch.where(f < 0, r, zero), torch.where(f > 0, r, zero)
    return np.where(f < 0, r, 0.0), np.where(f > 0, r, 0.0)


# ------------------------------------------------------------------ rollout metrics


def _as_2d(x: ArrayLike, name: str, dtype: Any = np.float64) -> np.ndarray:
    """numpy [R, T] view of a numpy/torch/list input; a 1-D input is one rollout."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    arr = np.asarray(x, dtype=dtype)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2:
        raise ValueError(f"{name} must have shape [R, T] (or [T]); got {arr.shape}")
    return arr


def _masked_mean(x: np.ndarray, valid: np.ndarray, n: np.ndarray) -> np.ndarray:
    return np.where(valid, x, 0.0).sum(axis=1) / n


def _glycemic(b: np.ndarray, valid: np.ndarray, n: np.ndarray) -> dict[str, np.ndarray]:
    """Consensus metrics of one chunk (b already finite where invalid)."""

    def pct(cond: np.ndarray) -> np.ndarray:
        return 100.0 * (cond & valid).sum(axis=1) / n

    mean = _masked_mean(b, valid, n)
    # sample variance (n - 1), as iglu's and cgmquantify's CV; undefined for one sample
    with np.errstate(invalid="ignore", divide="ignore"):
        var = np.where(valid, (b - mean[:, None]) ** 2, 0.0).sum(axis=1) / np.where(n > 1, n - 1, np.nan)
    rl, rh = kovatchev_risk(b)
    return {
        "tir": pct((b >= EU_LOW) & (b <= EU_HIGH)),
        "tbr70": pct(b < EU_LOW),
        "tbr54": pct(b < HYPO_L2),
        "tar180": pct(b > EU_HIGH),
        "tar250": pct(b > HYPER_L2),
        "cv": 100.0 * np.sqrt(var) / mean,
        "gmi": 3.31 + 0.02392 * mean,
        "lbgi": _masked_mean(rl, valid, n),
        "hbgi": _masked_mean(rh, valid, n),
        "_mean": mean,
    }


def _chunk_metrics(
    bg: np.ndarray,
    cgm: np.ndarray | None,
    insulin: np.ndarray | None,
    valid: np.ndarray,
    minutes_per_sample: float,
) -> dict[str, np.ndarray]:
    n = valid.sum(axis=1).astype(np.float64)
    b = np.where(valid, bg, 100.0)  # invalid samples may hold NaN/garbage: neutralise
    g = _glycemic(b, valid, n)
    mean = g.pop("_mean")
    min_bg = np.where(valid, b, np.inf).min(axis=1)
    max_bg = np.where(valid, b, -np.inf).max(axis=1)
    empty = n == 0
    min_bg[empty] = np.nan
    max_bg[empty] = np.nan
    out = {
        "risk": _masked_mean(magni_risk(b), valid, n),
        "eu": g["tir"],
        "hypo": g["tbr70"],
        "hyper": g["tar180"],
        "min_bg": min_bg,
        "max_bg": max_bg,
        "mean_bg": mean,
        "failure": min_bg < FAILURE_BG,  # NaN (empty rollout) -> False
        **g,
        "n_valid": n,
        "hours": n * minutes_per_sample / 60.0,
    }
    if cgm is not None:
        c = _glycemic(np.where(valid, cgm, 100.0), valid, n)
        c.pop("_mean")
        out.update({f"cgm_{k}": v for k, v in c.items()})
    if insulin is not None:
        out["insulin_per_day"] = _masked_mean(np.where(valid, insulin, 0.0), valid, n) * MINUTES_PER_DAY
    return out


def rollout_metrics(
    bg: ArrayLike,
    cgm: ArrayLike | None = None,
    insulin: ArrayLike | None = None,
    minutes_per_sample: float = 5.0,
    valid: ArrayLike | None = None,
) -> dict[str, np.ndarray]:
    """Per-rollout evaluation metrics (protocol §7), vectorised over rollouts.

    Args:
        bg: [R, T] true BG per control step (the per-step mean), mg/dL; the warm-up day
            must already be removed. numpy or torch; a 1-D [T] input is one rollout.
        cgm: optional [R, T] CGM per control step, mg/dL. If given, the consensus metrics
            are also computed on it, with a ``cgm_`` prefix (``cgm_tir`` ...).
        insulin: optional [R, T] per-step mean insulin rate, U/min.
        minutes_per_sample: simulator minutes per sample (5 for the paper's control
            step); only used for ``hours``. ``insulin_per_day`` needs no step length
            because ``insulin`` is a rate.
        valid: optional bool [R, T] mask, False for samples after an early termination
            (BG < 10 or > 1000 mg/dL). Every metric of a rollout is computed on its valid
            samples only, so a terminated rollout is measured up to its termination; the
            mask need not be a prefix. Values under False are ignored (may be NaN). A
            rollout with no valid sample gets NaN metrics and ``failure`` False.

    Returns:
        dict of numpy arrays of shape [R] (float64 unless noted):
        ``risk`` mean Magni risk; ``eu`` % of samples 70 <= BG <= 180; ``hypo`` % < 70;
        ``hyper`` % > 180; ``min_bg``/``max_bg``/``mean_bg`` mg/dL; ``failure`` (bool)
        min BG < 5 mg/dL. Consensus metrics on BG: ``tir`` (= eu), ``tbr70`` (= hypo),
        ``tbr54``, ``tar180`` (= hyper), ``tar250`` (%), ``cv`` (% = 100·SD/mean,
        sample SD with n − 1, NaN for one sample), ``gmi`` (% = 3.31 + 0.02392·mean BG), ``lbgi``/``hbgi``
        (Kovatchev, dimensionless). ``n_valid`` (samples used) and ``hours`` (their
        duration). With ``cgm``: ``cgm_``-prefixed consensus metrics. With ``insulin``:
        ``insulin_per_day`` = mean U/min × 1440 (U/day).

    Memory is bounded by processing rollouts in blocks (R=9000, T=2880 takes a few
    seconds); there is no Python loop over single rollouts.
    """
    if minutes_per_sample <= 0:
        raise ValueError("minutes_per_sample must be > 0")
    bg_a = _as_2d(bg, "bg")
    shape = bg_a.shape
    others: dict[str, np.ndarray | None] = {}
    for name, x in (("cgm", cgm), ("insulin", insulin)):
        others[name] = None if x is None else _as_2d(x, name)
    valid_a = np.ones(shape, bool) if valid is None else _as_2d(valid, "valid", bool)
    for name, x in (*others.items(), ("valid", valid_a)):
        if x is not None and x.shape != shape:
            raise ValueError(f"{name} has shape {x.shape}, bg has {shape}")

    rows = max(1, (1 << 20) // max(1, shape[1]))  # ~1M samples (8 MB) per temporary
    with np.errstate(invalid="ignore", divide="ignore"):  # empty rollouts -> NaN
        parts = [
            _chunk_metrics(
                bg_a[i : i + rows],
                None if others["cgm"] is None else others["cgm"][i : i + rows],
                None if others["insulin"] is None else others["insulin"][i : i + rows],
                valid_a[i : i + rows],
                minutes_per_sample,
            )
            for i in range(0, max(shape[0], 1), rows)
        ]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


# ------------------------------------------------------------------- statistics


def _as_1d(x: ArrayLike, dtype: Any = np.float64) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype).reshape(-1)


def median_iqr(values: ArrayLike) -> dict[str, float]:
    """Median and quartiles {"median", "q25", "q75"} (numpy linear percentiles).

    NaNs (rollouts with no valid sample) are dropped; an empty input gives NaNs.
    """
    v = _as_1d(values)
    v = v[~np.isnan(v)]
    if v.size == 0:
        return {"median": float("nan"), "q25": float("nan"), "q75": float("nan")}
    q25, med, q75 = np.percentile(v, [25.0, 50.0, 75.0], method="linear")
    return {"median": float(med), "q25": float(q25), "q75": float(q75)}


def fail_rate(failures: ArrayLike) -> float:
    """Percentage (0-100) of rollouts with a catastrophic failure."""
    f = _as_1d(failures, bool)
    if f.size == 0:
        raise ValueError("fail_rate of no rollouts")
    return 100.0 * float(f.mean())


def mood_median_test(a: ArrayLike, b: ArrayLike) -> float:
    """p-value of Mood's median test (scipy.stats.median_test, defaults) that a and b
    share a median; NaNs dropped. When every value lies on one side of the grand median
    (e.g. all values equal) scipy cannot build the table; there is then no evidence of a
    difference and 1.0 is returned.
    """
    x, y = _as_1d(a), _as_1d(b)
    x, y = x[~np.isnan(x)], y[~np.isnan(y)]
    if x.size == 0 or y.size == 0:
        raise ValueError("mood_median_test needs two non-empty samples")
    try:
        from scipy import stats  # here: scipy.stats costs ~1 s of CPU per process to import

        return float(stats.median_test(x, y)[1])
    except ValueError:
        return 1.0


def binomial_failure_test(fail_a: ArrayLike, fail_b: ArrayLike) -> float:
    """Two-sided p-value that method a's failure rate differs from method b's.

    Tests H0: "a's failures ~ Binomial(n_a, p_b)" where p_b = k_b / n_b is b's *observed*
    failure rate taken as the reference rate (scipy.stats.binomtest(k_a, n_a, p_b),
    two-sided) -- the paper's binomial test. It treats b's rate as known, so it is not
    symmetric in a and b.

    If p_b is 0 or 1 that test is degenerate (any single failure of a, resp. success,
    gives p = 0, although p_b is only an estimate from n_b rollouts). Then Fisher's exact
    test (scipy.stats.fisher_exact, two-sided) on the 2×2 table
    [[k_a, n_a − k_a], [k_b, n_b − k_b]] is returned instead, which accounts for the
    sampling of both rates.
    """
    a, b = _as_1d(fail_a, bool), _as_1d(fail_b, bool)
    if a.size == 0 or b.size == 0:
        raise ValueError("binomial_failure_test needs two non-empty samples")
    from scipy import stats

    ka, na, kb, nb = int(a.sum()), a.size, int(b.sum()), b.size
    if 0 < kb < nb:
        return float(stats.binomtest(ka, na, kb / nb, alternative="two-sided").pvalue)
    table = [[ka, na - ka], [kb, nb - kb]]
    return float(stats.fisher_exact(table, alternative="two-sided")[1])


def paired_patient_test(a: Mapping[str, float], b: Mapping[str, float]) -> dict[str, Any]:
    """Method a against method b with patients as the units: each patient's median risk under
    a and under b (on the same test seeds), paired. The paper's Mood test pools rollouts as if
    independent; rollouts of one patient are not, so a claim "a beats b" needs this too.

    Returns ``n`` (patients in both), ``better`` (a's median lower), ``worse``, ``ties``,
    ``median_diff`` (median over patients of a − b), ``sign_p`` (two-sided sign test: binomial
    test of better against worse, ties dropped) and ``wilcoxon_p`` (two-sided Wilcoxon
    signed-rank test of the differences, zero differences dropped; 1.0 where none is left).
    """
    common = [p for p in a if p in b]
    d = np.array([a[p] - b[p] for p in common], dtype=float)
    better, worse = int(np.sum(d < 0)), int(np.sum(d > 0))
    out: dict[str, Any] = {
        "n": len(common),
        "better": better,
        "worse": worse,
        "ties": len(common) - better - worse,
        "median_diff": float(np.median(d)) if d.size else float("nan"),
    }
    from scipy import stats

    nz = d[d != 0]
    out["sign_p"] = float(stats.binomtest(better, better + worse, 0.5).pvalue) if better + worse else 1.0
    out["wilcoxon_p"] = float(stats.wilcoxon(nz).pvalue) if nz.size else 1.0
    return out


def post_meal_insulin_share(
    insulin: ArrayLike, cho: ArrayLike, step_minutes: float = 5.0, window_minutes: float = 60.0
) -> np.ndarray:
    """% of each rollout's insulin delivered in the hour after meal starts (protocol §7's
    analysis). ``insulin`` (U/min) and ``cho`` (g/min) are per-step traces [R, T]; a meal
    starts at a step with carbohydrate after a step without; the window is that step and
    the following ``window_minutes``. NaN for a rollout without insulin."""
    ins = _as_2d(insulin, "insulin")
    eating = _as_2d(cho, "cho") > 0
    start = eating & ~np.concatenate([np.zeros_like(eating[:, :1]), eating[:, :-1]], axis=1)
    w = max(1, int(round(window_minutes / step_minutes)))
    # steps with a meal start among this and the previous w - 1 steps
    c = np.cumsum(start, axis=1)
    after = c - np.concatenate([np.zeros_like(c[:, :w]), c[:, :-w]], axis=1) > 0
    total = ins.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, 100.0 * (ins * after).sum(1) / total, np.nan)


def summarize(metrics: Mapping[str, ArrayLike]) -> dict[str, Any]:
    """Per-method table entry from :func:`rollout_metrics` output (rollouts pooled).

    Returns ``{"risk": {median, q25, q75}, "eu": ..., "hypo": ..., "hyper": ...,
    "fail_rate": % of rollouts, "n_rollouts": R, "all": {metric: {median, q25, q75}}}``
    where ``all`` holds every other numeric metric (not the four above, not ``failure``).
    """
    n = _as_1d(metrics["failure"], bool).size
    out: dict[str, Any] = {k: median_iqr(metrics[k]) for k in HEADLINE}
    out["fail_rate"] = fail_rate(metrics["failure"])
    out["n_rollouts"] = n
    out["all"] = {k: median_iqr(v) for k, v in metrics.items() if k not in HEADLINE and k != "failure"}
    return out
