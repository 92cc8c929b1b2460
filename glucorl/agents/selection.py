"""Model selection (protocol §6): which epoch of a run, and which restart of a patient, is tested.

Drop epochs whose validation episode terminated early or had minimum BG < 30 mg/dL; among
the rest, the lowest validation risk wins. Across restarts, the best restart by the same
rule. Where every epoch of every restart was dropped, the authors' rule (``get_best_itr`` of
MLD3/RL4BG) picks among all of them, and the rule's text says so: keep the epochs with the
longest validation runs (``val_steps``); of those, the ones with min BG >= 30 mg/dL, or, if
none reaches 30, >= 0.9 × the best min BG among them; of those, the highest mean reward per
step (``val_reward``); the first such epoch wins a tie.

The safety screen (:class:`Screening`, on where ``TrainConfig.screen_rollouts`` > 0; a
departure from the authors' rule) tests the rule's candidates in order on rollouts of their
run's screening seeds and takes the first with no failure and lowest BG >= 30 mg/dL; a
patient none of whose candidates passes is marked unsafe, never shipped silently.

Records written before ``val_steps`` and ``val_reward`` were kept count a run that did not
terminate as longer than any that did (its full length) and −``val_risk`` as its reward
(the reward per step of a run that did not terminate, but for a constant).
"""

from __future__ import annotations

import math
from typing import Any

MIN_BG_SELECT = 30.0  # mg/dL
FALLBACK_MIN_BG_SHARE = 0.9  # of the best min BG, where none reaches MIN_BG_SELECT
RULE = "lowest validation risk among epochs without termination and min BG >= 30"
FALLBACK = (
    "no epoch passed the filter (terminated or min BG < 30); the authors' rule used: "
    "longest validation runs, then min BG >= 30 (else >= 0.9 x the best), then the "
    "highest mean reward"
)


