"""``warp-metaboly bench throughput``: cell-steps per second against batch size.

The scene: cells cycling through d_cap/d_cell = 0.875, 1.0, 1.375 and a free cell, default
activation and resolution; each batch is prepared (rest shape, then ``warm`` steps into the
squeeze, untimed) and then ``steps`` backward-Euler steps are timed (Newton, per-cell
stopping test, the default tolerance). Beside it, in the same run, the baseline a user would
write: the NumPy/SciPy reference (``reference.ReferenceModel.solve_step``, dense
finite-difference Newton) stepping one cell at a time from the same states, driven to the
same per-step stopping test family (relative gradient 1e-10, the xtol of the numerics). Both
solve the same problems: the reference's states after the timed steps are compared with the
kernels' for the first four cells (``max_state_difference``, µm). With JAX installed (the
``bench`` extra), each float64 batch up to ``jax_max_batch`` is also solved by the JAX
baseline (``jaxstep``: the same functional, jax.grad, vmap, JAX's L-BFGS), each step from the
kernels' previous state, timed after its compilation, with the largest state difference
per step (``jax_max_state_difference``, µm). The reference is timed with its BLAS pools held
to ``REFERENCE_BLAS_THREADS`` (threadpoolctl), the baseline of one cell on one core: left to
every BLAS thread of a busy machine its rate, and so every ratio against it, depends on the
machine's load (a busy 2-core machine gave 1167–3078× where one thread gave 130×). The
report records the setting (``reference_blas_threads``) and what the pools said under it
(``reference["blas"]``). Last, an unconfined batch
and a confined one (d = 1.0) of the largest size, at most ``FEATURE_BATCH_MAX``, are timed
side by side (``features``): the first runs kernels compiled without wall, friction and plug.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np
import warp as wp
from threadpoolctl import threadpool_info, threadpool_limits

from . import __version__
from .benchio import device_label, device_name, save_report
from .jaxstep import JaxStep, available as jax_available
from .kernels.assemble import S_RAMP, S_RWALL, S_T
from .params import LBFGS_MAX_ITER, Cell, Numerics
from .reference import ReferenceModel
from .simulate import Simulation
from .solver import STATUS_NAMES

__all__ = ["scene_cells", "run_throughput"]

CONFINEMENTS = (0.875, 1.0, 1.375, None)
CPU_SIZES = (1, 2, 4, 8, 16, 32, 64)
GPU_SIZES = (1, 10, 100, 1000, 10_000, 100_000)
#: the feature comparison's batch cap: 1e4 cells already fill the GPU's step (its rate at
#: 1e5 is 1.9× that at 1e4 on an H200, not the 10× of the cell count), while two more
#: preparations of 1e5 cells do not fit a 200 s GPU stage beside the rows
FEATURE_BATCH_MAX = 10_000
#: BLAS threads of the NumPy reference while it is timed: one cell on one core
REFERENCE_BLAS_THREADS = 1


def scene_cells(n: int, confinements=CONFINEMENTS) -> list[Cell]:
    return [Cell(confinement=confinements[i % len(confinements)]) for i in range(n)]


def _warp_rate(n: int, num: Numerics, device: str, warm: int, steps: int,
               confinements=CONFINEMENTS, record: bool = True):
    sim = Simulation(scene_cells(n, confinements), num, device)
    sim.relax_rest_shape()
    for k in range(warm):
        sim.solver.step(k)
    x0 = sim.batch.state()
    stepv, states = [], []
    t0 = time.perf_counter()
    for k in range(warm, warm + steps):
        sim.solver.step(k)
        if record:
            stepv.append(sim.batch["stepv"].numpy().copy())
            states.append(sim.batch.state())
    wall = time.perf_counter() - t0
    return n * steps / wall, wall, x0, sim.batch.state(), stepv, sim.rest_volume, states


def _blas_pools() -> list[dict]:
    """The BLAS pools this process has loaded and their thread counts, as threadpoolctl
    reports them (an empty list if NumPy's BLAS is not a pool threadpoolctl knows)."""
    return [{"internal_api": i.get("internal_api"), "num_threads": i.get("num_threads")}
            for i in threadpool_info() if i.get("user_api") == "blas"]


def _reference_rate(cells, num, x0, stepv, rest_volume, steps):
    """The reference's rate with its BLAS pools held to REFERENCE_BLAS_THREADS; returns
    (cell-steps/s, wall, final states, the pools as they were during the timing)."""
    with threadpool_limits(limits=REFERENCE_BLAS_THREADS, user_api="blas"):
        pools = _blas_pools()
        return (*_reference_steps(cells, num, x0, stepv, rest_volume, steps), pools)


def _reference_steps(cells, num, x0, stepv, rest_volume, steps):
    out, t0 = [], time.perf_counter()
    for c, cell in enumerate(cells):
        ref = ReferenceModel(cell, num)
        ref.V_bar = float(rest_volume[c])
        x = x0[c].reshape(-1, 4)
        dt = cell.activation.period / num.steps_per_cycle
        for s in range(steps):
            sv = stepv[s][c]
            x, _ = ref.solve_step(x, float(sv[S_T]), dt, r_wall=float(sv[S_RWALL]),
                                  ramp=float(sv[S_RAMP]), gtol=1e-10)
        out.append(x.reshape(-1))
    wall = time.perf_counter() - t0
    return len(cells) * steps / wall, wall, np.array(out)


def _jax_rate(n, num, x0, stepv, states, vbar, steps):
    """JAX vmap + L-BFGS on the same steps (from the same states); the first solve compiles
    and is not timed. Returns (cell-steps/s, max |x_jax − x_kernels| after each step, µm)."""
    cells = scene_cells(n)
    js = JaxStep(cells, num)
    dt = np.array([c.activation.period / num.steps_per_cycle for c in cells])
    data = [js.step_data(x0 if s == 0 else states[s - 1], stepv[s][:, S_T], stepv[s][:, S_RWALL],
                         stepv[s][:, S_RAMP], dt, vbar) for s in range(steps)]
    js.solve(x0, data[0], vbar)                       # compile
    diffs, t0 = [], time.perf_counter()
    for s in range(steps):
        xs = js.solve(x0 if s == 0 else states[s - 1], data[s], vbar)
        diffs.append(float(np.max(np.abs(xs.reshape(n, -1) - states[s]))))
    wall = time.perf_counter() - t0
    return n * steps / wall, diffs


def _report_head(device: str) -> dict:
    """What every throughput and scale report starts with: device, versions, the default
    numerics and the scene."""
    return {"device": str(wp.get_device(device)), "device_name": device_name(device),
            "package_version": __version__,
            "warp_version": wp.config.version, "numerics": dataclasses.asdict(Numerics()),
            "scene": "confinement 0.875, 1.0, 1.375, none, cycling"}


def run_throughput(sizes=CPU_SIZES, precisions=("f64", "f32"), device: str = "cpu",
                   steps: int = 10, warm: int = 5, out_dir: str | None = None,
                   ref_cells: int = 4, log=print, jax_max_batch: int = 64,
                   jax_steps: int = 3) -> dict:
    base = Numerics()
    rows = []
    ref = None
    head = {**_report_head(device), "reference_blas_threads": REFERENCE_BLAS_THREADS}

    def partial():
        # written after every row: a run cut by a time limit (a GPU call's stage) keeps the
        # rows it finished, marked incomplete; the figure comes with the whole report only
        save_report(out_dir, "throughput", {**head, "complete": False, "rows": rows,
                                            "reference": ref})

    for prec in precisions:
        num = dataclasses.replace(base, precision=prec)
        _warp_rate(1, num, device, 1, 1)              # compile outside the timing
        for n in sizes:
            # timed without copies to the host; the comparisons below replay the same
            # (deterministic) steps untimed with every state recorded, only where needed
            rate, wall = _warp_rate(n, num, device, warm, steps, record=False)[:2]
            row = {"precision": prec, "batch": n, "cell_steps_per_s": rate, "wall_time": wall,
                   "steps": steps}
            want_jax = prec == "f64" and n <= jax_max_batch and jax_available()
            want_ref = prec == "f64" and ref is None and bool(ref_cells)
            m = min(ref_cells, n, 4)                  # the reference's cells
            if want_jax or want_ref:
                x0, x1, stepv, vbar, states = _warp_rate(
                    n if want_jax else m, num, device, warm, steps)[2:]
            if want_jax:
                # each JAX step starts from the kernels' previous state: a per-step comparison
                j_rate, diffs = _jax_rate(n, num, x0, stepv, states, vbar,
                                          min(jax_steps, steps))
                row["jax_cell_steps_per_s"] = j_rate
                row["jax_max_state_difference"] = max(diffs)
                log(f"throughput: jax vmap+L-BFGS batch {n:>6}: {j_rate:10.1f} cell-steps/s, "
                    f"its steps differ from the kernels' by up to {max(diffs):.1e} µm")
            if want_ref:
                r_rate, r_wall, xr, pools = _reference_rate(
                    scene_cells(m), num, x0, [sv[:m] for sv in stepv], vbar, steps)
                ref = {"cells": m, "cell_steps_per_s": r_rate, "wall_time": r_wall,
                       "max_state_difference": float(np.max(np.abs(xr - x1[:m]))),
                       "compared_with_batch": n if want_jax else m,
                       "blas_threads": REFERENCE_BLAS_THREADS, "blas": pools}
                log(f"throughput: reference (NumPy, one cell at a time, "
                    f"{REFERENCE_BLAS_THREADS} BLAS thread): {r_rate:.2f} "
                    f"cell-steps/s; states differ by {ref['max_state_difference']:.1e} "
                    f"µm from the kernels'")
            rows.append(row)
            partial()
            log(f"throughput: {prec} batch {n:>6}: {rate:10.1f} cell-steps/s")
    for r in rows:
        r["speedup_vs_reference"] = r["cell_steps_per_s"] / ref["cell_steps_per_s"] \
            if ref else None
    # what a scene does not need is compiled out: an unconfined batch (no wall, friction,
    # plug kernels) against a confined one (d = 1.0) of the same size, side by side
    n_cmp = min(max(sizes), FEATURE_BATCH_MAX)
    num = dataclasses.replace(base, precision=precisions[0])
    _warp_rate(1, num, device, 1, 1, confinements=(None,))
    _warp_rate(1, num, device, 1, 1, confinements=(1.0,))
    features = {}
    for name, conf in (("unconfined", (None,)), ("confined d=1.0", (1.0,))):
        rate = _warp_rate(n_cmp, num, device, warm, steps, confinements=conf, record=False)[0]
        features[name] = rate
        log(f"throughput: {precisions[0]} batch {n_cmp} {name}: {rate:10.1f} cell-steps/s")
    report = {**head, "complete": True, "rows": rows,
              "reference": ref, "jax": "jax vmap + jax.scipy L-BFGS per row (f64)"
              if jax_available() else None,
              "features": {"batch": n_cmp, "precision": precisions[0], **features}}
    save_report(out_dir, "throughput", report, _figure)
    return report


def _figure(report: dict, path: str) -> str:
    from matplotlib.figure import Figure     # matplotlib only for the figure, not the benchmark
    fig = Figure(figsize=(6, 4))
    ax = fig.add_subplot(1, 1, 1)
    for j, prec in enumerate(dict.fromkeys(r["precision"] for r in report["rows"])):
        sel = [r for r in report["rows"] if r["precision"] == prec]
        ax.loglog([r["batch"] for r in sel], [r["cell_steps_per_s"] for r in sel], "o-",
                  color=f"C{j}", label=f"warp_metaboly {prec}")
    jx = [r for r in report["rows"] if "jax_cell_steps_per_s" in r]
    if jx:
        ax.loglog([r["batch"] for r in jx], [r["jax_cell_steps_per_s"] for r in jx], "s:",
                  color="C3", label="JAX vmap + L-BFGS, f64 (looser steps)")
    if report["reference"]:
        ax.axhline(report["reference"]["cell_steps_per_s"], color="k", ls="--",
                   label="NumPy reference, one cell at a time")
    ax.set_xlabel("batch size (cells)")
    ax.set_ylabel("cell-steps per second")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title(f"throughput, {device_label(report)}, n_el {report['numerics']['n_el']}, "
                 f"T/{report['numerics']['steps_per_cycle']}", fontsize=9)
    fig.subplots_adjust(left=0.14, right=0.97, bottom=0.13, top=0.9)
    fig.savefig(path, dpi=120)
    return path


def scale_numerics(precision: str, cycles: float, solver: str = "newton") -> Numerics:
    """The default numerics of a bench scale row."""
    extra = {"max_iter": LBFGS_MAX_ITER} if solver == "lbfgs" else {}
    return dataclasses.replace(Numerics(), precision=precision, cycles=cycles, solver=solver,
                               **extra).validate()


def run_scale(n_cells: int = 10_000, cycles: float = 3.0, precisions=("f32", "f64"),
              device: str = "cpu", out_dir: str | None = None, log=print,
              solvers=("newton",)) -> dict:
    """One whole run at scale, as a user would: ``n_cells`` cells of the throughput scene at
    the default resolution, rest shape, squeeze and ramp (the preparation), then ``cycles``
    cycles, the observations at each output time included; compiled first on a one-cell run.
    One row per (solver, precision): the wall time of the preparation and of the cycles,
    cell-steps per second of the cycles, the worst status each cell reached, and each cell's
    mean speed over the cycles, compared with the first row's (``speed_difference``: max over
    cells of |v − v₁|, over max |v₁|): run time beside error, side by side in one run."""

    head = _report_head(device)
    rows = []
    first_speed = None
    for solver, prec in [(sv, p) for sv in solvers for p in precisions]:
        label = f"{solver} {prec}"
        num = scale_numerics(prec, cycles, solver)
        _warp_rate(1, num, device, 1, 1)                 # compile outside the timing
        stamps = {}
        worst = np.zeros(n_cells, dtype=np.int32)
        ends = {}

        def on_prepared(_s, stamps=stamps):
            wp.synchronize_device(device)
            stamps["prepared"] = time.perf_counter()

        def on_frame(j, obs, fields, status, iters, worst=worst, stamps=stamps, ends=ends):
            np.maximum(worst, status, out=worst)
            z = np.array(obs["centroid_z"], dtype=np.float64)
            t = float(np.asarray(obs["t"]).ravel()[0])
            if j == 0:
                stamps["cycles_start"] = time.perf_counter()
                ends["first"] = (t, z)
            ends["last"] = (t, z)

        def on_progress(done, total, label=label):
            # a run cut short by a time limit still says how far it got and how fast
            if done % max(1, total // 10) == 0:
                log(f"scale: {label} step {done}/{total} at {time.perf_counter() - t0:.1f} s")

        t0 = time.perf_counter()
        sim = Simulation(scene_cells(n_cells), num, device)
        t_build = time.perf_counter() - t0
        sim.run(on_frame, on_prepared=on_prepared, on_progress=on_progress)
        wp.synchronize_device(device)
        t1 = time.perf_counter()
        counts = {STATUS_NAMES.get(int(k), str(k)): int(v)
                  for k, v in zip(*np.unique(worst, return_counts=True))}
        (ta, za), (tb, zb) = ends["first"], ends["last"]
        speed = (zb - za) / (tb - ta) if tb > ta else np.full(n_cells, np.nan)
        if first_speed is None:
            first_speed = speed
        scale_v = float(np.max(np.abs(first_speed))) or 1.0
        row = {"solver": solver, "precision": prec, "cells": n_cells, "cycles": cycles,
               "prep_steps": sim.n_prep, "run_steps": sim.n_run, "wall_time": t1 - t0,
               "build_s": t_build, "rest_shape_s": stamps["prepared"] - t0 - t_build,
               "squeeze_ramp_s": stamps["cycles_start"] - stamps["prepared"],
               "cycles_s": t1 - stamps["cycles_start"],
               "cycles_cell_steps_per_s": n_cells * sim.n_run / (t1 - stamps["cycles_start"]),
               "worst_status": counts,
               "speed_median": float(np.median(speed)),
               "speed_difference": float(np.max(np.abs(speed - first_speed))) / scale_v}
        rows.append(row)
        # after each precision, so a run cut by a time limit keeps the ones it finished
        save_report(out_dir, "scale", {**head,
                                       "complete": len(rows) == len(precisions) * len(solvers),
                                       "rows": rows})
        log(f"scale: {label} {n_cells} cells: {row['wall_time']:.1f} s in all (build "
            f"{t_build:.1f}, rest shape {row['rest_shape_s']:.1f}, squeeze+ramp "
            f"{row['squeeze_ramp_s']:.1f} s over {sim.n_prep} prep steps, {cycles:g} cycles "
            f"{row['cycles_s']:.1f} s = {row['cycles_cell_steps_per_s']:.0f} cell-steps/s); "
            f"worst status {counts}; speeds {row['speed_difference']:.1e} from the first "
            f"row's")
    return {**head, "complete": True, "rows": rows}
