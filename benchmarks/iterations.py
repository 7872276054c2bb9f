"""Newton (and L-BFGS) iterations per step at several resolutions, on the demo's cells over
preparation + one cycle, and the per-step centroid displacement against the NumPy reference
driven to a 1e-10 relative gradient (every 10th step, confined cells).

    python benchmarks/iterations.py [OUT.json]
"""
import json
import sys
import time

import numpy as np
from warp_metaboly.warpinit import init_warp

wp = init_warp()   # Warp's log at WARNING: no per-module load lines

from warp_metaboly.config import demo_config          # noqa: E402
from warp_metaboly.reference import ReferenceModel    # noqa: E402
from warp_metaboly.simulate import Simulation          # noqa: E402
import dataclasses                                     # noqa: E402


def centroid(ref, x):
    return ref.observables(x, x, 1.0, 0.0)["centroid_z"]


def main(out):
    cfg = demo_config()
    res = {}
    for solver in ("newton", "lbfgs"):
        for n_el in (8, 16, 32):
            num = dataclasses.replace(cfg.numerics, n_el=n_el, cycles=1.0, solver=solver,
                                      max_iter=50 if solver == "newton" else 300)
            sim = Simulation(cfg.cells, num, device="cpu")
            sim.relax_rest_shape()
            refs = [ReferenceModel(c, num) for c in cfg.cells] if solver == "newton" else None
            for i, ref in enumerate(refs or []):
                ref.V_bar = float(sim.rest_volume[i])      # the target set by the preparation
            its, errs = [], []
            t0 = time.perf_counter()
            total = sim.n_prep + sim.n_run
            for k in range(total):
                xold = sim.batch.state()
                sim.solver.step(k)
                its.append(sim.solver.iters.numpy().copy())
                if refs is not None and n_el <= 16 and k >= sim.n_prep and k % 10 == 0:
                    x = sim.batch.state()
                    for c, (cell, ref) in enumerate(zip(cfg.cells, refs)):
                        if cell.confinement is None:
                            continue
                        dt = cell.activation.period / num.steps_per_cycle
                        t_new = float(sim.batch["stepv"].numpy()[c, 0])
                        r_wall = float(sim.batch["stepv"].numpy()[c, 1])
                        xo = xold[c].reshape(-1, 4)
                        xr, info = ref.solve_step(xo, t_new, dt, r_wall=r_wall, gtol=1e-10)
                        dk = centroid(ref, x[c].reshape(-1, 4)) - centroid(ref, xo)
                        dr = centroid(ref, xr) - centroid(ref, xo)
                        if abs(dr) > 1e-9:
                            errs.append(abs(dk - dr) / abs(dr))
            its = np.array(its)
            key = f"{solver}_n_el{n_el}"
            res[key] = {"median_iters": float(np.median(its)), "max_iters": int(its.max()),
                        "wall_s": time.perf_counter() - t0, "steps": total,
                        "status_max": int(sim.solver.status.numpy().max())}
            if errs:
                res[key]["centroid_step_rel_err_max"] = float(np.max(errs))
                res[key]["centroid_step_rel_err_median"] = float(np.median(errs))
                res[key]["n_compared"] = len(errs)
            print(key, res[key], flush=True)
    if out:
        json.dump(res, open(out, "w"), indent=1)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else None)
