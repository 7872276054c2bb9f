"""Exact gradients against central differences of the forward run, on any device: the check of
``tests/test_adjoint.py`` and of ``warp-metaboly bench gradient-check``.

Scene: the four confinements d = 0.875, 1.0, 1.375 and unconfined, the default cell with
activation wavelength 1.1 (the default 1.0 is the parameter's lower bound, where a central
difference cannot go), n_el 16, T/40, one cycle after a 0.25 + 0.25 cycle preparation, tight
tolerances. Each of the 11 scalar parameters (:data:`warp_metaboly.adjoint.SCALARS`) is
differenced at two relative steps, h and h/2 (:data:`FD_STEP`), all copies in one batch; a
gradient passes where |g − fd| ≤ tol·scale + 2·|fd_h − fd_h/2|, scale = max(|fd|, 1 % of
|J|/|θ|) (the floor: a parameter the objective hardly depends on, K, is compared on the scale
of a 1 % change of J per unit of ln θ), tol = :data:`TOL` except where :data:`ROUGH` says.
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Sequence

import numpy as np
import warp as wp

from .adjoint import SCALARS, gradients, parameter_value
from .fit import with_value
from .params import Activation, Cell, Numerics

NUMERICS = Numerics(n_el=16, steps_per_cycle=40, cycles=1.0, output_every=40,
                    squeeze_cycles=0.25, ramp_cycles=0.25, xtol=1e-10, translation_rtol=1e-10)
ACTIVATION = Activation(wavelength=1.1)
CONFINEMENTS = (0.875, 1.0, 1.375, None)
#: relative steps of the differences: small where the pattern moves the motor's clip point
#: (v⁰ = clip(…, ±v_max) makes the run piecewise smooth in the pattern), larger for K (its
#: effect on the speed is ~1e-5 of it, under the run's rounding at 1e-4)
FD_STEP = {**dict.fromkeys(SCALARS, 1e-4), "K": 1e-3, "activation.shear": 1e-6,
           "activation.width": 1e-6, "activation.wavelength": 1e-6}
TOL = 1e-5
#: the power at d = 1.375, in and out of a stiff contact (δ = 0.1 µm) every cycle, is resolved
#: to ~1e-3 only: its tangent moves by 3e-4 between relative steps 3e-6 and 3e-5, its forward
#: differences by up to 4e-3 between h and h/2 (docs/model.md, "Gradients")
ROUGH = {("power", 1.375): 2e-3}


def cells() -> list[Cell]:
    return [Cell(confinement=d, activation=ACTIVATION) for d in CONFINEMENTS]


def central(objective: str, shrink: float, device: str) -> dict[str, np.ndarray]:
    """Central differences of the forward run's ``objective`` by every parameter of
    :data:`SCALARS` at relative steps FD_STEP·``shrink``, all copies of the cells in one batch."""
    base, names = cells(), SCALARS
    batch = [with_value(c, n, parameter_value(c, n) * (1 + s * FD_STEP[n] * shrink))
             for n in names for s in (1, -1) for c in base]
    run = gradients(batch, NUMERICS, objective=objective, wrt=(), device=device)
    if not run.valid.all():
        raise RuntimeError(f"a perturbed run of {objective!r} needed the sub-step recovery")
    v = run.value.reshape(len(names), 2, len(base))
    return {n: (v[k, 0] - v[k, 1]) / (2 * FD_STEP[n] * shrink *
                                      np.array([parameter_value(c, n) for c in base]))
            for k, n in enumerate(names)}


def compare(objective: str, g: np.ndarray, value: np.ndarray, fd: np.ndarray, fd2: np.ndarray,
            name: str) -> dict:
    """Per cell: the error of ``g`` against ``fd`` on the scale above, the differences' own
    spread, the tolerance and whether it passes."""
    theta = np.array([parameter_value(c, name) for c in cells()])
    scale = np.maximum(np.abs(fd), 1e-2 * np.abs(value) / np.abs(theta))
    err = np.abs(g - fd) / scale
    spread = np.abs(fd - fd2) / scale
    tol = np.array([ROUGH.get((objective, d), TOL) for d in CONFINEMENTS])
    return {"error": err, "spread": spread, "tol": tol, "ok": err <= tol + 2 * spread}


def run_check(objectives: Sequence[str], device: str, out_dir: str | None = None) -> dict:
    """Every objective's gradients by all :data:`SCALARS` on ``device`` against its central
    differences; returns (and writes ``gradient_check_<device>.json``) the report."""
    dev = str(wp.get_device(device))
    rep = {"device": dev, "numerics": dataclasses.asdict(NUMERICS),
           "confinements": [d if d is not None else "none" for d in CONFINEMENTS],
           "tolerance": TOL, "objectives": {}}
    t0 = time.perf_counter()
    for obj in objectives:
        res = gradients(cells(), NUMERICS, objective=obj, wrt=SCALARS, device=device)
        fd, fd2 = central(obj, 1.0, device), central(obj, 0.5, device)
        rows = {}
        for n in SCALARS:
            c = compare(obj, res.grad[n], res.value, fd[n], fd2[n], n)
            rows[n] = {"grad": res.grad[n].tolist(), "fd": fd[n].tolist(),
                       **{k: v.tolist() for k, v in c.items()}}
        rep["objectives"][obj] = {"value": res.value.tolist(), "valid": bool(res.valid.all()),
                                  "max_error": max(max(r["error"]) for r in rows.values()),
                                  "passed": all(all(r["ok"]) for r in rows.values()),
                                  "parameters": rows}
    rep["wall_s"] = time.perf_counter() - t0
    rep["passed"] = all(o["passed"] and o["valid"] for o in rep["objectives"].values())
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
        name = "cpu" if dev == "cpu" else dev.replace(":", "")
        rep["file"] = os.path.join(out_dir, f"gradient_check_{name}.json")
        with open(rep["file"], "w") as f:
            json.dump(rep, f, indent=1)
    return rep
