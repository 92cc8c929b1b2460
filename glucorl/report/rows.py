"""Per-rollout results of the evaluation stages: :class:`Rows` and their readers."""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from glucorl import experiments as ex
from glucorl.evaluation import ROLLOUT_COLUMNS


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
