"""Short CPU/GPU agreement check of the current kernels (Newton and L-BFGS, f64 and f32; on
the GPU both the host loop and the captured-graph loop): two cells, 10 steps from a
stress-free start, states compared with the CPU host loop (also with the motor on its own
rule, ``motor_panels = 4``). Then the default cell's rest
relaxation (D10) on both devices, and a short
run on CUDA with the host reads deferred to output times (check mode "segment", the CUDA
default) against per-step reads.

    python benchmarks/gpu_smoke.py OUT.json
"""
import json
import sys
import time

import numpy as np
from warp_metaboly.warpinit import init_warp

wp = init_warp()   # Warp's log at WARNING: no per-module load lines

from warp_metaboly.params import Activation, Cell, Numerics   # noqa: E402
from warp_metaboly.simulate import Simulation                 # noqa: E402


def run(device, solver, precision, loop=None, motor_panels=0):
    act = Activation(period=12.0, width=0.2, compensate=False)
    cells = [Cell(rest_shear=0.0, confinement=0.95, activation=act),
             Cell(rest_shear=0.0, activation=act)]
    num = Numerics(n_el=8, steps_per_cycle=40, squeeze_cycles=0.0, ramp_cycles=0.0,
                   solver=solver, precision=precision, max_iter=50 if solver == "newton" else 200,
                   motor_panels=motor_panels)
    sim = Simulation(cells, num, device=device)
    if loop is not None:
        sim.solver.loop = loop
    t = time.perf_counter()
    st = []
    for k in range(10):
        sim.solver.step(k)
        st.append(int(sim.solver.status.numpy().max()))
    return sim.batch.state(), max(st), time.perf_counter() - t


def rest(device):
    sim = Simulation([Cell(confinement=1.0), Cell()], Numerics(), device=device)
    sim.relax_rest_shape()
    return sim.rest_volume, sim.batch.state()


def frames(device, check):
    num = Numerics(n_el=12, steps_per_cycle=20, cycles=0.5, squeeze_cycles=0.1,
                   ramp_cycles=0.1, output_every=5)
    sim = Simulation([Cell(confinement=0.875), Cell(confinement=1.0)], num, device=device)
    sim.solver.check = check
    out = []
    t = time.perf_counter()
    sim.run(lambda j, obs, f, st, it: out.append((f["rho"], st, it)))
    wp.synchronize_device(device)
    return out, time.perf_counter() - t


def main(out):
    res = {"device_name": wp.get_device("cuda:0").name}
    res["conditional_graphs"] = bool(wp.is_conditional_graph_supported())
    from warp_metaboly.solver import band_kernel
    res["band_kernel"] = {"cuda:0": band_kernel("cuda:0"), "cpu": band_kernel("cpu")}
    # the last: the motor on its own rule [D12] (its moments and per-cell gathers on CUDA)
    for solver, prec, mp in (("newton", "f64", 0), ("lbfgs", "f64", 0), ("newton", "f32", 0),
                             ("newton", "f64", 4)):
        xc, sc, tc = run("cpu", solver, prec, "host", mp)
        xh = None
        for loop in ("host", "graph"):       # the CUDA graph path against the CPU host loop
            if loop == "graph" and not res["conditional_graphs"]:
                continue
            xg, sg, tg = run("cuda:0", solver, prec, loop, mp)
            key = f"{solver}_{prec}_{loop}" + (f"_motor{mp}" if mp else "")
            res[key] = {"max_state_diff_um": float(np.abs(xg - xc).max()),
                        "status_gpu": sg, "status_cpu": sc,
                        "wall_s_gpu_incl_compile": tg, "wall_s_cpu_incl_compile": tc}
            if loop == "host":
                xh = xg
            else:   # captured against uncaptured on the same GPU (Speed issue, acceptance)
                res[key]["max_diff_vs_gpu_host_um"] = float(np.abs(xg - xh).max())
            print(key, res[key], flush=True)
            json.dump(res, open(out, "w"), indent=1)
    vc, xc = rest("cpu")
    vg, xg = rest("cuda:0")
    res["rest_f64"] = {"rest_volume_cpu": vc.tolist(), "rest_volume_gpu": vg.tolist(),
                       "max_state_diff_um": float(np.abs(xg - xc).max())}
    print("rest_f64", res["rest_f64"], flush=True)
    if res["conditional_graphs"]:
        fs, ts = frames("cuda:0", "step")
        fd, td = frames("cuda:0", "segment")
        same = all(np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
                   and np.array_equal(a[2], b[2]) for a, b in zip(fs, fd)) and len(fs) == len(fd)
        res["segment_vs_step"] = {"identical": bool(same), "frames": len(fs),
                                  "wall_s_step": ts, "wall_s_segment": td}
        print("segment_vs_step", res["segment_vs_step"], flush=True)
    json.dump(res, open(out, "w"), indent=1)


if __name__ == "__main__":
    main(sys.argv[1])
