"""``warp-metaboly bench work-precision``: error of the gait against wall time, per knob.

The standard scene: one cell at d_cap/d_cell = 1.0, the default activation, ``cycles``
cycles after the preparation. The reference run is float64 with 4× the default elements,
Δt/8 and a tight solver tolerance (``reference_numerics``). Each knob is varied alone from
the default ``Numerics`` (n_el, steps_per_cycle, the solver tolerance for Newton and
L-BFGS, the precision) and every run is compared with the reference:

``speed_error``
    max over cycles k of |v_k − v_k,ref| / |v_k,ref| (v_k the mean centroid speed of cycle
    k, ``gait.cycle_speeds``), relative.
``shape_error``
    max over the node grid of |ρ − ρ_ref| and |(z − z_c) − (z − z_c)_ref| at the final frame,
    over the reference's body length L (``gait.mean_body_length``: the mean of max z − min z
    over its last whole cycle, the same L as the gait summaries; nodes are material points at
    fixed u, so the grids match).

Wall time is that of ``Simulation.run`` (preparation included, kernels compiled beforehand
by a warm-up run of the same variant). The observed orders in h = 1/n_el and in Δt are the
least-squares slopes of log(speed error) against log(h) and log(Δt) over the points of each
knob whose error is above 10× the reference's own tolerance. ``default_choice`` is the
cheapest run with speed error ≤ 1 %.
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np
import warp as wp

from . import __version__
from .batch import features_for
from .benchio import declutter, device_label, device_name, save_report
from .gait import cycle_speeds, frames_per_cycle, mean_body_length
from .params import LBFGS_MAX_ITER, Cell, Numerics
from .simulate import Simulation

__all__ = ["reference_numerics", "knob_points", "run_work_precision", "observed_order"]

#: the relative speed error a default choice must stay within
SPEED_TARGET = 1e-2

PLAN = {
    "full": {"n_el": (8, 10, 12, 16, 20, 24, 32), "steps_per_cycle": (25, 50, 100, 200, 400),
             "tol": (1e-3, 1e-4, 1e-6, 1e-8), "precision": ("f32", "f64"),
             "ref_factor": (4, 8), "cycles": 2.0},
    "ci": {"n_el": (6,), "steps_per_cycle": (40,), "tol": (1e-4,), "precision": ("f64",),
           "ref_factor": (2, 2), "cycles": 1.0},
}


def base_numerics(subset: str) -> Numerics:
    if subset == "full":
        return Numerics(cycles=PLAN["full"]["cycles"])
    return Numerics(n_el=6, steps_per_cycle=20, output_every=1, cycles=1.0,
                    squeeze_cycles=0.25, ramp_cycles=0.25, n_nodes=33)


def reference_numerics(base: Numerics, subset: str = "full") -> Numerics:
    fe, ft = PLAN[subset]["ref_factor"]
    return dataclasses.replace(base, n_el=base.n_el * fe, steps_per_cycle=base.steps_per_cycle * ft,
                               output_every=base.output_every * ft, xtol=1e-12,
                               translation_rtol=1e-10, max_iter=200)


def _tol(base: Numerics, rtol: float) -> dict:
    # xtol follows the translation tolerance: the bound on a control point's last correction
    # (µm) ~ rtol × the step's translation scale v_max·Δt (≈ 0.08 µm at the defaults)
    return {"translation_rtol": rtol, "xtol": max(1e-12, rtol * 1e-4)}


def knob_points(subset: str = "full") -> list[tuple[str, Any, Numerics]]:
    """[(knob, value, numerics)] of the plan, each knob varied alone from the base."""
    p = PLAN[subset]
    base = base_numerics(subset)
    pts = []
    for n in p["n_el"]:
        pts.append(("n_el", n, dataclasses.replace(base, n_el=n)))
    for s in p["steps_per_cycle"]:
        oe = max(1, s // (base.steps_per_cycle // base.output_every))
        pts.append(("steps_per_cycle", s, dataclasses.replace(base, steps_per_cycle=s,
                                                              output_every=oe)))
    for t in p["tol"]:
        pts.append(("tol newton", t, dataclasses.replace(base, **_tol(base, t))))
        pts.append(("tol lbfgs", t, dataclasses.replace(base, solver="lbfgs", max_iter=LBFGS_MAX_ITER,
                                                        **_tol(base, t))))
    for pr in p["precision"]:
        pts.append(("precision", pr, dataclasses.replace(base, precision=pr)))
    return [(k, v, n.validate()) for k, v, n in pts]


def _run(cell: Cell, num: Numerics, device: str, warm: set) -> dict:
    key = (num.precision, num.solver, features_for([cell]), device)
    if key not in warm:       # compile this variant outside the timing
        w = dataclasses.replace(num, n_el=6, steps_per_cycle=20, output_every=1, cycles=0.05,
                                squeeze_cycles=0.0, ramp_cycles=0.0)
        Simulation([cell], w, device).run(lambda *a: None)
        warm.add(key)
    sim = Simulation([cell], num, device)
    t, zc, rho, z, st = [], [], [], [], []

    def on_frame(j, obs, fields, status, iters):
        t.append(float(obs["t"][0]))
        zc.append(float(obs["centroid_z"][0]))
        rho.append(fields["rho"][0].copy())
        z.append(fields["z"][0].copy())
        st.append(int(status[0]))
    t0 = time.perf_counter()
    sim.run(on_frame)
    wall = time.perf_counter() - t0
    return {"t": np.array(t), "zc": np.array(zc), "rho": np.array(rho), "z": np.array(z),
            "status": np.array(st), "wall_time": wall}


def _cycle_speeds(r: dict, period: float) -> np.ndarray:
    return cycle_speeds(r["t"], r["zc"], frames_per_cycle(r["t"], period))


def _errors(r: dict, ref: dict, period: float) -> dict:
    v, vr = _cycle_speeds(r, period), _cycle_speeds(ref, period)
    n = min(len(v), len(vr))
    speed_err = float(np.max(np.abs(v[:n] - vr[:n]) / np.maximum(np.abs(vr[:n]), 1e-12)))
    # the gait's L, not the first frame's: the first frame is the squeezed start, whose length
    # differs from the crawling body's by the confinement
    L = mean_body_length(ref["z"], frames_per_cycle(ref["t"], period))
    zr = ref["z"][-1] - ref["zc"][-1]
    zz = r["z"][-1] - r["zc"][-1]
    shape_err = float(max(np.max(np.abs(r["rho"][-1] - ref["rho"][-1])),
                          np.max(np.abs(zz - zr))) / L)
    return {"speed_error": speed_err, "shape_error": shape_err,
            "speeds": v.tolist(), "speeds_ref": vr.tolist()}


def observed_order(x: np.ndarray, err: np.ndarray, floor: float = 0.0) -> float:
    """Least-squares slope of log err against log x over the points with err > floor."""
    x, err = np.asarray(x, float), np.asarray(err, float)
    m = np.isfinite(err) & (err > floor) & (x > 0)
    if m.sum() < 2:
        return math.nan
    return float(np.polyfit(np.log(x[m]), np.log(err[m]), 1)[0])


def run_work_precision(subset: str = "full", out_dir: str | None = None, device: str = "cpu",
                       log=print, confinement: float = 1.0,
                       reference_device: str | None = None) -> dict:
    """Run the plan; returns the report (and writes work_precision.json / .png).
    ``confinement``: d_cap/d_cell of the scene (1.0, the standard scene that sets the default
    resolution; another value checks that resolution for another scene, e.g. 1.8, whose
    marginal contact converges more slowly: docs/status.md). ``reference_device``: where the
    reference runs (default ``device``). Its numbers do not depend on the device beyond
    rounding (the kernels agree to ~1e-12 µm across devices), but one cell is latency-bound
    on a GPU: on an H200 the full plan's reference (n_el 80, T/800) ran past 120 s, against
    8.8 s on one CPU core, so a GPU benchmark takes its reference from the CPU."""
    cell = Cell(confinement=confinement).validate()
    base = base_numerics(subset)
    ref_num = reference_numerics(base, subset).validate()
    warm: set = set()
    t0 = time.perf_counter()
    ref_dev = reference_device or device
    ref = _run(cell, ref_num, ref_dev, warm)
    log(f"work-precision: reference (n_el {ref_num.n_el}, T/{ref_num.steps_per_cycle}, "
        f"f64, rtol {ref_num.translation_rtol:g}, {ref_dev}) {ref['wall_time']:.1f} s")
    period = cell.activation.period
    head = {"device": str(wp.get_device(device)), "device_name": device_name(device),
            "subset": subset,
            "package_version": __version__, "warp_version": wp.config.version,
            "scene": {"confinement": confinement, "activation": "default",
                      "cycles": base.cycles},
            "base": dataclasses.asdict(base), "reference": dataclasses.asdict(ref_num),
            "reference_wall_time": ref["wall_time"],
            "reference_device": str(wp.get_device(ref_dev)),
            "reference_device_name": device_name(ref_dev),
            "reference_speeds": _cycle_speeds(ref, period).tolist()}
    rows = []
    done: dict = {}        # a knob value equal to the base is run once
    for knob, value, num in knob_points(subset):
        if num not in done:
            done[num] = _run(cell, num, device, warm)
        r = done[num]
        e = _errors(r, ref, period)
        ok = bool(np.all(np.isin(r["status"], (1, 5))))
        rows.append({"knob": knob, "value": value, "n_el": num.n_el,
                     "steps_per_cycle": num.steps_per_cycle, "solver": num.solver,
                     "precision": num.precision, "translation_rtol": num.translation_rtol,
                     "xtol": num.xtol, "wall_time": r["wall_time"], "all_converged": ok, **e})
        # a run cut by a time limit (a GPU call's stage) keeps the points it finished
        save_report(out_dir, "work_precision", {**head, "complete": False, "runs": rows})
        log(f"  {knob:>16} = {value!s:>6}: speed err {e['speed_error']:.2e}, shape err "
            f"{e['shape_error']:.2e}, {r['wall_time']:6.2f} s" + ("" if ok else " (failures)"))
    orders = {}
    for knob, xkey in (("n_el", "h"), ("steps_per_cycle", "dt")):
        sel = [r for r in rows if r["knob"] == knob]
        x = np.array([1.0 / r["value"] for r in sel])
        orders[xkey] = observed_order(x, np.array([r["speed_error"] for r in sel]),
                                      floor=1e-6)
    good = [r for r in rows if r["speed_error"] <= SPEED_TARGET and r["all_converged"]]
    choice = min(good, key=lambda r: r["wall_time"]) if good else None
    report = {**head, "complete": True, "observed_order": orders, "default_choice": choice,
              "runs": rows, "wall_time": time.perf_counter() - t0}
    save_report(out_dir, "work_precision", report, _figure)
    return report


def _figure(report: dict, path: str) -> str:
    """Wall time against the speed and the shape error, one line per knob (each point
    labelled with the knob's value where there is room); red crosses: some step did not
    converge; open squares: the speed error is above the 1 % target. The device is named in
    the title."""
    # matplotlib only for the figure, not the benchmark
    from matplotlib.figure import Figure
    from matplotlib.ticker import LogFormatter
    fig = Figure(figsize=(11, 4.8), layout="constrained")
    labels, handles = [], {}
    runs = report["runs"]
    knobs = list(dict.fromkeys(r["knob"] for r in runs))
    for i, metric in enumerate(("speed_error", "shape_error")):
        ax = fig.add_subplot(1, 2, i + 1)
        for j, knob in enumerate(knobs):
            sel = [r for r in runs if r["knob"] == knob]
            e = np.array([max(r[metric], 1e-16) for r in sel])
            w = np.array([r["wall_time"] for r in sel])
            (ln,) = ax.loglog(e, w, "o-", color=f"C{j}", ms=5)
            handles.setdefault(knob, ln)
            for r, x, y in zip(sel, e, w):
                labels.append(ax.annotate(f"{r['value']:g}" if isinstance(r["value"], float)
                                          else str(r["value"]), (x, y), fontsize=6,
                                          xytext=(3, 3), textcoords="offset points",
                                          color=f"C{j}"))
        bad = [r for r in runs if not r.get("all_converged", True)]
        if bad:
            (h,) = ax.loglog([max(r[metric], 1e-16) for r in bad],
                             [r["wall_time"] for r in bad], "x", color="red", ms=9, mew=2)
            handles.setdefault("solver did not converge at some step", h)
        if metric == "speed_error":
            far = [r for r in runs if r["speed_error"] > SPEED_TARGET]
            if far:
                (h,) = ax.loglog([r["speed_error"] for r in far], [r["wall_time"] for r in far],
                                 "s", mfc="none", mec="k", ms=9, mew=0.8)
                handles.setdefault(f"speed error above the {SPEED_TARGET:.0%} target", h)
            h = ax.axvline(SPEED_TARGET, color="k", lw=0.6, ls="--")
            handles.setdefault(f"{SPEED_TARGET:.0%} speed-error target", h)
        ax.set_xlabel(metric.replace("_", " ") + " (relative, against the reference)")
        ax.set_ylabel("wall time [s]")
        ax.yaxis.set_major_formatter(LogFormatter())       # "2", not "2 × 10⁰"
        ax.yaxis.set_minor_formatter(LogFormatter(labelOnlyBase=False,
                                                  minor_thresholds=(1, 0.4)))
        ax.grid(alpha=0.3, which="both")
    fig.legend(list(handles.values()), list(handles), loc="outside lower center",
               ncol=min(len(handles), 5), fontsize=7, frameon=False)
    o = report["observed_order"]
    fig.suptitle(f"work-precision on {device_label(report)}, d = "
                 f"{report['scene']['confinement']:g}: observed order in h {o['h']:.2f}, "
                 f"in Δt {o['dt']:.2f}", fontsize=9)
    declutter(fig, labels)
    fig.savefig(path, dpi=120)
    return path
