"""The generator (:func:`sample`): draws (glucorl.cohort.fitting) screened
(glucorl.cohort.screening) in rounds, from one generator seeded by ``seed``, until ``n``
are accepted; the result is a function of (group, n, seed) alone, and its CSV text is
byte-identical for the same call."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from glucorl import patients as patient_table
from glucorl.cohort.fitting import complete, draw
from glucorl.cohort.screening import screen
from glucorl.cohort.table import CohortError, patient_row, patients_csv

_DRAW_STREAM, _SIM_STREAM = 0xC0407, 0xC0408


@dataclass
class Sample:
    """What :func:`sample` drew: the accepted patients' rows and CSV text, and the count of
    draws screened and why those rejected were."""

    group: str
    seed: int
    rows: list[dict[str, object]]
    text: str
    drawn: int                       #: draws screened until ``n`` were accepted
    rejected: list[str] = field(default_factory=list)   #: the reason of each rejected draw

    def reject_counts(self) -> dict[str, int]:
        """Rejected draws by kind: basal state, range, simulated day."""
        kinds = {"basal state": 0, "range": 0, "simulated day": 0}
        for r in self.rejected:
            kinds["basal state" if r.startswith("no basal state") else
                  "simulated day" if r.startswith("BG ") else "range"] += 1
        return kinds


def sample(group: str, n: int, seed: int, max_draws: int | None = None) -> Sample:
    """``n`` new patients of ``group`` (named ``group#s0001`` …), drawn and screened in rounds
    (see the module docstring); the same (group, n, seed) gives the same :class:`Sample`.
    CohortError after ``max_draws`` (default 50·n + 100) draws with fewer accepted."""
    if group not in patient_table.GROUPS:
        raise CohortError(f"unknown group {group!r}; valid: {', '.join(patient_table.GROUPS)}")
    if not (isinstance(n, int) and n >= 1):
        raise CohortError(f"n must be an integer >= 1 (got {n!r})")
    max_draws = 50 * n + 100 if max_draws is None else max_draws
    rng = np.random.default_rng([int(seed), _DRAW_STREAM])
    sim_rng = np.random.default_rng([int(seed), _SIM_STREAM])
    accepted: list[dict[str, float]] = []
    rejected: list[str] = []
    drawn = 0
    while len(accepted) < n:
        if drawn >= max_draws:
            raise CohortError(f"only {len(accepted)} of {n} {group} draws accepted in {drawn} "
                              "draws")
        k = min(max_draws - drawn, math.ceil(1.25 * (n - len(accepted))) + 4)
        cands = draw(group, rng, k)
        seeds = sim_rng.integers(0, 2**31 - 1, size=k)
        for c, why in zip(cands, screen(cands, group, seeds)):
            if len(accepted) == n:
                break
            drawn += 1
            if why:
                rejected.append(why)
            else:
                accepted.append(c)
    rows = [patient_row(f"{group}#s{i + 1:04d}", complete(c), group, i + 1)
            for i, c in enumerate(accepted)]
    return Sample(group, int(seed), rows, patients_csv(rows), drawn, rejected)
