"""Model selection (SPEC §6): which epoch of a run, and which restart of a patient, is tested.

Drop epochs whose validation episode terminated early or had minimum BG < 30 mg/dL; among
the rest, the lowest validation risk wins. Across restarts, the best restart by the same
rule. Where every epoch of every restart was dropped, the authors' rule (``get_best_itr`` of
MLD3/RL4BG) picks among all of them, and the rule's text says so: keep the epochs with the
longest validation runs (``val_steps``); of those, the ones with min BG >= 30 mg/dL, or, if
none reaches 30, >= 0.9 × the best min BG among them; of those, the highest mean reward per
step (``val_reward``); the first such epoch wins a tie.

Records written before ``val_steps`` and ``val_reward`` were kept count a run that did not
terminate as longer than any that did (its full length) and −``val_risk`` as its reward
(the reward per step of a run that did not terminate, but for a constant).
"""
from __future__ import annotations

import math
from typing import Any

MIN_BG_SELECT = 30.0          # mg/dL
FALLBACK_MIN_BG_SHARE = 0.9   # of the best min BG, where none reaches MIN_BG_SELECT
RULE = "lowest validation risk among epochs without termination and min BG >= 30"
FALLBACK = ("no epoch passed the filter (terminated or min BG < 30); the authors' rule used: "
            "longest validation runs, then min BG >= 30 (else >= 0.9 x the best), then the "
            "highest mean reward")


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


def select(records: list[list[dict[str, Any]]]) -> tuple[int, dict[str, Any], str]:
    """(restart, epoch record, rule) for a patient's restarts' records."""
    i = select_restart([select_epoch(rs) for rs in records])
    if i is None:
        pooled = [(k, rec) for k, rs in enumerate(records) for rec in rs]
        rec = fallback_epoch([rec for _, rec in pooled])
        return next(k for k, r in pooled if r is rec), rec, FALLBACK
    return i, select_epoch(records[i]), RULE


def comparison(records: list[dict[str, Any]]) -> dict[str, Any]:
    """SPEC §7: the epoch three selection rules pick, with its test figures where measured."""
    if not records:
        return {}
    keys = ("epoch", "val_risk", "val_min_bg", "test_risk", "test_fail_rate")
    pick = {"last_epoch": records[-1], "lowest_risk": min(records, key=lambda r: r["val_risk"]),
            "lowest_risk_min_bg_30": select_epoch(records)}
    return {k: ({f: r.get(f) for f in keys} if r else None) for k, r in pick.items()}
