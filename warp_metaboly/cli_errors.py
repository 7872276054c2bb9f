"""Failures as messages: where the commands' exceptions become one or two lines on stderr
and an exit code (:class:`~warp_metaboly.exitcodes.ExitCode`), instead of a traceback.

:func:`run_command` runs a parsed command and translates what it raises (:func:`translate`):
a :class:`~warp_metaboly.exitcodes.UserFacingError` as it stands; a config problem
(``ConfigError``) as BAD_INPUT; a store that is locked, of another config or version, not
this package's, or whose metadata is corrupt (the file named) as STORE; a full disk, an
exhausted memory or an unreachable Dask scheduler as RESOURCES; Ctrl-C as INTERRUPTED with
the store to resume. An exception it does not know keeps its traceback: that is a bug to
report, not a user's mistake.

The checks that stop a command before it writes anything live here too: :func:`check_out`
(the output's parent exists and is writable), :func:`probe_scheduler` (a Dask scheduler
answers) and :func:`skeleton` (a store whose creation stopped before any result).
"""
from __future__ import annotations

import errno
import json
import os
import socket
import sys
from urllib.parse import urlsplit

import numpy as np

from .errors import ConfigError, ResumeError, SweepSpecError
from .exitcodes import ExitCode, UserFacingError
from .store_layout import NOT_COMPUTED, STORE_FORMAT

PROG = "warp-metaboly"


def _command(args) -> str:
    parts = [getattr(args, "command", None) or "", getattr(args, "bench", None) or ""]
    return " ".join(p for p in parts if p)


def _store_of(args) -> str | None:
    """The store a command writes or reads (``--out`` of run and sweep, the argument of
    plot and check)."""
    if getattr(args, "command", None) in ("run", "sweep"):
        return getattr(args, "out", None)
    return getattr(args, "store", None)


def bad_metadata(store: str) -> str | None:
    """The first ``zarr.json`` under ``store`` that is not valid JSON (None: all are)."""
    for dirpath, dirnames, filenames in os.walk(store):
        dirnames.sort()
        if "zarr.json" in filenames:
            p = os.path.join(dirpath, "zarr.json")
            try:
                with open(p, "rb") as f:
                    json.loads(f.read().decode("utf-8"))
            except (ValueError, OSError):
                return p
    return None


def _resume_hint(store: str | None) -> str:
    if store and os.path.isdir(store):
        return f"{store} is resumable: run the same command with --resume"
    return "nothing was written"


def translate(e: BaseException, args) -> tuple[str, ExitCode] | None:
    """(message, exit code) for an exception a user can cause or meet; None for the others
    (they keep their traceback)."""
    store = _store_of(args)
    if isinstance(e, UserFacingError):
        return str(e), e.code
    if isinstance(e, KeyboardInterrupt):
        return f"interrupted; {_resume_hint(store)}", ExitCode.INTERRUPTED
    if isinstance(e, BrokenPipeError):           # `… | head`: the reader went away
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return (f"stopped: its output pipe was closed; {_resume_hint(store)}",
                ExitCode.INTERRUPTED)
    if isinstance(e, ConfigError):
        return str(e), ExitCode.BAD_INPUT
    if isinstance(e, (ResumeError, SweepSpecError)):
        return str(e), ExitCode.STORE
    if isinstance(e, json.JSONDecodeError) or (
            isinstance(e, UnicodeDecodeError) and store and os.path.isdir(store)):
        bad = bad_metadata(store) if store and os.path.isdir(store) else None
        if bad:
            return (f"{bad} is corrupt ({e}); the store cannot be read. Restore it from a "
                    f"copy, or make it anew with --overwrite", ExitCode.STORE)
        return None
    if isinstance(e, MemoryError):
        return (f"out of memory ({e or 'an allocation failed'}); use fewer cells at once (a "
                f"sweep, a smaller --batch-size, a larger numerics.output_every); "
                f"{_resume_hint(store)}", ExitCode.RESOURCES)
    if isinstance(e, OSError):
        return _os_error(e, args, store)
    return None


def _os_error(e: OSError, args, store: str | None) -> tuple[str, ExitCode] | None:
    name = e.filename or store or ""
    if e.errno in (errno.ENOSPC, errno.EDQUOT):
        then = (f"then run the same command with --resume ({store} is resumable)"
                if store and os.path.isdir(store) else "then run it again")
        return (f"no space left on the device writing {name}: free some space, {then}",
                ExitCode.RESOURCES)
    if getattr(args, "scheduler", None) and (isinstance(e, (ConnectionError, TimeoutError))
                                             or type(e).__name__ == "CommClosedError"):
        return (f"the Dask scheduler {args.scheduler} stopped answering ({e}); "
                f"{_resume_hint(store)}", ExitCode.RESOURCES)
    if e.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return (f"cannot write {name}: {e.strerror} (a read-only file system or directory); "
                f"choose a writable --out", ExitCode.BAD_INPUT)
    if e.errno == errno.ENOENT:
        return f"{name}: no such file or directory", ExitCode.BAD_INPUT
    if e.errno in (errno.EEXIST, errno.ENOTDIR):
        return (f"{name}: a file is in the way of a directory there; choose another --out",
                ExitCode.BAD_INPUT)
    if e.errno is not None:
        return f"{name}: {e.strerror}", ExitCode.STORE
    # raised with a message of its own ("no zarr store at …"): the store is the problem
    return str(e), ExitCode.STORE


