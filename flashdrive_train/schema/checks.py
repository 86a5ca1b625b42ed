"""The pieces a schema field is made of: ``setting`` (a field whose value comes from the YAML) and the
checks it may carry (ranges, choices), each returning None for a good value, else what was expected."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import field
from typing import Any

from omegaconf import MISSING


class ConfigError(ValueError):
    """A composed config that does not fit its schema; the message names every bad key."""


# A check returns None for a good value, else what was expected ("an int >= 1").
Check = Callable[[Any], str | None]


def setting(check: Check | None = None, *, entries: Check | None = None) -> Any:
    """A schema field: its type is the annotation, its value comes from the YAML (``???`` here);
    ``check`` applies to the value, ``entries`` to each value of a mapping (named by its key)."""
    return field(default=MISSING, metadata={"check": check, "entries": entries})


def is_interpolation(v: Any) -> bool:
    """A value still written as ``${…}``: checked where it resolves, not here."""
    return isinstance(v, str) and "${" in v


def is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def at_least(lo: float) -> Check:
    return lambda v: None if not is_number(v) or v >= lo else f">= {lo}"


def above(lo: float) -> Check:
    return lambda v: None if not is_number(v) or v > lo else f"> {lo}"


def between(lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False) -> Check:
    want = f"in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"

    def check(v: Any) -> str | None:
        if not is_number(v):
            return None
        low_ok = v > lo if lo_open else v >= lo
        high_ok = v < hi if hi_open else v <= hi
        return None if low_ok and high_ok else want

    return check


def one_of(*choices: Any) -> Check:
    names = ", ".join("null" if c is None else str(c) for c in choices)
    return lambda v: None if v in choices else f"one of {names}"


def each(check: Check) -> Check:
    def run(v: Any) -> str | None:
        bad = [x for x in v if check(x) is not None] if isinstance(v, list) else []
        return f"every item {check(bad[0])}" if bad else None

    return run


def ordered_pair(lo: int) -> Check:
    """``[lo, hi]`` with ``lo`` at least ``lo`` and ``lo <= hi`` (a range of lengths)."""

    def check(v: Any) -> str | None:
        ok = isinstance(v, list) and len(v) == 2 and all(is_number(x) for x in v)
        return None if ok and lo <= v[0] <= v[1] else f"[lo, hi] with {lo} <= lo <= hi"

    return check


def target(v: Any) -> str | None:
    """An entry of a group of Hydra ``_target_`` nodes (loggers, callbacks), instantiated as written."""
    ok = isinstance(v, Mapping) and isinstance(v.get("_target_"), str)
    return None if ok else "a mapping with a '_target_' class path"
