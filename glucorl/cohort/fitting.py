"""The distribution of an age group that new patients are drawn from (:func:`fit`,
:func:`draw`, :func:`complete`).

Per age group, a multivariate normal is fitted to the transformed fundamental parameters of
the group's 10 patients in simglucose's table (logs of the positive ones, logits of the
fractions b and d, and the log of the paper's real age): the mean and SDs of the 10, and
their correlation matrix shrunk toward the identity with the analytic shrinkage intensity
of Schäfer & Strimmer (2005, Stat. Appl. Genet. Mol. Biol. 4:32, "target D": the variances
are kept, the correlations scaled by 1 − λ), since 10 patients cannot estimate the 27 × 27
correlations. Parameters equal across the group (HEb, f, ke1, ke2, Fsnc, dosekempt) stay at
their value. A draw is rounded to 6 significant digits, and its derived values solved from
the rounded ones (glucorl.cohort.steady). The age is rounded to whole years and clipped to
the group's range of real ages in the paper's table (it is used only by the
``paper-real-age`` meals).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np

from glucorl import patients as patient_table
from glucorl.cohort.steady import insulin_rates, steady_state
from glucorl.cohort.table import CohortError

#: the fundamental parameters of a draw (the derived ones, the rates and x0 follow from them)
FUNDAMENTAL = (
    "BW",
    "EGPb",
    "Gb",
    "Ib",
    "kabs",
    "kmax",
    "kmin",
    "b",
    "d",
    "Vg",
    "Vi",
    "Vmx",
    "Km0",
    "k2",
    "k1",
    "p2u",
    "m1",
    "m5",
    "CL",
    "HEb",
    "ki",
    "kp2",
    "kp3",
    "f",
    "ke1",
    "ke2",
    "Fsnc",
    "kd",
    "ksc",
    "ka1",
    "ka2",
    "dosekempt",
)
#: fundamental parameters in (0, 1): drawn as logits
FRACTIONS = ("b", "d")
SIGNIFICANT = 6  #: significant digits of a drawn fundamental parameter


@dataclass(frozen=True)
class GroupFit:
    """The fitted distribution of one age group (see the module docstring)."""

    group: str
    names: tuple[str, ...]  #: the 10 patients it was fitted to
    variables: tuple[str, ...]  #: the drawn parameters (and "age"), in order
    mean: np.ndarray  #: of the transformed variables
    sd: np.ndarray
    correlation: np.ndarray  #: shrunk
    shrinkage: float  #: Schäfer-Strimmer λ
    constants: dict[str, float]  #: the parameters equal across the group
    ranges: dict[str, tuple[float, float]]  #: Gb, basal (U/min), BW, age of the 10


def _transform(name: str, v: np.ndarray) -> np.ndarray:
    return np.log(v / (1.0 - v)) if name in FRACTIONS else np.log(v)


def _untransform(name: str, z: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-z)) if name in FRACTIONS else np.exp(z)


def shrunk_correlation(z: np.ndarray) -> tuple[np.ndarray, float]:
    """Schäfer & Strimmer's (2005) shrinkage of the correlation matrix of the rows of ``z``
    [n, p] toward the identity, with its analytic intensity λ (clipped to [0, 1])."""
    n = z.shape[0]
    x = (z - z.mean(0)) / z.std(0, ddof=1)
    w = x[:, :, None] * x[:, None, :]  # [n, p, p]
    wbar = w.mean(0)
    r = n / (n - 1.0) * wbar
    var_r = n / (n - 1.0) ** 3 * ((w - wbar) ** 2).sum(0)
    off = ~np.eye(z.shape[1], dtype=bool)
    lam = float(np.clip(var_r[off].sum() / (r[off] ** 2).sum(), 0.0, 1.0))
    shrunk = (1.0 - lam) * r
    np.fill_diagonal(shrunk, 1.0)
    return shrunk, lam


@cache
def fit(group: str) -> GroupFit:
    """The distribution of ``group`` fitted to its 10 patients of simglucose's table."""
    if group not in patient_table.GROUPS:
        raise CohortError(f"unknown group {group!r}; valid: {', '.join(patient_table.GROUPS)}")
    names = tuple(n for n in patient_table.builtin_names() if n.startswith(group + "#"))
    pats = patient_table.table().rows(names)
    values = {k: np.array([p.params[k] for p in pats]) for k in FUNDAMENTAL}
    values["age"] = np.array([p.age for p in pats])
    constants = {k: float(v[0]) for k, v in values.items() if np.all(v == v[0])}
    variables = tuple(k for k in (*FUNDAMENTAL, "age") if k not in constants)
    z = np.stack([_transform(k, values[k]) for k in variables], axis=1)
    corr, lam = shrunk_correlation(z)
    basal = np.array([p.basal for p in pats])
    ranges = {
        "Gb": (values["Gb"].min(), values["Gb"].max()),
        "basal": (basal.min(), basal.max()),
        "BW": (values["BW"].min(), values["BW"].max()),
        "age": (values["age"].min(), values["age"].max()),
    }
    return GroupFit(
        group,
        names,
        variables,
        z.mean(0),
        z.std(0, ddof=1),
        corr,
        lam,
        constants,
        {k: (float(a), float(b)) for k, (a, b) in ranges.items()},
    )


def _round(v: float, digits: int = SIGNIFICANT) -> float:
    return float(f"{v:.{digits - 1}e}")


def draw(group: str, rng: np.random.Generator, k: int) -> list[dict[str, float]]:
    """``k`` draws of the fundamental parameters (and age) of ``group``, rounded."""
    f = fit(group)
    chol = np.linalg.cholesky(f.correlation)
    z = f.mean + (rng.standard_normal((k, len(f.variables))) @ chol.T) * f.sd
    lo, hi = f.ranges["age"]
    out = []
    for row in z:
        d = dict(f.constants)
        for name, v in zip(f.variables, row):
            d[name] = _round(float(_untransform(name, v)))
        d["age"] = float(min(max(round(d["age"]), lo), hi))
        out.append({k2: d[k2] for k2 in (*FUNDAMENTAL, "age")})
    return out


def complete(fundamental: dict[str, float]) -> dict[str, float]:
    """Every model value of a draw: the rates from CL (:func:`insulin_rates`), the steady state
    (:func:`steady_state`) and x0; CohortError where it has no basal state."""
    p = dict(fundamental)
    p |= insulin_rates(p)
    p |= steady_state(p)
    return p
