"""``warp-metaboly bench adjoint``: the cost of the speed's gradients by all 11 scalar
parameters (:func:`warp_metaboly.adjoint.gradients`, :data:`~warp_metaboly.adjoint.SCALARS`)
against the forward run of the same batch, the four confinements d = 0.875, 1.0, 1.375 and
unconfined repeated over the cells. Both are timed warm (kernels compiled by a small run
first); the forward run is the same driver with no parameter (the simulation's steps, no
frames stored). Writes ``adjoint_<device>.json``."""
from __future__ import annotations

import json
import os
import time

import warp as wp

from .adjoint import SCALARS, gradients
from .params import Cell, Numerics

CONFINEMENTS = (0.875, 1.0, 1.375, None)


def bench_cells(n: int) -> list[Cell]:
    """``n`` default cells, the confinements of :data:`CONFINEMENTS` in turn."""
    return [Cell(confinement=CONFINEMENTS[i % len(CONFINEMENTS)]) for i in range(n)]


def run_adjoint_bench(n_cells: int, numerics: Numerics, device: str, out_dir: str) -> dict:
    numerics = numerics.validate()
    cells = bench_cells(n_cells)
    gradients(bench_cells(len(CONFINEMENTS)), numerics, wrt=SCALARS, device=device)
    t0 = time.perf_counter()
    fwd = gradients(cells, numerics, wrt=(), device=device)
    t_fwd = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = gradients(cells, numerics, wrt=SCALARS, device=device)
    t_grad = time.perf_counter() - t0
    dev = str(wp.get_device(device))
    rep = {"device": dev, "cells": n_cells, "parameters": list(SCALARS),
           "numerics": {"n_el": numerics.n_el, "steps_per_cycle": numerics.steps_per_cycle,
                        "cycles": numerics.cycles, "squeeze_cycles": numerics.squeeze_cycles,
                        "ramp_cycles": numerics.ramp_cycles},
           "forward_s": t_fwd, "gradients_s": t_grad, "ratio": t_grad / t_fwd,
           "per_parameter": (t_grad - t_fwd) / t_fwd / len(SCALARS),
           "valid_cells": int(res.valid.sum()), "speed_um_per_s": res.value.tolist(),
           "forward_speed_equal": bool((fwd.value == res.value).all())}
    os.makedirs(out_dir, exist_ok=True)
    name = "cpu" if dev == "cpu" else dev.replace(":", "")
    with open(os.path.join(out_dir, f"adjoint_{name}.json"), "w") as f:
        json.dump(rep, f, indent=1)
    rep["file"] = os.path.join(out_dir, f"adjoint_{name}.json")
    return rep
