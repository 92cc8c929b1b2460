"""Table 1/2 entries, paired per-patient tests and the tables' cells (and the report's constants)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from glucorl import experiments as ex
from glucorl import metrics
from glucorl import patients as patient_table
from glucorl.controllers import REFERENCES
from glucorl.evaluation import LABELS
from glucorl.report.rows import Rows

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
