"""Environment switches for measuring implementation variants side by side.

Every switch reads the same way: unset or empty means the default; any other value must be
one of the allowed ones, else a ValueError names the variable and the allowed values (read
when a solver or batch is built, before any compute). The switches change how work is laid
out or scheduled, never the physics; tests/test_layout.py and tests/test_solver.py check
that each variant gives the same numbers.
"""
from __future__ import annotations

import os

SWITCHES = {
    "WARP_METABOLY_BAND": ("block",),
    "WARP_METABOLY_LAYOUT": ("cell", "row"),
    "WARP_METABOLY_LOOP": ("host", "device", "graph"),
    "WARP_METABOLY_CHECK": ("segment", "step"),
    "WARP_METABOLY_FACTOR": ("thread", "block"),
    "WARP_METABOLY_HESS": ("point", "block"),
}


def env_choice(name: str) -> str | None:
    """The value of switch ``name``, or None when unset or empty (the caller's default)."""
    allowed = SWITCHES[name]
    v = os.environ.get(name, "")
    if v == "":
        return None
    if v not in allowed:
        raise ValueError(f"{name}={v!r}: allowed {' or '.join(repr(a) for a in allowed)} "
                         "(or unset for the default)")
    return v
