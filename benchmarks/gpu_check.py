"""GPU smoke and consistency check: the demo on cuda:0, the same batch on CPU and GPU, and a
first throughput figure (cells × steps per second) at a few batch sizes.

    python benchmarks/gpu_check.py OUTDIR
"""
import json
import os
import sys
import time

import numpy as np
from warp_metaboly.warpinit import init_warp

wp = init_warp()   # Warp's log at WARNING: no per-module load lines

from warp_metaboly.config import demo_config          # noqa: E402
from warp_metaboly.params import Cell, Numerics       # noqa: E402
from warp_metaboly.simulate import simulate, Simulation   # noqa: E402


def main(out):
    os.makedirs(out, exist_ok=True)
    res = {"device_name": wp.get_device("cuda:0").name if wp.is_cuda_available() else None}
    cfg = demo_config()
    fr = {}
    for dev in ("cuda:0", "cpu"):
        t = time.perf_counter()
        fr[dev] = simulate(cfg.cells, cfg.numerics, names=cfg.names, device=dev,
                           store=os.path.join("/tmp", f"demo_{dev.replace(':', '')}.zarr"),
                           config_raw=cfg.raw, overwrite=True)
        res[f"demo_wall_s_{dev}"] = time.perf_counter() - t
        res[f"demo_loop_s_{dev}"] = fr[dev].wall_time
        res[f"demo_status_max_{dev}"] = int(fr[dev].status.max())
        print(dev, "demo", res[f"demo_wall_s_{dev}"], flush=True)
    d = np.abs(fr["cuda:0"]["centroid_z"] - fr["cpu"]["centroid_z"]).max()
    res["demo_centroid_maxdiff_gpu_cpu_um"] = float(d)
    res["demo_rho_maxdiff_gpu_cpu_um"] = float(np.abs(fr["cuda:0"]["rho"] - fr["cpu"]["rho"]).max())
    # throughput: n cells (mixed confinements) × 20 steps after a warm-up
    confs = [0.875, 1.0, 1.375, 1.8, None]
    for prec in ("f64", "f32"):
        for n in (1, 100, 1000, 10000):
            cells = [Cell(confinement=confs[i % 5]) for i in range(n)]
            num = Numerics(n_el=16, steps_per_cycle=100, precision=prec)
            sim = Simulation(cells, num, device="cuda:0")
            sim.relax_rest_shape()  # from the rest shape, as a run starts
            for k in range(3):
                sim.solver.step(k)
            wp.synchronize()
            t = time.perf_counter()
            steps = 10
            for k in range(3, 3 + steps):
                sim.solver.step(k)
            wp.synchronize()
            dt = time.perf_counter() - t
            res[f"throughput_{prec}_{n}"] = n * steps / dt
            res[f"iters_{prec}_{n}"] = int(sim.solver.iters.numpy().max())
            print(prec, n, "cell-steps/s", n * steps / dt, flush=True)
            json.dump(res, open(os.path.join(out, "gpu_check.json"), "w"), indent=1)
    json.dump(res, open(os.path.join(out, "gpu_check.json"), "w"), indent=1)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "gpu_out")
