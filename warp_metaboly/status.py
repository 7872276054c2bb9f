"""The status of a cell's step, one enum for Python and the kernels alike.

A store's ``status`` arrays hold these values per cell and output time (run stores) or per
point (sweep stores); −1 marks what was not computed. RECOVERED is a step that failed at
first and converged as sub-steps (or, in float32, in float64); FAILED a step that failed
every recovery level, after which the cell stays frozen at its last good state.
"""
from __future__ import annotations

import enum

import warp as wp


class Status(enum.IntEnum):
    NOT_COMPUTED = -1
    RUNNING = 0
    CONVERGED = 1
    MAX_ITER = 2
    LINESEARCH_FAILED = 3
    NONFINITE = 4
    RECOVERED = 5
    FAILED = 6
    PENETRATED = 7


#: the name of each status value, as the CLI prints it
STATUS_NAMES = {int(s): s.name.lower() if s is not Status.NOT_COMPUTED else "not computed"
                for s in Status}

# the same values as Warp constants, for kernels (a kernel reads a module-level constant)
ST_RUNNING = wp.constant(int(Status.RUNNING))
ST_CONVERGED = wp.constant(int(Status.CONVERGED))
ST_MAX_ITER = wp.constant(int(Status.MAX_ITER))
ST_LINESEARCH_FAILED = wp.constant(int(Status.LINESEARCH_FAILED))
ST_NONFINITE = wp.constant(int(Status.NONFINITE))
ST_PENETRATED = wp.constant(int(Status.PENETRATED))
