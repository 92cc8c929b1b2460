"""The paper job's report: Table 1, Table 2, the figures and the analyses of protocol §7, from the
stages' ``rollouts.csv`` and the training folders (``workers/paper.py`` writes both).

The report is a list of blocks (headings, paragraphs, tables, figures) rendered twice: as
``report.md`` (figures as relative links) and as a self-contained ``report.html`` (figures
embedded as base64 PNG, no network needed). ``tables.json`` holds every number shown.

Comparisons (Mood's median test on risk, binomial test on failures, scipy) are always made
on the same rollouts: a method's rows against the baseline's rows of the same patients and
seed bases (test seeds are shared by every method of a patient and restart).
"""

from __future__ import annotations

import base64
import csv
import html
import json
import re
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from glucorl import experiments as ex
from glucorl import metrics
from glucorl import patients as patient_table
from glucorl.controllers import REFERENCES
from glucorl.evaluation import GROUP_TITLES, LABELS, ROLLOUT_COLUMNS, protocol_caption
from glucorl.figures import (
    TIR_KEYS,
    agp_figure,
    learning_curves_figure,
    one_day_figure,
    risk_by_patient_figure,
    tir_bars_figure,
    transfer_figure,
)
from glucorl.io import atomic_write_json, atomic_write_text, folder_as_a_set
from glucorl.jobs import JobFolder

TABLE_METHODS = ("bb", "pid", "pidma", "rl-scratch", "rl-trans", "rl-ma", "oracle")
RL_TABLE2 = ("rl-scratch", "rl-trans", "rl-ma")
#: test days of the paper report's ambulatory glucose profile (its first is the one-day figure)
AGP_DAYS = 7
#: the captions of the per-patient risk and the time-in-range figures
RISK_CAPTION = (
    "Risk per patient by age group: median (dot) and inter-quartile range (bar) of each patient's "
    "test rollouts, methods side by side, patients sorted by the first method's median"
)
TIR_CAPTION = (
    "Time in ranges per method: mean % of time below 54, 54-70, 70-180, 180-250 and above 250 mg/dL "
    "over the test rollouts (consensus colours)"
)


# ---------------------------------------------------------------------- data
@dataclass
class Rows:
    """Per-rollout results of one label: patient, restart, seed, epoch and metric columns."""

    patient: np.ndarray
    restart: np.ndarray
    cols: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.patient)

    def where(self, mask: np.ndarray) -> Rows:
        return Rows(self.patient[mask], self.restart[mask], {k: v[mask] for k, v in self.cols.items()})

    def pairs(self) -> set[tuple[str, int]]:
        return set(zip(self.patient.tolist(), self.restart.tolist()))

    def on(self, pairs: set[tuple[str, int]]) -> Rows:
        return self.where(np.array([(p, r) in pairs for p, r in zip(self.patient, self.restart)], bool))

    def metrics(self) -> dict[str, np.ndarray]:
        return {k: self.cols[k] for k in ROLLOUT_COLUMNS}


def read_rows(path: Path, key: str = "label") -> dict[str, Rows]:
    """{label: Rows} of one stage's rollouts.csv (``key="method"``: of a result set written by
    ``evaluation.write_results``, which has no restart column: restart 0)."""
    with open(path, newline="") as f:
        table = list(csv.DictReader(f))
    out: dict[str, Rows] = {}
    for label in dict.fromkeys(r[key] for r in table):
        sel = [r for r in table if r[key] == label]
        cols = {k: np.array([float(r[k]) for r in sel]) for k in ROLLOUT_COLUMNS}
        cols["failure"] = cols["failure"].astype(bool)
        cols["terminated"] = cols["terminated"].astype(bool)
        out[label] = Rows(
            np.array([r["patient"] for r in sel]), np.array([int(r.get("restart", 0)) for r in sel]), cols
        )
    return out


def job_rows(out: Path) -> dict[str, Rows]:
    """{method: Rows} over every patient's test results of a training job (PATIENT/rollouts.csv)."""
    parts: dict[str, list[Rows]] = {}
    for f in sorted(out.glob("*/rollouts.csv")):
        for method, rows in read_rows(f, key="method").items():
            parts.setdefault(method, []).append(rows)
    return {m: _concat(p) for m, p in parts.items()}


def _concat(parts: Sequence[Rows]) -> Rows:
    return Rows(
        np.concatenate([p.patient for p in parts]),
        np.concatenate([p.restart for p in parts]),
        {k: np.concatenate([p.cols[k] for p in parts]) for k in parts[0].cols},
    )


def collect(out: Path, stages: Sequence[ex.Stage]) -> dict[str, dict[str, Rows]]:
    """{stage name: {label: Rows}} of every finished evaluation stage."""
    data = {}
    for s in stages:
        f = out / s.name / "rollouts.csv"
        if s.kind in ("baselines", "test") and f.exists():
            data[s.name] = read_rows(f)
    return data


def method_rows(data: dict[str, dict[str, Rows]], label: str, stage_names: Sequence[str]) -> Rows | None:
    """The rows of ``label`` over the named stages."""
    parts = [data[n][label] for n in stage_names if n in data and label in data[n]]
    return _concat(parts) if parts else None


# ---------------------------------------------------------------------- tables
def entry(rows: Rows, refs: dict[str, Rows], name: str | None = None) -> dict[str, Any]:
    """One table row (of method ``name``): median (IQR) risk and times, failure %, tests
    against each other reference on the same patients and seed bases."""
    m = rows.metrics()
    e = metrics.summarize(m)
    out = {
        "n_rollouts": len(rows),
        "n_patients": len(set(rows.patient.tolist())),
        "risk": e["risk"],
        "eu": e["eu"],
        "hypo": e["hypo"],
        "hyper": e["hyper"],
        "fail_rate": e["fail_rate"],
        "post_meal_insulin": e["all"]["post_meal_insulin"],
        "insulin_per_day": e["all"]["insulin_per_day"],
    }
    for ref_name, ref in refs.items():
        same = ref.on(rows.pairs())
        if len(same) and ref_name != name:
            out[f"mood_p_vs_{ref_name}"] = metrics.mood_median_test(m["risk"], same.cols["risk"])
            out[f"binom_p_vs_{ref_name}"] = metrics.binomial_failure_test(m["failure"], same.cols["failure"])
    return out


def table(methods: dict[str, Rows]) -> dict[str, Any]:
    """{"all": {method: entry}, "child": {...}, ...} with tests against PID and BB."""
    refs = {k: methods[k] for k in REFERENCES if k in methods}
    out: dict[str, Any] = {"all": {k: entry(v, refs, k) for k, v in methods.items()}}
    for g in patient_table.GROUPS:
        block = {}
        for k, v in methods.items():
            mask = np.char.startswith(v.patient.astype(str), g + "#")
            if mask.any():
                sub = v.where(mask)
                block[k] = entry(
                    sub,
                    {n: r.where(np.char.startswith(r.patient.astype(str), g + "#")) for n, r in refs.items()},
                    k,
                )
        if block:
            out[g] = block
    return out


def patient_medians(rows: Rows) -> dict[str, float]:
    """Each patient's median risk over its rows."""
    return {str(p): float(np.median(rows.cols["risk"][rows.patient == p])) for p in np.unique(rows.patient)}


def paired_tests(methods: dict[str, Rows]) -> dict[str, dict[str, Any]]:
    """Every method against PID and BB with patients as the units
    (:func:`glucorl.metrics.paired_patient_test` on each patient's median risk, the reference on
    the same test seeds): {"METHOD vs REF": figures}."""
    refs = {k: methods[k] for k in REFERENCES if k in methods}
    out = {}
    for name, rows in methods.items():
        for ref_name, ref in refs.items():
            if ref_name != name and len(same := ref.on(rows.pairs())):
                out[f"{name} vs {ref_name}"] = metrics.paired_patient_test(
                    patient_medians(rows), patient_medians(same)
                )
    return out


