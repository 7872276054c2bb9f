"""``warp-metaboly bench motor-rule``: the motor's own rule [D12] — accuracy and cost.

Three measurements, printed and saved (``motor_rule.json``, ``motor_rule.png``):

1. **The rule** on a smooth v⁰ with two roots over the body (``PATTERN``), against adaptive
   quadrature split at its roots and graded around them: the relative error of ∫f/|v⁰|_ε
   for ``panels`` panels over the body at several v_ε, beside a Gauss–Legendre rule with as
   many points as the panels have nodes (2·panels + 1), the only alternative that samples.
2. **The motor term** of one state at d = 1.0, n_el 64 (a uniform γ increment from the
   start), over panels per span, against the term on the surface's 16 Gauss points.
3. **Cost**: the phase spec's resolution (n_el 32, T/100, 4 Gauss points, 4 cycles) for
   cells at d = 0.875 … 1.7, without the motor's rule and with 8 panels per span, timed one
   after the other in one process on one device, with their last cycles.
"""
from __future__ import annotations

import dataclasses
import time
import warnings

import numpy as np
import warp as wp
from scipy.integrate import IntegrationWarning, quad
from scipy.optimize import brentq

from . import __version__, motor_rule
from .batch import make_batch
from .benchio import device_name, save_report
from .params import Cell, Numerics
from .simulate import simulate
from .solver import StepSolver

__all__ = ["PATTERN", "PLAN", "adaptive_integrals", "rule_errors", "run_motor_bench", "table"]


def PATTERN(u):
    """The test pattern: a travelling-wave-like v⁰ over the body u ∈ [0, 1], two roots."""
    return 0.8 * np.sin(2 * np.pi * u / 1.1 + 0.3) + 0.1 * np.cos(5 * u)


def _density(u):
    return np.exp(-u) * (1 + u ** 3)


PLAN = {
    "full": {"panels": (16, 32, 64, 128, 256, 512), "v_eps": (1e-2, 1e-3, 1e-4, 1e-6),
             "per_span": (1, 2, 4, 8, 16, 32), "n_el": 64,
             "cost_d": (0.875, 1.0, 1.375, 1.5, 1.6, 1.65, 1.7),
             "cost_numerics": Numerics(n_el=32, n_gauss=4, cycles=4, error_estimate="none")},
    "ci": {"panels": (16, 64), "v_eps": (1e-3, 1e-6), "per_span": (2, 8), "n_el": 16,
           "cost_d": (1.0,),
           "cost_numerics": Numerics(n_el=8, n_gauss=4, steps_per_cycle=20, cycles=1,
                                     squeeze_cycles=0.25, ramp_cycles=0.25,
                                     error_estimate="none")},
}


def adaptive_integrals(f, v, eps: float, a: float = 0.0, b: float = 1.0) -> np.ndarray:
    """∫ f/|v|_ε and ∫ f v/|v|_ε over [a, b] by adaptive quadrature, split at v's roots and
    graded around them over the weight's peak (the rule's reference here and in the tests)."""
    u = np.linspace(a, b, 2001)
    s = np.sign(v(u))
    brk = {a, b}
    for i in np.nonzero(s[:-1] != s[1:])[0]:
        r = brentq(v, u[i], u[i + 1], xtol=1e-15)
        width = eps / abs((v(r + 1e-6) - v(r - 1e-6)) / 2e-6)
        brk |= {x for k in range(12) for x in (r - width * 3.0 ** k, r, r + width * 3.0 ** k)
                if a < x < b}
    brk = sorted(brk)
    out = []
    with warnings.catch_warnings():          # epsrel 1e-13 meets the rounding: said, not lost
        warnings.simplefilter("ignore", IntegrationWarning)
        for g in (lambda x: f(x) / np.hypot(v(x), eps),
                  lambda x: f(x) * v(x) / np.hypot(v(x), eps)):
            out.append(sum(quad(g, lo, hi, limit=500, epsabs=0.0, epsrel=1e-13)[0]
                           for lo, hi in zip(brk[:-1], brk[1:])))
    return np.array(out)


