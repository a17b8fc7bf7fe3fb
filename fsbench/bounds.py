"""Numeric options with documented ranges: one check for the options of every built-in model and
profile (docs/protocols.md and docs/forecasters.md list the ranges).

A value outside its range, a boolean, a string or a NaN is a :class:`~fsbench.errors.ConfigError`
saying the range, raised while the configuration is read, before anything is allocated from it.
"""

from __future__ import annotations

import math
from typing import Any

from fsbench.errors import ConfigError


def _say(what: str, kind: str, lo: float, hi: float, lo_open: bool, hi_open: bool, hint: str, value: Any) -> str:
    interval = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    return f"{what} must be {kind} in {interval}{f' ({hint})' if hint else ''}, got {value!r}"


def integer(value: Any, what: str, lo: int, hi: int, hint: str = "") -> int:
    """``value`` when it is an integer (not a bool) in [lo, hi], else ConfigError."""
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ConfigError(_say(what, "an integer", lo, hi, False, False, hint, value))
    return int(value)


def number(value: Any, what: str, lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False,
           hint: str = "") -> float:
    """``value`` as a float when it is a number (not a bool, not NaN) in the interval from ``lo``
    to ``hi`` (open at an end with ``lo_open`` / ``hi_open``), else ConfigError."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and not (
        isinstance(value, float) and math.isnan(value))
    if ok:
        v = float(value) if abs(value) < 1e308 else math.copysign(math.inf, value)
        ok = (lo < v if lo_open else lo <= v) and (v < hi if hi_open else v <= hi)
    if not ok:
        raise ConfigError(_say(what, "a number", lo, hi, lo_open, hi_open, hint, value))
    return float(value)
