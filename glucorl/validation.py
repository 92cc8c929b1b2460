"""Checks of config values, shared by the typed configs (``EnvConfig``, ``NetConfig``,
``TrainConfig``): each refusal is one ``ValueError`` that names the field, the value given and
what is valid, raised when the config is built, before any file of a job is written."""

from __future__ import annotations

import math
from typing import Any


def is_int(v: Any, low: int) -> bool:
    """An integer (not a bool) >= ``low``."""
    return isinstance(v, int) and not isinstance(v, bool) and v >= low


def is_number(v: Any, low: float, *, open_low: bool = True) -> bool:
    """A finite number (not a bool) > ``low`` (>= with ``open_low=False``)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return False
    return v > low if open_low else v >= low


def check(obj: Any, rules: dict[str, tuple[bool, str]]) -> None:
    """``rules``: field -> (whether its value is valid, what is valid)."""
    for key, (ok, valid) in rules.items():
        if not ok:
            raise ValueError(f"invalid {key}={getattr(obj, key)!r}; valid: {valid}")


def ints(obj: Any, low: int, *keys: str) -> dict[str, tuple[bool, str]]:
    return {k: (is_int(getattr(obj, k), low), f"an integer >= {low}") for k in keys}


def positive(obj: Any, *keys: str) -> dict[str, tuple[bool, str]]:
    return {k: (is_number(getattr(obj, k), 0.0), "a number > 0") for k in keys}


def flags(obj: Any, *keys: str) -> dict[str, tuple[bool, str]]:
    return {k: (isinstance(getattr(obj, k), bool), "true or false") for k in keys}


def finite_float(text: str) -> float:
    """A CSV cell as a finite float; ValueError "'…' is not a number" / "'…' is not finite"
    (the wording every file check of glucorl puts after its line and column)."""
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"{text!r} is not finite")
    return value
