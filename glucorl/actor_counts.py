"""How many Ray actors a training job starts by default on a machine of ``cpus`` CPUs:
arithmetic only (no Ray, no torch), so that ``launch.py train --help`` can show the defaults
without loading them. ``workers.job.plan`` sizes a job with these."""

from __future__ import annotations


def default_collectors(cpus: float) -> int:
    """Collector actors per run group: 2, one per 8 CPUs on big machines, at most 8."""
    return max(2, min(8, int(cpus) // 8))


def default_evaluators(cpus: float) -> int:
    """Evaluator actors of the job's shared pool: one per 4 CPUs, at least 1."""
    return max(1, int(cpus) // 4)
