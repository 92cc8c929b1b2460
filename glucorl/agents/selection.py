"""Model selection (SPEC §6): which epoch of a run, and which restart of a patient, is tested.

Drop epochs whose validation episode terminated early or had minimum BG < 30 mg/dL; among
the rest, the lowest validation risk wins. Across restarts, the best restart by the same
rule. Where every epoch of every restart was dropped, the lowest validation risk is used,
and the rule's text says so.
"""
from __future__ import annotations

from typing import Any

MIN_BG_SELECT = 30.0  # mg/dL
RULE = "lowest validation risk among epochs without termination and min BG >= 30"
FALLBACK = "no epoch passed the filter (terminated or min BG < 30); lowest risk used"


def select_epoch(records: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The selected epoch's record of one run (None if every epoch was dropped)."""
    ok = [r for r in records if not r["val_terminated"] and r["val_min_bg"] >= MIN_BG_SELECT]
    return min(ok, key=lambda r: r["val_risk"]) if ok else None


def select_restart(best: list[dict[str, Any] | None]) -> int | None:
    """Index of the best restart by the same rule applied to each restart's selected epoch."""
    cands = [(r["val_risk"], i) for i, r in enumerate(best) if r is not None]
    return min(cands)[1] if cands else None


def select(records: list[list[dict[str, Any]]]) -> tuple[int, dict[str, Any], str]:
    """(restart, epoch record, rule) for a patient's restarts' records."""
    i = select_restart([select_epoch(rs) for rs in records])
    if i is None:
        i, rec = min(((k, rec) for k, rs in enumerate(records) for rec in rs),
                     key=lambda kr: kr[1]["val_risk"])
        return i, rec, FALLBACK
    return i, select_epoch(records[i]), RULE


def comparison(records: list[dict[str, Any]]) -> dict[str, Any]:
    """SPEC §7: the epoch three selection rules pick, with its test figures where measured."""
    if not records:
        return {}
    keys = ("epoch", "val_risk", "val_min_bg", "test_risk", "test_fail_rate")
    pick = {"last_epoch": records[-1], "lowest_risk": min(records, key=lambda r: r["val_risk"]),
            "lowest_risk_min_bg_30": select_epoch(records)}
    return {k: ({f: r.get(f) for f in keys} if r else None) for k, r in pick.items()}
