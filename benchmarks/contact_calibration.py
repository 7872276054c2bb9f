"""The measurements behind ``warp_metaboly.contact``: wall penetration against confinement and
contact stiffness, and the speed's sensitivity to the chosen stiffness.

    python benchmarks/contact_calibration.py penetration [OUT.json]
    python benchmarks/contact_calibration.py speed [OUT.json]

``penetration``: the default cell at each d_cap/d_cell of ``contact.TABLE_D`` and each k of
``contact.TABLE_K`` (δ = 0.1 µm), under the two numerics the rule is taken from (the stress
matrix's: n_el 12, T/100, preparation 0.25 + 0.25 cycles, 0.5 cycles; and the default: n_el 20,
T/100, preparation 0.5 + 1, one cycle); per cell the worst (max ρ − r)/r over the stored
frames, Newton's most iterations in a step and the steps that needed sub-steps.
``speed``: at d = 0.6, 0.875, 1.0, 1.375, 1.8 (default numerics, 3 cycles) the last cycle's
displacement with the rule's k and with 0.5 and 2 times it.
"""
import dataclasses
import json
import math
import sys
import time

import numpy as np
from warp_metaboly.warpinit import init_warp

wp = init_warp()

from warp_metaboly import contact                    # noqa: E402
from warp_metaboly.params import Cell, Numerics      # noqa: E402
from warp_metaboly.simulate import Simulation        # noqa: E402
from warp_metaboly.solver import FAILED, RECOVERED   # noqa: E402

NUMERICS = {
    "stress": Numerics(n_el=12, squeeze_cycles=0.25, ramp_cycles=0.25, cycles=0.5, n_nodes=33,
                       steps_per_cycle=100, output_every=5, error_estimate="none"),
    "default": Numerics(cycles=1.0, error_estimate="none"),
}


def run(cells, num):
    """Per cell: worst penetration, most iterations, recovered and failed frames, and the
    last cycle's centroid displacement (µm; NaN for a run shorter than a cycle)."""
    sim = Simulation(cells, num, "cpu")
    mr, st, it, cz = [], [], [], []

    def on_frame(j, obs, fields, status, iters):
        # copies: on the CPU the observables are views of a buffer the next frame overwrites
        mr.append(np.array(obs["max_radius"], copy=True))
        st.append(np.array(status, copy=True))
        it.append(np.array(iters, copy=True))
        cz.append(np.array(obs["centroid_z"], copy=True))
    t0 = time.perf_counter()
    sim.run(on_frame)
    wall = time.perf_counter() - t0
    mr, st, it, cz = map(np.array, (mr, st, it, cz))
    per = num.steps_per_cycle // num.output_every
    out = []
    for c, cell in enumerate(cells):
        r = cell.capillary_radius
        out.append({"confinement": cell.confinement, "k_contact": cell.k_contact,
                    "delta": cell.delta, "penetration": float(np.max(mr[:, c] - r) / r),
                    "max_iterations": int(it[:, c].max()),
                    "recovered_frames": int(np.sum(st[:, c] == RECOVERED)),
                    "failed_frames": int(np.sum(st[:, c] == FAILED)),
                    "last_cycle": float(cz[-1, c] - cz[-1 - per, c]) if len(cz) > per
                    else math.nan})
    return out, wall


def penetration():
    cells = [Cell(confinement=d, k_contact=k) for d in contact.TABLE_D for k in contact.TABLE_K]
    report = {}
    for name, num in NUMERICS.items():
        res, wall = run(cells, num)
        report[name] = {"numerics": dataclasses.asdict(num), "wall_time": wall, "cells": res}
        print(f"{name}: {len(cells)} cells, {wall:.1f} s")
        for d in contact.TABLE_D:
            row = [r for r in res if r["confinement"] == d]
            print(f"  d = {d:<6g}" + "".join(f" {100 * r['penetration']:7.3f}" for r in row)
                  + "   max it " + ",".join(str(r["max_iterations"]) for r in row)
                  + "   recovered " + str(sum(r["recovered_frames"] for r in row)))
    worst = [[max(100 * next(r["penetration"] for r in report[n]["cells"]
                             if r["confinement"] == d and r["k_contact"] == k)
                  for n in NUMERICS) for k in contact.TABLE_K] for d in contact.TABLE_D]
    print("worst of the two, % (rows TABLE_D, columns TABLE_K):")
    for d, row in zip(contact.TABLE_D, worst):
        print(f"    ({', '.join(f'{p:.3g}' for p in row)}),   # d = {d:g}")
    report["worst_percent"] = worst
    return report


def speed():
    num = Numerics(cycles=3.0, error_estimate="none")
    ds = (0.6, 0.875, 1.0, 1.375, 1.8)
    factors = (0.5, 1.0, 2.0)
    cells = []
    for d in ds:
        k = Cell(confinement=d).k_contact          # the rule's choice
        cells += [Cell(confinement=d, k_contact=f * k) for f in factors]
    res, wall = run(cells, num)
    print(f"speed: {len(cells)} cells, {wall:.1f} s; last cycle's displacement, µm")
    print("  d       k_auto   x0.5      x1        x2        (x0.5, x2 relative to x1)")
    for i, d in enumerate(ds):
        lo, mid, hi = (res[3 * i + j]["last_cycle"] for j in range(3))
        rel = [(v - mid) / abs(mid) if mid else math.nan for v in (lo, hi)]
        print(f"  {d:<6g} {res[3 * i + 1]['k_contact']:8.4g} {lo:9.4f} {mid:9.4f} {hi:9.4f}"
              f"   {100 * rel[0]:+.2f} %, {100 * rel[1]:+.2f} %   "
              f"pen {100 * res[3 * i + 1]['penetration']:.2f} %")
    return {"numerics": dataclasses.asdict(num), "wall_time": wall, "factors": factors,
            "cells": res}


if __name__ == "__main__":
    what = sys.argv[1] if len(sys.argv) > 1 else "penetration"
    rep = {"penetration": penetration, "speed": speed}[what]()
    if len(sys.argv) > 2:
        with open(sys.argv[2], "w", encoding="utf-8") as f:
            json.dump(rep, f, indent=1, default=str)
