"""Fit cell parameters to measured per-cell objectives (speeds, powers) by bounded
quasi-Newton on exact gradients (:func:`warp_metaboly.adjoint.gradients`).

``fit(cells, numerics, target, free=("mu_bar", "zeta"))`` minimizes the misfit
M = Σ_c ((J_c(θ) − target_c) / s)², s = max_c |target_c| (one scale for the batch, so cells
weigh by their absolute misfit) — for ``objective = "shape"`` (``target`` a
:class:`~warp_metaboly.adjoint.ShapeTarget`) M = Σ_c J_c, the cells' shape misfits in µm² —
with SciPy's L-BFGS-B on ln(θ/θ_start) within ``bounds``
(default: a factor ``span`` either way of the start). ``shared=True``: one parameter set for
all cells (the cells differ in what is not free, e.g. their confinement); ``shared=False``:
each cell its own set, the problems solved together as one block-separable sum (every
evaluation is one batched run of all cells). Each evaluation is one forward run with its
tangents; ``on_iteration(k, record)`` is called after each L-BFGS-B iteration (``max_iter`` in
all; a line search that ends without a decrease restarts L-BFGS-B from its best point, at most
``restarts`` times). A trial point
at which some cell's step needed the sub-step recovery (no gradient there: ``adjoint``) is
refused as worse than every point seen (``refused`` counts them), so the line search backtracks.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from .adjoint import SCALARS, ShapeTarget, gradients, parameter_value
from .errors import ConfigError
from .params import Cell, Numerics

#: default bound of a free parameter: this factor either way of its start
SPAN = 4.0


@dataclass
class FitResult:
    """``cells``: the cells with the fitted values; ``values[p, k]`` free parameter k of
    problem p (one problem when shared, else one per cell); ``misfit``: M at the end;
    ``objective``: J_c there; ``history``: per iteration {"iteration", "misfit", "values"};
    ``success``/``message``: L-BFGS-B's; ``evaluations``: batched runs taken; ``refused``:
    trial points refused for a recovered step."""
    free: tuple[str, ...]
    cells: list[Cell]
    values: np.ndarray
    misfit: float
    objective: np.ndarray
    success: bool
    message: str
    evaluations: int
    refused: int = 0
    history: list[dict] = field(default_factory=list)


def with_value(cell: Cell, name: str, value: float) -> Cell:
    """``cell`` with the scalar parameter ``name`` set to ``value``."""
    if name.startswith("activation."):
        act = dataclasses.replace(cell.activation, **{name.split(".", 1)[1]: float(value)})
        return dataclasses.replace(cell, activation=act)
    return dataclasses.replace(cell, **{name: float(value)})


def fit(cells: Sequence[Cell], numerics: Numerics, target: Sequence[float] | ShapeTarget,
        free: Sequence[str] = ("mu_bar", "zeta"), objective: str = "speed",
        shared: bool = True, bounds: dict[str, tuple[float, float]] | None = None,
        span: float = SPAN, device: str | None = None, cycles: float = 1.0,
        max_iter: int = 50, gtol: float = 1e-10, ftol: float = 1e-14, restarts: int = 3,
        on_iteration: Callable[[int, dict], None] | None = None) -> FitResult:
    """Fit the parameters ``free`` (of :data:`~warp_metaboly.adjoint.SCALARS`) so that each
    cell's ``objective`` matches ``target`` (module doc). Inputs are checked before any
    compute (``ConfigError`` naming the argument)."""
    from scipy.optimize import minimize

    cells = [c.validate(f"cell[{i}]") for i, c in enumerate(cells)]
    free = tuple(free)
    shapes = target if objective == "shape" else None
    if shapes is not None and not isinstance(shapes, ShapeTarget):
        raise ConfigError("target", type(target).__name__, "objective \"shape\" fits a "
                                                           "ShapeTarget")
    target = np.zeros(len(cells)) if shapes is not None else np.asarray(target, dtype=float)
    _check(cells, free, target, bounds, span, max_iter)
    C, k = len(cells), len(free)
    P = 1 if shared else C
    start = np.array([[parameter_value(cells[p if not shared else 0], n) for n in free]
                      for p in range(P)])
    if shared and any(parameter_value(c, n) != start[0, j] for c in cells
                      for j, n in enumerate(free)):
        raise ConfigError("free", list(free), "shared=True needs the cells to start from one "
                          "value of each free parameter")
    lo, hi = _bounds(free, start, bounds or {}, span)
    # the shape misfit J_c (µm²) is itself the residual's square: M = Σ_c J_c
    scale = max(float(np.max(np.abs(target))), 1e-300) if shapes is None else 1.0
    history: list[dict] = []
    state = {"n": 0, "last": None, "refused": 0, "worst": 0.0}

    def cells_at(z):
        vals = start * np.exp(z.reshape(P, k))
        return [_set(c, free, vals[0 if shared else i]) for i, c in enumerate(cells)], vals

    def evaluate(z):
        trial, vals = cells_at(z)
        try:
            res = gradients(trial, numerics, objective=objective, wrt=free, device=device,
                            cycles=cycles, target=shapes)
        except ConfigError as e:     # e.g. a shear no volume offset compensates [D7]
            raise ConfigError("bounds", {n: (float(a), float(b)) for n, a, b in
                                         zip(free, lo.min(axis=0), hi.max(axis=0))},
                              f"let the fit reach an invalid cell ({e}); narrow them") from e
        state["n"] += 1
        if not res.valid.all():
            # a cell whose step needed the sub-step recovery has no gradient: the trial is
            # refused as worse than any point seen, so the line search backtracks from it
            state["refused"] += 1
            worst = max([h["misfit"] for h in history] + [state["worst"]])
            return 2.0 * worst + 1.0, np.zeros(P * k)
        dJ = np.stack([res.grad[n] for n in free], axis=1)            # (C, k) by θ
        m, dm = _misfit(res.value, dJ, target, scale, shapes is not None)
        state["worst"] = max(state["worst"], m)
        dz = dm * np.repeat(vals, C // P, axis=0)                       # by ln θ
        g = dz.sum(axis=0) if shared else dz.ravel()
        state["last"] = (m, res.value.copy(), vals.copy())
        return m, g

    def callback(zk):
        m, _, vals = state["last"]
        rec = {"iteration": len(history) + 1, "misfit": m, "values": vals.tolist()}
        history.append(rec)
        if on_iteration is not None:
            on_iteration(rec["iteration"], rec)

    z = np.zeros(P * k)
    zb = list(zip(np.log(lo / start).ravel(), np.log(hi / start).ravel()))
    for _ in range(1 + restarts):
        left = max_iter - len(history)
        if left < 1:
            break
        out = minimize(evaluate, z, jac=True, method="L-BFGS-B", bounds=zb, callback=callback,
                       options={"maxiter": left, "gtol": gtol, "ftol": ftol})
        # a line search that finds no decrease (the run is only piecewise smooth in its
        # parameters: contact made or lost, the motor's cap) starts again from the best point
        # with a fresh curvature memory
        z = out.x
        if out.success or "ABNORMAL" not in str(out.message):
            break
    fitted, vals = cells_at(z)
    final = gradients(fitted, numerics, objective=objective, wrt=(), device=device,
                      cycles=cycles, target=shapes)
    m, _ = _misfit(final.value, np.zeros((C, k)), target, scale, shapes is not None)
    return FitResult(free, fitted, vals, m, final.value, bool(out.success),
                     str(out.message), state["n"] + 1, state["refused"], history)


def _misfit(value, dJ, target, scale, is_shape: bool):
    """M and (C, k) ∂M/∂θ per cell: Σ ((J − target)/s)², or Σ J for a shape misfit."""
    if is_shape:
        return float(np.sum(value)), dJ
    r = (value - target) / scale
    return float(np.sum(r * r)), 2.0 * r[:, None] / scale * dJ


def _set(cell: Cell, free, values) -> Cell:
    for n, v in zip(free, values):
        cell = with_value(cell, n, v)
    return cell


def _bounds(free, start, bounds, span):
    lo = start / span
    hi = start * span
    for j, n in enumerate(free):
        if n in bounds:
            lo[:, j], hi[:, j] = bounds[n]
    if np.any(start < lo) or np.any(start > hi):
        raise ConfigError("bounds", bounds, "must contain the start values of the cells")
    return lo, hi


def check_options(free, span, max_iter, names=None) -> None:
    """The fit's options alone, before any config is read: ``names`` maps "free", "span",
    "max_iter" to the names the caller's user knows them by (the command's flags)."""
    name = {"free": "free", "span": "span", "max_iter": "max_iter", **(names or {})}
    if not free:
        raise ConfigError(name["free"], [], "name at least one parameter")
    for n in free:
        if n not in SCALARS:
            raise ConfigError(name["free"], n, f"must be one of {SCALARS}")
    if len(set(free)) != len(free):
        raise ConfigError(name["free"], list(free), "names a parameter twice")
    if not span > 1.0:
        raise ConfigError(name["span"], span, "must be > 1")
    if not (isinstance(max_iter, int) and max_iter >= 1):
        raise ConfigError(name["max_iter"], max_iter, "must be an integer >= 1")


def _check(cells, free, target, bounds, span, max_iter) -> None:
    check_options(free, span, max_iter)
    if target.shape != (len(cells),) or not np.all(np.isfinite(target)):
        raise ConfigError("target", target.tolist(), f"must be {len(cells)} finite numbers, one "
                                                     f"per cell")
    for c in cells:
        for n in free:
            if not parameter_value(c, n) > 0.0:
                raise ConfigError("free", n, "a free parameter must start > 0 (it is fitted "
                                             "on a log scale)")
    for n, b in (bounds or {}).items():
        if n not in free:
            raise ConfigError("bounds", n, "bounds a parameter that is not free")
        if len(b) != 2 or not (0.0 < b[0] < b[1] and math.isfinite(b[1])):
            raise ConfigError(f"bounds.{n}", b, "must be (lo, hi) with 0 < lo < hi < inf")
