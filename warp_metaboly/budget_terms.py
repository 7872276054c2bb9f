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
an analysis (one cell, CPU speed), not part of a production run
(``budget.power_budget``, ``simulate(budget=True)``). Only the run after the
preparation counts (during the squeeze the moving wall does work too).
"""
from __future__ import annotations

import math

import numpy as np

from .kernels.assemble import S_RAMP, S_RWALL, S_T
from .reference import ReferenceModel

__all__ = ["BudgetAccumulator", "BUDGET_META", "TERMS", "write_budget"]

TERMS = ("friction", "fluid", "motor", "gauge")


class BudgetAccumulator:
    """Per-step accumulation of the budget (module doc) for a :class:`Simulation`'s cells;
    :meth:`step` after every solver step with the state before it, :meth:`result` at the end."""

    ENERGY = ("stretch", "bend", "volume", "contact")

    def __init__(self, sim):
        self.sim = sim
        num = sim.numerics
        self.cells = list(sim.cells)
        self.refs = []
        for c, cell in enumerate(self.cells):
            ref = ReferenceModel(cell, num)
            ref.V_bar = float(sim.rest_volume[c])
            self.refs.append(ref)
        self.spc = num.steps_per_cycle
        self.n_cyc = int(math.floor(num.cycles + 1e-9))
        C = len(self.cells)
        self.acc = {k: np.zeros((C, self.n_cyc)) for k in
                    ("work", "dE") + tuple(f"D_{t}" for t in TERMS)}

    def step(self, k: int, xold: np.ndarray) -> None:
        """Account step ``k`` (global index, preparation included) from state ``xold``."""
        sim = self.sim
        if k < sim.n_prep:
            return
        j = (k - sim.n_prep) // self.spc
        if j >= self.n_cyc:
            return
        x = sim.batch.state()
        sv = sim.batch["stepv"].numpy()
        for c, (cell, ref) in enumerate(zip(self.cells, self.refs)):
            if sim.solver.failed[c]:
                continue
            xo, xn = xold[c].reshape(-1, 4), x[c].reshape(-1, 4)
            dt = cell.activation.period / self.spc
            args = (float(sv[c, S_T]), dt, float(sv[c, S_RWALL]), float(sv[c, S_RAMP]))
            kap = ref.contact_kappa(xo, args[2])
            plus = ref.step_terms(xn, xo, *args, kappa=kap)
            minus = ref.step_terms(2.0 * xo - xn, xo, *args, kappa=kap)
            old = ref.step_terms(xo, xo, *args, kappa=kap)
            self.acc["dE"][c, j] += sum(plus[t] - old[t] for t in self.ENERGY)
            for t in TERMS:
                a = 0.5 * (plus[t] + minus[t])
                b = 0.5 * (plus[t] - minus[t])
                self.acc[f"D_{t}"][c, j] += 2.0 * a
                if t == "motor":
                    self.acc["work"][c, j] += -b

    def result(self) -> dict:
        out = {k: v.copy() for k, v in self.acc.items()}
        dissipated = sum(out[f"D_{t}"] for t in TERMS)
        with np.errstate(invalid="ignore", divide="ignore"):
            out["closure"] = np.abs(out["work"] - out["dE"] - dissipated) / np.abs(out["work"])
        return out


#: name → (units, long_name) of the (cell, cycle) budget arrays a store gets with budget=True
BUDGET_META = {
    "work": ("nN*um", "active work of the motors over the cycle"),
    "dE": ("nN*um", "change of the elastic + contact + volume energy over the cycle"),
    "D_friction": ("nN*um", "energy dissipated by wall friction over the cycle"),
    "D_fluid": ("nN*um", "energy dissipated by the hydraulic plug over the cycle"),
    "D_motor": ("nN*um", "energy dissipated by the motors over the cycle"),
    "D_gauge": ("nN*um", "energy dissipated by the gauge drag over the cycle [D6]"),
    "closure": ("1", "|work - dE - dissipation| / work: the backward-Euler error, O(dt)"),
}


def write_budget(writer, result: dict) -> None:
    """The (cell, cycle) budget arrays into a store being written (``budget_<name>``)."""
    writer.write_cycle_arrays({f"budget_{name}": (result[name], units, long_name)
                               for name, (units, long_name) in BUDGET_META.items()})
