"""Roofline numbers for the energy+gradient evaluation, one Newton and one L-BFGS iteration.

FLOPs: counted statically in the C++ Warp generates for each kernel (the CPU source of the
same module the GPU compiles): every scalar arithmetic builtin in a function body, with the
bodies of the functions it calls added in (Warp emits each @wp.func as a function, their
adjoints as adj_* functions, so the count follows the call graph). Weights: add, sub, mul,
div, sqrt, neg = 1; adj_add, adj_sub = 2; adj_mul = 4; adj_div = 5; adj_sqrt = 3; min, max,
select, loads = 0. A body with a runtime loop is counted once per loop trip and flagged
(``loops``); the kernel's launch dimension multiplies the per-thread count.
Bytes: every per-cell array a kernel takes (read from its signature), at its full size, once (a lower bound on DRAM traffic for
a kernel that touches all of it; the per-cell rows of these kernels are read once per launch).

The per-cell linear algebra (k_factor, k_newton_dir, k_lbfgs_dir, k_lbfgs_update) runs
loops whose trip counts are the DOF count n, the half-bandwidth B and the history m, which a
static count sees once per trip; :func:`linalg_counts` counts those four from the loops of
kernels/linalg.py instead (one factorization attempt; each band or history array read once).

    python benchmarks/roofline.py OUT.json [--profile profile_f64.json] [--device-name H200]

With a GPU profile (benchmarks/gpu_profile.py on the device), each kernel's achieved FLOP/s
and bytes/s and their fractions of the device's peaks are added, and the fraction of its
roofline: achieved FLOP/s over min(peak FLOP/s, intensity × peak bandwidth), the bound that
applies at the kernel's own FLOP/B. ``--device-name`` names the card for a profile written
before profiles recorded it (``device_name``).
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

W = {"add": 1, "sub": 1, "mul": 1, "div": 1, "sqrt": 1, "neg": 1, "adj_add": 2, "adj_sub": 2,
     "adj_mul": 4, "adj_div": 5, "adj_sqrt": 3}
OPS = re.compile(r"wp::(" + "|".join(sorted(W, key=len, reverse=True)) + r")\(")
FUNC = re.compile(r"^static (?:WP_FORCEINLINE )?(?:CUDA_CALLABLE )?[\w:<>, ]+?\b(\w+)\(", re.M)

# per-device peaks (non-tensor FP64 / FP32 FLOP/s, DRAM B/s), from NVIDIA's data sheets
PEAKS = {"H100 80GB HBM3": (34e12, 67e12, 3.35e12), "H100 PCIe": (25.6e12, 51.2e12, 2.0e12),
         "H200": (34e12, 67e12, 4.8e12)}


def parse_functions(src: str) -> dict[str, str]:
    out, lines = {}, src.splitlines()
    i = 0
    while i < len(lines):
        m = FUNC.match(lines[i])
        if m and not lines[i].rstrip().endswith(";"):
            j = i + 1
            while j < len(lines) and lines[j] != "}":
                j += 1
            out[m.group(1)] = "\n".join(lines[i + 1:j])
            i = j
        i += 1
    return out


def flop_counts(funcs: dict[str, str]) -> tuple[dict[str, int], dict[str, bool]]:
    memo, loops = {}, {}
    names = sorted(funcs, key=len, reverse=True)
    call = re.compile(r"\b(" + "|".join(map(re.escape, names)) + r")\(") if names else None

    def count(name, depth=0):
        if name in memo:
            return memo[name]
        body = funcs[name]
        n = sum(W[o] for o in OPS.findall(body))
        loops[name] = bool(re.search(r"\bstart_(?:for|while)_\d+:", body))
        if depth < 50:
            for c in call.findall(body):
                if c != name:
                    n += count(c, depth + 1)
                    loops[name] |= loops.get(c, False)
        memo[name] = n
        return n
    for f in funcs:
        count(f)
    return memo, loops


def kernel_source(module, device="cpu") -> str:
    import warp as wp
    m = module
    wp.compile_aot_module(m, device=device)
    d = Path(wp.config.kernel_cache_dir) / m.get_module_identifier()
    return next(d.glob("*.cpp")).read_text()


def linalg_counts(n: int, B: int, m: int) -> dict[str, dict]:
    """FLOPs and bytes per cell of the banded linear algebra (kernels/linalg.py), f64.

    band solve (forward + back, B multiply-adds a row each way): 4nB + 2n; band × vector
    (symmetric, lower band stored): 2n(2B + 1); hv (band × vector + the four rank-one
    terms): 2n(2B + 1) + 16n; precondition (2 sweeps of a band solve, the Woodbury
    correction (8n + 13n), two residuals with hv and the rigid coarse step): 2(12nB + 65n);
    Cholesky (per column a pivot dot of B terms, B divisions, B(B − 1)/2 updates):
    n(B + 1)²; its tail (band_solve4 of the four Woodbury columns, UᵀZ, the rigid 2×2 from
    two hv): 16nB + 8n + 32n + 2(2n(2B + 1) + 16n)."""
    hv = 2 * n * (2 * B + 1) + 16 * n
    pre = 2 * (12 * n * B + 65 * n)
    band_b = 8 * n * (B + 1)       # one lower band (f64), read once
    vec = 8 * n
    rows = {
        "k_factor": {"flops_per_cell": n * (B + 1) ** 2 + 16 * n * B + 40 * n + 2 * hv,
                     "bytes_per_cell": 2 * band_b + 8 * vec + 2 * vec},   # band, fact, U, Z, work
        "k_newton_dir": {"flops_per_cell": pre + 4 * n,
                         "bytes_per_cell": 2 * band_b + 8 * vec + 3 * vec + 4 * vec},
        "k_lbfgs_dir": {"flops_per_cell": pre + 8 * m * n + 4 * n,
                        "bytes_per_cell": 2 * band_b + 8 * vec + 3 * vec + 4 * vec
                        + 2 * m * vec},
        "k_lbfgs_update": {"flops_per_cell": 6 * n,
                           "bytes_per_cell": 4 * vec + 2 * vec},   # x, g, prev, new pair
    }
    for r in rows.values():
        r.update(threads_per_cell=1, loops=False, counted="analytic",
                 intensity_flop_per_byte=r["flops_per_cell"] / r["bytes_per_cell"])
    return rows


def analyze(n_cells: int = 10_000) -> dict:
    from warp_metaboly.warpinit import init_warp
    wp = init_warp()
    from warp_metaboly.params import Numerics
    from warp_metaboly.simulate import Simulation
    from warp_metaboly.throughput import scene_cells
    sim = Simulation(scene_cells(4), Numerics(), "cpu")
    b, s = sim.batch, sim.solver
    nq, n = b.nq, b.n_dof
    dims = {"k_point": nq, "k_reduce": 1, "k_gather_grad": n, "k_project": 1,
            "k_point_hess": nq, "k_band": n, "k_gather": n, "k_fill_U": n}
    rows = {}
    for name, dim in dims.items():
        k = s.K.get(name) or s.SK.get(name) or s.LK.get(name)
        if k is None:
            continue
        funcs = parse_functions(kernel_source(k.module))
        fl, lp = flop_counts(funcs)
        fwd = [f for f in funcs if f.endswith("_cpu_kernel_forward")]
        per_thread = max(fl[f] for f in fwd) if fwd else 0
        rows[name] = {"flops_per_cell": per_thread * dim, "threads_per_cell": dim,
                      "loops": any(lp[f] for f in fwd)}
    # the arrays a kernel takes, from its own signature (the batch's names), so the count
    # follows the kernels; k_gather's generic src/out are the arrays the Hessian passes
    rename = {"k_gather": {"src": "d_vol", "out": "gradV"}}
    bytes_per_cell = {}
    for name in ("k_point", "k_reduce", "k_gather_grad", "k_point_hess", "k_band", "k_gather"):
        tot = 0.0
        for arg in s.K[name].adj.args:
            key = rename.get(name, {}).get(arg.label, arg.label)
            arr = b.arrays.get(key)
            if arr is not None and arr.shape[0] == b.n_cells:
                tot += arr.capacity / b.n_cells
        bytes_per_cell[name] = tot
    for name in rows:
        rows[name]["bytes_per_cell"] = bytes_per_cell.get(name)
        rows[name]["counted"] = "static"
        if rows[name]["bytes_per_cell"]:
            rows[name]["intensity_flop_per_byte"] = (rows[name]["flops_per_cell"]
                                                     / rows[name]["bytes_per_cell"])
    from warp_metaboly.kernels.assemble import BAND
    m = b.numerics.lbfgs_history
    rows.update(linalg_counts(n, int(BAND), m))
    # an iteration is its direction plus at least one evaluation (the line search's first
    # trial, accepted at α = 1 in most iterations of both solvers)
    ev = ["k_point", "k_reduce", "k_gather_grad", "k_project"]
    it = ev + ["k_point_hess", "k_band", "k_gather", "k_fill_U", "k_factor", "k_newton_dir"]
    lb = ev + ["k_lbfgs_dir", "k_lbfgs_update"]

    def tot(names, key):
        return sum(rows[k].get(key) or 0 for k in names if k in rows)
    return {"n_el": b.numerics.n_el, "nq": nq, "n_dof": n, "band": int(BAND),
            "lbfgs_history": m, "precision": "f64", "kernels": rows,
            "eval_flops_per_cell": tot(ev, "flops_per_cell"),
            "eval_bytes_per_cell": tot(ev, "bytes_per_cell"),
            "newton_iter_flops_per_cell": tot(it, "flops_per_cell"),
            "newton_iter_bytes_per_cell": tot(it, "bytes_per_cell"),
            "lbfgs_iter_flops_per_cell": tot(lb, "flops_per_cell"),
            "lbfgs_iter_bytes_per_cell": tot(lb, "bytes_per_cell")}


def with_profile(rep: dict, prof: dict, device_name: str | None = None) -> dict:
    dev = prof["device"]
    name = device_name or prof.get("device_name", dev)
    peak = next((v for k, v in PEAKS.items() if k in name), None)
    C = prof["cells"]
    f64 = prof["precision"] == "f64"
    out = []
    # the evaluation timed on every cell (gpu_profile's evaluation_all_cells) replaces the
    # step's launches of the same kernels, which skip converged cells
    every = {kr["name"]: kr for kr in prof.get("evaluation_all_cells", [])}
    for kr in [every.get(k["name"], k) for k in prof["kernels"]]:
        k = kr["name"]
        if k not in rep["kernels"] or not kr["launches"]:
            continue
        t = kr["ms"] / kr["launches"] * 1e-3
        row = rep["kernels"][k]
        fl = row["flops_per_cell"] * C / t
        by = (row.get("bytes_per_cell") or 0) * C / t
        r = {"kernel": k, "ms_per_launch": t * 1e3, "gflop_s": fl / 1e9, "gb_s": by / 1e9,
             "all_cells": k in every}
        if peak:
            pf = peak[0] if f64 else peak[1]
            r["flop_fraction"] = fl / pf
            r["bandwidth_fraction"] = by / peak[2]
            if row.get("bytes_per_cell"):
                r["roofline_fraction"] = fl / min(pf, row["intensity_flop_per_byte"] * peak[2])
        out.append(r)
    rep["achieved"] = {"device": name, "cells": C, "precision": prof["precision"],
                       "peaks": peak, "kernels": out}
    return rep


def main(argv):
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--profile", default=None)
    ap.add_argument("--device-name", default=None)
    a = ap.parse_args(argv)
    rep = analyze()
    if a.profile:
        rep = with_profile(rep, json.load(open(a.profile)), a.device_name)
    json.dump(rep, open(a.out, "w"), indent=1)
    for k, r in rep["kernels"].items():
        print(f"{k:14s} {r['flops_per_cell']:>10.0f} FLOP/cell {r.get('bytes_per_cell') or 0:>10.0f} "
              f"B/cell{'  (loops: per trip)' if r['loops'] else ''}"
              f"{'  (analytic)' if r.get('counted') == 'analytic' else ''}")
    print(f"evaluation: {rep['eval_flops_per_cell']:.0f} FLOP, {rep['eval_bytes_per_cell']:.0f} "
          f"B per cell; Newton iteration {rep['newton_iter_flops_per_cell']:.0f} FLOP, "
          f"{rep['newton_iter_bytes_per_cell']:.0f} B; L-BFGS iteration "
          f"{rep['lbfgs_iter_flops_per_cell']:.0f} FLOP, {rep['lbfgs_iter_bytes_per_cell']:.0f} B "
          f"per cell (one evaluation each)")
    for r in rep.get("achieved", {}).get("kernels", []):
        print(f"  {r['kernel']:14s} {r['ms_per_launch']:.3f} ms {r['gflop_s']:.0f} GFLOP/s "
              f"{r['gb_s']:.0f} GB/s" + (f" ({100 * r['flop_fraction']:.1f} % FLOP, "
                                         f"{100 * r['bandwidth_fraction']:.1f} % BW"
                                         + (f", {100 * r['roofline_fraction']:.1f} % of "
                                            "its roofline" if "roofline_fraction" in r
                                            else "") + ")"
                                         if "flop_fraction" in r else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
