"""Where a step's GPU time goes: per-kernel totals over a few steps of a large batch (the
host loop, so each launch is timed; Warp's CUDA activity timing), with the bytes each
kernel's arrays hold, for the roofline note.

    python benchmarks/gpu_profile.py OUT.json [--cells 10000] [--steps 5] [--precision f64]
        [--solver newton|lbfgs]
"""
import argparse
import collections
import json
import os
import time

from warp_metaboly.warpinit import init_warp

wp = init_warp()   # Warp's log at WARNING: no per-module load lines

from warp_metaboly.simulate import Simulation     # noqa: E402
from warp_metaboly.throughput import scale_numerics, scene_cells  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--cells", type=int, default=10_000)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--precision", default="f64")
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--solver", choices=("newton", "lbfgs"), default="newton")
    a = ap.parse_args()
    # bench scale's numerics: the defaults, L-BFGS with its larger iteration cap
    num = scale_numerics(a.precision, 3.0, a.solver)
    sim = Simulation(scene_cells(a.cells), num, a.device)
    sim.relax_rest_shape()
    sim.solver.loop = "host"
    for k in range(3):                      # into the squeeze, compiled and warm
        sim.solver.step(k)
    wp.synchronize_device(a.device)
    wp.timing_begin(cuda_filter=wp.TIMING_ALL)
    t = time.perf_counter()
    for k in range(3, 3 + a.steps):
        sim.solver.step(k)
    wp.synchronize_device(a.device)
    wall = time.perf_counter() - t
    res = wp.timing_end()
    tot = collections.defaultdict(lambda: [0, 0.0])
    for r in res:
        # kernels built in factories are named <factory>__locals__<kernel>_<hash>
        name = r.name.split("__locals__")[-1].rsplit("_", 1)[0] if "__locals__" in r.name else r.name
        tot[name][0] += 1
        tot[name][1] += r.elapsed
    rows = sorted(([n, c, ms] for n, (c, ms) in tot.items()), key=lambda x: -x[2])
    # The step's launches skip converged cells, so their time per launch is not that of C
    # cells' work: for the roofline, the evaluation (energy + gradient) of every cell, timed
    # alone (20 launches at the last state)
    wp.synchronize_device(a.device)
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
    for _ in range(20):
        sim.solver.evaluate()
    wp.synchronize_device(a.device)
    all_cells = collections.defaultdict(lambda: [0, 0.0])
    for r in wp.timing_end():
        name = r.name.split("__locals__")[-1].rsplit("_", 1)[0] if "__locals__" in r.name else r.name
        all_cells[name][0] += 1
        all_cells[name][1] += r.elapsed
    gpu_ms = sum(r[2] for r in rows)
    arrays = {k: v.capacity for k, v in sim.batch.arrays.items()} \
        if hasattr(sim.batch, "arrays") else {}
    from warp_metaboly.batch import cell_minor
    from warp_metaboly.benchio import device_name
    rep = {"device": str(wp.get_device(a.device)), "device_name": device_name(a.device),
           "cells": a.cells, "steps": a.steps,
           "layout": "cell" if cell_minor(a.device) else "row", "band": sim.solver.band_name,
           "precision": a.precision, "solver": a.solver, "wall_s": wall, "gpu_ms": gpu_ms,
           "cell_steps_per_s": a.cells * a.steps / wall,
           "iters_max": int(sim.solver.iters.numpy().max()),
           "factor": "block" if sim.solver.factor_block else "thread",
           "kernels": [{"name": n, "launches": c, "ms": ms, "share": ms / gpu_ms}
                       for n, c, ms in rows],
           "evaluation_all_cells": [{"name": n, "launches": c, "ms": ms}
                                    for n, (c, ms) in all_cells.items()],
           "array_bytes": arrays}
    json.dump(rep, open(a.out, "w"), indent=1)
    print(f"profile: {a.cells} cells x {a.steps} steps {a.precision} {rep['layout']} layout, {rep['band']}, {a.solver}, factor {rep['factor']}: wall {wall:.3f} s, GPU "
          f"activity {gpu_ms:.1f} ms, {rep['cell_steps_per_s']:.0f} cell-steps/s")
    for n, c, ms in rows[:20]:
        print(f"  {n:34s} {c:6d} launches {ms:9.2f} ms {100 * ms / gpu_ms:5.1f} %")
    for r in rep["evaluation_all_cells"]:
        print(f"  all {a.cells} cells: {r['name']:28s} {r['ms'] / r['launches']:.3f} ms a launch")


if __name__ == "__main__":
    main()
