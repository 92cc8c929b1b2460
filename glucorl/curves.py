"""Learning curves of a group of runs, and the update budget where they have flattened.

The paper's table trains every run for a fixed budget; here the budget is read off a
learning curve run first (several patients × restarts, far past any affordable budget), so
that it is chosen by the protocol's own validation figures, not by the sitting's length.

The rule (:func:`flattened_at`), written as data in :class:`Flattening`:

1. ``m(e)``: the median over the runs of one figure (validation risk by default) at epoch
   ``e`` — the runs of one stacked group share their epochs and updates;
2. ``s(e)``: ``m`` smoothed by a centred moving median of ``window`` epochs (a validation
   figure is a fresh sample of rollouts every epoch, so single epochs are noisy);
3. the drop ``D = s(first) − min s``; the budget is the updates of the first epoch whose
   ``s(e) ≤ min s + share · D``: beyond it at most ``share`` of the curve's whole
   improvement is left (``share = 0.05``: 95 % of it is reached).

Pure functions of the epoch records (``epochs.json`` of each run); no file is read here.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Flattening:
    """The flattening rule's parameters."""

    figure: str = "val_risk"  #: the epoch record's figure (lower is better)
    window: int = 9  #: epochs of the centred moving median (odd)
    share: float = 0.05  #: improvement still allowed after the budget (of the whole drop)
    skip: int = 1  #: first epochs left out (epoch 0 only collects: a random policy's figure)


@dataclass(frozen=True)
class Curve:
    """One figure's median curve over a group of runs.

    ``epochs``, ``updates`` (per run), ``median`` (over the runs), ``smooth`` (the moving
    median of ``median``), ``runs`` (how many runs had the epoch), and per run the figure
    (``per_run``: [runs, epochs], NaN where a run has no record)."""

    figure: str
    epochs: np.ndarray
    updates: np.ndarray
    median: np.ndarray
    smooth: np.ndarray
    runs: np.ndarray
    per_run: np.ndarray


def moving_median(x: np.ndarray, window: int) -> np.ndarray:
    """Centred moving median of ``window`` points (shorter at the ends; NaNs ignored)."""
    if window < 1 or window % 2 == 0:
        raise ValueError(f"window {window}: an odd number of epochs ≥ 1")
    h = window // 2
    return np.array([np.nanmedian(x[max(0, i - h) : i + h + 1]) for i in range(len(x))])


def median_curve(
    records: Sequence[Sequence[Mapping[str, Any]]], figure: str = "val_risk", window: int = 9, skip: int = 0
) -> Curve:
    """The median of ``figure`` over the runs' records at every epoch that has it.

    Args:
        records: one list of epoch records per run (each a dict with ``epoch``, ``updates``
            and ``figure``; records without ``figure`` are left out: a test figure exists only
            at the test epochs).
        figure: record key (e.g. ``val_risk``, ``test_risk``).
        window: the moving median's epochs (:func:`moving_median`).
        skip: epochs below this are left out.
    Returns:
        :class:`Curve`; ValueError if no run has the figure."""
    epochs = sorted(
        {
            int(r["epoch"])
            for rs in records
            for r in rs
            if figure in r and r[figure] is not None and int(r["epoch"]) >= skip
        }
    )
    if not epochs:
        raise ValueError(f"no record has {figure!r}")
    col = {e: i for i, e in enumerate(epochs)}
    per_run = np.full((len(records), len(epochs)), np.nan)
    updates = np.zeros(len(epochs))
    for k, rs in enumerate(records):
        for r in rs:
            e = int(r["epoch"])
            if e in col and r.get(figure) is not None:
                per_run[k, col[e]] = float(r[figure])
                updates[col[e]] = max(updates[col[e]], float(r.get("updates", 0)))
    runs = np.sum(~np.isnan(per_run), axis=0)
    med = np.nanmedian(per_run, axis=0)
    return Curve(figure, np.array(epochs), updates, med, moving_median(med, window), runs, per_run)


def flattened_at(
    records: Sequence[Sequence[Mapping[str, Any]]], rule: Flattening = Flattening()
) -> dict[str, Any]:
    """The budget where the runs' median ``rule.figure`` has flattened (the module's rule).

    Returns:
        ``{"epoch", "updates", "smooth" (s at the budget), "best" (min s), "best_epoch",
        "first" (s at the first epoch counted), "drop", "left" (s(budget) − min s), "rule"}``.
        ``flat`` is False where the budget lies in the curve's last quarter (too little curve
        after it to show the level holds: the budget is then a lower bound)."""
    c = median_curve(records, rule.figure, rule.window, rule.skip)
    s = c.smooth
    best_i = int(np.nanargmin(s))
    drop = float(s[0] - s[best_i])
    bar = s[best_i] + rule.share * max(drop, 0.0)
    i = int(np.argmax(s <= bar))
    return {
        "epoch": int(c.epochs[i]),
        "updates": int(c.updates[i]),
        "smooth": float(s[i]),
        "best": float(s[best_i]),
        "best_epoch": int(c.epochs[best_i]),
        "best_updates": int(c.updates[best_i]),
        "first": float(s[0]),
        "drop": drop,
        "left": float(s[i] - s[best_i]),
        "flat": i <= 0.75 * (len(s) - 1),
        "rule": {"figure": rule.figure, "window": rule.window, "share": rule.share, "skip": rule.skip},
    }


def value_at(curve: Curve, updates: float, smooth: bool = True) -> float:
    """The curve (smoothed, or its raw median) at the last epoch with at most ``updates``
    updates per run (NaN before its first)."""
    i = np.searchsorted(curve.updates, updates, side="right") - 1
    return float("nan") if i < 0 else float((curve.smooth if smooth else curve.median)[i])
