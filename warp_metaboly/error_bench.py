"""``warp-metaboly bench error-estimate``: the speed-error estimate against a finer run.

A sample of cells spread over confinement d_cap/d_cell (0.6 … 2.5) and wall friction µ̄ (the
default activation and ζ) runs at the base numerics through :func:`simulate.simulate`, which
gives each its speed v_h (the last whole cycle's mean) and error estimate ε
(:mod:`warp_metaboly.error_estimate`: the embedded coarser solve at 3/4·n_el, 2Δt). A
reference run of the same cells at 2× n_el and 2× steps per cycle gives the true error
|v_h − v_ref|. A point passes when ε is within a factor 3 of the true error or above it
(conservative).

Other estimators are measured from the same sample beside it, to show why the embedded one
is chosen: twins at n_el/2 and 3/4·n_el, each with Δt and 2Δt, and a Δt-only twin (n_el,
2Δt), each with p = 1, 2, 3 (:func:`candidates`); the embedded one the run computes is row
``chosen``, and it must equal its twin's p = 1 candidate ("3h/4,2dt p1"). Each row of the
report gives every estimator's ε and its ratio to the truth, and the wall gap and contact
length of the last cycle of the run, its twins and the reference.
"""
from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import warp as wp

from . import __version__, error_estimate
from .benchio import device_name, save_report
from .params import Cell, Numerics, to_dict
from .simulate import Simulation, simulate

__all__ = ["PLAN", "sample_cells", "run_error_bench", "FACTOR"]

#: an estimate passes within this factor of the true error (or above it)
FACTOR = 3.0

PLAN = {
    "full": {"confinement": (0.6, 0.875, 1.0, 1.2, 1.375, 1.5, 1.6, 1.65, 1.7, 1.8, 2.0, 2.5),
             "mu_bar": (1e-6, 1e-5, 1e-4),
             "numerics": Numerics(n_el=20, steps_per_cycle=100, cycles=3.0, output_every=5)},
    "ci": {"confinement": (1.0, 1.375), "mu_bar": (1e-5,),
           "numerics": Numerics(n_el=8, steps_per_cycle=20, cycles=2.0, output_every=5,
                                squeeze_cycles=0.25, ramp_cycles=0.25)},
}


def sample_cells(subset: str = "full") -> list[Cell]:
    p = PLAN[subset]
    return [Cell(confinement=d, mu_bar=m) for d in p["confinement"] for m in p["mu_bar"]]


#: the twins measured beside the run: name → (n_el factor, steps-per-cycle factor)
TWINS = {"h/2,2dt": (0.5, 0.5), "3h/4,2dt": (0.75, 0.5), "3h/4,dt": (0.75, 1.0),
         "h,2dt": (1.0, 0.5), "h/2,dt": (0.5, 1.0)}


def _variant(numerics: Numerics, fe: float, ft: float) -> Numerics:
    """``numerics`` with n_el × ``fe`` and steps per cycle × ``ft`` (rounded), its frames at
    the run's frame times where they divide, no estimate of its own."""
    n_el = max(4, int(round(numerics.n_el * fe)))
    spc = int(round(numerics.steps_per_cycle * ft))
    oe = math.gcd(spc, numerics.output_every * max(1, int(round(ft))))
    return dataclasses.replace(numerics, n_el=n_el, steps_per_cycle=spc, output_every=oe,
                               error_estimate="none")


def _measure(cells, numerics: Numerics, device: str) -> dict:
    """Per cell the last whole cycle's speed (µm/s), its least wall gap R − max ρ (µm; NaN
    without a wall) and max contact length (µm), and the run's wall time."""
    sim = Simulation(cells, numerics, device)
    C = len(cells)
    t = np.full((C, sim.n_times), np.nan)
    zc, rmax, cl = (np.full_like(t, np.nan) for _ in range(3))

    def on_frame(j, obs, fields, status, iters):
        t[:, j], zc[:, j] = obs["t"], obs["centroid_z"]
        rmax[:, j], cl[:, j] = obs["max_radius"], obs["contact_length"]

    t0 = time.perf_counter()
    sim.run(on_frame)
    wall = time.perf_counter() - t0
    return {"speed": error_estimate.last_cycle_speed(error_estimate.cell_speeds(
                t, zc, [c.activation.period for c in cells])),
            **_last_cycle_contact(cells, numerics, rmax, cl), "wall_time": wall,
            "n_el": numerics.n_el, "steps_per_cycle": numerics.steps_per_cycle}


