"""The power budget of a gait, per cycle: active work in = dissipation + change of energy.

Each backward-Euler step minimizes R(X) = E(X) + Δt·(friction + motor + fluid + gauge)
(Eq. 49), and every dissipative term is quadratic in the increment ΔX = X − Xⁿ (friction
with the contact pressure frozen at Xⁿ [D5], the plug's Q linear in ΔX, the motors' v =
w·Δγ/Δt against the step's fixed v⁰ [D4]). Along X(λ) = Xⁿ + λΔX each term is a·λ² + b·λ,
so its values at λ = 1 and λ = −1 split it: a (the dissipation of the step is 2a) and b
(only the motors have one: the active work of the step is −b). Stationarity of R at λ = 1
gives ∇E·ΔX + 2a + b = 0 exactly; with ΔE = E(X) − E(Xⁿ) the budget

    active work W = ΔE + D_friction + D_fluid + D_motor + D_gauge + numerical dissipation

closes up to the backward-Euler error ½ΔXᵀ∇²EΔX = O(Δt) per unit time. ``closure`` is
|W − ΔE − ΣD| / W per cycle. The terms are evaluated by the NumPy reference
(``reference.ReferenceModel.step_terms``) on the kernels' states of every step, so this is
an analysis (one cell, CPU speed), not part of a production run. Only the run after the
preparation counts (during the squeeze the moving wall does work too).
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from .params import Cell, Numerics

__all__ = ["power_budget", "TERMS"]

TERMS = ("friction", "fluid", "motor", "gauge")


def power_budget(cells: Sequence[Cell], numerics: Numerics, device: str = "cpu") -> dict:
    """Per cell and cycle after the preparation (arrays (cells, cycles), nN·µm per cycle):
    ``work`` (active), ``dE``, ``D_friction``, ``D_fluid``, ``D_motor``, ``D_gauge`` and
    ``closure`` (relative); see the module doc."""
    from .kernels.assemble import S_RAMP, S_RWALL, S_T
    from .reference import ReferenceModel
    from .simulate import Simulation
    cells = [c.validate() for c in cells]
    sim = Simulation(cells, numerics, device)
    sim.relax_rest_shape()
    refs = []
    for c, cell in enumerate(cells):
        ref = ReferenceModel(cell, numerics)
        ref.V_bar = float(sim.rest_volume[c])
        refs.append(ref)
    C, spc = len(cells), numerics.steps_per_cycle
    n_cyc = int(math.floor(numerics.cycles + 1e-9))
    acc = {k: np.zeros((C, n_cyc)) for k in ("work", "dE") + tuple(f"D_{t}" for t in TERMS)}
    energy = ("stretch", "bend", "volume", "contact")
    for k in range(sim.n_prep + sim.n_run):
        xold = sim.batch.state()
        sim.solver.step(k)
        if k < sim.n_prep:
            continue
        j = (k - sim.n_prep) // spc
        if j >= n_cyc:
            break
        x = sim.batch.state()
        sv = sim.batch["stepv"].numpy()
        for c, (cell, ref) in enumerate(zip(cells, refs)):
            xo, xn = xold[c].reshape(-1, 4), x[c].reshape(-1, 4)
            dt = cell.activation.period / spc
            args = (float(sv[c, S_T]), dt, float(sv[c, S_RWALL]), float(sv[c, S_RAMP]))
            kap = ref.contact_kappa(xo, args[2])
            plus = ref.step_terms(xn, xo, *args, kappa=kap)
            minus = ref.step_terms(2.0 * xo - xn, xo, *args, kappa=kap)
            old = ref.step_terms(xo, xo, *args, kappa=kap)
            acc["dE"][c, j] += sum(plus[t] - old[t] for t in energy)
            for t in TERMS:
                a = 0.5 * (plus[t] + minus[t])
                b = 0.5 * (plus[t] - minus[t])
                acc[f"D_{t}"][c, j] += 2.0 * a
                if t == "motor":
                    acc["work"][c, j] += -b
    dissipated = sum(acc[f"D_{t}"] for t in TERMS)
    with np.errstate(invalid="ignore", divide="ignore"):
        acc["closure"] = np.abs(acc["work"] - acc["dE"] - dissipated) / np.abs(acc["work"])
    return acc
