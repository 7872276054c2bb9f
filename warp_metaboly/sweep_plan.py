"""What a sweep would do, before it does it: ``warp-metaboly sweep SPEC --out STORE --dry-run``.

A phase diagram of thousands of points is planned before it is run: how many points along
which axes, how many steps each, how the points fall into batches on the chosen device, and,
for a store already there, how many points are done and what the rest should cost at the
rate that store measured, and the memory and time the sweep needs
(:mod:`warp_metaboly.resources`). Nothing is computed or written; a store is only read.

A spec of more than :data:`FULL_PLAN_POINTS` points is planned from its :func:`outline`:
the points are counted from the axes, entries and replicates instead of expanded (a 10⁶-point
grid in about a second, not minutes), and checked by every axis value and a random sample
of points; the sweep itself validates every point before computing.
"""
from __future__ import annotations

import os
import random
import re
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from . import accuracy, resources
from .batch import prep_steps, run_steps
from .cli_errors import skeleton
from .config import MAX_REPLICATES, ConfigErrors, config_from_dict, convert_grid
from .errors import ConfigError, SweepSpecError
from .resolution import spec_note
from .simulate import REST_STEPS, REST_STEPS_PER_CYCLE
from .sweep import batch_size_for, check_resumable, numerics_label, sweep_from_dict
from .sweep_store import open_sweep, point_status


@dataclass(frozen=True)
class StoreProgress:
    """A store's state as :func:`store_progress` reads it."""
    done: int                      # points with a status (computed, valid gait or not)
    total: int
    resumable: bool                # same spec and version: ``--resume`` would complete it
    reason: str                    # why not, when not resumable
    point_seconds: float           # measured wall time per point (NaN: none done)


#: above this many points ``sweep --dry-run`` plans from :func:`outline` (the points are
#: counted, not expanded: a 1e6-point grid is planned in seconds, not expanded for minutes)
FULL_PLAN_POINTS = 5_000
#: points of an outline validated at random, besides every axis value
SAMPLE_POINTS = 200
#: values of one axis an outline validates (evenly spaced, both ends included)
MAX_AXIS_CHECK = 2000


