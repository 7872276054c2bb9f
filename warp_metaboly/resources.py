"""Sizes before compute: the memory, store size and wall time a run or a sweep will take.

:func:`estimate` counts, for the cells allocated at once (a run: all of them, one batch; a
sweep: a batch per worker), the bytes of their device arrays — the batch's
(``batch.make_batch``) and its solver's (``solver.StepSolver``, the deferred-segment
snapshot included), per cell, as :func:`device_bytes_per_cell` adds them up from their
shapes (tests/test_faults.py checks the sum against the arrays Warp allocates) — and of the
host copies a run keeps (``simulate.Frames``: every frame of every cell, float64), plus the
store's size uncompressed (an upper bound: zstd shrinks it). The time is the work in
cell-steps over a rate measured by ``warp-metaboly bench throughput`` (:data:`RATES`, one
core of this project's 2-core CPU, one NVIDIA H200), interpolated in the batch size,
scaled by 20/n_el (the benchmark's n_el; a step's cost grows linearly with it, as the
work-precision runs at n_el 8–32 show) and by :data:`WHOLE_RUN` (a whole run steps slower
than the benchmark's steady state): a guide to within a factor of about two, not a promise
(Newton iterations vary per scene; the phase sweep of ``sweeps/`` is estimated at 25 min
with ``--workers 2`` and took 30 on the shared 2-core CPU).

``warp-metaboly run`` and ``sweep`` print the estimate with ``--dry-run``, warn above
:data:`WARN_SECONDS`, and refuse (exit code RESOURCES, before anything is allocated) a run
whose memory exceeds what the machine has available (:func:`available_memory`) unless
``--force`` is given.
"""
from __future__ import annotations

import math
import os
import shutil
from dataclasses import dataclass
from typing import Sequence

import warp as wp

from . import geometry
from .batch import prep_steps, run_steps
from .error_estimate import coarse_numerics
from .exitcodes import ExitCode, UserFacingError
from .kernels import assemble as A
from .kernels import linalg as L
from .params import Numerics
from .simulate import OBS_NAMES, REST_STEPS

#: a run or sweep estimated longer than this gets a warning (seconds)
WARN_SECONDS = 3600.0
#: share of the available memory a run may plan to use (the rest: Python, Warp, the OS)
MEMORY_SHARE = 0.9
#: bytes of one expanded point in the driver (its Cell, label and config entry), measured
#: with tracemalloc on a 20000-point grid: ≈ 2.4 kB; rounded up
HOST_BYTES_PER_POINT = 3000

#: cell-steps per second against batch size, ``warp-metaboly bench throughput`` at n_el 20
#: (the standard scene: confinement 0.875, 1.0, 1.375, none; Newton). CPU: one core of this
#: project's 2-core CPU (Warp's CPU backend runs a launch on one thread), from
#: benchmarks/results/throughput_cpu.json; GPU: one NVIDIA H200, from
#: benchmarks/results/throughput_gpu_h200.json (an H100 is within a few tens of per cent).
RATES: dict[tuple[str, str], tuple[tuple[int, float], ...]] = {
    ("cpu", "f64"): ((1, 1285.5), (2, 1311.8), (4, 1337.0), (8, 1350.6), (16, 1332.5),
                     (32, 1268.4), (64, 890.1)),
    ("cpu", "f32"): ((1, 2066.2), (2, 2212.9), (4, 2193.2), (8, 2312.1), (16, 2316.6),
                     (32, 2182.0), (64, 2223.3)),
    ("cuda", "f64"): ((1, 86.7), (100, 3877.7), (1000, 26091.5), (10000, 133440.2),
                      (100000, 251022.8)),
    ("cuda", "f32"): ((1, 139.2), (100, 6059.9), (1000, 42753.9), (10000, 227009.0),
                      (100000, 443852.9)),
}
RATE_SOURCES = {"cpu": "benchmarks/results/throughput_cpu.json (one core of a 2-core CPU)",
                "cuda": "benchmarks/results/throughput_gpu_h200.json (one NVIDIA H200)"}
RATE_N_EL = 20
#: a whole run (rest relaxation, preparation, contact, output) steps at this share of the
#: steady rate of :data:`RATES`: one cell of the work-precision benchmark at n_el 16–32, its
#: wall time against these rates at its n_el (benchmarks/results/work_precision_cpu.json:
#: 0.67–0.84; work_precision_gpu_h200.json: 0.59–0.74); within a quarter either way, which is
#: what an estimate across machines can promise
WHOLE_RUN = {"cpu": 0.7, "cuda": 0.7}


