"""The paper job's report: Table 1, Table 2, the figures and the analyses of protocol §7, from the
stages' ``rollouts.csv`` and the training folders (``workers/paper.py`` writes both).

The report is a list of blocks (headings, paragraphs, tables, figures) rendered twice: as
``report.md`` (figures as relative links) and as a self-contained ``report.html`` (figures
embedded as base64 PNG, no network needed). ``tables.json`` holds every number shown.

Comparisons (Mood's median test on risk, binomial test on failures, scipy) are always made
on the same rollouts: a method's rows against the baseline's rows of the same patients and
seed bases (test seeds are shared by every method of a patient and restart).

The package by job: ``rows`` (the stages' per-rollout results), ``tables`` (entries, tests,
cells), ``markdown`` (the block renderer), ``job`` (a training job's report), ``paper`` (the
paper job's sections), ``browser`` (the headless-Chromium check). Every name is re-exported
here."""

from __future__ import annotations

from glucorl.report.browser import BROWSERS, browser, check_in_browser
from glucorl.report.job import write_job_report
from glucorl.report.markdown import Report
from glucorl.report.paper import (
    SELECTION_RULE,
    TITLE,
    _compute_rows,
    _Context,
    _one_day,
    _selected_and_pid,
    best_restarts,
    claim_results,
    selection_rows,
    settings_text,
    stage_hours,
    table2_methods,
    training_compute,
    transfer_curve,
    write,
)
from glucorl.report.rows import Rows, collect, job_rows, method_rows, read_rows
from glucorl.report.tables import (
    AGP_DAYS,
    PAIRED_HEAD,
    PAIRED_TEXT,
    RISK_CAPTION,
    RL_TABLE2,
    TABLE_HEAD,
    TABLE_METHODS,
    TIR_CAPTION,
    entry,
    paired_rows,
    paired_tests,
    patient_medians,
    table,
    table_rows,
    unsafe_runs,
)

__all__ = [
    "Rows",
    "collect",
    "job_rows",
    "method_rows",
    "read_rows",
    "AGP_DAYS",
    "PAIRED_HEAD",
    "PAIRED_TEXT",
    "RISK_CAPTION",
    "RL_TABLE2",
    "TABLE_HEAD",
    "TABLE_METHODS",
    "TIR_CAPTION",
    "entry",
    "paired_rows",
    "paired_tests",
    "patient_medians",
    "table",
    "table_rows",
    "unsafe_runs",
    "Report",
    "write_job_report",
    "SELECTION_RULE",
    "TITLE",
    "best_restarts",
    "claim_results",
    "selection_rows",
    "settings_text",
    "stage_hours",
    "table2_methods",
    "training_compute",
    "transfer_curve",
    "write",
    "_Context",
    "_compute_rows",
    "_one_day",
    "_selected_and_pid",
    "BROWSERS",
    "browser",
    "check_in_browser",
]