@dataclass(frozen=True)
class Outline:
    """A sweep spec counted and checked without expanding its points (:func:`outline`):
    ``base`` is the spec with every grid axis at its first value and one replicate per
    entry; it answers for the options and numerics blocks of the whole spec."""
    n_points: int
    n_cells: int                   # points per numerics block
    base: object                   # SweepSpec
    document: dict
    checked: int                   # cells validated (0: not checked)
    every_value: bool              # every value of every axis was among them
    sampled: int = 0               # of them, points drawn at random

    @property
    def config(self):
        return self.base.config

    @property
    def blocks(self):
        return self.base.blocks

    @property
    def numerics_axes(self):
        return self.base.numerics_axes

    @property
    def all_numerics(self):
        return self.base.all_numerics

    @property
    def trajectories(self):
        return self.base.trajectories

    @property
    def batch_size(self):
        return self.base.batch_size

    def numerics_of(self, point: int):
        return self.base.blocks[point // self.n_cells] if self.base.blocks \
            else self.base.config.numerics


def _grid_axes_raw(doc) -> list[tuple[tuple[str, ...], list]] | None:
    """The [grid] axes as written: ((key,) or ("activation", key), values); None when the
    grid is not a table of non-empty arrays (the full parser then names the problem)."""
    grid = doc.get("grid", {})
    if not isinstance(grid, Mapping):
        return None
    out = []
    for k, v in grid.items():
        if k == "numerics":
            continue
        if k == "activation":
            if not isinstance(v, Mapping):
                return None
            items = [(("activation", k2), v2) for k2, v2 in v.items()]
        else:
            items = [((k,), v)]
        for path, values in items:
            if not isinstance(values, list) or not values:
                return None
            out.append((path, values))
    return out


def _entries_raw(doc) -> list | None:
    cells = doc.get("cell", [])
    if not isinstance(cells, list) or not all(isinstance(c, Mapping) for c in cells):
        return None
    return cells


def _replicates(entry) -> int:
    r = entry.get("replicates", 1)
    ok = isinstance(r, int) and not isinstance(r, bool) and 1 <= r <= MAX_REPLICATES
    return r if ok else 1


def _reduced(doc, axes, values: dict[int, list], sweep_opts: bool) -> dict:
    """``doc`` with axis i's values replaced by ``values[i]`` (default: its first value) and
    one replicate per entry (an invalid replicates value kept, to be reported)."""
    d = {k: v for k, v in doc.items() if sweep_opts or k != "sweep"}
    grid = {k: (dict(v) if k == "activation" else v) for k, v in dict(doc.get("grid", {})).items()
            if sweep_opts or k != "numerics"}
    for i, (path, vals) in enumerate(axes):
        new = values.get(i, vals[:1])
        if len(path) == 2:
            grid["activation"][path[1]] = new
        else:
            grid[path[0]] = new
    if grid:
        d["grid"] = grid
    else:
        d.pop("grid", None)
    if isinstance(doc.get("cell"), list):
        d["cell"] = [dict(c, replicates=1) if "replicates" in c and _replicates(c) == c[
            "replicates"] else c for c in doc["cell"]]
    return d


def _remap(errors, axes, index_maps: dict[int, list[int]]) -> list:
    """Errors of a reduced document with their grid indices as in the full one."""
    names = {".".join(p): i for i, (p, _) in enumerate(axes)}
    out = []
    for e in errors:
        m = re.fullmatch(r"grid\.(.+)\[(\d+)\](.*)", e.field)
        if m and m.group(1) in names and names[m.group(1)] in index_maps:
            j = index_maps[names[m.group(1)]][int(m.group(2))]
            e = ConfigError(f"grid.{m.group(1)}[{j}]{m.group(3)}", e.value, e.allowed)
        out.append(e)
    return out


def outline(doc, check: bool = True, sample: int = SAMPLE_POINTS, seed: int = 0):
    """The :class:`Outline` of a spec document, or None when its grid or cell list is not
    well formed (the full parser, :func:`sweep.sweep_from_dict`, then says why).

    ``check``: validate every value of every axis (up to :data:`MAX_AXIS_CHECK` per axis,
    evenly spaced), each with the other axes at their first value, and ``sample`` points
    at random, every problem found raised at once (``config.ConfigErrors``); the options,
    the numerics blocks and the entries are validated either way (``base``). A spec that
    passes may still hold a bad combination elsewhere: the run validates every point."""
    if not isinstance(doc, Mapping):
        return None
    axes, entries = _grid_axes_raw(doc), _entries_raw(doc)
    if axes is None or entries is None:
        return None
    base = sweep_from_dict(_reduced(doc, axes, {}, sweep_opts=True))
    combos = int(np.prod([len(v) for _, v in axes], dtype=object)) if axes else 1
    per_combo = sum(_replicates(e) for e in entries) if entries else 1
    n_cells = combos * per_combo
    n_points = n_cells * max(1, len(base.blocks))
    checked, every, sampled = 0, True, 0
    if check:
        errors: list = []

        def run(d, maps):
            try:
                return config_from_dict(d).n_cells
            except ConfigErrors as e:
                errors.extend(_remap(e.errors, axes, maps))
            except ConfigError as e:
                errors.extend(_remap([e], axes, maps))
            return 0

        grid = {k: v for k, v in dict(doc.get("grid", {})).items() if k != "numerics"}
        if grid:
            try:                                  # units and distinctness of every value
                convert_grid(grid)
            except ConfigError as e:
                errors.append(e)
        for i, (_, vals) in enumerate(axes):
            if len(vals) == 1:
                continue
            idx = list(range(len(vals)))
            if len(vals) > MAX_AXIS_CHECK:
                every = False
                idx = sorted({round(k * (len(vals) - 1) / (MAX_AXIS_CHECK - 1))
                              for k in range(MAX_AXIS_CHECK)})
            checked += run(_reduced(doc, axes, {i: [vals[j] for j in idx]}, False), {i: idx})
        rng = random.Random(seed)
        if len(axes) > 1:
            for _ in range(min(sample, combos)):
                c = rng.randrange(combos)
                pick, maps = {}, {}
                for i in range(len(axes) - 1, -1, -1):     # the first axis slowest
                    n = len(axes[i][1])
                    c, j = divmod(c, n)
                    pick[i], maps[i] = [axes[i][1][j]], [j]
                checked += run(_reduced(doc, axes, pick, False), maps)
                sampled += 1
        checked += base.n_cells
        if errors:
            seen, uniq = set(), []
            for e in errors:
                if e.field not in seen:
                    seen.add(e.field)
                    uniq.append(e)
            raise uniq[0] if len(uniq) == 1 else ConfigErrors(uniq[:20])
    return Outline(n_points, n_cells, base, dict(doc), checked, every, sampled)


def grid_axes(spec) -> list[tuple[str, int]]:
    """(axis, length) of the spec's [grid] product in expansion order (first slowest),
    [grid.numerics] first (its blocks are the slowest axis of all); the axes as the config
    parser reads them (``config.convert_grid``)."""
    if isinstance((spec.document.get("grid") or {}).get("numerics"), list):
        out = [("numerics levels", len(spec.blocks))]      # [[grid.numerics]]: no product
    else:
        out = [(f"numerics.{k}", len(v)) for k, v in spec.numerics_axes]
    grid = {k: v for k, v in (spec.document.get("grid") or {}).items() if k != "numerics"}
    if grid:
        out += [(key, len(values)) for key, values, _ in convert_grid(grid)]
    return out


def sweep_estimate(spec, device: str, batch_size: int, workers: int | None = None):
    """:func:`resources.estimate` of a sweep (a spec or an :class:`Outline`): batches of
    ``batch_size`` points, ``workers`` at once (one on a device of its own otherwise)."""
    return resources.estimate([(m.resolved(), n) for m, n in _point_groups(spec)], device,
                              batch_size=batch_size, parallel=workers or 1, kind="sweep",
                              trajectories=spec.trajectories)


def _point_groups(spec) -> list[tuple]:
    """(numerics, points) of the spec, each block's points by the level ``speed_rtol``
    gives them (:func:`accuracy.counts`; an :class:`Outline` is not expanded: its blocks'
    numerics as written)."""
    if isinstance(spec, Outline):
        return [(m, spec.n_cells) for m in spec.all_numerics]
    return [g for m in spec.all_numerics for g in accuracy.counts(spec.config.cells, m)]


def _cycles_label(num) -> str:
    return (f"auto: at most {num.max_cycles} cycles" if num.auto else f"{num.cycles:g} cycles")


def steps_per_point(numerics) -> tuple[int, int, int]:
    """(rest-relaxation steps, preparation steps, run steps) of one point (``cycles =
    "auto"``: at most)."""
    return REST_STEPS, prep_steps(numerics), run_steps(numerics.resolved())


def store_progress(spec, store: str) -> StoreProgress | None:
    """The progress of an existing sweep store (None: no store there)."""
    if not os.path.exists(store):
        return None
    if skeleton(store):
        # its creation stopped before the status array (a full disk, a kill): no point done
        return StoreProgress(0, spec.n_points, True, "its creation was interrupted before "
                             "any point was computed: --resume makes it anew", float("nan"))
    g = open_sweep(store, "r")
    if isinstance(spec, Outline):
        ok, why = False, (f"not checked by --dry-run for a spec of more than "
                          f"{FULL_PLAN_POINTS} points (the spec's digest needs every point "
                          f"expanded); --resume checks it")
    else:
        try:
            check_resumable(g, spec, store)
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
    cores = cores if cores is not None else (os.cpu_count() or 1)
    if device != "cpu" or workers or scheduler or cores < 2:
        return None
    batches = -(-spec.n_points // batch_size_for(spec, device))
    if batches < 2:
        return None
    n = min(cores, batches)
    return (f"{_ONE_CORE.format(cores=cores)}: --workers {n} runs {n} of the {batches} "
            f"batches at once (same numbers)")


#: a CPU sweep estimated to take less than this in one process runs there under
#: ``--workers auto``, and an explicit ``--workers N`` gets a note: every worker process starts
#: Warp and loads (or, the first time, compiles) the kernels itself. Measured on the 2-core
#: CPU: sweeps/quick.toml (16 points, ≈ 9 s in one process) took 2.3× as long with 2 workers;
#: the phase spec (2223 points, ≈ 1 h in one process) 38 min with 2.
WORKERS_MIN_SECONDS = 120.0


def choose_workers(spec, device: str, requested, batch_size: int | None = None,
                   cores: int | None = None) -> tuple[int | None, str | None]:
    """The worker processes a sweep runs with (None: this process) and a note for stderr.

    ``requested`` "auto": this process on a GPU (one device: batches would take turns on
    it), on a single core, for a single batch, or when the sweep is estimated shorter than
    :data:`WORKERS_MIN_SECONDS` in one process; else as many workers as cores (at most one a
    batch). An explicit N is kept, with a note where it cannot gain. ``spec``: a
    :class:`~warp_metaboly.sweep.SweepSpec`, or an :class:`Outline` (a sweep too large to
    expand, which always has the batches to share)."""
    if requested is None:
        return None, None
    if requested == "auto" and device != "cpu":
        return None, "note: --workers auto: runs in this process (a GPU is one device)"
    cores = cores if cores is not None else (os.cpu_count() or 1)
    if isinstance(spec, Outline):
        batches, seconds = spec.n_points, float("inf")
    else:
        bs = batch_size_for(spec, device, None if requested == "auto" else requested,
                            batch_size)
        batches = -(-spec.n_points // bs)
        seconds = sweep_estimate(spec, device, bs, None).seconds
    if requested == "auto":
        why = None
        if cores < 2:
            why = "one core"
        elif batches < 2:
            why = "one batch"
        elif seconds < WORKERS_MIN_SECONDS:
            why = (f"about {seconds:.0f} s in one process, less than the workers' start-up "
                   f"would save")
        if why:
            return None, f"note: --workers auto: runs in this process ({why})"
        n = min(cores, batches)
        return n, f"note: --workers auto: {n} worker processes ({batches} batches)"
    reasons = []
    if batches < requested:
        reasons.append(f"{batches} batch(es) for {requested} workers")
    if device == "cpu" and seconds < WORKERS_MIN_SECONDS:
        reasons.append(f"about {seconds:.0f} s in one process")
    if not reasons:
        return requested, None
    return requested, (f"note: --workers {requested} is unlikely to gain ({'; '.join(reasons)}:"
                       f" every worker starts Warp and loads its kernels; sweeps/quick.toml"
                       f" took 2.3× as long with 2 workers as in one process); --workers"
                       f" auto chooses")


#: below this many cells a GPU run gets :func:`gpu_small_note`: about where one CPU core
#: overtakes the GPU. `bench throughput` on an H200 (f64, n_el 20;
#: benchmarks/results/throughput_gpu_h200.json): 1 cell 86.7 cell-steps/s, 100 cells 3.9e3,
#: against ≈ 2.75e3 on one core of a 2-core CPU (throughput_cpu_epyc.json); the two meet
#: near 60–70 cells.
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
    cell_steps = sum((sum(steps_per_point(m)) + resources.twin_steps(m)) * n
                     for m, n in _point_groups(spec))
    for b, num in enumerate(spec.all_numerics):
        rest, prep, run = steps_per_point(num)
        per = rest + prep + run
        twin = resources.twin_steps(num)
        tag = f"block {b}: " if spec.blocks else ""
        # the other swept numerics (n_gauss, tolerances …), else two blocks read the same
        other = "".join(f", {k} {numerics_label(getattr(num, k))}" for k, _ in spec.numerics_axes
                        if k not in _BLOCK_SHOWN)
        lines.append(
            f"{tag}n_el {num.n_el}, Δt = T/{num.steps_per_cycle}, {num.precision}, "
            f"{num.solver}{other}: {rest} rest-relaxation steps (T/{REST_STEPS_PER_CYCLE}) + "
            f"{prep} preparation + {run} run ({_cycles_label(num)}) = {per} steps per point"
            + (f", and {twin} of its error-bar twin" if twin else ""))
        if isinstance(spec, Outline):
            levels = (f"speed_rtol {num.speed_rtol:g}: the resolution is chosen per point; "
                      f"above {FULL_PLAN_POINTS} points the plan is not expanded, so work, "
                      f"memory and time below are at the numerics as written (a lower bound)"
                      if num.speed_rtol else None)
        else:
            levels = accuracy.describe(spec.config.cells, num)
        if levels:
            lines.append(f"{tag}{levels}")
    lines.append(f"work: {cell_steps:.3g} cell-steps, trajectories \"{spec.trajectories}\"")
    bs = None
    try:
        bs = batch_size_for(spec, device, workers, batch_size)
        how = "given" if batch_size or spec.batch_size else "auto"
        nb = -(-spec.n_points // bs)
        lines.append(f"batches: {nb} of ≤ {bs} points ({how}, on {device}"
                     + (f", {workers} workers" if workers else "") + ")")
    except Exception as e:  # noqa: BLE001 - e.g. no such CUDA device: say so, plan the rest
        lines.append(f"batches: not planned for {device}: {e}")
    if bs is not None:
        est = sweep_estimate(spec, device, bs, workers)
        lines += resources.describe(est)
        lines += resources.check(est, store, dry_run=True)
    if isinstance(spec, Outline):
        what = ("every value of every axis" if spec.every_value else
                f"up to {MAX_AXIS_CHECK} values of each axis") \
            + " (the other axes at their first value)" \
            + (f" and {spec.sampled} points at random" if spec.sampled else "")
        lines.append(f"checked: {spec.checked} cells, {what}; the sweep validates all "
                     f"{spec.n_points} points before computing")
    prog = store_progress(spec, store)
    if prog is None:
        lines.append(f"store: {store}: new")
    else:
        left = prog.total - prog.done
        head = f"store: {store}: exists, {prog.done} of {prog.total} points done"
        if isinstance(spec, Outline) and prog.total != spec.n_points:
            lines.append(f"{head}; --resume would refuse it: it holds {prog.total} points, "
                         f"this spec has {spec.n_points}")
        elif not prog.resumable and not isinstance(spec, Outline):
            lines.append(f"{head}; --resume would refuse it: {prog.reason}")
        elif left == 0:
            lines.append(f"{head}; complete")
        elif isinstance(spec, Outline):
            lines.append(f"{head}; {prog.reason}")
        else:
            eta = ""
            if np.isfinite(prog.point_seconds):
                t = left * prog.point_seconds / max(1, workers or 1)
                eta = (f"; at its measured {prog.point_seconds:.3g} s per point, the "
                       f"{left} left take ≈ {t:.0f} s" + (f" on {workers} workers" if workers
                                                         else ""))
            lines.append(f"{head}; " + (prog.reason if prog.reason else
                                        f"--resume computes the {left} left" + eta))
    note = None if isinstance(spec, Outline) else spec_note(spec)
    if note:
        lines.append(note)
    hint = cpu_hint(spec, device, workers)
    if hint:
        lines.append(hint)
    lines.append("nothing was computed or written (--dry-run)")
    return "\n".join(lines)