def rule_errors(panels: int, v_eps: float, exact: float) -> tuple[float, float]:
    """(panels', Gauss's) relative error of ∫f/|v⁰|_ε over the body, ``panels`` panels
    (one span) against 2·panels + 1 Gauss–Legendre points."""
    u = np.linspace(0.0, 1.0, 2 * panels + 1)
    om, _ = motor_rule.node_weights(PATTERN(u), v_eps, panels)
    got = float(np.sum(om * _density(u)) / panels)
    x, w = np.polynomial.legendre.leggauss(2 * panels + 1)
    ug = (x + 1.0) / 2.0
    gauss = float(np.sum(w / 2.0 * _density(ug) / np.hypot(PATTERN(ug), v_eps)))
    return abs(got / exact - 1.0), abs(gauss / exact - 1.0)


def _motor_term(cell: Cell, n_el: int, panels: int, device: str) -> float:
    """The motor term (k_observe's motor·Δt) of one state: a uniform γ increment of 0.02 from
    the cell's start, v⁰ at t = 8·T/50 without a ramp."""
    num = Numerics(n_el=n_el, n_gauss=16, motor_panels=panels, steps_per_cycle=50,
                   squeeze_cycles=0.0, ramp_cycles=0.0)
    b = make_batch([cell], num, device=device)
    s = StepSolver(b)
    x0 = b.initial_state()
    x = x0 + 0.02 * np.tile([0.0, 0.0, 0.0, 1.0], b.n_ctrl)[None]
    s.value_and_grad(x, x0, 7)              # t = 8Δt: v⁰ has its sign changes
    out = wp.zeros((1, 14), dtype=wp.float64, device=device)
    s.observe(out)
    return float(out.numpy()[0, 13])


def _cost(ds, numerics: Numerics, device: str) -> dict:
    cells = [Cell(confinement=d, mu_bar=1e-5, zeta=5e-5) for d in ds]
    rows = {}
    for mp in (0, 8):
        num = dataclasses.replace(numerics, motor_panels=mp)
        # compile first: one frame of one cell
        simulate(cells[:1], dataclasses.replace(num, cycles=num.output_every / num.steps_per_cycle),
                 device=device)
        t = time.perf_counter()
        fr = simulate(cells, num, device=device)
        wall = time.perf_counter() - t
        z = np.asarray(fr["centroid_z"])
        tt = np.asarray(fr["t"][0])
        i0 = int(np.searchsorted(tt, tt[-1] - cells[0].activation.period - 1e-9))
        rows[str(mp)] = {"wall_s": wall, "last_cycle_um": (z[:, -1] - z[:, i0]).tolist()}
    return rows


def run_motor_bench(subset: str = "full", out_dir: str | None = None,
                    device: str = "cpu") -> dict:
    p = PLAN[subset]
    t0 = time.perf_counter()
    rule = []
    for ve in p["v_eps"]:
        ex = adaptive_integrals(_density, PATTERN, ve)[0]
        for n in p["panels"]:
            e_p, e_g = rule_errors(n, ve, ex)
            rule.append({"v_eps": ve, "panels": n, "nodes": 2 * n + 1, "error_panels": e_p,
                         "error_gauss": e_g})
    cell = Cell(confinement=1.0)
    term = {"surface_16": _motor_term(cell, p["n_el"], 0, device),
            "panels": {str(m): _motor_term(cell, p["n_el"], m, device) for m in p["per_span"]}}
    rep = {"device": device, "device_name": device_name(device), "package_version": __version__,
           "subset": subset, "rule": rule, "motor_term": term, "n_el": p["n_el"],
           "cost": {"confinement": list(p["cost_d"]),
                    "numerics": dataclasses.asdict(p["cost_numerics"]),
                    "rows": _cost(p["cost_d"], p["cost_numerics"], device)}}
    c = rep["cost"]["rows"]
    rep["cost"]["ratio"] = c["8"]["wall_s"] / c["0"]["wall_s"]
    rep["wall_time"] = time.perf_counter() - t0
    save_report(out_dir, "motor_rule", rep, plot_motor_bench if out_dir else None)
    return rep