def paired_rows(tests: dict[str, dict[str, Any]]) -> list[list[str]]:
    return [
        [
            k,
            str(v["n"]),
            f"{v['better']} / {v['worse']} / {v['ties']}",
            f"{v['median_diff']:+.2f}",
            _p(v["sign_p"]),
            _p(v["wilcoxon_p"]),
        ]
        for k, v in tests.items()
    ]


PAIRED_HEAD = [
    "comparison",
    "patients",
    "better / worse / tied",
    "median difference",
    "sign test p",
    "Wilcoxon p",
]
PAIRED_TEXT = (
    "Patients as the units: each patient's median test risk under the method against the "
    "reference's on the same seeds; \"better\" = the method's median lower. Mood's test above "
    "pools rollouts as independent; a claim that a method beats another needs both."
)


def unsafe_runs(out: Path, stages: Sequence[ex.Stage]) -> list[str]:
    """ "METHOD PATIENT restart R" of every run tested for the tables (not a study's extra
    checkpoint, ``METHOD@...``) none of whose candidates passed the safety screen (the test
    stages' items.json)."""
    found = []
    for s in stages:
        f = out / s.name / "items.json"
        if s.kind == "test" and f.exists():
            found += [
                f"{it['label']} {it['patient']} restart {it['restart']}"
                for it in json.loads(f.read_text())["items"]
                if not it.get("safe", True) and "@" not in it["label"]
            ]
    return found


def _p(v: float | None) -> str:
    if v is None or not np.isfinite(v):
        return "–"
    return "<0.001" if v < 1e-3 else f"{v:.3f}"


def _iqr(d: dict[str, float], digits: int = 2) -> str:
    if not np.isfinite(d["median"]):
        return "–"
    return f"{d['median']:.{digits}f} ({d['q25']:.{digits}f}–{d['q75']:.{digits}f})"


def table_rows(block: dict[str, Any]) -> list[list[str]]:
    return [
        [
            LABELS.get(k, k),
            str(v["n_patients"]),
            _iqr(v["risk"]),
            _iqr(v["eu"], 1),
            _iqr(v["hypo"], 1),
            _iqr(v["hyper"], 1),
            f"{v['fail_rate']:.2f}",
            _p(v.get("mood_p_vs_pid")),
            _p(v.get("mood_p_vs_bb")),
            _p(v.get("binom_p_vs_pid")),
            _p(v.get("binom_p_vs_bb")),
        ]
        for k, v in block.items()
    ]


TABLE_HEAD = [
    "Method",
    "Patients",
    "Risk",
    "% eu (70–180)",
    "% hypo (<70)",
    "% hyper (>180)",
    "% failure",
    "Mood p vs PID",
    "Mood p vs BB",
    "binom. p vs PID",
    "binom. p vs BB",
]


# ---------------------------------------------------------------------- report blocks
@dataclass
class Report:
    blocks: list[tuple[str, Any]] = field(default_factory=list)

    def h(self, level: int, text: str) -> None:
        self.blocks.append(("h", (level, text)))

    def p(self, text: str) -> None:
        self.blocks.append(("p", text))

    def table(self, head: list[str], rows: list[list[str]]) -> None:
        self.blocks.append(("table", (head, rows)))

    def figure(self, path: Path, caption: str) -> None:
        self.blocks.append(("figure", (path, caption)))

    def markdown(self, root: Path) -> str:
        out = []
        for kind, v in self.blocks:
            if kind == "h":
                out.append("#" * v[0] + " " + v[1])
            elif kind == "p":
                out.append(v)
            elif kind == "table":
                head, rows = v
                out.append(
                    "\n".join(
                        ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
                        + ["| " + " | ".join(r) + " |" for r in rows]
                    )
                )
            else:
                out.append(f"![{v[1]}]({v[0].relative_to(root).as_posix()})\n\n*{v[1]}*")
        return "\n\n".join(out) + "\n"

    def html(self, title: str) -> str:
        out = [
            f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            "<style>body{font-family:sans-serif;max-width:1200px;margin:2em auto;line-height:1.4}"
            "table{border-collapse:collapse;margin:1em 0;font-size:90%}"
            "td,th{border:1px solid #bbb;padding:3px 7px;text-align:right}"
            "td:first-child,th:first-child{text-align:left}img{max-width:100%}"
            "figcaption{font-style:italic;color:#444}</style></head><body>"
        ]
        for kind, v in self.blocks:
            if kind == "h":
                out.append(f"<h{v[0]}>{html.escape(v[1])}</h{v[0]}>")
            elif kind == "p":
                out.append("<p>" + re.sub(r"`([^`]+)`", r"<code>\1</code>", html.escape(v)) + "</p>")
            elif kind == "table":
                head, rows = v
                out.append(
                    "<table><tr>"
                    + "".join(f"<th>{html.escape(c)}</th>" for c in head)
                    + "</tr>"
                    + "".join(
                        "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows
                    )
                    + "</table>"
                )
            else:
                data = base64.b64encode(Path(v[0]).read_bytes()).decode()
                out.append(
                    f"<figure><img alt='{html.escape(v[1])}' src='data:image/png;base64,{data}'>"
                    f"<figcaption>{html.escape(v[1])}</figcaption></figure>"
                )
        out.append("</body></html>")
        return "\n".join(out)


