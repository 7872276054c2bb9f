"""What a sweep would do, before it does it: ``warp-metaboly sweep SPEC --out STORE --dry-run``.

A phase diagram of thousands of points is planned before it is run: how many points along
which axes, how many steps each, how the points fall into batches on the chosen device, and,
for a store already there, how many points are done and what the rest should cost at the
rate that store measured. Nothing is computed or written; a store is only read.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from .batch import prep_steps, run_steps
from .simulate import REST_STEPS, REST_STEPS_PER_CYCLE


@dataclass(frozen=True)
class StoreProgress:
    """A store's state as :func:`store_progress` reads it."""
    done: int                      # points with a status (computed, valid gait or not)
    total: int
    resumable: bool                # same spec and version: ``--resume`` would complete it
    reason: str                    # why not, when not resumable
    point_seconds: float           # measured wall time per point (NaN: none done)


def grid_axes(spec) -> list[tuple[str, int]]:
    """(axis, length) of the spec's [grid] product in expansion order (first slowest),
    [grid.numerics] first (its blocks are the slowest axis of all); the axes as the config
    parser reads them (``config._convert_grid``)."""
    from .config import _convert_grid
    out = [(f"numerics.{k}", len(v)) for k, v in spec.numerics_axes]
    grid = {k: v for k, v in (spec.document.get("grid") or {}).items() if k != "numerics"}
    if grid:
        out += [(key, len(values)) for key, values, _ in _convert_grid(grid)]
    return out


def steps_per_point(numerics) -> tuple[int, int, int]:
    """(rest-relaxation steps, preparation steps, run steps) of one point."""
    return REST_STEPS, prep_steps(numerics), run_steps(numerics)


def store_progress(spec, store: str) -> StoreProgress | None:
    """The progress of an existing sweep store (None: no store there)."""
    if not os.path.exists(store):
        return None
    from .sweep import SweepSpecError, _check_resumable
    from .sweep_store import open_sweep, point_status
    g = open_sweep(store, "r")
    try:
        _check_resumable(g, spec, store)
        ok, why = True, ""
    except SweepSpecError as e:
        ok, why = False, str(e)
    bs = int(g.attrs.get("batch_size", 1))
    status = point_status(g, bs)
    done = status >= 0
    total = int(status.size)
    sec = float("nan")
    if done.any() and "wall_time" in g:
        w = np.asarray(g["wall_time"][:], dtype=float)[done]
        w = w[np.isfinite(w)]
        if w.size:
            sec = float(w.mean())
    return StoreProgress(int(done.sum()), total, ok, why, sec)


#: a run of this many cells or more on a multi-core CPU gets :func:`run_hint`
RUN_HINT_CELLS = 32
_ONE_CORE = "hint: Warp's CPU backend uses one core per process; this machine has {cores}"


def cpu_hint(spec, device: str, workers: int | None, scheduler: str | None = None,
               cores: int | None = None) -> str | None:
    """A hint to use the other cores: Warp's CPU backend runs a launch on one thread, so a
    CPU sweep in this process uses one core however many the machine has; ``--workers N``
    runs N batches at once, with the same numbers (tests/test_sweep.py)."""
    from .sweep import batch_size_for, plan_batches
    cores = cores if cores is not None else (os.cpu_count() or 1)
    if device != "cpu" or workers or scheduler or cores < 2:
        return None
    batches = len(plan_batches(spec.n_points, batch_size_for(spec, device)))
    if batches < 2:
        return None
    n = min(cores, batches)
    return (f"{_ONE_CORE.format(cores=cores)}: --workers {n} runs {n} of the {batches} "
            f"batches at once (same numbers)")


def threads_note(nthreads: dict) -> str | None:
    """A note when a scheduler's workers have several threads (``dask worker``'s default is
    one per core): a worker's batches then take turns on its device
    (:func:`warp_metaboly.warpinit.device_lock`, since Warp's graph capture is per device),
    so only processes add speed. ``nthreads``: ``Client.nthreads()``, worker → threads."""
    many = sorted(n for n in nthreads.values() if n > 1)
    if not many:
        return None
    return (f"note: {len(many)} of the scheduler's {len(nthreads)} workers have several "
            f"threads (up to {many[-1]}); a worker runs one batch at a time per device (Warp's "
            f"graph capture is per device), so its other threads only wait: start workers "
            f"with --nthreads 1 (and more of them) to use more cores")


#: below this many cells a GPU run gets :func:`gpu_small_note`: about where one CPU core
#: overtakes the GPU. `bench throughput` on an H200 (stop 29, f64, n_el 20; docs/status.md
#: "GPU, stop 29"): 1 cell 66 cell-steps/s, 100 cells 3.2e3, against ≈ 1.3e3 on one core of
#: the 2-core CPU at any batch size (benchmarks/results/throughput_cpu.json); the GPU's rate
#: grows about as n^0.84 there, so the two meet near 34 cells.
GPU_SMALL_CELLS = 32