def from_value_error(e: ValueError, store: str | None, args=None) -> BaseException:
    """What a command raises for a ValueError of the store layer or of its own argument
    checks: the exception itself when :func:`translate` knows it (a corrupt zarr.json),
    else a UserFacingError: STORE when the message names the store (not a store of this
    package, of the other layout), BAD_INPUT otherwise."""
    if args is not None and translate(e, args) is not None:
        return e
    code = ExitCode.STORE if store and os.fspath(store) in str(e) else ExitCode.BAD_INPUT
    return UserFacingError(str(e), code)


def run_command(args) -> int:
    """``args.func(args)`` with its failures translated (:func:`translate`)."""
    try:
        return int(args.func(args) or 0)
    except SystemExit:
        raise
    except BaseException as e:  # noqa: BLE001 - translated below, or raised again
        t = translate(e, args)
        if t is None:
            raise
        message, code = t
        cmd = _command(args)
        print(f"{PROG}{' ' + cmd if cmd else ''}: {message}", file=sys.stderr, flush=True)
        return int(code)


# ---------------------------------------------------------------------------------------
# checks before anything is written

def check_out(path: str, flag: str = "--out") -> None:
    """The output ``path`` can be made: its parent directory exists and is writable, and
    the path itself is not a file. Raises UserFacingError (BAD_INPUT)."""
    p = os.path.abspath(path)
    parent = os.path.dirname(p)
    if os.path.isfile(p):
        raise UserFacingError(f"{flag} {path}: is a file, not a store directory; choose "
                              f"another --out")
    if not os.path.isdir(parent):
        what = "is not a directory" if os.path.exists(parent) else "does not exist"
        raise UserFacingError(f"{flag} {path}: the directory {parent} {what}; create it "
                              f"first (mkdir -p) or choose another --out")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UserFacingError(f"{flag} {path}: the directory {parent} is not writable; "
                              f"choose a writable --out")
    if os.path.isdir(p) and not os.access(p, os.W_OK | os.X_OK):
        raise UserFacingError(f"{flag} {path}: the store is not writable (read-only); "
                              f"choose another --out or make it writable")


def probe_scheduler(address: str, timeout: float = 5.0) -> None:
    """A TCP connection to the Dask scheduler at ``address`` (``tcp://host:port``, or
    ``host:port``); raises UserFacingError (RESOURCES) when nothing answers. Other
    protocols (tls, ucx, inproc) are left to Dask."""
    a = address if "://" in address else f"tcp://{address}"
    u = urlsplit(a)
    if u.scheme != "tcp":
        return
    try:
        port = u.port or 8786
        host = u.hostname or "localhost"
    except ValueError:
        raise UserFacingError(f"--scheduler {address}: not an address (tcp://host:port)") \
            from None
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except OSError as e:
        reason = e.strerror or type(e).__name__
        raise UserFacingError(f"--scheduler {address}: no Dask scheduler answers there "
                              f"({reason}); start one (dask scheduler) or check the address; "
                              f"nothing was written", ExitCode.RESOURCES) from None


def nothing_computed(store: str) -> bool:
    """Whether ``store`` holds no computed point or frame: a :func:`skeleton`, or a store
    whose status array says so everywhere."""
    if skeleton(store):
        return True
    if not os.path.isfile(os.path.join(store, "status", "zarr.json")):
        return False
    try:
        import zarr  # here, not at the top: the CLI starts without loading zarr
        st = np.asarray(zarr.open_array(os.path.join(store, "status"), mode="r")[...])
    except Exception:  # noqa: BLE001 - unreadable: not provably empty, so kept
        return False
    return bool(np.all(st == NOT_COMPUTED))


def skeleton(store: str) -> bool:
    """Whether ``store`` is this package's store whose creation stopped before its status
    array (written last at creation): no point or frame was ever computed in it, so making
    it anew loses nothing. An empty directory counts too."""
    if not os.path.isdir(store):
        return False
    entries = [f for f in os.listdir(store) if not f.startswith(".")]
    if not entries:
        return True
    meta = os.path.join(store, "zarr.json")
    try:
        with open(meta, "rb") as f:
            attrs = json.loads(f.read().decode("utf-8")).get("attributes", {})
    except (OSError, ValueError):
        return False
    if attrs.get("store_format") != STORE_FORMAT:
        return False
    return not os.path.isfile(os.path.join(store, "status", "zarr.json"))
