"""The power budget of a gait, per cycle (:func:`power_budget`): active work in = dissipation
+ change of energy, accounted step by step by :mod:`warp_metaboly.budget_terms` (the terms and
why they close).
"""
from __future__ import annotations

from typing import Sequence

from .budget_terms import BUDGET_META, TERMS, BudgetAccumulator, write_budget
from .params import Cell, Numerics
from .simulate import Simulation

__all__ = ["power_budget", "BudgetAccumulator", "BUDGET_META", "TERMS", "write_budget"]


def power_budget(cells: Sequence[Cell], numerics: Numerics, device: str = "cpu") -> dict:
    """Per cell and cycle after the preparation (arrays (cells, cycles), nN·µm per cycle):
    ``work`` (active), ``dE``, ``D_friction``, ``D_fluid``, ``D_motor``, ``D_gauge`` and
    ``closure`` (relative); see :mod:`warp_metaboly.budget_terms`."""
    sim = Simulation([c.validate() for c in cells], numerics, device)
    sim.relax_rest_shape()
    acc = BudgetAccumulator(sim)
    for k in range(sim.n_prep + sim.n_run):
        xold = sim.batch.state()
        sim.solver.step(k)
        acc.step(k, xold)
    return acc.result()