def table(rep: dict) -> list[str]:
    lines = ["the rule, relative error of ∫f/|v0|_eps over the body (panels | Gauss, as many nodes):"]
    ves = sorted({r["v_eps"] for r in rep["rule"]}, reverse=True)
    lines.append("  panels " + "".join(f"   v_eps {v:<8.0e}        " for v in ves))
    for n in sorted({r["panels"] for r in rep["rule"]}):
        row = {r["v_eps"]: r for r in rep["rule"] if r["panels"] == n}
        lines.append(f"  {n:6d} " + "".join(f"   {row[v]['error_panels']:8.1e} | {row[v]['error_gauss']:8.1e}   "
                                           for v in ves))
    t = rep["motor_term"]
    ref = t["panels"][max(t["panels"], key=int)]
    lines.append(f"the motor term at d = 1.0, n_el {rep['n_el']}: surface's 16 points "
                 f"{t['surface_16']:.6g} ({t['surface_16'] / ref - 1:+.2e})")
    for m, v in t["panels"].items():
        lines.append(f"  {m:>3s} panels per span {v:.10g} ({v / ref - 1:+.2e})")
    c = rep["cost"]["rows"]
    nc = len(rep['cost']['confinement'])
    lines.append(f"cost, {nc} cell{'s' if nc > 1 else ''} at the phase spec's resolution: "
                 f"{c['0']['wall_s']:.2f} s without the rule, {c['8']['wall_s']:.2f} s with 8 "
                 f"panels ({rep['cost']['ratio']:.2f}x) on {rep['device']}")
    lines.append("  last cycle, um: " + ", ".join(
        f"d {d:g} {a:.3f} -> {b:.3f}" for d, a, b in zip(
            rep["cost"]["confinement"], c["0"]["last_cycle_um"], c["8"]["last_cycle_um"])))
    return lines


def plot_motor_bench(rep: dict, path: str) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 5))
    ves = sorted({r["v_eps"] for r in rep["rule"]}, reverse=True)
    for i, v in enumerate(ves):
        rows = sorted((r for r in rep["rule"] if r["v_eps"] == v), key=lambda r: r["panels"])
        col = f"C{i}"
        a.loglog([r["panels"] for r in rows], [r["error_panels"] for r in rows], "o-", color=col,
                 label=f"panels, v_eps {v:.0e}")
        a.loglog([r["panels"] for r in rows], [r["error_gauss"] for r in rows], "x--", color=col,
                 label=f"Gauss, v_eps {v:.0e}")
    ns = sorted({r["panels"] for r in rep["rule"]})
    a.set_xscale("log", base=2)
    a.set_xticks(ns, [str(n) for n in ns])
    a.minorticks_off()
    a.set_xlabel("panels over the body (Gauss: as many nodes)")
    a.set_ylabel("relative error of ∫ f / |v⁰|_ε")
    a.set_title("the motor's rule on a pattern with two roots")
    a.legend(fontsize=7, ncol=2, loc="upper center", bbox_to_anchor=(0.5, -0.16))
    t = rep["motor_term"]
    ms = sorted(t["panels"], key=int)
    ref = t["panels"][ms[-1]]
    b.semilogy([int(m) for m in ms[:-1]], [abs(t["panels"][m] / ref - 1) for m in ms[:-1]],
               "o-", label="panels per span")
    b.axhline(abs(t["surface_16"] / ref - 1), color="gray", ls=":",
              label="on the surface's 16 Gauss points")
    b.set_xscale("log", base=2)
    b.set_xlabel("panels per span")
    b.set_ylabel(f"motor term, relative to {ms[-1]} panels")
    b.set_title(f"d = 1.0, n_el {rep['n_el']}; cost with 8 panels {rep['cost']['ratio']:.2f}x "
                f"({rep['device_name']})", fontsize=9)
    b.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