def _quadrature_sizes(numerics: Numerics) -> tuple[int, int]:
    """(quadrature points, control points) of a cell at these numerics."""
    q = _quadrature(numerics)
    return q.nq, q.n_ctrl


def _quadrature(numerics: Numerics):
    return geometry.quadrature(numerics.n_el, numerics.n_gauss, numerics.pole_grading,
                               numerics.motor_panels)


def _point_sizes(numerics: Numerics) -> tuple[int, int, int]:
    """(all points, the surface's points, energy slots): the motor's nodes [D12] carry v⁰
    alone (``Quadrature.n_slots``)."""
    q = _quadrature(numerics)
    return q.nq, q.n_surface, q.n_slots


def device_bytes_per_cell(numerics: Numerics, pattern_rows: int = 1,
                          profile_samples: int = 1) -> int:
    """Bytes of one cell's device arrays: its share of the batch (``batch.make_batch``) and
    of the solver (``solver.StepSolver`` with the per-cell gradient gather's scratch, the
    L-BFGS history when that solver runs, and the snapshot of a deferred segment). Not
    counted: the float64 rescue batches of float32 runs (only cells that failed a step) and
    Warp's graphs. ``pattern_rows``: time rows of the longest user pattern (kind "table"),
    ``profile_samples``: samples of the longest wall profile."""
    nq, n_ctrl = _quadrature_sizes(numerics)
    _, ns, slots = _point_sizes(numerics)
    n = 4 * n_ctrl                                   # degrees of freedom (geometry.N_FIELDS)
    s = 8 if numerics.precision == "f64" else 4      # the state's float
    f8 = 8
    batch = (A.NP * s + 7 * nq * s                   # cellp, refq
             + nq * pattern_rows * f8 + profile_samples * 3 * f8     # tab, wall
             + 7 * n * s + A.NS * s + 2 * A.NR * f8  # x … d, stepv, red, redtrial
             + 4 * ns * s + (nq + 3 * ns + slots) * s  # oldq; v0q, kappa, e_vol, e_flow, e_loc
             + 9 * (2 * ns + slots) * s               # d_vol, d_flow, d_loc
             + ns * A.NH * f8                         # hxi
             + 2 * n * A.NBAND * f8 + 4 * n * f8 + 4 * f8 + 2 * n * f8  # band, fact, U, S, gradV/Q
             + 14 * f8 * (numerics.n_el if numerics.motor_panels else 1))  # motm [D12]
    solver = (10 * 4 + f8                            # the per-cell int32 flags, alpha
              + L.NI * f8 + 4 * n * f8 + 16 * f8 + L.NF * f8 + L.NWORK * n * f8  # info … work
              + n * f8 + 2 * f8)                     # gacc, rigid_scale
    if numerics.solver == "lbfgs":
        m = numerics.lbfgs_history
        solver += 2 * m * n * f8 + 2 * m * f8 + 2 * 4 + 2 * n * f8
    return int(batch + solver + snapshot_bytes_per_cell(numerics))


def snapshot_bytes_per_cell(numerics: Numerics) -> int:
    """Bytes of one cell's copy of the step arrays that a deferred segment keeps to replay
    a failed one (``solver._STEP_ARRAYS``: x, xold, xhist, g, stepv, red, oldq, kappa, v0q)."""
    nq, n_ctrl = _quadrature_sizes(numerics)
    _, ns, _ = _point_sizes(numerics)
    n, s = 4 * n_ctrl, (8 if numerics.precision == "f64" else 4)
    return int(4 * n * s + A.NS * s + A.NR * 8 + 4 * ns * s + ns * s + nq * s)


def frames_per_run(numerics: Numerics) -> int:
    """Frames a run stores: t = 0 and every ``output_every`` steps of the run."""
    return run_steps(numerics) // numerics.output_every + 1


def host_bytes_per_cell(numerics: Numerics) -> int:
    """Bytes of one cell's frames kept by ``simulate`` (``Frames``): t, the observables and
    the maximal radius, the four fields on the node grid (float64), status and iterations."""
    T, Nn = frames_per_run(numerics), numerics.n_nodes
    return T * ((1 + len(OBS_NAMES) + 1) * 8 + 4 * Nn * 8 + 2 * 4)


def run_store_bytes_per_cell(numerics: Numerics) -> int:
    """Uncompressed bytes of one cell in a run store: its frames and its solver state per
    frame (float64, for ``--resume``; BDF2 keeps the state a step before it as well)."""
    nq, n_ctrl = _quadrature_sizes(numerics)
    states = 2 if numerics.two_step else 1
    return host_bytes_per_cell(numerics) + frames_per_run(numerics) * states * 4 * n_ctrl * 8


