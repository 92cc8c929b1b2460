"""Every figure of glucorl (matplotlib, Agg): the risk per patient of a result set faceted by
age group, the learning curves, one test day, a simulated trace, the time-in-range bars, the
ambulatory glucose profile, the transfer curve. Each is a function of the numbers it draws and
the PNG path it writes (atomically); none reads a job folder or a patients table.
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


def _risk_scale(ax: Any) -> None:
    """A log y axis with plain tick labels (2, 5, 10 rather than 2x10^0) where the data drawn span
    a factor of 3 or more, else a linear one (a log axis within one decade may show no label)."""
    from matplotlib.ticker import FuncFormatter

    lo, hi = ax.dataLim.intervaly
    if not (np.isfinite(lo) and np.isfinite(hi) and lo > 0 and hi / lo >= 3):
        return
    ax.set_yscale("log")

    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_formatter(FuncFormatter(lambda v, _: f"{v:g}" if f"{v:g}"[0] in "25" else ""))


def learning_curves_figure(
    curves: Mapping[str, Sequence[Sequence[dict[str, Any]]]],
    path: Path,
    title: str,
    selected: Mapping[str, tuple[int, int]] | None = None,
    pid_risk: Mapping[str, float] | None = None,
) -> bool:
    """Validation risk per epoch, one panel per patient, one line per restart; the selected
    epoch of each patient marked (a star on its restart's line) and PID's test risk on the
    same test seeds as a dashed line where the caller has them; one legend for the figure.

    Args:
        curves: {patient: the epoch records of each restart (``epoch``, ``val_risk``)}.
        path: the PNG to write.
        title: the figure's title.
        selected: {patient: (restart, epoch)} the selection rule's pick (selection.json).
        pid_risk: {patient: PID's median test risk (mean Magni risk per rollout)}.

    Returns:
        Whether any line was drawn."""
    plt = _plt()
    selected, pid_risk = selected or {}, pid_risk or {}
    patients = list(curves)
    if not patients:
        raise ValueError("learning_curves_figure: no patient's curves to draw")
    n = len(patients)
    cols = min(5, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.4 * rows + 0.6), squeeze=False)
    drawn = False
    handles: dict[str, Any] = {}
    for ax, p in zip(axes.flat, patients):
        for r, recs in enumerate(curves[p]):
            if recs:
                (line,) = ax.plot(
                    [x["epoch"] for x in recs], [x["val_risk"] for x in recs], lw=1, color=f"C{r % 10}"
                )
                handles.setdefault(f"restart {r}", line)
                drawn = True
        if p in selected:
            r, epoch = selected[p]
            recs = curves[p][r] if r < len(curves[p]) else []
            hit = [x["val_risk"] for x in recs if x["epoch"] == epoch]
            if hit:
                handles["selected epoch"] = ax.plot(
                    [epoch], hit[:1], "*", ms=11, color="k", mfc="gold", zorder=5
                )[0]
        if p in pid_risk and np.isfinite(pid_risk[p]):
            handles["PID test risk (median)"] = ax.axhline(pid_risk[p], color="k", lw=1, ls="--")
        ax.set_title(p, fontsize=9)
        _risk_scale(ax)
        ax.set_xlabel("epoch", fontsize=8)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.supylabel("validation risk")
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.5 / fig.get_size_inches()[1], 1, 1))
    if handles:
        fig.legend(
            list(handles.values()),
            list(handles),
            loc="lower center",
            ncol=min(6, len(handles)),
            fontsize=8,
            frameon=False,
        )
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


#: the age groups' panels, top to bottom
AGE_GROUPS = ("child", "adolescent", "adult")


def risk_by_patient_figure(
    series: Mapping[str, tuple[Sequence[str], np.ndarray]],
    groups: Mapping[str, str],
    path: Path,
    labels: Mapping[str, str],
) -> dict[str, list[str]]:
    """Risk per patient, one panel per age group (child, adolescent, adult): per patient and
    method the median of its test rollouts as a dot and the inter-quartile range as a bar,
    methods side by side, the patients of a panel sorted by the first method's median;
    readable at 300 patients (fixed width, tick labels thinned to about 60 per panel).

    Args:
        series: {method: (patient of each rollout, risk of each rollout)}; risk is the mean
            Magni risk per rollout.
        groups: {patient: age group}; every patient of ``series`` needs one.
        path: the PNG to write.
        labels: the methods' names as shown.

    Returns:
        {age group: its patients in the panel's order} (the panels drawn)."""
    if not series or not any(len(names) for names, _ in series.values()):
        raise ValueError("risk_by_patient_figure: no rollouts to draw")
    data: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for method, (names, risk) in series.items():
        names, risk = np.asarray(names, dtype=str), np.asarray(risk, dtype=float)
        if names.shape != risk.shape:
            raise ValueError(f"risk_by_patient_figure: {method}: {len(names)} patients for {len(risk)} risks")
        bad = ~np.isfinite(risk)
        if bad.any():
            raise ValueError(
                f"risk_by_patient_figure: {method}: {int(bad.sum())} rollouts with a non-finite risk "
                f"(first of {names[bad][0]})"
            )
        data[method] = (names, risk)
    seen = list(dict.fromkeys(p for names, _ in data.values() for p in names.tolist()))
    missing = [p for p in seen if groups.get(p) not in AGE_GROUPS]
    if missing:
        raise ValueError(f"risk_by_patient_figure: no age group ({', '.join(AGE_GROUPS)}) for {missing[:5]}")
    methods = list(data)
    first = methods[0]

    def key(p: str) -> tuple[int, float, str]:
        """The first method with rollouts of ``p``, and its median."""
        for j, method in enumerate(methods):
            names, risk = data[method]
            v = risk[names == p]
            if len(v):
                return (j, float(np.median(v)), p)
        raise AssertionError(p)  # every patient of ``seen`` has rollouts

    panels = {g: sorted((p for p in seen if groups[p] == g), key=key) for g in AGE_GROUPS}
    panels = {g: ps for g, ps in panels.items() if ps}
    plt = _plt()
    fig, axes = plt.subplots(len(panels), 1, figsize=(14, 3.0 * len(panels) + 0.6), squeeze=False)
    width = 0.8 / len(methods)
    for ax, (g, ps) in zip(axes[:, 0], panels.items()):
        for j, method in enumerate(methods):
            names, risk = data[method]
            med, lo, hi, xs = [], [], [], []
            for i, p in enumerate(ps):
                v = risk[names == p]
                if len(v):
                    q = np.percentile(v, [25, 50, 75])
                    lo.append(q[1] - q[0])
                    med.append(q[1])
                    hi.append(q[2] - q[1])
                    xs.append(i + (j - (len(methods) - 1) / 2) * width)
            ax.errorbar(
                xs,
                med,
                yerr=[lo, hi],
                fmt="o",
                ms=3 if len(ps) > 40 else 4,
                lw=0.8,
                color=f"C{j}",
                label=labels.get(method, method),
            )
        step = max(1, -(-len(ps) // 60))
        ticks = list(range(0, len(ps), step))
        ax.set_xticks(ticks)
        ax.set_xticklabels([ps[i] for i in ticks], rotation=70, fontsize=7)
        ax.set_xlim(-0.6, len(ps) - 0.4)
        _risk_scale(ax)
        ax.set_title(
            f"{g}: {len(ps)} patient{'s' if len(ps) > 1 else ''}"
            + (f" (one in {step} named)" if step > 1 else ""),
            fontsize=9,
            loc="left",
        )
        ax.grid(axis="y", lw=0.3, alpha=0.5)
    axes[0, 0].legend(fontsize=8, ncol=min(6, len(methods)), loc="upper left")
    fig.supylabel("mean Magni risk per rollout")
    fig.suptitle(
        f"Risk per patient by age group: median (dot) and IQR (bar) of the test rollouts, "
        f"sorted by {labels.get(first, first)}'s median"
    )
    fig.tight_layout()
    atomic_save_figure(fig, path, dpi=110)
    return panels


def learning_curve(
    records: Sequence[Mapping[str, Any]],
    path: Path,
    title: str,
    min_bg: float,
    selected_epoch: int | None = None,
    pid_risk: float | None = None,
) -> None:
    """One run's training return, validation risk and lowest validation BG (mg/dL) per epoch
    (``records``: its epoch records), the selection rule's BG floor ``min_bg`` (mg/dL) as a
    dashed line; the selected epoch (``selected_epoch``, the rule's pick) as a dotted line on
    every panel and a star on the risk, PID's median test risk on the same test seeds
    (``pid_risk``) as a dashed line on the risk; a legend on each panel."""
    if not records:
        raise ValueError("learning_curve: no epoch records to draw")
    plt = _plt()
    ep = [r["epoch"] for r in records]
    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    axes[0].plot(ep, [r["train_return"] for r in records], label="training return")
    axes[0].set_ylabel("training return")
    risk = [r["val_risk"] for r in records]
    axes[1].plot(ep, risk, color="C1", label="validation risk")
    axes[1].set_ylabel("validation risk")
    axes[2].plot(ep, [r["val_min_bg"] for r in records], color="C2", label="min validation BG")
    axes[2].axhline(min_bg, color="k", lw=0.8, ls="--", label=f"selection floor {min_bg:g} mg/dL")
    axes[2].set_ylabel("min validation BG (mg/dL)")
    axes[2].set_xlabel("epoch")
    if pid_risk is not None and np.isfinite(pid_risk):
        axes[1].axhline(pid_risk, color="k", lw=1, ls="--", label=f"PID test risk (median) {pid_risk:.2f}")
    if selected_epoch is not None:
        for ax in axes:
            ax.axvline(selected_epoch, color="k", lw=0.8, ls=":")
        hit = [v for e, v in zip(ep, risk) if e == selected_epoch]
        if hit:
            axes[1].plot(
                [selected_epoch],
                hit[:1],
                "*",
                ms=12,
                color="k",
                mfc="gold",
                label=f"selected epoch {selected_epoch}",
            )
    _risk_scale(axes[1])
    for ax in axes:
        ax.legend(fontsize=7, loc="best")
    fig.suptitle(title)
    fig.tight_layout()
    atomic_save_figure(fig, path, dpi=110)


def trace_figure(
    minutes: np.ndarray,
    bg: np.ndarray,
    cgm: np.ndarray,
    insulin: np.ndarray,
    cho: np.ndarray,
    path: Path,
    title: str,
) -> None:
    """One simulated trace (``launch.py simulate --plot``): BG (true) and CGM (mg/dL) with the
    70-180 mg/dL range, insulin (U/h), meals (g/min eaten, as bars).

    Args:
        minutes: each row's minute (from the trace's start).
        bg, cgm: mg/dL per row.
        insulin: U/min per row (drawn as U/h).
        cho: carbohydrate eaten per row, g/min.
        path: the PNG to write.
        title: the figure's title."""
    arrays = [np.asarray(a, dtype=float) for a in (minutes, bg, cgm, insulin, cho)]
    if not len(arrays[0]) or any(a.shape != arrays[0].shape for a in arrays):
        raise ValueError("trace_figure: the trace is empty or its columns differ in length")
    t, bg, cgm, insulin, cho = arrays
    h = t / 60
    plt = _plt()
    fig, (a1, a2, a3) = plt.subplots(
        3, 1, figsize=(10, 7), sharex=True, gridspec_kw={"height_ratios": [3, 1.4, 1]}
    )
    a1.axhspan(70, 180, color="g", alpha=0.08, label="70-180 mg/dL")
    a1.plot(h, bg, lw=1.3, color="C0", label="BG (true)")
    a1.plot(h, cgm, lw=0.8, color="C1", alpha=0.8, label="CGM")
    a1.set_ylabel("glucose (mg/dL)")
    a1.legend(fontsize=8, loc="upper right")
    a2.step(h, insulin * 60, where="post", lw=1, color="C3")
    a2.set_ylabel("insulin (U/h)")
    a2.set_yscale("symlog", linthresh=1)
    a2.set_ylim(bottom=0)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    a3.bar(h, cho * dt, width=dt / 60, align="edge", color="C2")
    a3.set_ylabel(f"meals (g per {dt:g} min)")
    a3.set_xlabel("hours")
    fig.suptitle(title)
    fig.tight_layout()
    atomic_save_figure(fig, path, dpi=110)


#: the consensus time-in-range bands (Battelino et al. 2019), low to high: (label, colour)
TIR_BANDS = (
    ("TBR <54", "#8b0000"),
    ("TBR 54-70", "#e41a1c"),
    ("TIR 70-180", "#4daf4a"),
    ("TAR 180-250", "#ffd92f"),
    ("TAR >250", "#ff7f00"),
)


#: the per-rollout metrics (% of time) the bands are drawn from (glucorl.metrics.CONSENSUS)
TIR_KEYS = ("tbr54", "tbr70", "tir", "tar180", "tar250")


def tir_shares(m: Mapping[str, np.ndarray]) -> np.ndarray:
    """The mean % of time in each band of :data:`TIR_BANDS` over the rollouts of one method
    (``m``: per-rollout ``tbr54``, ``tbr70``, ``tir``, ``tar180``, ``tar250`` in %)."""
    missing = [k for k in TIR_KEYS if k not in m]
    if missing:
        raise ValueError(f"tir_shares: the rows have no {missing} column")
    with np.errstate(all="ignore"):
        mean = {k: float(np.mean(np.asarray(m[k], dtype=float))) if len(m[k]) else np.nan for k in TIR_KEYS}
    bad = [k for k, v in mean.items() if not np.isfinite(v)]
    if bad:
        raise ValueError(f"tir_shares: no finite mean of {bad} (empty or NaN rows)")
    return np.array(
        [
            mean["tbr54"],
            mean["tbr70"] - mean["tbr54"],
            mean["tir"],
            mean["tar180"] - mean["tar250"],
            mean["tar250"],
        ]
    )


def tir_bars_figure(
    methods: Mapping[str, Mapping[str, np.ndarray]], path: Path, labels: Mapping[str, str]
) -> dict[str, np.ndarray]:
    """Time-in-range stacked bars, one per method: the mean % of time below 54, 54-70, 70-180,
    180-250 and above 250 mg/dL over its rollouts, in the consensus colours.

    Args:
        methods: {method: per-rollout metrics with ``tbr54``, ``tbr70``, ``tir``, ``tar180``,
            ``tar250`` (% of time)}.
        path: the PNG to write.
        labels: the methods' names as shown.

    Returns:
        {method: the five shares (%), low to high}."""
    if not methods:
        raise ValueError("tir_bars_figure: no method to draw")
    shares = {k: tir_shares(m) for k, m in methods.items()}
    plt = _plt()
    fig, ax = plt.subplots(figsize=(1.3 * len(shares) + 3.2, 4.5))
    x = np.arange(len(shares))
    bottom = np.zeros(len(shares))
    for b, (band, colour) in enumerate(TIR_BANDS):
        v = np.array([s[b] for s in shares.values()])
        ax.bar(x, v, 0.6, bottom=bottom, color=colour, edgecolor="k", lw=0.3, label=band)
        for xi, (vi, bi) in enumerate(zip(v, bottom)):
            if vi >= 4:
                ax.text(xi, bi + vi / 2, f"{vi:.0f}%", ha="center", va="center", fontsize=7)
        bottom += v
    ax.set_xticks(x)
    ax.set_xticklabels([labels.get(k, k) for k in shares], fontsize=8)
    ax.set_ylim(0, 100)
    ax.set_ylabel("% of time (mean over test rollouts)")
    handles, names = ax.get_legend_handles_labels()
    ax.legend(handles[::-1], names[::-1], fontsize=8, loc="center left", bbox_to_anchor=(1.0, 0.5))
    ax.set_title("Time in ranges (mg/dL)", fontsize=10)
    fig.tight_layout()
    atomic_save_figure(fig, path, dpi=110)
    return shares


def agp_days(bg: np.ndarray, step_minutes: float) -> np.ndarray:
    """BG traces [rows, steps] (mg/dL, ``step_minutes`` per step) cut into whole days: [rows x
    days, steps per day]; rows shorter than a day are kept as they are (one partial day each)."""
    bg = np.asarray(bg, dtype=float)
    per_day = int(round(1440 / step_minutes))
    d = bg.shape[1] // per_day
    if d < 1:
        return bg
    return bg[:, : d * per_day].reshape(-1, per_day)


def agp_figure(traces: Mapping[str, Any], path: Path, labels: Mapping[str, str], title: str) -> int:
    """Ambulatory glucose profile per method: the median BG (mg/dL) by hour of the test day and
    its 25-75 % and 5-95 % bands over the days of its trace, one panel per method.

    Args:
        traces: {method: anything with ``bg`` [rows, steps] (mg/dL) and ``step_minutes``, e.g.
            its ``glucorl.evaluation.Rollouts``; every row starts at the same time of day and
            is cut into whole days (a row shorter than a day is one partial day)}.
        path: the PNG to write.
        labels: the methods' names as shown.
        title: the figure's title.

    Returns:
        The number of days per method (the least over methods)."""
    if not traces:
        raise ValueError("agp_figure: no method's traces to draw")
    by_day = {k: (agp_days(r.bg, r.step_minutes), r.step_minutes) for k, r in traces.items()}
    days = min(bg.shape[0] for bg, _ in by_day.values())
    if days < 1 or min(bg.shape[1] for bg, _ in by_day.values()) < 2:
        raise ValueError("agp_figure: a method has no day of BG")
    plt = _plt()
    n = len(traces)
    cols = 2 if n == 4 else min(3, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.4 * cols, 3.0 * rows + 0.5), squeeze=False, sharey=True)
    for ax, (k, (bg, step)) in zip(axes.flat, by_day.items()):
        t = np.arange(bg.shape[1]) * step / 60
        q = np.nanpercentile(bg, [5, 25, 50, 75, 95], axis=0)
        ax.fill_between(t, q[0], q[4], color="C0", alpha=0.18, lw=0, label="5-95 %")
        ax.fill_between(t, q[1], q[3], color="C0", alpha=0.4, lw=0, label="25-75 %")
        ax.plot(t, q[2], color="C0", lw=1.4, label="median")
        for y in (70, 180):
            ax.axhline(y, color="g", lw=0.7, ls="--")
        ax.set_title(f"{labels.get(k, k)} ({bg.shape[0]} days)", fontsize=9)
        ax.set_xlim(0, t[-1])
        ax.set_xticks(np.arange(0, t[-1] + 1e-9, 6))
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    axes[0, 0].legend(fontsize=7, loc="upper left")
    fig.supxlabel("hours into the test day")
    fig.supylabel("BG (mg/dL)")
    fig.suptitle(title)
    fig.tight_layout()
    atomic_save_figure(fig, path, dpi=110)
    return days
