"""The exit codes of the ``warp-metaboly`` commands, one per kind of failure a user meets.

Every failure a user can cause or meet ends in one or two lines on stderr naming the file,
field or resource and what to do, and in one of these codes (the README's table lists them):

====================  ====  ==============================================================
name                  code  meaning
====================  ====  ==============================================================
OK                    0     done; every cell or point computed
BAD_INPUT             2     a config, flag or argument is wrong (the message names it);
                            nothing was computed or written
STORE                 3     a store is missing, locked, corrupt, of another config or
                            version, or not this package's; it was left as it was
RESOURCES             4     the run does not fit (memory, disk, time) or a resource (a
                            Dask scheduler, a device) is unreachable
CELLS_FAILED          5     the run finished but some cells or points failed (their status
                            is in the store)
INTERRUPTED           130   stopped by Ctrl-C; the store is resumable with ``--resume``
====================  ====  ==============================================================
"""
from __future__ import annotations

import enum


class ExitCode(enum.IntEnum):
    OK = 0
    BAD_INPUT = 2
    STORE = 3
    RESOURCES = 4
    CELLS_FAILED = 5
    INTERRUPTED = 130


class UserFacingError(Exception):
    """An error whose message is for the user as it stands (no traceback) and whose exit
    code says what kind of failure it is."""

    code: ExitCode = ExitCode.BAD_INPUT

    def __init__(self, message: str, code: ExitCode | None = None):
        super().__init__(message)
        if code is not None:
            self.code = code
