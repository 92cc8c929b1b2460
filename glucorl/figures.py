"""Every figure of glucorl (matplotlib, Agg): the risk per patient of a result set, the
learning curves, one test day, the transfer curve. Each is a function of the numbers it
draws and the PNG path it writes (atomically); none reads a job folder or a patients table.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from glucorl.io import atomic_save_figure


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def learning_curves_figure(
    curves: Mapping[str, Sequence[Sequence[dict[str, Any]]]], path: Path, title: str
) -> bool:
    """Validation risk per epoch, one panel per patient, one line per restart.

    Args:
        curves: {patient: the epoch records of each restart (``epoch``, ``val_risk``)}.
        path: the PNG to write.
        title: the figure's title.

    Returns:
        Whether any line was drawn."""
    plt = _plt()
    patients = list(curves)
    n = len(patients)
    cols = min(5, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.4 * rows), squeeze=False)
    drawn = False
    for ax, p in zip(axes.flat, patients):
        for r, recs in enumerate(curves[p]):
            if recs:
                ax.plot([x["epoch"] for x in recs], [x["val_risk"] for x in recs], lw=1, label=f"restart {r}")
                drawn = True
        ax.set_title(p, fontsize=9)
        ax.set_yscale("log")
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.supxlabel("epoch")
    fig.supylabel("validation risk")
    fig.suptitle(title)
    fig.tight_layout()
    atomic_save_figure(fig, path, dpi=100)
    return drawn


def one_day_figure(
    traces: Mapping[str, Any], patient: str, seed: int, path: Path, labels: Mapping[str, str]
) -> None:
    """BG (mg/dL) and insulin (U/h) over one test day for each method on the same seed; meals
    marked. ``traces``: {method: its ``glucorl.evaluation.Rollouts`` of one row}; ``labels``:
    the methods' names as shown."""
    plt = _plt()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for j, (label, r) in enumerate(traces.items()):
        t = np.arange(r.bg.shape[1]) * r.step_minutes / 60
        a1.plot(t, r.bg[0], lw=1.2, color=f"C{j}", label=labels.get(label, label))
        a2.plot(t, r.insulin[0] * 60, lw=1, color=f"C{j}")
    r0 = next(iter(traces.values()))
    t = np.arange(r0.bg.shape[1]) * r0.step_minutes / 60
    eating = r0.cho[0] > 0
    starts = t[eating & ~np.concatenate([[False], eating[:-1]])]
    for x in starts:
        for a in (a1, a2):
            a.axvline(x, color="k", lw=0.6, ls=":")
    a1.axhspan(70, 180, color="g", alpha=0.08)
    a1.set_ylabel("BG (mg/dL)")
    a2.set_ylabel("insulin (U/h)")
    a2.set_yscale("symlog", linthresh=1)
    a2.set_ylim(bottom=0)
    a2.set_xlabel("hours into the test rollout (dotted: meal starts)")
    a1.legend(fontsize=8)
    fig.suptitle(f"One test day of {patient}, seed {seed}")
    fig.tight_layout()
    atomic_save_figure(fig, path, dpi=110)


def transfer_figure(curve: list[dict[str, Any]], path: Path) -> None:
    """RL-Trans's transfer curve: median test risk and % of runs beating PID per epochs of the
    target patient's data (``curve``: one dict per point)."""
    plt = _plt()
    fig, a1 = plt.subplots(figsize=(7, 3.6))
    e = [c["epochs"] for c in curve]
    a1.plot(e, [c["median_risk"] for c in curve], "o-", label="median test risk")
    a1.set_xlabel("epochs of patient data")
    a1.set_ylabel("median test risk (targets)")
    a2 = a1.twinx()
    a2.plot(e, [c["share_beating_pid"] for c in curve], "s--", color="C1", label="% runs beating PID")
    a2.set_ylabel("% of runs beating PID", color="C1")
    a2.set_ylim(0, 100)
    fig.suptitle("RL-Trans: transfer with 0…N epochs of the target patient's data")
    fig.tight_layout()
    atomic_save_figure(fig, path, dpi=110)


def risk_points_figure(
    series: Mapping[str, tuple[Sequence[str], np.ndarray]],
    path: Path,
    labels: Mapping[str, str],
    order: Sequence[str],
) -> None:
    """One point per rollout per patient, the median as a line, methods side by side.

    Args:
        series: {method: (patient of each rollout, risk of each rollout)}.
        path: the PNG to write.
        labels: the methods' names as shown.
        order: the patients' order on the x axis (those of ``series`` not in it follow, in
            the order they first appear)."""
    plt = _plt()
    seen = list(dict.fromkeys(p for names, _ in series.values() for p in names))
    order = list(dict.fromkeys(order))
    patients = [p for p in order if p in set(seen)] + [p for p in seen if p not in set(order)]
    methods = list(series)
    width = 0.8 / len(methods)
    fig, ax = plt.subplots(figsize=(max(8, 0.55 * len(patients) * max(1, len(methods) / 2)), 4.5))
    rng = np.random.default_rng(0)
    for j, method in enumerate(methods):
        names, risk = np.asarray(series[method][0]), np.asarray(series[method][1])
        color = f"C{j}"
        for i, p in enumerate(patients):
            v = risk[names == p]
            if not len(v):
                continue
            x = i + (j - (len(methods) - 1) / 2) * width
            ax.scatter(
                x + rng.uniform(-width / 3, width / 3, len(v)),
                v,
                s=4,
                alpha=0.35,
                color=color,
                linewidths=0,
                label=labels.get(method, method) if i == 0 else None,
            )
            ax.hlines(np.median(v), x - width / 2, x + width / 2, color=color, lw=2)
    ax.set_xticks(range(len(patients)))
    ax.set_xticklabels(patients, rotation=70, fontsize=7)
    ax.set_yscale("log")
    ax.set_ylabel("mean Magni risk per rollout (log)")
    ax.legend(markerscale=3, fontsize=8)
    ax.set_title("Risk per patient: one point per test rollout, median as a line")
    fig.tight_layout()
    atomic_save_figure(fig, path, dpi=130)


def learning_curve(records: Sequence[Mapping[str, Any]], path: Path, title: str, min_bg: float) -> None:
    """One run's training return, validation risk and lowest validation BG (mg/dL) per epoch
    (``records``: its epoch records), the selection rule's BG floor ``min_bg`` (mg/dL) as a
    dashed line."""
    plt = _plt()
    ep = [r["epoch"] for r in records]
    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    axes[0].plot(ep, [r["train_return"] for r in records])
    axes[0].set_ylabel("training return")
    axes[1].plot(ep, [r["val_risk"] for r in records], color="C1")
    axes[1].set_ylabel("validation risk")
    axes[1].set_yscale("log")
    axes[2].plot(ep, [r["val_min_bg"] for r in records], color="C2")
    axes[2].axhline(min_bg, color="k", lw=0.8, ls="--")
    axes[2].set_ylabel("min validation BG (mg/dL)")
    axes[2].set_xlabel("epoch")
    fig.suptitle(title)
    fig.tight_layout()
    atomic_save_figure(fig, path, dpi=110)
