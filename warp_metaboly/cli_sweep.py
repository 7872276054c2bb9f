"""``warp-metaboly sweep SPEC --out STORE [--resume] [--workers N | --scheduler ADDRESS] [--dry-run]``.

Validates the spec before anything is computed or written (exit 2 with the field named),
refuses an existing store without ``--resume``/``--overwrite``, and prints a progress line
per batch: points done, points/s, ETA and points without a valid gait so far. ``--dry-run``
prints the plan (:mod:`warp_metaboly.sweep_plan`) and stops.
"""
from __future__ import annotations

import argparse
import sys
import time


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("sweep", help="a parameter sweep (TOML spec) into a resumable "
                                            "zarr store, here or on a Dask cluster")
    p.add_argument("spec", help="sweep spec (TOML: a run config plus an optional [sweep] table)")
    p.add_argument("--out", required=True, help="output store (.zarr)")
    p.add_argument("--resume", action="store_true",
                   help="complete an interrupted store of the same spec")
    p.add_argument("--overwrite", action="store_true", help="replace an existing store")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, default=None,
                   help="Dask LocalCluster of N worker processes (default: this process)")
    g.add_argument("--scheduler", default=None, help="address of a running Dask scheduler")
    p.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: the spec's, "
                                                  "else cuda when present)")
    p.add_argument("--batch-size", type=int, default=None,
                   help="points per batch (new stores only; default: the spec's or auto)")
    p.add_argument("--dry-run", action="store_true",
                   help="print the plan (points, axes, steps, batches, the store's progress "
                        "and measured rate) and stop: nothing is computed or written")
    p.set_defaults(func=run)
    return p


def _progress():
    """One line per batch at most every 5 s (0.5 s, updating in place, on a terminal)."""
    tty = sys.stdout.isatty()
    state = {"last": -1e9, "first": None}

    def report(done: int, total: int, failed: int, elapsed: float) -> None:
        if state["first"] is None:
            state["first"] = done          # points already done when this call began
        now = time.perf_counter()
        if done < total and now - state["last"] < (0.5 if tty else 5.0):
            return
        state["last"] = now
        new = done - state["first"]
        rate = new / elapsed if elapsed > 0 else 0.0
        # before the first new point (a resumed store reports what it holds) there is no rate
        rate_s = f"{rate:6.2f}" if rate > 0 else f"{'-':>6}"
        eta_s = f"{(total - done) / rate:7.1f}" if rate > 0 else f"{'-':>7}"
        line = (f"sweep: {done}/{total} points ({100 * done / max(total, 1):3.0f} %), "
                f"{rate_s} points/s, ETA {eta_s} s, {failed} failed")
        print(("\r" + line) if tty else line, end="\n" if (done == total or not tty) else "",
              flush=True)
    return report


def _step_progress():
    """Inside a long batch (in this process): its step count, at most every 10 s."""
    last = [time.perf_counter()]

    def report(lo: int, hi: int, done: int, total: int) -> None:
        now = time.perf_counter()
        if now - last[0] >= 10.0 and done < total:
            last[0] = now
            print(f"sweep: points {lo}-{hi - 1}: step {done}/{total}", flush=True)
    return report


def run(args) -> int:
    from .params import ConfigError
    from .sweep import SweepSpecError, load_sweep, run_sweep
    from .store import StoreLockedError
    try:
        spec = load_sweep(args.spec)
    except (ConfigError, OSError) as e:
        print(f"warp-metaboly sweep: {e}", file=sys.stderr)
        return 2
    if args.workers is not None and args.workers < 1:
        print(f"warp-metaboly sweep: --workers = {args.workers}: must be >= 1", file=sys.stderr)
        return 2
    if args.batch_size is not None and args.batch_size < 1:
        print(f"warp-metaboly sweep: --batch-size = {args.batch_size}: must be >= 1",
              file=sys.stderr)
        return 2
    from .cli import _quiet_warp, refuse_existing
    from .sweep import _default_device
    _quiet_warp()
    try:        # the device the batches run on, checked here unless the cluster's workers
        device = _default_device(args.device or spec.config.device,
                                 local=args.scheduler is None)
    except ValueError as e:
        print(f"warp-metaboly sweep: {e}", file=sys.stderr)
        return 2
    if args.dry_run:
        from .sweep_plan import describe
        try:
            print(describe(spec, args.out, device, args.workers, args.batch_size,
                           source=args.spec))
        except (SweepSpecError, ValueError, OSError) as e:
            print(f"warp-metaboly sweep: {e}", file=sys.stderr)
            return 2
        return 0
    if refuse_existing("sweep", args):
        return 2
    from .resolution import spec_note
    note = spec_note(spec)
    if note:
        print(note, file=sys.stderr, flush=True)
    print(f"warp-metaboly sweep: {spec.n_points} points from {args.spec}"
          + (f", {args.workers} workers" if args.workers else "")
          + (f", scheduler {args.scheduler}" if args.scheduler else ""), flush=True)
    from .sweep_plan import cpu_hint
    hint = cpu_hint(spec, device, args.workers, args.scheduler)
    if hint:
        print(hint, file=sys.stderr, flush=True)
    if (args.device or spec.config.device) in (None, "auto") and args.scheduler is None:
        from .cli import _gpu_small_note      # a sweep's point is one cell of a batch
        _gpu_small_note(spec.n_points, device)
    try:
        res = run_sweep(spec, args.out, resume=args.resume, overwrite=args.overwrite,
                        workers=args.workers, scheduler=args.scheduler, device=args.device,
                        batch_size=args.batch_size, progress=_progress(),
                        on_step=_step_progress())
    except (SweepSpecError, StoreLockedError, ValueError) as e:
        print(f"warp-metaboly sweep: {e}", file=sys.stderr)
        return 2
    print(f"store: {res.store}: {res.computed} points computed, {res.skipped} already done, "
          f"{res.failed} without a valid gait; batch size {res.batch_size}; "
          f"{res.wall_time:.1f} s on {res.device}")
    from .phase import SETTLE_RTOL, changing_points
    n = changing_points(res.store).size
    if n:
        print(f"{n} points have a speed still changing by more than {SETTLE_RTOL:.0%} between "
              "the last two cycles (phase.still_changing): not on the limit cycle yet, more "
              "cycles would settle them")
    return 0
