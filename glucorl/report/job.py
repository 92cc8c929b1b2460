"""A training job's report: report.md, summary.json and the figures of a ``launch.py train`` folder."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from glucorl import patients as patient_table
from glucorl.evaluation import GROUP_TITLES, LABELS
from glucorl.figures import (
    TIR_KEYS,
    risk_by_patient_figure,
    tir_bars_figure,
)
from glucorl.io import atomic_write_json, atomic_write_text
from glucorl.jobs import JobFolder
from glucorl.report.markdown import Report
from glucorl.report.rows import job_rows
from glucorl.report.tables import (
    PAIRED_HEAD,
    PAIRED_TEXT,
    RISK_CAPTION,
    TABLE_HEAD,
    TIR_CAPTION,
    paired_rows,
    paired_tests,
    table,
    table_rows,
)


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
