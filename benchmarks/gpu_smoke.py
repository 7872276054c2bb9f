"""Short CPU/GPU agreement check of the current kernels (Newton and L-BFGS, f64 and f32; on
the GPU both the host loop and the captured-graph loop): two cells, 10 steps from a
stress-free start, states compared with the CPU host loop.

    python benchmarks/gpu_smoke.py OUT.json
"""
import json
import logging
import sys
import time

import numpy as np
import warp as wp

wp.config.quiet = True
wp.config.log_level = logging.WARNING

from warp_metaboly.params import Activation, Cell, Numerics   # noqa: E402
from warp_metaboly.simulate import Simulation                 # noqa: E402


def run(device, solver, precision, loop=None):
    act = Activation(period=12.0, width=0.2, compensate=False)
    cells = [Cell(rest_shear=0.0, confinement=0.95, activation=act),
             Cell(rest_shear=0.0, activation=act)]
    num = Numerics(n_el=8, steps_per_cycle=40, squeeze_cycles=0.0, ramp_cycles=0.0,
                   solver=solver, precision=precision, max_iter=50 if solver == "newton" else 200)
    sim = Simulation(cells, num, device=device)
    if loop is not None:
        sim.solver.loop = loop
    t = time.perf_counter()
    st = []
    for k in range(10):
        sim.solver.step(k)
        st.append(int(sim.solver.status.numpy().max()))
    return sim.batch.state(), max(st), time.perf_counter() - t


def main(out):
    res = {"device_name": wp.get_device("cuda:0").name}
    res["conditional_graphs"] = bool(wp.is_conditional_graph_supported())
    for solver, prec in (("newton", "f64"), ("lbfgs", "f64"), ("newton", "f32")):
        xc, sc, tc = run("cpu", solver, prec, "host")
        for loop in ("host", "graph"):       # the CUDA graph path against the CPU host loop
            if loop == "graph" and not res["conditional_graphs"]:
                continue
            xg, sg, tg = run("cuda:0", solver, prec, loop)
            key = f"{solver}_{prec}_{loop}"
            res[key] = {"max_state_diff_um": float(np.abs(xg - xc).max()),
                        "status_gpu": sg, "status_cpu": sc,
                        "wall_s_gpu_incl_compile": tg, "wall_s_cpu_incl_compile": tc}
            print(key, res[key], flush=True)
            json.dump(res, open(out, "w"), indent=1)


if __name__ == "__main__":
    main(sys.argv[1])
