"""First GPU throughput figures of the batched Newton step (cell-steps per second).

    python benchmarks/gpu_throughput.py OUT.json [sizes...]
"""
import json
import sys
import time

from warp_metaboly.warpinit import init_warp

wp = init_warp()   # Warp's log at WARNING: no per-module load lines

from warp_metaboly.params import Cell, Numerics      # noqa: E402
from warp_metaboly.simulate import Simulation         # noqa: E402


def main(out, sizes):
    res = {"device_name": wp.get_device("cuda:0").name}
    confs = [0.875, 1.0, 1.375, 1.8, None]
    for prec, n in sizes:
        cells = [Cell(confinement=confs[i % 5]) for i in range(n)]
        sim = Simulation(cells, Numerics(n_el=16, steps_per_cycle=100, precision=prec), device="cuda:0")
        sim.relax_rest_shape()      # from the rest shape, as a run starts
        sim.solver.step(0)
        sim.solver.step(1)
        wp.synchronize()
        t = time.perf_counter()
        steps = 4
        for k in range(2, 2 + steps):
            sim.solver.step(k)
        wp.synchronize()
        dt = time.perf_counter() - t
        res[f"{prec}_{n}"] = {"cell_steps_per_s": n * steps / dt, "s_per_step": dt / steps,
                              "max_iters": int(sim.solver.iters.numpy().max()),
                              "status_max": int(sim.solver.status.numpy().max())}
        print(prec, n, res[f"{prec}_{n}"], flush=True)
        json.dump(res, open(out, "w"), indent=1)


if __name__ == "__main__":
    sizes = [tuple(s.split(":")) for s in sys.argv[2:]] or [("f64", "10000"), ("f32", "1000"), ("f32", "10000")]
    main(sys.argv[1], [(p, int(n)) for p, n in sizes])