# ---------------------------------------------------------------------- the job's report
def write_job_report(out: Path) -> dict[str, Any]:
    """summary.json and report.md of a training job's folder from its patients' summaries
    (``launch.py report``, and a job's last step); {} when it has no patient's summary yet."""
    folder = JobFolder(out)
    rows, per_patient, unsafe = [], {}, []
    for s in folder.patient_summaries():
        summ = json.loads(s.read_text())
        patient = summ["settings"]["patient"]
        if not summ["settings"].get("selection", {}).get("safe", True):
            unsafe.append(patient)
        methods = {
            m: {
                "risk_median": v["risk"]["median"],
                "risk_q25": v["risk"]["q25"],
                "risk_q75": v["risk"]["q75"],
                "eu_median": v["eu"]["median"],
                "fail_rate": v["fail_rate"],
            }
            for m, v in summ["methods"].items()
        }
        per_patient[patient] = methods
        rows.append((patient, methods))
    if not rows:
        return {}
    names = list(rows[0][1])
    lines = [
        "# Test results per patient",
        "",
        "Median risk (IQR) over the test rollouts; failure = % of rollouts with BG < 5 mg/dL.",
        "",
        "| patient | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for patient, methods in rows:
        cells = [
            f"{methods[m]['risk_median']:.2f} ({methods[m]['risk_q25']:.2f}–{methods[m]['risk_q75']:.2f}), "
            f"{methods[m]['fail_rate']:.1f}%"
            if m in methods
            else "–"
            for m in names
        ]
        lines.append(f"| {patient}{' (UNSAFE)' if patient in unsafe else ''} | " + " | ".join(cells) + " |")
    agps = [p for p, _ in rows if (folder.patient(p) / "agp.png").exists()]
    if agps:
        lines += [
            "",
            "Per patient (its folder): `one_day.png`, the first test day of every method on the same "
            "seed; `agp.png`, the ambulatory glucose profile of every method over all its test days "
            "(median BG by time of day, 25-75 % and 5-95 % bands)"
            + ("." if len(agps) == len(rows) else f" ({len(agps)} of {len(rows)} patients)."),
        ]
    if unsafe:
        lines += [
            "",
            f"**UNSAFE**: no candidate checkpoint of {', '.join(unsafe)} passed the safety screen "
            "(selection.json → screen); the rule's first candidate was tested.",
        ]
    runs = {}
    for f in folder.run_records():
        recs = json.loads(f.read_text())
        if recs:
            runs[f"{f.parent.parent.name} {f.parent.name}"] = {
                "epochs": len(recs),
                "collector_restarts": recs[-1].get("collector_restarts", 0),
                "recoveries": recs[-1].get("recoveries", 0),
            }
    if runs:
        lines += [
            "",
            "Per run: epochs, collector restarts by Ray, learner recoveries in the job.",
            "",
            "| run | epochs | collector restarts | recoveries |",
            "|---|---|---|---|",
        ]
        lines += [
            f"| {name} | {r['epochs']} | {r['collector_restarts']} | {r['recoveries']} |"
            for name, r in runs.items()
        ]
    summary = {"patients": per_patient, "unsafe": unsafe, "runs": runs}
    if len(rows) > 1:
        summary |= _table_one(out, per_patient, lines)
    atomic_write_json(folder.summary, summary)
    atomic_write_text(folder.report, "\n".join(lines) + "\n")
    return summary


def _table_one(out: Path, per_patient: dict[str, dict], lines: list[str]) -> dict[str, Any]:
    """The paper's Table-1 layout over the job's patients (rollouts pooled, each age group
    apart, Mood and binomial tests against PID and BB on the same seeds), the median over
    patients of each patient's median risk, the per-patient figure by age group
    (``risk_by_patient.png``) and the time-in-range bars (``time_in_range.png``); appended to
    ``lines``."""
    folder = JobFolder(out)
    cohort = (folder.saved().get("request") or {}).get("cohort", "") if folder.job.exists() else ""
    patients = patient_table.table(cohort, "the job's patients file")
    methods = job_rows(out)
    tables = table(methods)
    rep = Report()
    rep.h(1, "Table-1 layout")
    rep.p(
        "Rollouts of the patients above pooled: median (IQR), % failure, p-values against PID "
        "and BB on the same test seeds."
    )
    for g, block in tables.items():
        rep.h(2, "All patients" if g == "all" else GROUP_TITLES[g])
        rep.table(TABLE_HEAD, table_rows(block))
    names = list(next(iter(per_patient.values())))
    medians: dict[str, dict[str, float]] = {}
    for g in ("all",) + patient_table.GROUPS:
        ps = [p for p in per_patient if g == "all" or patients.group_of(p) == g]
        if ps:
            medians[g] = {
                m: float(np.median([per_patient[p][m]["risk_median"] for p in ps if m in per_patient[p]]))
                for m in names
            }
            medians[g]["n_patients"] = len(ps)
    paired = paired_tests(methods)
    rep.h(2, "Per patient: paired tests")
    rep.p(PAIRED_TEXT)
    rep.table(PAIRED_HEAD, paired_rows(paired))
    rep.h(2, "Median over patients of each patient's median risk")
    rep.table(
        ["patients", "n", *(LABELS.get(m, m) for m in names)],
        [[g, str(v["n_patients"]), *(f"{v[m]:.2f}" for m in names)] for g, v in medians.items()],
    )
    figure = out / "risk_by_patient.png"
    seen = {p for r in methods.values() for p in r.patient.tolist()}
    risk_by_patient_figure(
        {m: (r.patient, r.cols["risk"]) for m, r in methods.items()},
        {p: patients.group_of(p) for p in seen},
        figure,
        LABELS,
    )
    rep.figure(figure, RISK_CAPTION)
    if all(set(TIR_KEYS) <= set(r.cols) for r in methods.values()):
        bars = out / "time_in_range.png"
        tir_bars_figure({m: r.cols for m, r in methods.items()}, bars, LABELS)
        rep.figure(bars, TIR_CAPTION)
    lines += ["", rep.markdown(out).rstrip("\n")]
    return {"table": tables, "paired": paired, "median_of_patient_medians": medians}


# ---------------------------------------------------------------------- analyses
def transfer_curve(
    out: Path, stages: Sequence[ex.Stage], data: dict[str, dict[str, Rows]], pid: Rows | None
) -> list[dict[str, Any]]:
    """Median test risk over the target runs after 0 (the source) and every tested epoch,
    and the % of runs whose median risk is below PID's on the same seeds."""
    if pid is None:
        return []
    pid_med = {
        (p, r): float(np.median(pid.cols["risk"][(pid.patient == p) & (pid.restart == r)]))
        for p, r in pid.pairs()
    }
    by_epochs: dict[int, list[tuple[float, float]]] = {}
    for s in stages:
        if s.study != "transfer" or s.name not in data or "rl-trans@0" not in data[s.name]:
            continue
        zero = data[s.name]["rl-trans@0"]
        for p, r in zero.pairs():
            v = float(np.median(zero.cols["risk"][(zero.patient == p) & (zero.restart == r)]))
            by_epochs.setdefault(0, []).append((v, pid_med.get((p, r), np.nan)))
            for rec in JobFolder(out / s.name.replace("test-", "train-", 1)).run(p, r).records():
                if "test_risk" in rec:
                    by_epochs.setdefault(rec["epoch"] + 1, []).append(
                        (rec["test_risk"], pid_med.get((p, r), np.nan))
                    )
    curve = []
    for e in sorted(by_epochs):
        v = np.array(by_epochs[e])
        curve.append(
            {
                "epochs": e,
                "runs": len(v),
                "median_risk": float(np.median(v[:, 0])),
                "share_beating_pid": float(100 * np.mean(v[:, 0] < v[:, 1])),
            }
        )
    return curve


def best_restarts(train_dir: Path, patients: Sequence[str], restarts: int) -> set[tuple[str, int]]:
    """(patient, restart) chosen per patient by the selection rule (Table 2)."""
    from glucorl.agents import selection

    chosen = set()
    for p in patients:
        recs = [JobFolder(train_dir).run(p, r).records() for r in range(restarts)]
        if any(recs):
            chosen.add((p, selection.select(recs)[0]))
    return chosen


def training_compute(out: Path, stages: Sequence[ex.Stage], scale: ex.Scale) -> list[dict[str, Any]]:
    """Per training stage with records: its budget (updates per run, epochs, the wall-minutes
    cap) and what its runs did at their last epoch (updates per run, fewest and most over
    the runs; epochs; wall minutes of training, the longest run's)."""
    rows = []
    for s in stages:
        if s.kind != "train":
            continue
        last = [
            recs[-1]
            for p in s.patients
            for r in range(s.restarts)
            if (recs := JobFolder(out / s.name).run(p, r).records())
        ]
        if not last:
            continue
        cfg = ex.stage_config(s, scale)
        rows.append(
            {
                "stage": s.name,
                "method": s.method,
                "runs": len(last),
                "budget_updates": cfg.updates,
                "budget_epochs": cfg.epochs,
                "cap_minutes": cfg.minutes,
                "updates_min": min(r["updates"] for r in last),
                "updates_max": max(r["updates"] for r in last),
                "epochs": max(r["epoch"] for r in last) + 1,
                "wall_minutes": max(r["wall_minutes"] for r in last),
            }
        )
    return rows


def _compute_rows(rows: list[dict[str, Any]]) -> list[list[str]]:
    """The cells of :func:`training_compute`'s table."""
    out = []
    for r in rows:
        budget = (
            f"{r['budget_updates']:,} updates"
            if r["budget_updates"] is not None
            else f"{r['budget_epochs']} epochs"
        )
        if r["cap_minutes"] is not None:
            budget += f", ≤ {r['cap_minutes']:g} min"
        done = f"{r['updates_min']:,}" + (
            f"–{r['updates_max']:,}" if r["updates_max"] != r["updates_min"] else ""
        )
        out.append(
            [
                r["stage"],
                LABELS.get(r["method"], r["method"]),
                str(r["runs"]),
                budget,
                done,
                str(r["epochs"]),
                f"{r['wall_minutes']:.1f}",
            ]
        )
    return out


def _study_block(rep: Report, title: str, rows: dict[str, Rows]) -> dict[str, Any]:
    t = {k: entry(v, {}) for k, v in rows.items() if v is not None and len(v)}
    if t:
        rep.h(3, title)
        rep.table(
            ["Variant", "Patients", "Risk", "% eu", "% hypo", "% hyper", "% failure"],
            [
                [
                    k,
                    str(v["n_patients"]),
                    _iqr(v["risk"]),
                    _iqr(v["eu"], 1),
                    _iqr(v["hypo"], 1),
                    _iqr(v["hyper"], 1),
                    f"{v['fail_rate']:.2f}",
                ]
                for k, v in t.items()
            ],
        )
    return t


def settings_text(scale: ex.Scale, stages: Sequence[ex.Stage], state: dict[str, Any]) -> list[str]:
    from glucorl.agents.config import make_config
    from glucorl.agents.evaluate import protocol_of
    from glucorl.controllers import DESCRIPTIONS

    cfg = make_config(scale.preset, "rl-scratch", **scale.train)
    req = state["request"]
    lines = [
        f"Scale `{scale.name}` (training preset `{scale.preset}`), patients: {', '.join(req['patients'])}; "
        f"{req['restarts']} restart(s) per patient (restart r trains and tests on seed base r); "
        f"{cfg.test_rollouts} test rollouts × {cfg.test_days:g} days per patient and restart.",
        protocol_caption(
            {
                "protocol": protocol_of(cfg).to_dict(),
                "methods": {b: DESCRIPTIONS.get(b, b) for b in ex.BASELINES},
            }
        ),
    ]
    if scale.train or scale.trans or scale.study:
        lines.append(
            f"Training budgets (config overrides): RL-Scratch/RL-MA/Oracle {scale.train}, "
            f"RL-Trans {scale.trans}, studies {scale.study}; RL-Trans test figures every "
            f"{scale.trans_test_every} epoch(s)."
        )
    if scale.preset != "paper":
        lines.append(
            f"Departures of the `{scale.preset}` preset from the paper (glucorl/agents/config.py): "
            f"{cfg.net.kind.upper()} {cfg.net.layers}×{cfg.net.hidden} networks instead of the GRU "
            f"2×128, {cfg.env.episode_days:g}-day episodes × {cfg.n_envs} rollouts per epoch, "
            f"rewards × {cfg.env.reward_scale:g}, residual-basal action "
            f"(ω_b = {cfg.env.action_scale:g}·basal), utd {cfg.utd:g}, replay {cfg.buffer_size:,}, "
            f"validation on {cfg.val_rollouts} × {cfg.val_days:g}-day rollouts "
            f"({'the same seeds every epoch' if cfg.val_seeds == 'fixed' else 'new seeds every epoch'}), "
            f"{cfg.random_frames:,} uniform-random frames per run before learning starts "
            f"(RL-Trans: none, and no update before one epoch of its own transitions)."
        )
    lines.append(
        "RL-Trans fine-tunes each age group's RL-Scratch source (child#001, adolescent#004, "
        "adult#001; its selected restart and epoch) on every patient of the group here; on the "
        "source patient itself that is a fine-tuning of its own model. The sources are trained "
        "from scratch even when not asked for."
    )
    subs = [s.name for s in stages if s.study in ("termination", "action", "meals") and s.kind == "train"]
    lines.append(
        "Studies on protocol §6's subsets, restricted to this run's patients"
        + (" (smoke scale: the first patient where none is in the run)" if scale.subsets_fall_back else "")
        + f": {', '.join(subs) or 'none'}."
    )
    lines += [f"Skipped: {s}." for s in ex.skipped_studies(scale, req["patients"])]
    bad = {n: s for n, s in state["stages"].items() if s.get("status") not in ("done", "running")}
    for n, s in bad.items():
        lines.append(f"Stage {n}: {s.get('status')} ({s.get('error') or s.get('reason', '')}).")
    return lines


def write(out: Path, scale: ex.Scale, stages: Sequence[ex.Stage], state: dict[str, Any]) -> dict[str, Any]:
    """report.md, report.html, tables.json and figures/ into ``out/report`` (written as a set)."""
    with folder_as_a_set(out / "report") as tmp:
        return _write(out, tmp, scale, stages, state)


TITLE = "glucorl: the paper's experiments"


def _write(
    out: Path, tmp: Path, scale: ex.Scale, stages: Sequence[ex.Stage], state: dict[str, Any]
) -> dict[str, Any]:
    """Every section in order into ``tmp`` (report.md, report.html, tables.json, figures/);
    returns the numbers of tables.json."""
    figs = tmp / "figures"
    figs.mkdir()
    ctx = _context(out, figs, scale, stages, state)
    rep = Report()
    numbers: dict[str, Any] = {}
    rep.h(1, TITLE)
    for section in (
        _section_settings,
        _section_training_compute,
        _section_table1,
        _section_table2,
        _section_baselines_all,
        _section_figures,
        _section_analyses,
        _section_claims,
        _section_stage_hours,
    ):
        section(rep, numbers, ctx)
    atomic_write_json(tmp / "tables.json", numbers)
    atomic_write_text(tmp / "report.md", rep.markdown(tmp))
    atomic_write_text(tmp / "report.html", rep.html(TITLE))
    return numbers


@dataclass(frozen=True)
class _Context:
    """What the report's sections share: the job folder ``out`` and its plan, scale and state;
    the evaluation stages' rows (``data``, :func:`collect`); Table 1's rows per method
    (``methods``: the run's patients); the run's patients and restarts; the figures folder."""

    out: Path
    stages: Sequence[ex.Stage]
    scale: ex.Scale
    state: dict[str, Any]
    data: dict[str, dict[str, Rows]]
    methods: dict[str, Rows]
    patients: Sequence[str]
    R: int
    figs: Path


def _context(
    out: Path, figs: Path, scale: ex.Scale, stages: Sequence[ex.Stage], state: dict[str, Any]
) -> _Context:
    """The sections' shared context of the job folder ``out``, its figures going to ``figs``."""
    data = collect(out, stages)
    req = state["request"]
    patients = req["patients"]
    return _Context(
        out,
        stages,
        scale,
        state,
        data,
        _table1_methods(data, stages, patients),
        patients,
        req["restarts"],
        figs,
    )


def _table1_methods(
    data: dict[str, dict[str, Rows]], stages: Sequence[ex.Stage], patients: Sequence[str]
) -> dict[str, Rows]:
    """Table 1's rows per method, in TABLE_METHODS order: the baselines and the RL methods'
    test stages (with selection and transfer, without the other studies) on the run's patients."""
    base = data.get("baselines", {})
    methods: dict[str, Rows] = {}
    for b in ex.BASELINES:
        if b in base:
            methods[b] = base[b].where(np.isin(base[b].patient, patients))
    for m in ("rl-scratch", "rl-trans", "rl-ma", "oracle"):
        names = [
            s.name
            for s in stages
            if s.kind == "test" and s.method == m and s.study in (None, "selection", "transfer")
        ]
        rows = method_rows(data, m, names)
        if rows is not None:
            methods[m] = rows.where(np.isin(rows.patient, patients))
    return {k: methods[k] for k in TABLE_METHODS if k in methods}


def _section_settings(rep: Report, numbers: dict[str, Any], ctx: _Context) -> None:
    """Settings: scale, patients, restarts, protocol, budgets, preset departures, studies,
    skipped studies and stages that did not finish (:func:`settings_text`)."""
    rep.h(2, "Settings")
    for line in settings_text(ctx.scale, ctx.stages, ctx.state):
        rep.p(line)


def _section_training_compute(rep: Report, numbers: dict[str, Any], ctx: _Context) -> None:
    """Training compute: each training stage's updates per run, epochs and wall minutes at its
    last epoch beside its budget (:func:`training_compute`); no section without records."""
    compute = training_compute(ctx.out, ctx.stages, ctx.scale)
    numbers["training_compute"] = compute
    if compute:
        rep.h(2, "Training compute")
        rep.p(
            "Updates per run of every training stage at its last epoch (one update: one gradient "
            "step of each network of a run on a batch), beside its budget; a stage whose updates "
            "fall short of its budget was ended by its wall-minutes cap."
        )
        rep.table(
            ["Stage", "Method", "Runs", "Budget", "Updates per run", "Epochs", "Wall minutes"],
            _compute_rows(compute),
        )


def claim_results(ctx: _Context) -> list[dict[str, Any]]:
    """Every claim of :data:`glucorl.claims.CLAIMS` with its figures and verdict on this job's
    rows (glucorl.claims' rule): {"key", "text", "paper", "ours" (figures as text), "tests",
    "verdict"}."""
    from glucorl import claims as cl

    m = ctx.methods
    empty = Rows(np.array([], str), np.array([], int), {k: np.array([]) for k in ROLLOUT_COLUMNS})

    def rows(x: Rows | None) -> Rows:
        return empty if x is None else x

    def versus(a: Rows | None, b: Rows | None, col: str = "risk", lower: bool = True) -> dict[str, Any]:
        a, b = rows(a), rows(b)
        b = b.on(a.pairs()) if len(a) else b
        return cl.compare(a.cols[col], a.patient, b.cols[col], b.patient, lower=lower)

    def variant(study: str) -> tuple[Rows | None, Rows | None]:
        st = [s for s in ctx.stages if s.kind == "test" and s.study == study and s.name in ctx.data]
        if not st or "rl-scratch" not in m:
            return None, None
        v = ctx.data[st[0].name].get("rl-scratch")
        return (None, None) if v is None else (v, m["rl-scratch"].on(v.pairs()))

    out: dict[str, dict[str, Any]] = {
        "scratch_vs_pid": versus(m.get("rl-scratch"), m.get("pid")),
        "scratch_vs_bb": versus(m.get("rl-scratch"), m.get("bb")),
        "ma_vs_pidma": versus(m.get("rl-ma"), m.get("pidma")),
        "oracle_bound": versus(m.get("oracle"), m.get("rl-scratch")),
        "post_meal_insulin": versus(m.get("rl-scratch"), m.get("pid"), "post_meal_insulin", lower=False),
    }
    trans = versus(m.get("rl-trans"), m.get("rl-scratch"))  # "not worse": only a worse one refutes it
    if trans["verdict"] == cl.NO_DIFFERENCE:
        trans["verdict"] = cl.SUPPORTED
    out["trans_vs_scratch"] = trans
    curve = transfer_curve(ctx.out, ctx.stages, ctx.data, m.get("pid"))
    if len(curve) > 1:
        f, l_ = curve[0], curve[-1]
        out["transfer_curve"] = cl.shares_grow(
            (round(f["share_beating_pid"] * f["runs"] / 100), f["runs"]),
            (round(l_["share_beating_pid"] * l_["runs"] / 100), l_["runs"]),
        )
        out["transfer_curve"]["epochs"] = l_["epochs"]
    else:
        out["transfer_curve"] = {"verdict": cl.NOT_TESTED}
    out["rl_failures"] = cl.within_bound(
        {k: v.cols["failure"] for k, v in m.items() if k not in ex.BASELINES}
    )
    sel = selection_rows(ctx)
    rule = sel[1].get(SELECTION_RULE) if sel else None
    for key, other in (
        ("selection_vs_last", "last epoch"),
        ("selection_vs_lowest", "lowest validation risk"),
    ):
        o = sel[1].get(other) if sel else None
        out[key] = cl.compare_failures(rows(rule).cols["failure"], rows(o).cols["failure"])
    t2 = table2_methods(ctx).get("rl-scratch") if ctx.R > 1 else None
    out["restarts"] = versus(t2, m.get("rl-scratch")) if t2 is not None else {"verdict": cl.NOT_TESTED}
    if t2 is not None:  # Table 2 is a subset of Table 1's rollouts: the pooled test only
        out["restarts"]["paired"] = None
    no_pen, with_pen = variant("termination")
    out["termination"] = versus(no_pen, with_pen, lower=False)
    act, base = variant("action")
    a = versus(act, base)
    if a["verdict"] == cl.NOT_SUPPORTED:  # the claim is two-sided: a difference either way
        a["verdict"] = cl.SUPPORTED
    out["action"] = a
    meals = {
        s.name.split("-", 2)[2]: ctx.data[s.name]
        for s in ctx.stages
        if s.kind == "test" and s.study == "meals" and s.name in ctx.data
    }
    if {"0.1", "10"} <= set(meals) and all({"pid", "rl-scratch"} <= set(d) for d in meals.values()):
        at = {sd: versus(meals[sd]["rl-scratch"], meals[sd]["pid"]) for sd in ("0.1", "10")}
        margin = {sd: r["b"] - r["a"] for sd, r in at.items()}
        verdict = (
            cl.SUPPORTED
            if at["0.1"]["verdict"] == cl.SUPPORTED and margin["0.1"] > margin["10"]
            else cl.NOT_SUPPORTED
            if margin["0.1"] <= margin["10"] and at["10"]["verdict"] == cl.SUPPORTED
            else cl.NO_DIFFERENCE
        )
        out["meals"] = {"margins": margin, "at": at, "verdict": verdict}
    else:
        out["meals"] = {"verdict": cl.NOT_TESTED}
    return [
        {
            "key": c.key,
            "text": c.text,
            "paper": c.paper,
            **_claim_cells(c.key, out[c.key]),
            "verdict": out[c.key]["verdict"],
        }
        for c in cl.CLAIMS
    ]


def _claim_cells(key: str, r: dict[str, Any]) -> dict[str, str]:
    """The claims table's "ours" and "tests" cells of one result."""
    from glucorl import claims as cl

    if r["verdict"] == cl.NOT_TESTED:
        return {"ours": "-", "tests": "-"}
    if key == "rl_failures":
        return {
            "ours": ", ".join(f"{LABELS.get(k, k)} {v:.2f} %" for k, v in r["rates"].items()),
            "tests": f"bound {r['bound']:.2f} %",
        }
    if key == "meals":
        return {
            "ours": f"PID − RL-Scratch: SD 0.1 h {r['margins']['0.1']:+.2f}, SD 10 h {r['margins']['10']:+.2f}",
            "tests": f"RL vs PID Mood p: 0.1 h {_p(r['at']['0.1']['mood_p'])}, 10 h {_p(r['at']['10']['mood_p'])}"
            " (no test of the margins' difference)",
        }
    if key == "transfer_curve":
        return {
            "ours": f"{100 * r['b']:.1f} % of runs at 0 epochs, {100 * r['a']:.1f} % at {r['epochs']}",
            "tests": f"Fisher p {_p(r['fisher_p'])}",
        }
    if key.startswith("selection"):
        return {
            "ours": f"{r['a']:.2f} % against {r['b']:.2f} % of rollouts failing",
            "tests": f"binomial p {_p(r['binom_p'])}",
        }
    unit = " %" if key == "post_meal_insulin" else ""
    tests = f"Mood p {_p(r['mood_p'])}"
    if r.get("paired"):
        pr = r["paired"]
        tests += f"; per patient {pr['better']}/{pr['worse']}/{pr['ties']} better/worse/tied, Wilcoxon p {_p(pr['wilcoxon_p'])}"
    else:
        tests += "; pooled only"
    return {"ours": f"{r['a']:.2f}{unit} against {r['b']:.2f}{unit}", "tests": tests}


def _section_claims(rep: Report, numbers: dict[str, Any], ctx: _Context) -> None:
    """The paper's claims, one line each: the paper's figure, ours, the tests and the verdict
    (glucorl.claims: pooled and per-patient tests must agree)."""
    from glucorl import claims as cl

    results = claim_results(ctx)
    numbers["claims"] = results
    rep.h(2, "The paper's claims")
    rep.p(
        f"Each claim on this job's test rollouts (same patients and seeds on both sides). Verdict: "
        f'"{cl.SUPPORTED}" where Mood\'s median test over the rollouts and the Wilcoxon test over the '
        f"patients' medians both show the claimed direction at p < {cl.RULE.alpha:g} (with fewer than "
        f'{cl.RULE.min_patients} patients the pooled test alone), "{cl.NOT_SUPPORTED}" where both show '
        f'the opposite, "{cl.NO_DIFFERENCE}" otherwise, "{cl.NOT_TESTED}" where the job has no rows '
        f"for it (glucorl/claims.py)."
    )
    rep.table(
        ["Claim", "Paper", "Ours", "Tests", "Verdict"],
        [[r["text"], r["paper"] or "-", r["ours"], r["tests"], r["verdict"]] for r in results],
    )


def stage_hours(stages: Sequence[ex.Stage], state: dict[str, Any]) -> list[dict[str, Any]]:
    """Per stage: the estimate paper.json kept when the job started (the dry run's, at the
    reference rates on the cluster's CPUs) and the wall hours its attempts took (every launch,
    failed and interrupted attempts included; a launch killed outright, SIGKILL or a lost
    machine, loses its running attempt's time); None where either is unknown."""
    est = state.get("estimate", {}).get("seconds", {})
    rows = []
    for s in stages:
        st = state.get("stages", {}).get(s.name, {})
        spent = st.get("wall_seconds", st.get("seconds"))
        e = est.get(s.name)
        rows.append(
            {
                "stage": s.name,
                "status": st.get("status", "not run"),
                "estimate_hours": None if e is None else e / 3600,
                "hours": None if spent is None else spent / 3600,
                "ratio": spent / e if spent is not None and e else None,
            }
        )
    return rows


def _section_stage_hours(rep: Report, numbers: dict[str, Any], ctx: _Context) -> None:
    """Hours per stage: the plan's estimate beside what each stage took (:func:`stage_hours`)."""
    rows = stage_hours(ctx.stages, ctx.state)
    numbers["stage_hours"] = rows
    if not any(r["hours"] is not None for r in rows):
        return
    cpus = ctx.state.get("estimate", {}).get("cpus")
    rep.h(2, "Hours per stage")
    rep.p(
        "The estimate the job kept when it started (the dry run's, at the reference rates"
        + (f" on {cpus:g} CPUs" if cpus else "")
        + ") beside the wall hours of the stage's attempts, "
        "over every launch; actual / estimate > 1: slower than planned."
    )
    h = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    done = [r for r in rows if r["hours"] is not None and r["estimate_hours"] is not None]
    total = (
        [
            [
                "total",
                "",
                h(sum(r["estimate_hours"] for r in done)),
                h(sum(r["hours"] for r in done)),
                f"{sum(r['hours'] for r in done) / max(1e-9, sum(r['estimate_hours'] for r in done)):.2f}",
            ]
        ]
        if done
        else []
    )
    rep.table(
        ["Stage", "Status", "Estimate (h)", "Actual (h)", "Actual / estimate"],
        [
            [
                r["stage"],
                r["status"],
                h(r["estimate_hours"]),
                h(r["hours"]),
                "-" if r["ratio"] is None else f"{r['ratio']:.2f}",
            ]
            for r in rows
        ]
        + total,
    )


def _section_table1(rep: Report, numbers: dict[str, Any], ctx: _Context) -> None:
    """Table 1: every method over every restart, on all patients and per age group, with the
    tests against PID and BB."""
    rep.h(2, "Table 1: every restart")
    rep.p(
        "Median (IQR) over patients × restarts × test rollouts; % failure = rollouts with BG < 5 mg/dL. "
        "Tests against PID and BB on the same patients and test seeds (Mood's median test on risk, "
        "binomial test on failures)."
    )
    t1 = table(ctx.methods) if ctx.methods else {}
    numbers["table1"] = t1
    for g, block in t1.items():
        rep.h(3, "All patients" if g == "all" else GROUP_TITLES[g])
        rep.table(TABLE_HEAD, table_rows(block))
    unsafe = unsafe_runs(ctx.out, ctx.stages)
    numbers["unsafe_runs"] = unsafe
    if unsafe:
        rep.p(
            f"**UNSAFE** (no candidate checkpoint passed the safety screen; the rule's pick is in the "
            f"table): {', '.join(unsafe)}."
        )
    if ctx.methods:
        paired = paired_tests(ctx.methods)
        numbers["table1_paired"] = paired
        rep.h(3, "Per patient: paired tests")
        rep.p(PAIRED_TEXT)
        rep.table(PAIRED_HEAD, paired_rows(paired))


def _section_table2(rep: Report, numbers: dict[str, Any], ctx: _Context) -> None:
    """Table 2: the RL methods on the restart each patient's selection picks (RL-Trans: over
    its age groups' stages), the baselines on every restart; all patients only."""
    rep.h(2, "Table 2: the best restart per patient")
    t2_methods = table2_methods(ctx)
    t2 = table(t2_methods) if t2_methods else {}
    numbers["table2"] = t2
    rep.p(
        f"The restart each patient's selection picks (validation risk of its selected epoch); "
        f"baselines over every restart's seeds. With {ctx.R} restart(s), Table 2 "
        + ("equals Table 1." if ctx.R == 1 else "is a subset of Table 1.")
    )
    if "all" in t2:
        rep.table(TABLE_HEAD, table_rows(t2["all"]))


def table2_methods(ctx: _Context) -> dict[str, Rows]:
    """Table 2's rows: the RL methods on the restart each patient's selection picks (RL-Trans:
    over its age groups' stages), the baselines on every restart."""
    t2_methods = {k: v for k, v in ctx.methods.items() if k in ex.BASELINES}
    for m in RL_TABLE2:
        if m not in ctx.methods:
            continue
        if m == "rl-trans":
            chosen = set().union(
                *[
                    best_restarts(ctx.out / s.name, s.patients, ctx.R)
                    for s in ctx.stages
                    if s.kind == "train" and s.method == "rl-trans"
                ]
            )
        else:
            chosen = best_restarts(ctx.out / f"train-{m}", ctx.patients, ctx.R)
        t2_methods[m] = ctx.methods[m].on(chosen)
    return t2_methods


def _section_baselines_all(rep: Report, numbers: dict[str, Any], ctx: _Context) -> None:
    """Baselines on all 30 patients (the baselines stage tests every patient, not only the
    run's); no section without the baselines stage."""
    base = ctx.data.get("baselines", {})
    if base:
        rep.h(2, "Baselines on all 30 patients")
        tb = table({b: base[b] for b in ex.BASELINES if b in base})
        numbers["baselines_all"] = tb
        rep.table(TABLE_HEAD, table_rows(tb["all"]))


def _section_figures(rep: Report, numbers: dict[str, Any], ctx: _Context) -> None:
    """Figures: risk per patient and method (Table 1's rollouts), one test day of RL-Scratch
    and the baselines (:func:`_one_day`), the learning curves of every training stage."""
    rep.h(2, "Figures")
    if ctx.methods:
        f = ctx.figs / "risk_by_patient.png"
        table = patient_table.table(ctx.state["request"].get("cohort", ""), "the paper job's patients file")
        seen = {p for r in ctx.methods.values() for p in r.patient.tolist()}
        risk_by_patient_figure(
            {k: (v.patient.tolist(), v.cols["risk"]) for k, v in ctx.methods.items()},
            {p: table.group_of(p) for p in seen},
            f,
            LABELS,
        )
        rep.figure(f, RISK_CAPTION + " (all restarts)")
        if all(set(TIR_KEYS) <= set(v.cols) for v in ctx.methods.values()):
            bars = ctx.figs / "time_in_range.png"
            tir_bars_figure({k: v.cols for k, v in ctx.methods.items()}, bars, LABELS)
            rep.figure(bars, TIR_CAPTION + " (all restarts)")
    for f, caption in _one_day(
        ctx.out,
        ctx.patients,
        ctx.scale,
        ctx.figs,
        patient_table.table(ctx.state["request"].get("cohort", ""), "the paper job's patients file"),
    ):
        rep.figure(f, caption)
    for s in ctx.stages:
        if s.kind == "train" and (ctx.out / s.name).exists():
            f = ctx.figs / f"learning_{s.name}.png"
            curves = {
                p: [JobFolder(ctx.out / s.name).run(p, r).records() for r in range(s.restarts)]
                for p in s.patients
            }
            selected, pid_risk = _selected_and_pid(ctx, s)
            if learning_curves_figure(curves, f, f"{s.name}: validation risk", selected, pid_risk):
                rep.figure(
                    f,
                    f"Learning curves of {s.name}: validation risk per epoch, one line per restart; "
                    "the star the selected epoch (selection.json), the dashed line PID's median test "
                    "risk on the selected restart's test seeds",
                )


def _selected_and_pid(ctx: _Context, s: ex.Stage) -> tuple[dict[str, tuple[int, int]], dict[str, float]]:
    """The training stage ``s``'s pick per patient, {patient: (restart, epoch)} (its
    selection.json), and PID's median test risk on the test seeds of that restart, {patient:
    risk}, where the job has them."""
    selected: dict[str, tuple[int, int]] = {}
    pid_risk: dict[str, float] = {}
    pid = ctx.methods.get("pid")
    for p in s.patients:
        sel = JobFolder(ctx.out / s.name).selection(p)
        if not sel.exists():
            continue
        chosen = json.loads(sel.read_text())
        selected[p] = (int(chosen["restart"]), int(chosen["epoch"]))
        if pid is not None:
            risk = pid.cols["risk"][(pid.patient == p) & (pid.restart == selected[p][0])]
            if len(risk):
                pid_risk[p] = float(np.median(risk))
    return selected, pid_risk


def _section_analyses(rep: Report, numbers: dict[str, Any], ctx: _Context) -> None:
    """Analyses (protocol §7): each of its subsections in order, each left out without its data
    (the heading of insulin after meals is always there)."""
    rep.h(2, "Analyses")
    for analysis in (
        _section_insulin_after_meals,
        _section_model_selection,
        _section_random_restarts,
        _section_transfer,
        _section_termination,
        _section_action_space,
        _section_meal_predictability,
    ):
        analysis(rep, numbers, ctx)


def _section_insulin_after_meals(rep: Report, numbers: dict[str, Any], ctx: _Context) -> None:
    """Insulin in the hour after meals: the share of daily insulin given in the hour after
    meal starts, RL-Scratch against the baselines (Table 1's rollouts)."""
    rep.h(3, "Insulin in the hour after meals")
    post = {LABELS.get(k, k): v for k, v in ctx.methods.items() if k in ("rl-scratch", "bb", "pid", "pidma")}
    if post:
        rep.table(
            ["Method", "% of daily insulin in the hour after meal starts, median (IQR)"],
            [[k, _iqr(metrics.median_iqr(v.cols["post_meal_insulin"]), 1)] for k, v in post.items()],
        )
        numbers["post_meal_insulin"] = {
            k: metrics.median_iqr(v.cols["post_meal_insulin"]) for k, v in post.items()
        }


def _section_model_selection(rep: Report, numbers: dict[str, Any], ctx: _Context) -> None:
    """Model selection four ways: RL-Scratch's test figures at the last epoch, at the lowest
    validation risk, by the rule and by the rule with the safety screen, on the first selection
    or restarts test stage."""
    got = selection_rows(ctx)
    if got is None:
        return
    sel_stage, rows_ = got
    rep.h(3, f"Model selection (RL-Scratch, restarts-study patients: {sel_stage.name})")
    t = {k: entry(v, {}) for k, v in rows_.items()}
    numbers["selection"] = t
    rep.table(
        ["Rule", "Patients", "% failure", "Risk"],
        [[k, str(v["n_patients"]), f"{v['fail_rate']:.2f}", _iqr(v["risk"])] for k, v in t.items()],
    )


SELECTION_RULE = "lowest risk with min BG ≥ 30 (the rule)"


def selection_rows(ctx: _Context) -> tuple[ex.Stage, dict[str, Rows]] | None:
    """The model-selection study's rows by rule (last epoch, lowest validation risk, the rule,
    the rule with the screen) from the first selection or restarts test stage; None without."""
    sel_stage = next(
        (
            s
            for s in ctx.stages
            if s.kind == "test"
            and s.study in ("selection", "restarts")
            and "rl-scratch@last" in ctx.data.get(s.name, {})
        ),
        None,
    )
    if sel_stage is None:
        return None
    sel_rows = ctx.data[sel_stage.name]
    study = sel_rows["rl-scratch@last"].pairs()
    rows_ = {
        "last epoch": sel_rows["rl-scratch@last"],
        "lowest validation risk": sel_rows["rl-scratch@lowest-risk"],
    }
    rule, screened = SELECTION_RULE, "the rule with the safety screen"
    if "rl-scratch@screened" in sel_rows:  # the stage tested the authors' rule
        rows_ |= {rule: sel_rows["rl-scratch"].on(study), screened: sel_rows["rl-scratch@screened"]}
    elif "rl-scratch@rule" in sel_rows:  # the stage tested the screened pick
        rows_ |= {rule: sel_rows["rl-scratch@rule"], screened: sel_rows["rl-scratch"].on(study)}
    else:  # a stage tested before the screen was built
        rows_[rule] = sel_rows["rl-scratch"].on(study)
    return sel_stage, rows_


def _section_random_restarts(rep: Report, numbers: dict[str, Any], ctx: _Context) -> None:
    """Random restarts: the restarts study's RL-Scratch over every restart, restart 0 only and
    the restart the selection rule picks per patient."""
    restarts = next(
        (s for s in ctx.stages if s.kind == "test" and s.study == "restarts" and s.name in ctx.data), None
    )
    if restarts is None:
        return
    rows = ctx.data[restarts.name]["rl-scratch"]
    chosen = best_restarts(
        ctx.out / restarts.name.replace("test-", "train-", 1), restarts.patients, restarts.restarts
    )
    t = {
        "every restart": entry(rows, {}),
        "restart 0 only": entry(rows.where(rows.restart == 0), {}),
        "the restart the rule picks": entry(rows.on(chosen), {}),
    }
    numbers["restarts"] = t
    rep.h(3, f"Random restarts ({restarts.note}; {len(restarts.patients)} patients)")
    rep.p(
        "Test figures of each restart's selected epoch; the rule picks one restart per patient by "
        "its validation records (protocol §6: Table 2's choice)."
    )
    rep.table(
        ["Restarts", "Patients", "% failure", "Risk"],
        [[k, str(v["n_patients"]), f"{v['fail_rate']:.2f}", _iqr(v["risk"])] for k, v in t.items()],
    )


def _section_transfer(rep: Report, numbers: dict[str, Any], ctx: _Context) -> None:
    """Transfer with 0…N epochs of patient data: RL-Trans's median test risk and share of runs
    beating PID after each number of epochs (:func:`transfer_curve`), table and figure."""
    curve = transfer_curve(ctx.out, ctx.stages, ctx.data, ctx.methods.get("pid"))
    if not curve:
        return
    numbers["transfer"] = curve
    rep.h(3, "Transfer with 0…N epochs of patient data")
    rep.table(
        ["Epochs", "Runs", "Median test risk", "% runs beating PID"],
        [
            [str(c["epochs"]), str(c["runs"]), f"{c['median_risk']:.2f}", f"{c['share_beating_pid']:.0f}"]
            for c in curve
        ],
    )
    transfer_figure(curve, ctx.figs / "transfer.png")
    rep.figure(ctx.figs / "transfer.png", "RL-Trans after 0…N epochs on the target patient")


def _section_termination(rep: Report, numbers: dict[str, Any], ctx: _Context) -> None:
    """Termination penalty: RL-Scratch without it against Table 1's RL-Scratch on the same runs."""
    _variant_study(rep, numbers, ctx, "termination", "Termination penalty")


def _section_action_space(rep: Report, numbers: dict[str, Any], ctx: _Context) -> None:
    """Action space: RL-Scratch with the other action against Table 1's RL-Scratch on the same runs."""
    _variant_study(rep, numbers, ctx, "action", "Action space")


def _variant_study(rep: Report, numbers: dict[str, Any], ctx: _Context, study: str, title: str) -> None:
    """A study of one RL-Scratch variant (its first test stage) beside Table 1's RL-Scratch on
    the variant's patients and restarts; left out without either."""
    st = [s for s in ctx.stages if s.kind == "test" and s.study == study and s.name in ctx.data]
    scratch = ctx.methods.get("rl-scratch")
    if st and scratch is not None:
        variant = ctx.data[st[0].name]["rl-scratch"]
        numbers[study] = _study_block(
            rep,
            f"{title} ({st[0].note})",
            {"RL-Scratch (as in Table 1)": scratch.on(variant.pairs()), st[0].note: variant},
        )


def _section_meal_predictability(rep: Report, numbers: dict[str, Any], ctx: _Context) -> None:
    """Meal predictability: PID and RL-Scratch with predictable meals, per meal-time SD."""
    meal_stages = [s for s in ctx.stages if s.kind == "test" and s.study == "meals" and s.name in ctx.data]
    if not meal_stages:
        return
    rows_ = {}
    for s in meal_stages:
        sd = s.name.split("-", 2)[2]
        rows_[f"PID, SD {sd} h"] = ctx.data[s.name].get("pid")
        rows_[f"RL-Scratch, SD {sd} h"] = ctx.data[s.name].get("rl-scratch")
    numbers["meals"] = _study_block(rep, "Meal predictability (adult#001, predictable meals)", rows_)


def _one_day(
    out: Path, patients: Sequence[str], scale: ex.Scale, figs: Path, table: patient_table.PatientTable
) -> list[tuple[Path, str]]:
    """The first :data:`AGP_DAYS` test days of RL-Scratch, PID, BB and PID-MA on the same seeds
    (adult#001 where it is in the run, else the first patient) of ``table`` (the job's
    patients): the first day as ``figs/one_day.png``, all of them as the ambulatory glucose
    profile ``figs/agp.png``; returns [(figure, caption)], [] without RL-Scratch."""
    from glucorl.agents import checkpoints
    from glucorl.agents.config import make_config
    from glucorl.agents.evaluate import StackedPolicyController, protocol_of
    from glucorl.evaluation import baseline_factory, get_protocol, run_rollouts

    patient = "adult#001" if "adult#001" in patients else patients[0]
    sel = JobFolder(out / "train-rl-scratch").selection(patient)
    if not sel.exists():
        return []
    ckpt = json.loads(sel.read_text())
    cfg = make_config(scale.preset, "rl-scratch", **scale.train)
    restart = ckpt["restart"]
    seeds = [ex.seed_pools.seed_for_test(restart, i) for i in range(AGP_DAYS)]
    seed = seeds[0]
    w = checkpoints.stacked_weights([checkpoints.load(ckpt["checkpoint"])], cfg)
    traces = {
        "rl-scratch": run_rollouts(
            lambda sim: StackedPolicyController(sim, cfg, w),
            [patient] * len(seeds),
            seeds,
            protocol_of(cfg),
            1.0,
            table=table,
        )
    }
    for b in ("pid", "bb", "pidma"):
        traces[b] = run_rollouts(
            baseline_factory(b, get_protocol("paper")),
            [patient] * len(seeds),
            seeds,
            protocol_of(cfg),
            1.0,
            table=table,
        )
    one_day_figure(traces, patient, seed, figs / "one_day.png", LABELS)
    days = agp_figure(
        traces, figs / "agp.png", LABELS, f"Ambulatory glucose profile of {patient}: {len(seeds)} test days"
    )
    one = (
        f"The first test day of {patient} (seed {seed}, test seeds of restart {restart}): BG and insulin "
        f"of RL-Scratch (selected model), PID, BB and PID-MA on the same meals and sensor noise"
    )
    agp = (
        f"Ambulatory glucose profile of {patient}: median BG by hour of the test day and its 25-75 % "
        f"and 5-95 % bands over {days} test days (the first {days} test seeds of restart {restart}), "
        "RL-Scratch (selected model), PID, BB and PID-MA on the same meals and sensor noise"
    )
    return [(figs / "one_day.png", one), (figs / "agp.png", agp)]


# ---------------------------------------------------------------------- browser check
BROWSERS = ("chromium-headless-shell", "chromium", "chromium-browser", "google-chrome")
_COUNT_IMAGES = (
    "<script>window.addEventListener('load',function(){var im=document.images,ok=0;"
    "for(var i=0;i<im.length;i++){if(im[i].complete&&im[i].naturalWidth>0)ok++;}"
    "document.title='figures '+ok+'/'+im.length;});</script>"
)


def browser() -> str | None:
    """A headless Chromium on this machine's PATH, or None."""
    return next((b for b in map(shutil.which, BROWSERS) if b), None)


def check_in_browser(
    report_html: Path, screenshot: Path | None = None, exe: str | None = None
) -> tuple[int, int]:
    """Open ``report_html`` in headless Chromium: (figures decoded, figures in the page);
    with ``screenshot``, also a PNG of the page's top 1280 × 2400 pixels."""
    exe = exe or browser()
    if exe is None:
        raise FileNotFoundError("no headless Chromium (apt-get install chromium-headless-shell)")
    flags = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=10000"]
    with tempfile.TemporaryDirectory() as d:
        probe = Path(d) / "probe.html"
        probe.write_text(report_html.read_text().replace("</body>", _COUNT_IMAGES + "</body>"))
        dom = subprocess.run(
            flags + ["--dump-dom", probe.as_uri()], capture_output=True, text=True, timeout=120
        ).stdout
    m = re.search(r"<title>figures (\d+)/(\d+)</title>", dom)
    if m is None:
        raise RuntimeError(f"{report_html} did not load in {exe}")
    if screenshot is not None:
        subprocess.run(
            flags + [f"--screenshot={screenshot}", "--window-size=1280,2400", report_html.resolve().as_uri()],
            capture_output=True,
            timeout=120,
            check=True,
        )
    return int(m.group(1)), int(m.group(2))
