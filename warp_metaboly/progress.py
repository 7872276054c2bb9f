"""Progress of a long command (run, demo, sweep, plot): a tqdm bar on stderr when stderr is
a terminal; otherwise plain lines on stdout at every quarter, so that logs and tests stay
readable.

The remaining time is shown only once it means something: after :data:`ETA_MIN_FRACTION`
of the work *and* :data:`ETA_MIN_SECONDS` since the first report. The rate is measured from
the first report on, so the kernel compile and the preparation before it do not enter it.
No elapsed time is printed here: the command prints its one wall time at the end.
"""
from __future__ import annotations

import sys
import time

__all__ = ["ETA_MIN_FRACTION", "ETA_MIN_SECONDS", "Progress", "stderr_is_terminal"]

#: the share of the work done before an ETA is shown ...
ETA_MIN_FRACTION = 0.05
#: ... and the seconds of measured work: a rate over fewer steps is noise (the first steps
#: of a run include the host reads of the recovery checks)
ETA_MIN_SECONDS = 3.0


def stderr_is_terminal() -> bool:
    """True when stderr is a terminal (a bar is drawn there); False in a pipe or a log."""
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):        # closed or replaced stream
        return False


class Progress:
    """Reports ``update(done, total)`` as a bar (``bar=True``; default: when stderr is a
    terminal) or as a line ``"{label}: {unit} {done}/{total} ( 25 %)[, ETA 12 s]"`` on stdout
    at each ``every`` percent and at the end (none with ``plain=False``: a command whose
    stdout is its result, the paths ``plot`` writes). Callable as ``progress(done, total)``,
    the signature of :func:`warp_metaboly.simulate.simulate`'s ``on_progress``."""

    def __init__(self, label: str, unit: str = "step", every: int = 25,
                 bar: bool | None = None, extra=None, plain: bool = True):
        self.label, self.unit, self.every, self.plain = label, unit, every, plain
        self.use_bar = stderr_is_terminal() if bar is None else bar
        self.extra = extra          # callable () -> str appended to each line (e.g. failures)
        self._bar = None
        self._t0 = None
        self._d0 = 0
        self._last_pct = -1
        self._closed = False

    def eta(self, done: int, total: int, now: float | None = None) -> float | None:
        """Seconds left at the rate measured since the first report; None while too little
        has been measured (:data:`ETA_MIN_FRACTION`, :data:`ETA_MIN_SECONDS`)."""
        if self._t0 is None or total <= 0:
            return None
        now = time.perf_counter() if now is None else now
        el, new = now - self._t0, done - self._d0
        if new <= 0 or el < ETA_MIN_SECONDS or done < ETA_MIN_FRACTION * total:
            return None
        return el / new * (total - done)

    def __call__(self, done: int, total: int) -> None:
        self.update(done, total)

    def update(self, done: int, total: int) -> None:
        now = time.perf_counter()
        if self._t0 is None:
            self._t0, self._d0 = now, done
        eta = self.eta(done, total, now)
        extra = self.extra() if self.extra else ""
        if self.use_bar:
            self._update_bar(done, total, eta, extra)
            return
        if not self.plain:
            return
        pct = int(100 * done / total) if total else 100
        if pct // self.every == self._last_pct // self.every and done < total:
            return
        if done >= total and self._last_pct >= 100:
            return
        self._last_pct = pct
        line = f"{self.label}: {self.unit} {done}/{total} ({pct:3d} %)"
        if eta is not None and done < total:
            line += f", ETA {_fmt_s(eta)}"
        print(line + (f", {extra}" if extra else ""), flush=True)

    def _update_bar(self, done, total, eta, extra):
        if self._bar is None:
            from tqdm import tqdm
            # no tqdm rate or remaining time: the ETA below is shown once it means something
            self._bar = tqdm(total=total, initial=done, desc=self.label, unit=self.unit,
                             file=sys.stderr, dynamic_ncols=True, leave=True,
                             bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt}"
                                        " {unit}s{postfix}")
        if self._bar.total != total:
            self._bar.total = total
        post = ([f"ETA {_fmt_s(eta)}"] if eta is not None and done < total else []) + \
               ([extra] if extra else [])
        self._bar.set_postfix_str(", ".join(post), refresh=False)
        self._bar.update(done - self._bar.n)
        if done >= total:
            self.close()

    def note(self, text: str) -> None:
        """A word on the work inside one report (a long batch's step count): beside the bar
        on a terminal, a line of its own else."""
        if self.use_bar and self._bar is not None and not self._closed:
            self._bar.set_postfix_str(text)
        elif self.plain:
            print(f"{self.label}: {text}", flush=True)

    def close(self) -> None:
        """End the bar (idempotent); the plain lines need no ending."""
        if self._bar is not None and not self._closed:
            self._bar.close()
        self._closed = True


def _fmt_s(s: float) -> str:
    if s < 90:
        return f"{s:.0f} s"
    if s < 5400:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.1f} h"