def sweep_store_bytes_per_point(numerics: Numerics, trajectories: str) -> int:
    """Uncompressed bytes of one point in a sweep store: ≈ 30 summaries and coordinates, the
    speed per cycle, and the trajectories the spec keeps."""
    T = frames_per_run(numerics)
    cycles = max(1, int(math.ceil(numerics.cycles)))
    out = 30 * 8 + cycles * 8
    if trajectories in ("centroid", "frames"):
        out += 2 * T * 8
    if trajectories == "frames":
        out += 2 * T * numerics.n_nodes * 8
    return out


def rate(device: str, precision: str, batch: int, n_el: int) -> float:
    """Cell-steps per second of a batch of ``batch`` cells (:data:`RATES`, log-log
    interpolation, constant beyond the measured sizes), scaled to ``n_el``."""
    kind = "cuda" if device.startswith("cuda") else "cpu"
    pts = RATES[(kind, precision if precision in ("f32", "f64") else "f64")]
    b = max(1, batch)
    if b <= pts[0][0]:
        r = pts[0][1]
    elif b >= pts[-1][0]:
        r = pts[-1][1]
    else:
        for (b0, r0), (b1, r1) in zip(pts, pts[1:]):
            if b0 <= b <= b1:
                f = math.log(b / b0) / math.log(b1 / b0)
                r = math.exp(math.log(r0) + f * (math.log(r1) - math.log(r0)))
                break
    return r * RATE_N_EL / max(1, n_el)


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation (psutil, else /proc/meminfo's
    MemAvailable, else the physical pages); None when none of them answers."""
    try:
        import psutil          # optional (the test extra); /proc/meminfo stands in
        return int(psutil.virtual_memory().available)
    except Exception:  # noqa: BLE001 - psutil absent or unsupported here
        pass
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def device_free_memory(device: str) -> int | None:
    """Free bytes of a CUDA device (None on the CPU: its arrays are host memory)."""
    if not device.startswith("cuda"):
        return None
    try:
        return int(wp.get_device(device if ":" in device else "cuda:0").free_memory)
    except Exception:  # noqa: BLE001 - no such device: resolved and reported elsewhere
        return None


def free_disk(path: str) -> int | None:
    """Free bytes on the file system that would hold ``path``."""
    p = os.path.abspath(path)
    while p and not os.path.exists(p):
        p = os.path.dirname(p)
    try:
        return int(shutil.disk_usage(p or ".").free)
    except OSError:
        return None


@dataclass(frozen=True)
class Estimate:
    """What a run or sweep needs (:func:`estimate`)."""
    points: int                  # cells of a run, points of a sweep
    at_once: int                 # cells allocated at the same time (all processes)
    device_bytes: int            # device arrays of those cells
    host_bytes: int              # host memory: frames of those cells, the expanded spec
    store_bytes: int             # the store, uncompressed (an upper bound)
    cell_steps: int
    seconds: float
    rate: float                  # cell-steps/s of one batch, as used
    device: str
    parallel: int                # batches at once

    @property
    def memory_bytes(self) -> int:
        """What the machine's memory must hold: the host part, and on the CPU the device
        arrays too (they are host memory there)."""
        return self.host_bytes + (0 if self.device.startswith("cuda") else self.device_bytes)


def estimate(numerics_points: Sequence[tuple[Numerics, int]], device: str, *,
             batch_size: int | None = None, parallel: int = 1, kind: str = "run",
             trajectories: str = "none", pattern_rows: int = 1,
             profile_samples: int = 1) -> Estimate:
    """The estimate of a run (``kind="run"``: one batch of every cell) or a sweep
    (``kind="sweep"``: batches of ``batch_size`` points, ``parallel`` of them at once).
    ``numerics_points``: (numerics, points) per numerics block."""
    total = sum(n for _, n in numerics_points)
    big = max((m for m, _ in numerics_points), key=lambda m: device_bytes_per_cell(
        m, pattern_rows, profile_samples) + host_bytes_per_cell(m))
    per_batch = total if kind == "run" else max(1, min(batch_size or 1, total))
    par = 1 if kind == "run" else max(1, min(parallel, math.ceil(total / per_batch)))
    at_once = per_batch * par
    dev = at_once * device_bytes_per_cell(big, pattern_rows, profile_samples)
    host = at_once * host_bytes_per_cell(big)
    if kind == "sweep":
        host += total * HOST_BYTES_PER_POINT
        store = sum(n * sweep_store_bytes_per_point(m, trajectories) for m, n in numerics_points)
    else:
        store = sum(n * run_store_bytes_per_cell(m) for m, n in numerics_points)
    steps = sum(n * (REST_STEPS + prep_steps(m) + run_steps(m) + twin_steps(m))
                for m, n in numerics_points)
    kind_ = "cuda" if device.startswith("cuda") else "cpu"
    r = rate(device, big.precision, per_batch, big.n_el) * WHOLE_RUN[kind_]
    seconds = steps / (r * par)
    return Estimate(total, at_once, int(dev), int(host), int(store), int(steps), seconds, r,
                    device, par)


def twin_steps(numerics: Numerics) -> int:
    """The error-bar twin's steps (:func:`warp_metaboly.error_estimate.coarse_numerics`),
    counted at the run's cost per step: at ¾ of the elements a step costs about as much
    (measured, CPU: the twin of 36 cells at n_el 20, T/100, 3 cycles took 7.3 s beside the
    run's 12.1 s, 0.60; its steps are 0.52 of the run's)."""
    coarse = coarse_numerics(numerics) if numerics.error_estimate == "embedded" else None
    if coarse is None:
        return 0
    return REST_STEPS + prep_steps(coarse) + run_steps(coarse)


def gib(b: float) -> str:
    """Bytes in the unit that reads best (kB … TiB)."""
    for unit, f in (("TiB", 2 ** 40), ("GiB", 2 ** 30), ("MiB", 2 ** 20), ("kB", 1e3)):
        if b >= f:
            return f"{b / f:.3g} {unit}"
    return f"{int(b)} B"


def duration(s: float) -> str:
    """Seconds as the unit that reads best."""
    if s < 120:
        return f"{s:.3g} s"
    if s < 7200:
        return f"{s / 60:.3g} min"
    if s < 3 * 86400:
        return f"{s / 3600:.3g} h"
    return f"{s / 86400:.3g} days"


def describe(e: Estimate) -> list[str]:
    """The lines ``--dry-run`` prints."""
    kind = "cuda" if e.device.startswith("cuda") else "cpu"
    where = "device" if kind == "cuda" else "memory"
    lines = [f"memory: {gib(e.device_bytes)} of {where} arrays for {e.at_once} cells at once"
             + (f" ({e.parallel} batches)" if e.parallel > 1 else "")
             + f", {gib(e.host_bytes)} on the host; store ≤ {gib(e.store_bytes)} "
               f"(uncompressed)",
             f"time: ≈ {duration(e.seconds)} ({e.cell_steps:.3g} cell-steps at "
             f"≈ {e.rate:.3g} cell-steps/s per batch: {WHOLE_RUN[kind]:g} × the steady rate "
             f"in {RATE_SOURCES[kind]}; within about 2x)"]
    return lines


def check(e: Estimate, store: str | None = None, force: bool = False,
          dry_run: bool = False) -> list[str]:
    """Warnings for ``e`` (a long run, a store that may not fit on its disk); raises
    :class:`~warp_metaboly.exitcodes.UserFacingError` (RESOURCES) when the memory needed
    exceeds what is available, unless ``force`` (or ``dry_run``: then it is a line saying
    that the run would be refused)."""
    warnings = []
    avail = available_memory()
    need = e.memory_bytes
    problems = []
    if avail is not None and need > MEMORY_SHARE * avail:
        problems.append(f"needs ≈ {gib(need)} of memory for {e.at_once} cells at once, "
                        f"{gib(avail)} is available")
    free_dev = device_free_memory(e.device)
    if free_dev is not None and e.device_bytes > MEMORY_SHARE * free_dev:
        problems.append(f"needs ≈ {gib(e.device_bytes)} on {e.device}, {gib(free_dev)} is "
                        f"free")
    if problems:
        msg = ("does not fit this machine: " + "; ".join(problems)
               + ". Use fewer cells (or fewer frames: a larger numerics.output_every), a "
                 "sweep (batches of --batch-size points), or --force to try anyway")
        if dry_run:
            warnings.append("refused without --force: " + msg.split(". Use")[0])
        elif not force:
            raise UserFacingError(msg, ExitCode.RESOURCES)
        else:
            warnings.append("warning (--force): " + msg.split(". Use")[0])
    disk = free_disk(store) if store else None
    if disk is not None and e.store_bytes > disk:
        warnings.append(f"warning: the store may not fit its disk: up to {gib(e.store_bytes)} "
                        f"uncompressed, {gib(disk)} free there")
    if e.seconds > WARN_SECONDS:
        warnings.append(f"warning: this takes ≈ {duration(e.seconds)} "
                        f"({e.cell_steps:.3g} cell-steps); Ctrl-C stops it and --resume "
                        f"completes it later")
    return warnings
