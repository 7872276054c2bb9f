"""Start Warp without its driver warning on a machine that has no GPU.

On a laptop without an NVIDIA driver, ``wp.init()`` prints "Warp CUDA warning: Could not find
or load the NVIDIA CUDA driver" from native code, straight to file descriptor 2, whatever
``wp.config.log_level`` says (Warp 1.19 has no ``wp.config.quiet``: setting it is a no-op).
CPU is a first-class device here, so that line is noise: the commands already say which
device they run on, and asking for ``cuda`` without one still fails with Warp's own error.
Everything else native init prints is passed on unchanged. The Python API
(:func:`warp_metaboly.simulate.simulate`, :func:`warp_metaboly.batch.make_batch`) starts Warp
here too, with the caller's log level left as it is.

:class:`compile_notice` says so while Warp compiles the kernels on a machine's first run.
"""
from __future__ import annotations

import logging
import os
import re
import sys
import tempfile
import threading

from .config import DEVICE_PATTERN

#: the native lines dropped (exact text, Warp 1.19); any other output is re-emitted
DROPPED = ("Warp CUDA warning: Could not find or load the NVIDIA CUDA driver. "
           "GPU execution will not be available.",)


def init_warp(quiet: bool = True):
    """``wp.init()`` (idempotent) with :data:`DROPPED` filtered from its native stderr."""
    import warp as wp      # Warp loads when it is started, not when this module is imported
    if quiet:
        wp.config.log_level = logging.WARNING   # no banner, no per-module load lines
    from warp._src import context      # as above
    if getattr(context, "runtime", None) is not None:
        return wp
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:             # no fd 2 (a detached process): nothing to filter
        wp.init()
        return wp
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            text = tmp.read().decode(errors="replace")
    kept = [ln for ln in text.splitlines() if ln.strip() not in DROPPED]
    if any(ln.strip() for ln in kept):
        print("\n".join(kept), file=sys.stderr, flush=True)
    return wp


def resolve_device(device: str | None) -> str:
    """``None``/"auto" → "cuda:0" when Warp sees a GPU, else "cpu"; "cpu", "cuda" and "cuda:N"
    are checked against this machine before anything is computed (ValueError naming what
    there is), instead of Warp's RuntimeError from deep inside the first allocation."""
    wp = init_warp(quiet=False)     # the caller's Warp settings stay as they are
    if device in (None, "auto"):
        return "cuda:0" if wp.is_cuda_available() else "cpu"
    n = wp.get_cuda_device_count() if wp.is_cuda_available() else 0
    have = ["cpu"] + [f"cuda:{k}" for k in range(n)]
    if not re.fullmatch(DEVICE_PATTERN, device):
        why = "not a device name ('cpu', 'cuda' or 'cuda:N')"
    elif device == "cpu" or (n > 0 and (device == "cuda" or int(device[5:]) < n)):
        return device
    else:
        why = "no CUDA device here" if n == 0 else f"this machine has {n} CUDA device(s)"
    raise ValueError(f"device = {device!r}: {why}; allowed here: {', '.join(have)}")


_DEVICE_LOCKS: dict[str, threading.RLock] = {}
_DEVICE_LOCKS_GUARD = threading.Lock()


def device_lock(device: str | None) -> threading.RLock:
    """The process's lock of one Warp device ("cpu", "cuda:0", …; None is Warp's default).

    Warp's graph capture is per device, not per thread: while one thread captures a solver
    step, every launch, fill or copy on that device from any other thread goes into its
    graph (the CPU's recorder; a CUDA stream capture takes in whatever is enqueued on the
    captured stream). Two ``simulate`` calls on threads of one process — a Dask worker
    with several threads, a thread pool in a notebook — then fail ("CPU graph replay
    failed", "Graph capture already in progress") or, worse, give other numbers without an
    error (both seen on this CPU, Warp 1.19, in 5 of 5 tries of two 2-cell runs). So
    :func:`warp_metaboly.simulate.simulate` holds this lock for its whole run: runs on one
    device take turns, runs on different devices do not wait for each other. Re-entrant:
    a nested call in the same thread does not deadlock."""
    key = str(init_warp(quiet=False).get_device(device))
    with _DEVICE_LOCKS_GUARD:
        lock = _DEVICE_LOCKS.get(key)
        if lock is None:
            lock = _DEVICE_LOCKS[key] = threading.RLock()
    return lock


class compile_notice:
    """A context manager that says, once, on stderr ``"compiling kernels for <device>, once
    per machine (Warp caches them in <dir>) …"`` as soon as Warp starts building a module
    during the block: a first run on a machine spends its first seconds to a minute there
    (≈ 35 s for the demo on a 2-core CPU) and would otherwise print nothing. The sign is a
    new entry in Warp's kernel cache directory (Warp builds each module into it), polled
    every ``poll`` seconds from a daemon thread; Warp's compilers run in native code without
    the interpreter lock, so the thread speaks while they work. A run whose kernels are
    cached adds nothing to the cache and prints nothing. ``cache_dir``: the directory to
    watch (default: Warp's ``kernel_cache_dir``); ``stream``: where to say it (stderr).
    ``printed`` tells afterwards whether it spoke."""

    def __init__(self, device: str, cache_dir: str | None = None, poll: float = 0.25,
                 stream=None):
        self.device, self.poll = device, poll
        self.cache_dir, self.stream = cache_dir, stream
        self.printed = False
        self._stop = threading.Event()
        self._thread = None

    def _entries(self) -> set:
        try:
            return set(os.listdir(self.cache_dir))
        except OSError:
            return set()

    def __enter__(self):
        if self.cache_dir is None:
            self.cache_dir = init_warp(quiet=False).config.kernel_cache_dir
        if not self.cache_dir:
            return self
        before = self._entries()

        def watch():
            while not self._stop.wait(self.poll):
                if self._entries() - before:
                    print(f"compiling kernels for {self.device}, once per machine (Warp "
                          f"caches them in {self.cache_dir}) …",
                          file=self.stream or sys.stderr, flush=True)
                    self.printed = True
                    return
        self._thread = threading.Thread(target=watch, name="compile-notice", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop watching (idempotent)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join()

    def __exit__(self, *exc) -> None:
        self.stop()