def select_epoch(records: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The selected epoch's record of one run (None if every epoch was dropped)."""
    ok = [r for r in records if not r["val_terminated"] and r["val_min_bg"] >= MIN_BG_SELECT]
    return min(ok, key=lambda r: r["val_risk"]) if ok else None


def _steps(r: dict[str, Any]) -> float:
    """Mean control steps of the epoch's validation runs (see the module docstring)."""
    if "val_steps" in r:
        return r["val_steps"]
    return 0.0 if r["val_terminated"] else math.inf


def _reward(r: dict[str, Any]) -> float:
    """Mean reward per step of the epoch's validation runs (see the module docstring)."""
    return r["val_reward"] if "val_reward" in r else -r["val_risk"]


def fallback_epoch(records: list[dict[str, Any]]) -> dict[str, Any]:
    """The authors' pick (``get_best_itr``) among ``records`` (not empty)."""
    longest = max(_steps(r) for r in records)
    keep = [r for r in records if _steps(r) == longest]
    best_min_bg = max(r["val_min_bg"] for r in keep)
    floor = MIN_BG_SELECT if best_min_bg >= MIN_BG_SELECT else FALLBACK_MIN_BG_SHARE * best_min_bg
    return max((r for r in keep if r["val_min_bg"] >= floor), key=_reward)


def select_restart(best: list[dict[str, Any] | None]) -> int | None:
    """Index of the best restart by the same rule applied to each restart's selected epoch."""
    cands = [(r["val_risk"], i) for i, r in enumerate(best) if r is not None]
    return min(cands)[1] if cands else None


def candidates(records: list[list[dict[str, Any]]]) -> tuple[list[tuple[int, dict[str, Any]]], str]:
    """Every (restart, epoch record) of a patient's restarts in the rule's order, and the
    rule: the epochs that pass the filter by validation risk (a tie: the lower restart, then
    the earlier epoch), so the first is the pick of :func:`select_restart` and
    :func:`select_epoch`; where none passes, all epochs in the authors' order (their pick,
    then their pick among the rest, and so on)."""
    ok = [
        (k, r)
        for k, rs in enumerate(records)
        for r in rs
        if not r["val_terminated"] and r["val_min_bg"] >= MIN_BG_SELECT
    ]
    if ok:
        return sorted(ok, key=lambda kr: (kr[1]["val_risk"], kr[0], kr[1]["epoch"])), RULE
    pooled = [(k, r) for k, rs in enumerate(records) for r in rs]
    order = []
    while pooled:
        rec = fallback_epoch([r for _, r in pooled])
        order.append(pooled.pop(next(j for j, (_, r) in enumerate(pooled) if r is rec)))
    return order, FALLBACK


def select(records: list[list[dict[str, Any]]]) -> tuple[int, dict[str, Any], str]:
    """(restart, epoch record, rule) for a patient's restarts' records: the first of
    :func:`candidates`."""
    order, rule = candidates(records)
    if not order:
        raise ValueError("no epoch record to select from")
    k, rec = order[0]
    return k, rec, rule


# ------------------------------------------------------------------------- the screen
#: the screen's size (rollouts, days) where one is reported beside a rule that had none (the
#: paper preset's model-selection study): the laptop preset's
STUDY_SCREEN = (100, 2.0)
#: candidates screened at most per patient (in the rule's order); none passing: unsafe
SCREEN_MAX = 64
#: candidates per screening batch (one simulator batch of the evaluator)
SCREEN_CHUNK = 8


def passes_screen(fig: dict[str, Any]) -> bool:
    """A candidate's screen (``agents.evaluate.screen``'s figures) passes: no rollout failed
    (BG < 5 mg/dL) and the lowest BG over all of them is >= 30 mg/dL."""
    return fig["failures"] == 0 and fig["min_bg"] >= MIN_BG_SELECT


def screen_rule(rollouts: int, days: float) -> str:
    return (
        f"the first of the rule's candidates whose safety screen passes: {rollouts} rollouts of "
        f"{days:g} days on its run's screening seeds, none failing (BG < 5 mg/dL) and the lowest "
        f"BG >= {MIN_BG_SELECT:g} mg/dL (a departure from the authors' rule)"
    )


class Screening:
    """The safety screen of one patient's candidates, a chunk at a time (a departure from the
    authors' rule, ``TrainConfig.screen_rollouts`` > 0): candidates are screened in the rule's
    order until one passes or :data:`SCREEN_MAX` have failed. The pick is the first that
    passes; where none does, the rule's own first candidate, marked unsafe (never shipped
    silently: ``safe`` is False in selection.json, the summaries, the report and the table)."""

    def __init__(self, records: list[list[dict[str, Any]]], rollouts: int, days: float):
        self.order, self.base_rule = candidates(records)
        self.order = self.order[:SCREEN_MAX]
        self.rollouts, self.days = rollouts, days
        self.screened: list[dict[str, Any]] = []  #: per screened candidate: restart, epoch, figures, passed

    def next_chunk(self) -> list[tuple[int, dict[str, Any]]]:
        """The next candidates to screen (none once the screen is decided)."""
        if self.done:
            return []
        n = len(self.screened)
        return self.order[n : n + SCREEN_CHUNK]

    def add(self, figures: list[dict[str, Any]]) -> None:
        """The screen's figures of the first candidates :meth:`next_chunk` gave, in its order
        (all of them, or a first few: those screened before, ``known``)."""
        chunk = self.next_chunk()
        if len(figures) > len(chunk):
            raise ValueError(f"{len(figures)} screen figures for {len(chunk)} candidates")
        for (k, rec), fig in zip(chunk, figures):
            self.screened.append(
                {
                    "restart": k,
                    "epoch": rec["epoch"],
                    "val_risk": rec["val_risk"],
                    **fig,
                    "passed": passes_screen(fig),
                }
            )
            if self.screened[-1]["passed"]:
                break  # the rest of the chunk is not the pick: not recorded as screened

    def add_known(self, known: dict[tuple[int, int], dict[str, Any]]) -> None:
        """Take the figures of candidates screened before (``{(restart, epoch): figures}``) as
        far as they reach in the rule's order."""
        while not self.done:
            fig = known.get(self._key(self.order[len(self.screened)]))
            if fig is None:
                return
            self.add([fig])

    @staticmethod
    def _key(candidate: tuple[int, dict[str, Any]]) -> tuple[int, int]:
        return candidate[0], candidate[1]["epoch"]

    def figures(self) -> dict[tuple[int, int], dict[str, Any]]:
        """{(restart, epoch): the screen's figures} of every screened candidate."""
        keep = ("rollouts", "days", "failures", "min_bg", "seconds")
        return {(s["restart"], s["epoch"]): {k: s[k] for k in keep} for s in self.screened}

    @property
    def done(self) -> bool:
        return any(s["passed"] for s in self.screened) or len(self.screened) >= len(self.order)

    @property
    def safe(self) -> bool:
        return any(s["passed"] for s in self.screened)

    def pick(self) -> tuple[int, dict[str, Any], str]:
        """(restart, epoch record, rule) once :attr:`done`."""
        if not self.done:
            raise RuntimeError("the screen is not decided yet")
        if self.safe:
            i = next(i for i, s in enumerate(self.screened) if s["passed"])
            k, rec = self.order[i]
            return k, rec, f"{self.base_rule}; {screen_rule(self.rollouts, self.days)}"
        k, rec = self.order[0]
        return (
            k,
            rec,
            (
                f"{self.base_rule}; UNSAFE: none of the {len(self.screened)} candidates passed the "
                f"safety screen ({self.rollouts} rollouts of {self.days:g} days, no failure and "
                f"lowest BG >= {MIN_BG_SELECT:g} mg/dL): the rule's first candidate is tested"
            ),
        )

    def to_dict(self) -> dict[str, Any]:
        """selection.json's ``screen``: its size, every screened candidate, whether one passed."""
        return {
            "rollouts": self.rollouts,
            "days": self.days,
            "safe": self.safe,
            "seconds": round(sum(s["seconds"] for s in self.screened), 3),
            "candidates": self.screened,
        }


def comparison(records: list[dict[str, Any]]) -> dict[str, Any]:
    """protocol §7: the epoch three selection rules pick, with its test figures where measured."""
    if not records:
        return {}
    keys = ("epoch", "val_risk", "val_min_bg", "test_risk", "test_fail_rate")
    pick = {
        "last_epoch": records[-1],
        "lowest_risk": min(records, key=lambda r: r["val_risk"]),
        "lowest_risk_min_bg_30": select_epoch(records),
    }
    return {k: ({f: r.get(f) for f in keys} if r else None) for k, r in pick.items()}