def gpu_small_note(n_cells: int, device: str) -> str | None:
    """A note for a run (or a sweep: a point is a cell) of few cells on a GPU that was
    chosen by default (``--device`` not given): each cell's banded factorization and solves
    are one GPU thread's serial chain, so a small batch waits on latency and a CPU core runs
    it faster."""
    if not device.startswith("cuda") or n_cells >= GPU_SMALL_CELLS:
        return None
    return (f"note: {n_cells} cell(s) on {device} (the default when a GPU is present): a batch "
            f"of fewer than {GPU_SMALL_CELLS} cells is latency-bound on a GPU (on an H200 one "
            f"cell steps 66 times a second, one CPU core about 1300); --device cpu may be "
            f"faster; from a few dozen cells the GPU wins (at 100 cells an H200 steps 2.5x as "
            f"many cells a second as one CPU core)")


def run_hint(config: str, n_cells: int, device: str, cores: int | None = None) -> str | None:
    """:func:`cpu_hint` for ``warp-metaboly run``: a run is one batch in one process, so a
    config of :data:`RUN_HINT_CELLS` cells or more on a multi-core CPU is pointed to
    ``sweep --workers`` (a sweep store; any run config is a sweep spec)."""
    cores = cores if cores is not None else (os.cpu_count() or 1)
    if device != "cpu" or cores < 2 or n_cells < RUN_HINT_CELLS:
        return None
    return (f"{_ONE_CORE.format(cores=cores)}: 'warp-metaboly sweep {config} --out STORE "
            f"--workers {cores}' runs these {n_cells} cells in {cores} processes (a sweep "
            f"store; [sweep] trajectories = \"frames\" keeps the fields)")


#: numerics every block line of :func:`describe` shows
_BLOCK_SHOWN = ("n_el", "steps_per_cycle", "precision", "solver", "cycles")


def describe(spec, store: str, device: str, workers: int | None = None,
             batch_size: int | None = None, source: str = "") -> str:
    """The plan, as the lines ``--dry-run`` prints."""
    from .sweep import _num_label, batch_size_for, plan_batches
    from .resolution import spec_note
    lines = []
    desc = spec.document.get("description", "")
    lines.append(f"spec: {source}" + (f" ({desc})" if desc else ""))
    axes = grid_axes(spec)
    line = f"points: {spec.n_points}"
    if axes:
        grid = int(np.prod([n for _, n in axes]))
        line += " = " + " × ".join(f"{k} {n}" for k, n in axes)
        if grid != spec.n_points:      # [[cell]] entries or replicates multiply the grid
            line += f" × {spec.n_points // grid} cells ([[cell]] entries, replicates included)"
    lines.append(line)
    cell_steps = 0
    for b, num in enumerate(spec.all_numerics):
        rest, prep, run = steps_per_point(num)
        per = rest + prep + run
        n_pts = spec.n_cells
        cell_steps += per * n_pts
        tag = f"block {b}: " if spec.blocks else ""
        # the other swept numerics (n_gauss, tolerances …), else two blocks read the same
        other = "".join(f", {k} {_num_label(getattr(num, k))}" for k, _ in spec.numerics_axes
                        if k not in _BLOCK_SHOWN)
        lines.append(
            f"{tag}n_el {num.n_el}, Δt = T/{num.steps_per_cycle}, {num.precision}, "
            f"{num.solver}{other}: {rest} rest-relaxation steps (T/{REST_STEPS_PER_CYCLE}) + "
            f"{prep} preparation + {run} run ({num.cycles:g} cycles) = {per} steps per point")
    lines.append(f"work: {cell_steps:.3g} cell-steps, trajectories \"{spec.trajectories}\"")
    try:
        bs = batch_size_for(spec, device, workers, batch_size)
        how = "given" if batch_size or spec.batch_size else "auto"
        nb = len(plan_batches(spec.n_points, bs))
        lines.append(f"batches: {nb} of ≤ {bs} points ({how}, on {device}"
                     + (f", {workers} workers" if workers else "") + ")")
    except Exception as e:  # noqa: BLE001 - e.g. no such CUDA device: say so, plan the rest
        lines.append(f"batches: not planned for {device}: {e}")
    prog = store_progress(spec, store)
    if prog is None:
        lines.append(f"store: {store}: new")
    else:
        left = prog.total - prog.done
        head = f"store: {store}: exists, {prog.done} of {prog.total} points done"
        if not prog.resumable:
            lines.append(f"{head}; --resume would refuse it: {prog.reason}")
        elif left == 0:
            lines.append(f"{head}; complete")
        else:
            eta = ""
            if np.isfinite(prog.point_seconds):
                t = left * prog.point_seconds / max(1, workers or 1)
                eta = (f"; at its measured {prog.point_seconds:.3g} s per point, the "
                       f"{left} left take ≈ {t:.0f} s" + (f" on {workers} workers" if workers
                                                         else ""))
            lines.append(f"{head}; --resume computes the {left} left" + eta)
    note = spec_note(spec)
    if note:
        lines.append(note)
    hint = cpu_hint(spec, device, workers)
    if hint:
        lines.append(hint)
    lines.append("nothing was computed or written (--dry-run)")
    return "\n".join(lines)
