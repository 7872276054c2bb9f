"""``warp-metaboly sweep SPEC --out STORE [--resume] [--workers N | --scheduler ADDRESS] [--dry-run]``.

Counts the points first (a line at once, with the memory and time estimate, even for 10⁶
points), validates the spec before anything is computed or written (exit code BAD_INPUT with
the field named), refuses an existing store without ``--resume``/``--overwrite``, a batch
that does not fit the machine (RESOURCES, unless ``--force``) and an unreachable
``--scheduler`` (RESOURCES, nothing written), and prints a progress line per batch: points
done, points/s, ETA and points without a valid gait so far. Ends with CELLS_FAILED when a
point's solver failed. ``--dry-run`` prints the plan (:mod:`warp_metaboly.sweep_plan`) and
stops.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import sys
import time
from pathlib import Path

from .cli_common import failed_cells, print_gpu_small_note, quiet_warp, refuse_existing


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("sweep", help="a parameter sweep (TOML spec) into a resumable "
                                            "zarr store, here or on a Dask cluster")
    p.add_argument("spec", help="sweep spec (TOML: a run config plus an optional [sweep] table)")
    p.add_argument("--out", required=True, help="output store (.zarr)")
    p.add_argument("--resume", action="store_true",
                   help="complete an interrupted store of the same spec")
    p.add_argument("--overwrite", action="store_true", help="replace an existing store")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=_workers, default=None,
                   help="Dask LocalCluster of N worker processes, or 'auto' (as many as "
                        "cores where the sweep is long enough to gain; default: this process)")
    g.add_argument("--scheduler", default=None, help="address of a running Dask scheduler")
    p.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: the spec's, "
                                                  "else cuda when present)")
    p.add_argument("--batch-size", type=int, default=None,
                   help="points per batch (new stores only; default: the spec's or auto)")
    p.add_argument("--dry-run", action="store_true",
                   help="print the plan (points, axes, steps, batches, memory and time, the "
                        "store's progress and measured rate) and stop: nothing is computed "
                        "or written")
    p.add_argument("--force", action="store_true",
                   help="run even when the estimate says a batch does not fit this machine")
    p.set_defaults(func=run)
    return p


def _nothing():
    return contextlib.nullcontext()


def _progress():
    """The sweep's progress: a bar (:class:`warp_metaboly.progress.Progress`, points, the
    failures so far) when stderr is a terminal; else one line per batch at most every 5 s,
    with the rate and ETA once a point of this call is done (a resumed store's first report
    gives neither). Inside a long batch, its step count at most every 10 s (``report.steps``,
    for ``run_sweep``'s ``on_step``)."""
    from .progress import Progress, stderr_is_terminal
    failed = [0]
    bar = Progress("sweep", unit="point", extra=lambda: f"{failed[0]} failed") \
        if stderr_is_terminal() else None
    state = {"last": -1e9, "first": None, "step": time.perf_counter()}

    def report(done: int, total: int, failed_now: int, elapsed: float) -> None:
        failed[0] = failed_now
        if bar is not None:
            bar.update(done, total)
            return
        if state["first"] is None:
            state["first"] = done          # points already done when this call began
        now = time.perf_counter()
        if done < total and now - state["last"] < 5.0:
            return
        state["last"] = now
        new = done - state["first"]
        rate = new / elapsed if elapsed > 0 else 0.0
        rate_s = f"{rate:6.2f}" if rate > 0 else f"{'-':>6}"
        eta_s = f"{(total - done) / rate:7.1f}" if rate > 0 else f"{'-':>7}"
        print(f"sweep: {done}/{total} points ({100 * done / max(total, 1):3.0f} %), "
              f"{rate_s} points/s, ETA {eta_s} s, {failed_now} failed", flush=True)

    def steps(lo: int, hi: int, done: int, total: int) -> None:
        now = time.perf_counter()
        if now - state["step"] >= 10.0 and done < total:
            state["step"] = now
            text = f"points {lo}-{hi - 1}: step {done}/{total}"
            if bar is not None:
                bar.note(text)
            else:
                print(f"sweep: {text}", flush=True)

    def close() -> None:
        if bar is not None:
            bar.close()
    report.steps, report.close = steps, close
    return report


def _workers(text: str):
    """``--workers``: a count ≥ 1 or "auto"."""
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: a number of workers or 'auto'") from None


def run(args) -> int:
    """``warp-metaboly sweep``: its failures are raised and become messages and exit codes
    in :func:`warp_metaboly.cli_errors.run_command`."""
    from .config import load_document
    from .exitcodes import ExitCode, UserFacingError
    from .sweep import SweepSpecError, default_device, load_sweep, run_sweep
    from .sweep_plan import FULL_PLAN_POINTS, outline
    if isinstance(args.workers, int) and args.workers < 1:
        raise UserFacingError(f"--workers = {args.workers}: must be >= 1")
    if args.batch_size is not None and args.batch_size < 1:
        raise UserFacingError(f"--batch-size = {args.batch_size}: must be >= 1")
    doc = load_document(Path(args.spec))        # a path, never TOML text
    rough = outline(doc, check=False)           # counted, not expanded: prompt for 1e6 points
    quiet_warp()
    try:        # the device the batches run on, checked here unless the cluster's workers
        device = default_device(args.device or (rough.config.device if rough else None),
                                 local=args.scheduler is None)
    except ValueError as e:
        raise UserFacingError(str(e)) from None
    loaded = None     # the expanded spec, once: a sweep too large to expand early is counted
    if args.workers is not None and args.scheduler is None:
        from .sweep_plan import choose_workers
        if rough is None or rough.n_points <= FULL_PLAN_POINTS:
            loaded = load_sweep(Path(args.spec))
        whole = loaded if loaded is not None else rough
        args.workers, note = choose_workers(whole, device, args.workers, args.batch_size)
        if note:
            print(note, file=sys.stderr, flush=True)
    if args.dry_run:
        from .sweep_plan import describe
        if rough is not None and rough.n_points > FULL_PLAN_POINTS:
            plan = outline(doc)                  # checked by axis values and a sample
        else:
            plan = loaded if loaded is not None else load_sweep(Path(args.spec))
        try:
            text = describe(plan, args.out, device, args.workers, args.batch_size,
                            source=args.spec)
        except ValueError as e:         # a store there that is not a sweep store
            from .cli_errors import from_value_error
            raise from_value_error(e, args.out, args) from None
        print(text)
        return ExitCode.OK
    if refuse_existing("sweep", args):
        return ExitCode.BAD_INPUT
    from .cli_errors import check_out, nothing_computed, probe_scheduler, skeleton
    check_out(args.out)
    if args.workers or args.scheduler:
        try:
            import distributed  # noqa: F401 - optional (warp_metaboly[dask]): checked first
        except ImportError:
            raise UserFacingError("--workers/--scheduler need Dask: pip install "
                                  "'warp_metaboly[dask]' (dask[distributed]); without them "
                                  "the sweep runs in this process", ExitCode.RESOURCES) from None
    if args.scheduler:
        probe_scheduler(args.scheduler)
    n = rough.n_points if rough is not None else None
    if n is not None:
        print(f"warp-metaboly sweep: {n} points from {args.spec}"
              + (f", {args.workers} workers" if args.workers else "")
              + (f", scheduler {args.scheduler}" if args.scheduler else "")
              + ("; expanding and validating them" if n > FULL_PLAN_POINTS else ""),
              flush=True)
        # with speed_rtol the cost depends on each point's confinement: estimated expanded
        per_point = any(m.speed_rtol for m in rough.all_numerics)
        if not per_point:
            _estimate(rough, device, args)
    spec = loaded if loaded is not None else load_sweep(Path(args.spec))
    if n is None:
        print(f"warp-metaboly sweep: {spec.n_points} points from {args.spec}", flush=True)
    if n is None or per_point:
        _estimate(spec, device, args)
    from . import accuracy
    from .resolution import spec_note
    for m in spec.all_numerics:
        levels = accuracy.describe(spec.config.cells, m)
        if levels:
            print(levels, file=sys.stderr, flush=True)
    note = spec_note(spec)
    if note:
        print(note, file=sys.stderr, flush=True)
    from .sweep_plan import cpu_hint
    hint = cpu_hint(spec, device, args.workers, args.scheduler)
    if hint:
        print(hint, file=sys.stderr, flush=True)
    if (args.device or spec.config.device) in (None, "auto") and args.scheduler is None:
        print_gpu_small_note(spec.n_points, device)  # a sweep's point is one cell of a batch
    resume, overwrite = args.resume, args.overwrite
    if resume and skeleton(args.out):
        # its creation stopped before the status array (a full disk, a kill): made anew
        print(f"note: {args.out} holds no computed point (its creation was interrupted); "
              f"it is made anew", file=sys.stderr, flush=True)
        resume, overwrite = False, True
    created = not os.path.exists(args.out)
    progress = _progress()
    from .warpinit import compile_notice
    try:
        # workers compile in their own processes: only an in-process sweep is watched
        with compile_notice(device) if not (args.workers or args.scheduler) else _nothing():
            res = run_sweep(spec, args.out, resume=resume, overwrite=overwrite,
                            workers=args.workers, scheduler=args.scheduler,
                            device=args.device, batch_size=args.batch_size,
                            progress=progress, on_step=progress.steps)
    except SweepSpecError as e:
        raise UserFacingError(str(e) + _spec_diff(args.out, spec), ExitCode.STORE) from None
    except ValueError as e:             # a store it cannot use, or its argument checks
        from .cli_errors import from_value_error
        if created and nothing_computed(args.out):
            shutil.rmtree(args.out, ignore_errors=True)
        raise from_value_error(e, args.out, args) from None
    except BaseException:
        if created and nothing_computed(args.out):    # made by this call, nothing in it yet
            shutil.rmtree(args.out, ignore_errors=True)
        raise
    finally:
        progress.close()
    print(f"store: {res.store}: {res.computed} points computed, {res.skipped} already done, "
          f"{res.failed} without a valid gait; batch size {res.batch_size}; "
          f"{res.wall_time:.1f} s on {res.device}")
    from .phase import SETTLE_RTOL, changing_points
    n = changing_points(res.store).size
    if n:
        print(f"{n} points have a speed still changing by more than {SETTLE_RTOL:.0%} between "
              "the last two cycles (phase.still_changing): not on the limit cycle yet, more "
              "cycles would settle them")
    return _failed_points(res.store)


def _spec_diff(store: str, spec) -> str:
    """"; it differs in …": the fields where the store's spec (as written) and this one
    differ ("" when they agree as written, or the store's cannot be read)."""
    from .config import differences
    from .store import json_safe
    try:
        import zarr     # the CLI starts without zarr and NumPy: they load in the command
        stored = zarr.open_group(store, mode="r").attrs.get("spec")
    except Exception:  # noqa: BLE001 - the difference is a courtesy; the refusal stands
        return ""
    if stored is None:
        return ""
    diff = differences(json_safe(spec.document), stored)
    return f"; it differs in {', '.join(diff)}" if diff else ""


def _estimate(spec, device: str, args) -> None:
    """Memory and time of the sweep (:mod:`warp_metaboly.resources`): refused when a batch
    does not fit (exit code RESOURCES) unless ``--force``; warnings on stderr."""
    from . import resources
    from .sweep import batch_size_for
    from .sweep_plan import sweep_estimate
    try:
        bs = batch_size_for(spec, device, args.workers, args.batch_size)
    except Exception:  # noqa: BLE001 - no device to size a batch for: run_sweep says why
        return
    est = sweep_estimate(spec, device, bs, args.workers)
    for w in resources.check(est, args.out, force=args.force):
        print(w, file=sys.stderr, flush=True)


def _failed_points(store: str) -> int:
    """CELLS_FAILED with a line when a point's solver status is a failure; else OK."""
    import numpy as np      # as zarr above
    from .sweep_store import open_sweep
    g = open_sweep(store, "r")
    status = np.asarray(g["status"][:])
    names = [str(x) for x in g["name"][:]] if "name" in g else [str(i) for i in
                                                                 range(status.size)]
    return failed_cells("sweep", status, names, store)