def _last_cycle_contact(cells, numerics: Numerics, rmax, cl) -> dict:
    F = numerics.steps_per_cycle // numerics.output_every
    whole = int(math.floor(float(numerics.cycles) + 1e-9))
    sl = slice((whole - 1) * F, whole * F + 1)
    R = np.array([c.capillary_radius if c.has_wall else math.nan for c in cells])
    return {"gap": R - np.max(rmax[:, sl], axis=1), "contact": np.max(cl[:, sl], axis=1)}


def _verdict(est: np.ndarray, true: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        r = est / true
    return (r >= 1.0 / FACTOR) & ~np.isnan(est)


def candidates(base: Numerics, v: np.ndarray, twins: dict) -> dict:
    """Every estimator measured: |v − v_twin| / (r^p − 1) for each twin and p = 1, 2, 3, with
    r the twin's coarsening of the dominant knob (its h ratio, or 2 for the Δt-only twin)."""
    out = {}
    for name, m in twins.items():
        r = base.n_el / m["n_el"] if m["n_el"] != base.n_el else \
            base.steps_per_cycle / m["steps_per_cycle"]
        for p in (1, 2, 3):
            out[f"{name} p{p}"] = error_estimate.richardson_error(v, m["speed"], r, p)
    return out


def run_error_bench(subset: str = "full", out_dir: str | None = None,
                    device: str = "cpu") -> dict:
    """Run the sample and the reference; the report (and, with ``out_dir``,
    ``error_estimate.json`` / ``.png`` there)."""
    p = PLAN[subset]
    base = p["numerics"].validate()
    cells = sample_cells(subset)
    t0 = time.perf_counter()
    fr = simulate(cells, base, device=device)
    e = fr.error
    v = e["speed"]
    contact = _last_cycle_contact(cells, base, fr.obs["max_radius"], fr.obs["contact_length"])
    twins = {name: _measure(cells, _variant(base, fe, ft), device)
             for name, (fe, ft) in TWINS.items()}
    ref_num = _variant(base, 2.0, 2.0)
    ref = _measure(cells, ref_num, device)
    true = np.abs(v - ref["speed"])
    ests = candidates(base, v, twins)
    ests["chosen"] = e["speed_error_estimate"]
    if not np.allclose(ests["chosen"], ests["3h/4,2dt p1"], rtol=1e-9, equal_nan=True):
        raise RuntimeError("the run's embedded estimate differs from its twin's candidate "
                           "'3h/4,2dt p1'")
    rows = []
    for i, c in enumerate(cells):
        T = c.activation.period
        rows.append({"confinement": c.confinement, "mu_bar": c.mu_bar, "zeta": c.zeta,
                     "speed_um_per_cycle": v[i] * T, "speed_ref_um_per_cycle": ref["speed"][i] * T,
                     "true_error_um_per_cycle": true[i] * T, "settled": bool(e["settled"][i]),
                     "gap_um": contact["gap"][i], "contact_um": contact["contact"][i],
                     "ref_gap_um": ref["gap"][i], "ref_contact_um": ref["contact"][i],
                     "twins": {k: {"speed_um_per_cycle": m["speed"][i] * T,
                                   "gap_um": m["gap"][i], "contact_um": m["contact"][i]}
                               for k, m in twins.items()},
                     "estimates_um_per_cycle": {k: a[i] * T for k, a in ests.items()},
                     "ratio": {k: (a[i] / true[i] if true[i] > 0 else math.inf)
                               for k, a in ests.items()}})
    summary = {}
    for k, a in ests.items():
        ok = _verdict(a, true)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = a / true
        fin = r[np.isfinite(r)]
        summary[k] = {"pass": int(ok.sum()), "points": len(cells),
                      "within_factor": int(((r >= 1 / FACTOR) & (r <= FACTOR)).sum()),
                      "conservative": int((r > 1).sum()),
                      "underestimates_beyond_factor": int((r < 1 / FACTOR).sum()),
                      "median_ratio": float(np.median(fin)) if fin.size else math.nan}
    rep = {"device": device, "device_name": device_name(device), "subset": subset,
           "package_version": __version__, "warp_version": wp.config.version,
           "base": to_dict(base), "coarse": to_dict(error_estimate.coarse_numerics(base)),
           "estimator": error_estimate.protocol(base),
           "reference": to_dict(ref_num), "factor": FACTOR, "chosen": "chosen",
           "twins": {k: {"n_el": m["n_el"], "steps_per_cycle": m["steps_per_cycle"],
                         "wall_time": m["wall_time"]} for k, m in twins.items()},
           "wall_time": {"base_with_embedded": fr.wall_time, "reference": ref["wall_time"],
                         "total": time.perf_counter() - t0},
           "summary": summary, "rows": rows}
    save_report(out_dir, "error_estimate", rep, plot_error_bench if out_dir else None)
    return rep


def table(rep: dict) -> list[str]:
    """The report as printed lines: one per point, then one per estimator."""
    ch = rep["chosen"]
    out = [f"{'d':>6} {'mu_bar':>8} {'v [um/cyc]':>11} {'v_ref':>8} {'true err':>9} "
           f"{'estimate':>9} {'ratio':>7} {'settled':>7}"]
    for r in rep["rows"]:
        out.append(f"{r['confinement']:6.3f} {r['mu_bar']:8.0e} {r['speed_um_per_cycle']:11.3f} "
                   f"{r['speed_ref_um_per_cycle']:8.3f} {r['true_error_um_per_cycle']:9.3f} "
                   f"{r['estimates_um_per_cycle'][ch]:9.3f} {r['ratio'][ch]:7.2f} "
                   f"{str(r['settled']):>7}")
    for k, s in rep["summary"].items():
        out.append(f"{k:>16}: {s['pass']}/{s['points']} pass (within x{rep['factor']:g}: "
                   f"{s['within_factor']}, conservative: {s['conservative']}, under by more: "
                   f"{s['underestimates_beyond_factor']}), median ratio {s['median_ratio']:.2f}"
                   f"{'  <- chosen' if k == ch else ''}")
    return out


def plot_error_bench(rep: dict, path: str) -> str:
    """Estimate against true error (µm per cycle), log-log, the factor band shaded."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 5.2), constrained_layout=True)
    true = np.array([r["true_error_um_per_cycle"] for r in rep["rows"]])
    floor = max(np.nanmin(true[true > 0]) / 3 if np.any(true > 0) else 1e-6, 1e-9)
    lo, hi = floor, 10 * max(np.nanmax(true), floor)
    x = np.geomspace(lo, hi, 50)
    ax.fill_between(x, x / rep["factor"], x * rep["factor"], color="0.9",
                    label=f"within a factor {rep['factor']:g}")
    ax.plot(x, x, color="0.5", lw=0.8)
    # the run's own estimator and three it was chosen over
    marks = {"chosen": "o", "h/2,2dt p1": "^", "3h/4,2dt p2": "s", "h,2dt p1": "x"}
    for k, m in marks.items():
        est = np.array([r["estimates_um_per_cycle"][k] for r in rep["rows"]])
        s = rep["summary"][k]
        ax.scatter(np.maximum(true, floor), np.maximum(est, floor), marker=m,
                   s=30 if k == rep["chosen"] else 14,
                   alpha=1.0 if k == rep["chosen"] else 0.5,
                   label=(f"{'run (3h/4, 2dt, p 1)' if k == 'chosen' else k}: "
                          f"{s['pass']}/{s['points']} pass"))
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("true error |v_h - v_ref| [um per cycle]")
    ax.set_ylabel("estimate [um per cycle]")
    b, r = rep["base"], rep["reference"]
    ax.set_title(f"speed-error estimate, n_el {b['n_el']} T/{b['steps_per_cycle']} vs "
                 f"n_el {r['n_el']} T/{r['steps_per_cycle']} ({rep['device']})", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
