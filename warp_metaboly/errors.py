"""The errors of bad input, and the range checks that raise them.

Every check names the field, the value and the allowed range (``ConfigError``, a
``ValueError``), before any compute; the CLI reports it with exit code 2 (``BAD_INPUT``). A
store that cannot be resumed with the config or spec given raises :class:`ResumeError` (a run)
or :class:`SweepSpecError` (a sweep); the CLI reports those with exit code 3 (``STORE``).
"""
from __future__ import annotations

import math
from typing import Any


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type, or out of range."""

    def __init__(self, field_name: str, value: Any, allowed: str):
        self.field = field_name
        self.value = value
        self.allowed = allowed
        super().__init__(f"{field_name} = {value!r}: {allowed}")


def check_number(name: str, value: Any, lo: float | None = None, hi: float | None = None,
                  lo_open: bool = False, hi_open: bool = False, allow_inf: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(name, value, "must be a number")
    v = float(value)
    lo_s = "" if lo is None else (f"> {lo:g}" if lo_open else f">= {lo:g}")
    hi_s = "" if hi is None else (f"< {hi:g}" if hi_open else f"<= {hi:g}")
    rng = " and ".join(s for s in (lo_s, hi_s) if s)
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise ConfigError(name, value, "must be finite" + (f" and {rng}" if rng else ""))
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise ConfigError(name, value, f"must be {rng}")
    if hi is not None and (v > hi or (hi_open and v == hi)):
        raise ConfigError(name, value, f"must be {rng}")
    return v


def check_int(name: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(name, value, f"must be an integer in [{lo}, {hi}]")
    if not lo <= value <= hi:
        raise ConfigError(name, value, f"must be an integer in [{lo}, {hi}]")
    return value


class ResumeError(ValueError):
    """A store cannot be resumed with this configuration."""


class SweepSpecError(ValueError):
    """A store cannot be resumed with this spec (or by this version)."""
