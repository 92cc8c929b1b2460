"""The generator (:func:`sample`): draws (glucorl.cohort.fitting) screened
(glucorl.cohort.screening) in rounds, from one generator seeded by ``seed``, until ``n``
are accepted; the result is a function of (group, n, seed, screen) alone, and its CSV texts
(the patients file and the record of the rejected draws) are byte-identical for the same
call."""

from __future__ import annotations

import csv
import io
import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from glucorl import patients as patient_table
from glucorl.cohort.fitting import complete, draw
from glucorl.cohort.screening import SCREENS, Failure, screen
from glucorl.cohort.table import CohortError, patient_row, patients_csv

_DRAW_STREAM, _SIM_STREAM = 0xC0407, 0xC0408
#: the columns of the record of rejected draws (:meth:`Sample.rejected_csv`)
REJECTED_COLUMNS = ("draw", "seed", "check", "quantity", "value", "bound", "reason")


@dataclass(frozen=True)
class Rejection:
    """A rejected draw of :func:`sample`: which one, and why (its :class:`Failure` s, all of
    one check: the screen stops at a draw's first failed check)."""

    draw: int  #: the draw's number in the generator's order (1, 2, …)
    seed: int  #: its simulator seed (the meals and CGM noise of its days)
    failures: tuple[Failure, ...]  #: what failed

    @property
    def check(self) -> str:
        """The failed check: steady state, range, basal-only day or ideal-BB day."""
        return self.failures[0].check

    @property
    def reason(self) -> str:
        """Every failure's sentence, "; "-joined."""
        return "; ".join(f.text for f in self.failures)


@dataclass
class Sample:
    """What :func:`sample` drew: the accepted patients' rows and CSV text, the count of draws
    screened, and the rejected draws with why."""

    group: str
    seed: int
    rows: list[dict[str, object]]
    text: str
    drawn: int  #: draws screened until ``n`` were accepted
    rejected: list[Rejection] = field(default_factory=list)  #: the rejected draws, in order
    kept: list[int] = field(default_factory=list)  #: the draw number of each row (draw order)
    screen_rule: str = "basal"  #: the rule's name (glucorl.cohort.screening.SCREENS)

    def reject_counts(self) -> dict[str, Counter[str]]:
        """Rejected draws by check ("steady state", "range", the simulated day's), each by the
        quantity that failed (a draw failing several counts once per quantity)."""
        out: dict[str, Counter[str]] = {}
        for r in self.rejected:
            out.setdefault(r.check, Counter()).update(f.quantity for f in r.failures)
        return out

    def summary(self) -> str:
        """One line: drawn, kept, rejected by check and quantity."""
        parts = []
        for check, counts in self.reject_counts().items():
            total = sum(1 for r in self.rejected if r.check == check)
            each = ", ".join(f"{q} {c}" for q, c in sorted(counts.items()))
            parts.append(f"{total} {check} ({each})")
        rej = f"{len(self.rejected)} rejected" + (f": {'; '.join(parts)}" if parts else "")
        return f"{self.drawn} drawn, {len(self.rows)} kept, {rej}"

    def rejected_csv(self) -> str:
        """The record of the rejected draws (:data:`REJECTED_COLUMNS`), one line per draw:
        its number and seed, the check, the quantities, figures and bounds (";"-joined where
        several failed) and the reason; only the header where none was rejected."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(REJECTED_COLUMNS)
        for r in self.rejected:
            w.writerow(
                [
                    r.draw,
                    r.seed,
                    r.check,
                    ";".join(f.quantity for f in r.failures),
                    ";".join(f"{f.value:.6g}" for f in r.failures),
                    ";".join(f.bound for f in r.failures),
                    r.reason,
                ]
            )
        return buf.getvalue()


def sample(group: str, n: int, seed: int, max_draws: int | None = None, screen_rule: str = "basal") -> Sample:
    """``n`` new patients of ``group`` (named ``group#s0001`` …), drawn and screened in rounds
    (see the module docstring) by the rule ``screen_rule`` (a name of
    glucorl.cohort.screening.SCREENS: "basal", controller-free, or "ideal-bb", the screen
    before issue 37); the same (group, n, seed, screen_rule) gives the same :class:`Sample`.
    CohortError after ``max_draws`` (default 50·n + 100) draws with fewer accepted."""
    if group not in patient_table.GROUPS:
        raise CohortError(f"unknown group {group!r}; valid: {', '.join(patient_table.GROUPS)}")
    if not (isinstance(n, int) and n >= 1):
        raise CohortError(f"n must be an integer >= 1 (got {n!r})")
    if screen_rule not in SCREENS:
        raise CohortError(f"unknown screen {screen_rule!r}; valid: {', '.join(SCREENS)}")
    bounds = SCREENS[screen_rule]
    max_draws = 50 * n + 100 if max_draws is None else max_draws
    rng = np.random.default_rng([int(seed), _DRAW_STREAM])
    sim_rng = np.random.default_rng([int(seed), _SIM_STREAM])
    accepted: list[dict[str, float]] = []
    kept: list[int] = []
    rejected: list[Rejection] = []
    drawn = 0
    while len(accepted) < n:
        if drawn >= max_draws:
            raise CohortError(f"only {len(accepted)} of {n} {group} draws accepted in {drawn} draws")
        k = min(max_draws - drawn, math.ceil(1.25 * (n - len(accepted))) + 4)
        cands = draw(group, rng, k)
        seeds = sim_rng.integers(0, 2**31 - 1, size=k)
        for c, s, why in zip(cands, seeds, screen(cands, group, seeds, bounds)):
            if len(accepted) == n:
                break
            drawn += 1
            if why:
                rejected.append(Rejection(drawn, int(s), tuple(why)))
            else:
                accepted.append(c)
                kept.append(drawn)
    rows = [patient_row(f"{group}#s{i + 1:04d}", complete(c), group, i + 1) for i, c in enumerate(accepted)]
    return Sample(group, int(seed), rows, patients_csv(rows), drawn, rejected, kept, screen_rule)
