"""Gradients of per-cell objectives by cell parameters, through every step of the run.

``gradients(cells, numerics, objective="speed", wrt=("mu_bar", "zeta"))`` runs the batch once
— the rest shape [D10], the preparation [D9] and the run, step for step the protocol of
:class:`warp_metaboly.simulate.Simulation` — and returns each cell's objective and, for each
name in ``wrt``, its derivative over the cells.

Method: every step is X^{n+1} = argmin R_Δt(X; Xⁿ, θ), so at the converged step
P∇ₓR(X^{n+1}; Xⁿ, θ) = 0 and its sensitivity s = dX^{n+1}/dθ solves

    P H P s^{n+1} = −P [∂(∇ₓR)/∂Xⁿ · sⁿ + ∂(∇ₓR)/∂θ],

H the step's Hessian at X^{n+1} (``StepSolver.solve_with_hessian``: the factorization the
Newton step builds, band + rank-one terms, solved against the unshifted H; then once more on
the residual of the linearized optimality, evaluated as below, since the Newton model's band is
itself a difference of point gradients). The bracket is one
directional derivative of the step's projected gradient, taken as a central difference of the
solver's own gradient kernels in the direction (sⁿ, e_θ): a batch of 2·len(wrt) copies of the
cells evaluates ∇ₓR at X^{n+1} with Xⁿ ± h·sⁿ and θ ± h (relative step ``rel_step``), each copy
prepared as a step is (clock, squeeze radius, activation ramp, the previous state at the points,
the plug weights κ [D5] and the gauge coefficients [D6] from the perturbed Xⁿ, the motor
pattern and its volume compensation β̇ [D7] from the perturbed θ). So every path by which a
step depends on θ and on its previous state is differentiated with the kernels that define it,
and none has to be written twice. The rest shape's outputs enter the later steps as
parameters: dV̄/dθ = ∇V·s at the rest cell, and the squeeze's start radius 1.02·max ρ follows
its node. The gauge coefficients and the plug's presence are piecewise constant in Xⁿ (zero
derivative) and jump where contact is made or lost: a step whose perturbed copies land across
such a jump takes the one-sided difference from the copy on the batch's side
(``_Tangents._same_switches``), so the gradient is that of the smooth piece.

This is forward (tangent) propagation: its cost grows with ``len(wrt)`` and not with the
number of objectives, and it needs no stored states (memory: len(wrt) sensitivity vectors per
cell). Measured (docs/model.md, "Gradients"): against central differences of the forward run
at d = 0.875, 1.0, 1.375 and unconfined (tests/test_adjoint.py), the speed's gradients ≤ 7.9e-6
relative for every parameter but ζ at d = 1.375 (1.2e-5) and K (up to 3e-3 of a derivative
that moves the speed by 1e-5 of itself); the power's ≤ 1.4e-6 of a 1 % change per unit ln θ
but at d = 1.375 (≤ 1.3e-3: a stiff contact made and lost every cycle); all 11 gradients of
the speed of 64 cells cost 3.7–4.1× the forward run on the shared 2-core CPU
(``warp-metaboly bench adjoint``).

Objectives (per cell):

- ``"speed"``: mean axial centroid speed over the last ``cycles`` cycles of the run,
  (z_c(t_end) − z_c(t_end − cycles·T)) / (cycles·T) in µm/s, z_c the volume centroid
  (``centroid_z`` of the store; ``gait``'s ``speed`` of a cycle for ``cycles = 1``).
- ``"shape"``: misfit to target generating curves (:class:`ShapeTarget`: ρ, z on the node
  grid at given times, in the lab frame or the cell's), the mean over times and nodes of
  (ρ − ρ*)² + (z − z*)², µm², plus (ρ*(ψ − ψ*))² where the target holds the pellicle's
  twist ψ* (``cycles`` is not used).
- ``"power"``: mean dissipated power over the same window, nN·µm/s: the energy the steps
  dissipate (wall friction, plug, motors, gauge; :func:`step_dissipation`, the budget's
  D_friction + D_fluid + D_motor + D_gauge of ``warp_metaboly.budget``) over cycles·T.
- ``"area"``: the largest change of the surface area from its mean over the window,
  max_k |A_k/Ā − 1| (dimensionless; A_k = Σ 2πρ|X′|ω after each of the window's
  cycles·steps_per_cycle steps, the store's ``area``; Ā their mean): the SI's "area changes
  below 2 %" of an unconfined limit cycle. ``residual`` holds the series A_k/Ā − 1 and
  ``jacobian`` its derivatives, so a minimax design (min t subject to −t ≤ A_k/Ā − 1 ≤ t)
  has smooth constraints; ``grad`` is that of the largest |A_k/Ā − 1|.
- ``"radius"``: the largest radius over the window, max_k max_nodes ρ (µm, the store's
  ``max_radius`` on the node grid of ``numerics.n_nodes``): the bulge of a free cell, which
  must pass a wall's radius for that confinement to be touched. ``residual``: the series of
  per-step maxima, ``jacobian`` their derivatives (each at its own node).

Parameters: :data:`PARAMETERS`; ``activation.period`` changes Δt = T/steps_per_cycle, the
clock, the squeeze and ramp durations, Δt_rest = T/100 of the rest shape and the objective's
T; ``table`` is every value of the cells' ``kind = "table"`` patterns (one shape), its gradient
(cells, n_t, n_s), each value a parameter of its own (the copies get the σ-sampled table ± h
times that of the unit pattern: the sampling is linear), so a table costs as many parameters.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import warp as wp

from . import geometry
from .activation import table_in_sigma
from .batch import SQUEEZE_CLEARANCE, make_batch
from .errors import ConfigError
from .kernels import assemble as A
from .params import Cell, Numerics
from .pattern import load_pattern
from .simulate import REST_MAX_ITER, REST_STEP, REST_STEPS_PER_CYCLE, Simulation
from .solver import CONVERGED, StepSolver

#: the scalar parameters ``wrt`` may name (a cell's field, or ``activation.<field>``)
SCALARS = ("mu_bar", "zeta", "Y", "D", "K", "tau_stall", "v_max", "activation.shear",
           "activation.width", "activation.wavelength", "activation.period")
#: ... and "table": every value P[i, j] of the cells' ``kind = "table"`` patterns (one shape)
PARAMETERS = SCALARS + ("table",)
#: the parameters that change the activation pattern, hence its volume offset β [D7]
PATTERN_PARAMETERS = ("activation.shear", "activation.width", "activation.wavelength",
                      "activation.period", "table")
#: the objectives ``gradients`` computes
OBJECTIVES = ("speed", "power", "shape", "area", "radius")
#: ... of them those measured at every step of the window, a series in ``Gradients.residual``
SERIES = ("area", "radius")
#: relative step, per parameter, of the central differences of the step gradient: 1e-5
#: balances rounding (∝ 1/h) against curvature (∝ h²) for most; K's term (K/2)(V − V̄)² is
#: tiny and R is linear in K, so its step is larger (1e-3: the free cell's speed derivative,
#: 1.77e-7 µm/s per unit K, is 0.09 % from its forward differences there, 0.8 % at 1e-4 and
#: 5 % at 1e-5, rounding-bound; the confined cells' move by < 2e-5 relative); the bulge's width and wavelength reshape
#: the pattern along the whole cell, as do the table's values, and need smaller ones (measured:
#: the power's width derivative moved by 3e-3 relative from a step of 1e-5 to 1e-6, by 3e-6
#: from 3e-6 to 1e-6; a table value's speed derivative by 2e-5 from 1e-5 to 1e-6;
#: tests/test_adjoint.py checks each against the forward run's differences)
REL_STEP = {**dict.fromkeys(PARAMETERS, 1e-5), "K": 1e-3, "activation.width": 1e-6,
            "activation.wavelength": 1e-6, "table": 1e-6}
#: correction passes of each step's sensitivity solve (``_Tangents.step``)
REFINE = 1


@dataclass
class Gradients:
    """``value[c]`` the objective of cell c, ``grad[name][c]`` its derivative by parameter
    ``name`` (units: the objective's over the parameter's), ``valid[c]`` whether every step of
    cell c converged (a recovered or failed step has no sensitivity here: NaN)."""
    objective: str
    value: np.ndarray
    grad: dict[str, np.ndarray] = field(default_factory=dict)
    valid: np.ndarray | None = None
    #: ``objective = "shape"``: the residuals r[c] (per target time the ρ − ρ*, the z − z*
    #: and, with a twist target, the ρ*(ψ − ψ*) nodes; value = Σ r² / (times × nodes)) and ``jacobian[name][c]`` ∂r/∂θ (residuals × the
    #: parameter's shape): the Gauss–Newton model of a least-squares fit, and its conditioning
    #: (a ``table`` pattern's σ-column means are its null space: v⁰ sees only ∂P/∂t);
    #: ``"area"``, ``"radius"``: the per-step series the value is the largest of, and its
    #: derivatives (module doc)
    residual: np.ndarray | None = None
    jacobian: dict[str, np.ndarray] = field(default_factory=dict)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.grad[name]


@dataclass(frozen=True)
class ShapeTarget:
    """Target generating curves for ``objective = "shape"``: ``times`` (n_t,) in cycles after
    t = 0 (each a whole number of steps within the run: fixed steps whatever the period),
    ``rho`` and ``z`` (cells, n_t, n_nodes) µm on the node grid u = j/(n_nodes − 1) of the
    stored fields, ``frame`` "lab" (z as it stands) or "cell" (z from the cell's volume
    centroid, for shapes filmed in the cell's frame). ``psi`` (optional, same shape, rad):
    the pellicle's azimuthal rotation ψ* at the nodes — what the strips' tilt shows
    (ρψ′ is the strips' shear) — weighed as the azimuthal displacement ρ*(ψ − ψ*) µm; in the
    "cell" frame ψ is taken from its mean over the nodes (a rigid rotation is a gauge)."""
    times: Sequence[float]
    rho: np.ndarray
    z: np.ndarray
    frame: str = "lab"
    psi: np.ndarray | None = None


def parameter_value(cell: Cell, name: str) -> float:
    """The value of the scalar parameter ``name`` (:data:`SCALARS`) of ``cell``."""
    if name.startswith("activation."):
        return float(getattr(cell.activation, name.split(".", 1)[1]))
    return float(getattr(cell, name))


def _columns(cell: Cell, numerics: Numerics, name: str, rest: bool) -> dict[int, float]:
    """∂(the cell's ``cellp`` row)/∂θ in the rest-shape relaxation (``rest``) or the run
    (``batch.cell_parameter_row``; the rest shape runs with K = 0, no wall and Δt_rest)."""
    act = cell.activation
    active = act.kind != "none"
    if name in ("mu_bar", "zeta"):
        return {A.P_MU if name == "mu_bar" else A.P_ZETA: 1.0} if cell.has_wall else {}
    if name == "K":
        return {} if rest else {A.P_K: 1.0}
    if name in ("Y", "D", "tau_stall"):
        return {{"Y": A.P_Y, "D": A.P_D, "tau_stall": A.P_TAU}[name]: 1.0}
    if name == "v_max":
        cols = {A.P_VMAX: 1.0}
        if cell.motor_v_eps is None:          # v_ε = 1e-3·v_max [D4]
            cols[A.P_VEPS] = 1e-3
        return cols
    if name == "activation.shear":
        return {A.P_SHEAR: 1.0} if active else {}
    if name == "activation.width":
        return {A.P_WIDTH: 1.0}
    if name == "activation.wavelength":
        return {A.P_WAVE: 1.0}
    if name == "activation.period":
        spc = REST_STEPS_PER_CYCLE if rest else numerics.steps_per_cycle
        return {A.P_PERIOD: 1.0, A.P_DT: 1.0 / spc, A.P_DTW: 1.0 / spc, A.P_TSQ: numerics.squeeze_cycles,
                A.P_TRAMP: numerics.ramp_cycles}
    raise ConfigError("wrt", name, f"must be one of {PARAMETERS}")


def _at_points(quad: geometry.Quadrature, x: np.ndarray):
    """The quadrature's dense N and N′, the states ``x`` (C, n_dof) as (C, n_ctrl, fields),
    and ρ and z′ at its points (what the centroid and the area both need)."""
    N, N1, _ = quad.dense()
    xc = x.reshape(x.shape[0], -1, geometry.N_FIELDS)
    return N, N1, xc, xc[:, :, geometry.RHO] @ N.T, xc[:, :, geometry.Z] @ N1.T


def centroid_and_grad(quad: geometry.Quadrature, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(C,) volume centroids z_c = Σ πρ²z z′ω / Σ πρ²z′ω of the states ``x`` (C, n_dof) and
    (C, n_dof) their gradients by the controls."""
    N, N1, xc, rho, dz = _at_points(quad, x)
    C = x.shape[0]
    z = xc[:, :, geometry.Z] @ N.T
    w = np.pi * quad.weight
    V = np.sum(w * rho * rho * dz, axis=1)
    M = np.sum(w * rho * rho * z * dz, axis=1)
    zc = M / V
    dV_rho = (2.0 * w * rho * dz) @ N
    dV_z = (w * rho * rho) @ N1
    dM_rho = (2.0 * w * rho * z * dz) @ N
    dM_z = (w * rho * rho * dz) @ N + (w * rho * rho * z) @ N1
    g = np.zeros_like(xc)
    g[:, :, geometry.RHO] = (dM_rho - zc[:, None] * dV_rho) / V[:, None]
    g[:, :, geometry.Z] = (dM_z - zc[:, None] * dV_z) / V[:, None]
    return zc, g.reshape(C, -1)


def _pattern(cell: Cell) -> np.ndarray | None:
    return load_pattern(cell.activation.table) if cell.activation.kind == "table" else None


def table_shape(cells: Sequence[Cell]) -> tuple[int, int]:
    """(n_t, n_s) of the cells' ``table`` patterns, which ``wrt = ("table", …)`` needs to be
    one shape (ConfigError otherwise, or when no cell has one)."""
    shapes = {_pattern(c).shape for c in cells if c.activation.kind == "table"}
    if len(shapes) != 1:
        raise ConfigError("wrt", "table", "needs cells of activation kind 'table' whose "
                          f"patterns have one shape (found {sorted(shapes) or 'none'})")
    return shapes.pop()


class _Tangents:
    """The sensitivities dX/du (u = θ/scale per parameter) of one batch, step by step."""

    def __init__(self, sim: Simulation, wrt: Sequence[str], rel_step: dict[str, float],
                 refine: int):
        b = sim.batch
        self.sim, self.refine = sim, int(refine)
        # one slot per scalar parameter, n_t·n_s for "table" (row-major over its grid)
        shape = table_shape(b.cells) if "table" in wrt else (0, 0)
        self.wrt = [(k, None) if k != "table" else (k, (i, j))
                    for k in wrt for i in range(shape[0] if k == "table" else 1)
                    for j in range(shape[1] if k == "table" else 1)]
        C, P, n = b.n_cells, len(self.wrt), b.n_dof
        self.h = np.array([rel_step[k] for k, _ in self.wrt])[:, None, None]     # (P, 1, 1)
        vals = np.zeros((C, P))
        for i, cell in enumerate(b.cells):
            table = _pattern(cell) if shape[0] else None
            for k, (name, ij) in enumerate(self.wrt):
                if ij is None:
                    vals[i, k] = parameter_value(cell, name)
                elif table is not None:       # a table value: on the scale of its pattern
                    vals[i, k] = np.max(np.abs(table))
        # derivatives by u = θ/scale: sensitivities of the state's own size, steps ± h
        self.scale = np.where(vals != 0.0, np.abs(vals), 1.0)
        self.dcol = {}
        for rest in (True, False):
            d = np.zeros((C, P, A.NP))
            for i, cell in enumerate(b.cells):
                for k, (name, ij) in enumerate(self.wrt):
                    if ij is None:
                        for col, v in _columns(cell, sim.numerics, name, rest).items():
                            d[i, k, col] = v * self.scale[i, k]
            self.dcol[rest] = d
        self.s = np.zeros((C, P, n))
        self.dvbar = np.zeros((C, P))
        self.drstart = np.zeros((C, P))
        if P:
            copies = [c for _ in range(2 * P) for c in b.cells]
            self.pb = make_batch(copies, sim.numerics, b.device, features=b.features)
            self.ps = StepSolver(self.pb)
            if shape[0]:
                self._perturb_tables(shape)

    def _perturb_tables(self, shape) -> None:
        """The copies of a "table" slot (i, j) get the batch's table (σ-sampled at each cell's
        quadrature points, ``batch.pattern_table``) ± h·scale times that of the unit pattern
        e_ij: the sampling is linear in the pattern, and fixed over the run."""
        b, pb = self.sim.batch, self.pb
        C, P = b.n_cells, len(self.wrt)
        tab = b["tab"].numpy()
        dtab = np.zeros((P,) + tab.shape)
        for c, cell in enumerate(b.cells):
            if cell.activation.kind != "table":
                continue
            sig = b.refs[c].sigma if cell.activation.direction > 0 else 1.0 - b.refs[c].sigma
            w = table_in_sigma(np.eye(shape[1]), sig)          # (n_s, nq): e_j sampled
            for k, (name, ij) in enumerate(self.wrt):
                if ij is not None:
                    dtab[k, c, :, ij[0]] = self.scale[c, k] * w[ij[1]]
        sign = np.array([1.0, -1.0])[:, None, None, None, None]
        ptab = tab[None, None] + sign * self.h[None, :, :, :, None] * dtab[None]
        pb["tab"].assign(ptab.reshape((2 * P * C,) + tab.shape[1:]))

    def step(self, step: int, xn: np.ndarray, rest: bool) -> None:
        """Propagate the sensitivities over the step just taken from ``xn`` (C, n_dof): the
        linearized optimality F(s) = d/dε P∇ₓR(X^{n+1} + εs; Xⁿ + εsⁿ, θ + εe_θ) = 0, solved
        by ``1 + refine`` passes s ← s − H⁻¹F(s) from s = 0 (the first pass is the plain
        solve; each further one corrects the Newton model's H by the exact product)."""
        P = len(self.wrt)
        if P == 0:
            return
        b, pb, h = self.sim.batch, self.pb, self.h
        C, n = b.n_cells, b.n_dof
        x1 = b.state()
        self._s_old = self.s
        d = self.dcol[rest].copy()
        if not rest:
            d[:, :, A.P_VBAR] += self.dvbar
            d[:, :, A.P_RSTART] += self.drstart
        cp = b["cellp"].numpy().astype(np.float64)
        sign = np.array([1.0, -1.0])[:, None, None, None]
        pcp = cp[None, None] + sign * h[None] * d.transpose(1, 0, 2)[None]
        pxold = xn[None, None] + sign * h[None] * self.s.transpose(1, 0, 2)[None]
        pb["cellp"].assign(pcp.reshape(2 * P * C, A.NP))
        pb.set_state(pxold.reshape(2 * P * C, n), "xold")
        self._prepare_copies(step)
        side = self._same_switches()                       # (2, P, C) bool
        g0 = b["g"].numpy().astype(np.float64)[None]       # the step's own, at X^{n+1}
        # from s = 0, not from the previous step's s: across a jump of the run (contact made
        # or lost) that prediction is far off, and one pass from it left the fit of
        # tests/test_fit.py stalled at 7 % (two passes from 0 recover the values to 1e-9)
        s_new = np.zeros((C, P, n))
        for it in range(1 + self.refine):
            px = x1[None, None] + sign * h[None] * s_new.transpose(1, 0, 2)[None]
            pb.set_state(px.reshape(2 * P * C, n))
            self.ps.evaluate()
            g = pb["g"].numpy().astype(np.float64).reshape(2, P, C, n)
            F = np.where((side[0] & side[1])[..., None], (g[0] - g[1]) / (2.0 * h),
                         np.where(side[0][..., None], (g[0] - g0) / h, (g0 - g[1]) / h))
            s_new -= self.sim.solver.solve_with_hessian(F, factor=(it == 0)).transpose(1, 0, 2)
        self.s = s_new
        self._step_states = (xn, x1)
        self._sides = side

    def _prepare_copies(self, step: int) -> None:
        """The perturbed copies' step data. Only the copies of a parameter of the pattern
        (:data:`PATTERN_PARAMETERS`: β̇ and v⁰ change) compute the volume offset, and only
        they and those of v_max (v⁰'s cap) compute v⁰; the others take the batch's β̇ and v⁰,
        which their perturbation leaves as they are. Measured: the copies' activation
        kernels took 7.5 of the 33.5 s of all 11 gradients of 32 cells (CPU)."""
        ps = self.ps
        ps.prepare(step, activity=False)
        if self.sim.batch.features.activity:
            self._copies_activation()
        ps.motor_moments()

    def _copies_activation(self) -> None:
        """β̇ and v⁰ of the perturbed copies (:meth:`_prepare_copies`)."""
        b, pb, ps = self.sim.batch, self.pb, self.ps
        C, nq, P = b.n_cells, b.nq, len(self.wrt)
        K = ps.K
        blocks = [((sgn * P + k) * C, (sgn * P + k + 1) * C, name)
                  for sgn in range(2) for k, (name, _) in enumerate(self.wrt)]
        sv, base = pb["stepv"].numpy().copy(), b["stepv"].numpy()
        for lo, hi, name in blocks:
            if name not in PATTERN_PARAMETERS:
                sv[lo:hi, A.S_BDOT] = base[:, A.S_BDOT]
        pb["stepv"].assign(sv)
        for lo, hi, name in blocks:
            view = [pb["cellp"][lo:hi], pb["stepv"][lo:hi], pb["refq"][lo:hi]]
            if name in PATTERN_PARAMETERS:
                ps._launch(K["k_beta"], C, [b.quad.n_surface] + view + [pb["tab"][lo:hi]])
            if name in PATTERN_PARAMETERS or name == "v_max":
                ps._launch(K["k_v0"], (C, nq), view + [pb["v0q"][lo:hi], pb["tab"][lo:hi]])
            else:
                wp.copy(pb["v0q"][lo:hi], b["v0q"])

    def _same_switches(self) -> np.ndarray:
        """(2, P, C): whether the + and − copies of each slot prepared the step's switches as
        the batch did — the gauge coefficients [D6] and whether a plug exists (κ ≢ 0, D5),
        both piecewise constant in Xⁿ and jumping where contact is made or lost. A copy
        across such a jump would difference the jump: the derivative is then one-sided, from
        the copy on the batch's side (O(h) instead of O(h²); where neither is, central)."""
        b, pb = self.sim.batch, self.pb
        C, P = b.n_cells, len(self.wrt)

        def switches(batch):
            sv = batch["stepv"].numpy()
            plug = np.any(batch["kappa"].numpy() != 0.0, axis=1)
            return np.stack([sv[:, A.S_CG], sv[:, A.S_CGPSI], plug], axis=1)

        same = np.all(switches(pb).reshape(2, P, C, 3) == switches(b)[None, None], axis=3)
        neither = ~(same[0] | same[1])
        return same | neither[None]

    def dissipation(self) -> np.ndarray:
        """(C, P) d/du of the energy the step just propagated dissipates (:func:`step_dissipation`),
        with X^{n+1}, Xⁿ and θ moved together along (s^{n+1}, sⁿ, e_θ) on the prepared copies."""
        P = len(self.wrt)
        b, pb, h = self.sim.batch, self.pb, self.h
        C, n = b.n_cells, b.n_dof
        xn, x1 = self._step_states
        sign = np.array([1.0, -1.0])[:, None, None, None]
        s_old = self._s_old
        px = x1[None, None] + sign * h[None] * self.s.transpose(1, 0, 2)[None]
        pxold = xn[None, None] + sign * h[None] * s_old.transpose(1, 0, 2)[None]
        d = step_dissipation(self.ps, px.reshape(2 * P * C, n), pxold.reshape(2 * P * C, n))
        d = d.reshape(2, P, C)
        d0 = step_dissipation(self.sim.solver)[None]
        side, hh = self._sides, h[:, :, 0]
        return np.where(side[0] & side[1], (d[0] - d[1]) / (2.0 * hh),
                        np.where(side[0], (d[0] - d0) / hh, (d0 - d[1]) / hh)).T

    def rest_outputs(self, rmax_node: np.ndarray, finite_r: np.ndarray, start_from_rmax: np.ndarray):
        """dV̄/du = ∇V·s at the rest cell (∇V of the last Hessian, assembled there) and the
        squeeze's start radius 1.02·ρ(u*) at the node u* of the max radius, where it is the
        start (r < 1.02·max ρ)."""
        if not self.wrt:
            return
        b = self.sim.batch
        gv = b["gradV"].numpy().astype(np.float64)
        self.dvbar = np.einsum("cn,ckn->ck", gv, self.s)
        sr = self.s.reshape(b.n_cells, len(self.wrt), b.n_ctrl, geometry.N_FIELDS)[..., geometry.RHO]
        drm = np.einsum("cj,ckj->ck", rmax_node, sr)
        self.drstart = np.where((finite_r & start_from_rmax)[:, None],
                                SQUEEZE_CLEARANCE * drm, 0.0)


def step_dissipation(solver: StepSolver, x: np.ndarray | None = None,
                     xold: np.ndarray | None = None) -> np.ndarray:
    """(C,) energy dissipated by a step (nN·µm): every dissipative term of R_Δt − E is
    a·λ² + b·λ along Xⁿ + λΔX (``budget_terms``), so the step dissipates
    2a = (R − E)(Xⁿ + ΔX) + (R − E)(Xⁿ − ΔX), the motors' active work cancelling. Evaluated with
    the step prepared last on ``solver``'s batch, at its ``x`` and ``xold`` or the ones given
    (the prepared data are kept: a given ``xold`` only mirrors the state)."""
    b = solver.b
    if x is not None:
        b.set_state(x)
        solver.evaluate()
    else:
        x = b.state()
    xold = b.state("xold") if xold is None else xold
    plus = b["red"].numpy()[:, A.R_VAL] - _energy(solver, "x", "red")
    b.set_state(2.0 * xold - x, "xtrial")
    solver.evaluate("xtrial", "gtrial", "redtrial")
    return plus + b["redtrial"].numpy()[:, A.R_VAL] - _energy(solver, "xtrial", "redtrial")


def _energy(solver: StepSolver, x: str, red: str) -> np.ndarray:
    """(C,) E at the batch's array ``x`` (the observables kernel, as ``Simulation.observe``)."""
    b = solver.b
    out = wp.zeros((b.n_cells, 14), dtype=wp.float64, device=b.device)
    solver.observe(out, x, red)
    return out.numpy()[:, 0]


def _check(cells, numerics: Numerics, objectives: tuple, wrt, cycles: float,
           target=None) -> None:
    if not objectives or len(set(objectives)) != len(objectives):
        raise ConfigError("objective", list(objectives), "must name one or more objectives, "
                                                         "each once")
    for objective in objectives:
        if objective not in OBJECTIVES:
            raise ConfigError("objective", objective, f"must be one of {OBJECTIVES}")
    for name in wrt:
        if name not in PARAMETERS:
            raise ConfigError("wrt", name, f"must be one of {PARAMETERS}")
    if len(set(wrt)) != len(wrt):
        raise ConfigError("wrt", list(wrt), "names a parameter twice")
    if "table" in wrt:
        table_shape(cells)
    if numerics.precision != "f64":
        raise ConfigError("numerics.precision", numerics.precision,
                          "gradients are computed in float64 only: use \"f64\"")
    if numerics.cycles == "auto":
        raise ConfigError("numerics.cycles", "auto", "gradients need a fixed number of "
                          "cycles, not \"auto\"")
    if numerics.speed_rtol:
        raise ConfigError("numerics.speed_rtol", numerics.speed_rtol,
                          "gradients run one batch at one resolution: must be 0, with n_el, "
                          "steps_per_cycle and n_gauss set (accuracy.choose gives a cell's)")
    if numerics.time_scheme != "euler":
        raise ConfigError("numerics.time_scheme", numerics.time_scheme,
                          "gradients differentiate backward-Euler steps: must be \"euler\"")
    steps = cycles * numerics.steps_per_cycle
    if not (0.0 < cycles <= numerics.cycles) or abs(steps - round(steps)) > 1e-9 * max(1.0, steps):
        raise ConfigError("cycles", cycles, f"must be > 0, <= numerics.cycles = "
                                            f"{numerics.cycles:g} and a whole number of steps "
                                            f"(a multiple of 1/steps_per_cycle)")
    if not cells:
        raise ConfigError("cells", [], "at least one cell is needed")
    if ("shape" in objectives) != (target is not None):
        raise ConfigError("target", target, "a ShapeTarget is needed by objective \"shape\" "
                                            "and by no other")
    if target is not None:
        _check_target(target, len(cells), numerics)


def _check_target(target: "ShapeTarget", n_cells: int, numerics: Numerics) -> None:
    if not isinstance(target, ShapeTarget):
        raise ConfigError("target", target, "must be a ShapeTarget")
    if target.frame not in ("lab", "cell"):
        raise ConfigError("target.frame", target.frame, "must be \"lab\" or \"cell\"")
    times = np.asarray(target.times, dtype=float)
    spc = numerics.steps_per_cycle
    if times.ndim != 1 or times.size < 1 or not np.all(np.isfinite(times)) or \
            np.any(times < 0.0) or np.any(times > numerics.cycles + 1e-12) or \
            np.any(np.abs(times * spc - np.round(times * spc)) > 1e-9 * spc):
        raise ConfigError("target.times", target.times, f"must be cycles in [0, "
                          f"{numerics.cycles:g}], each a multiple of 1/steps_per_cycle")
    for name in ("rho", "z") + (("psi",) if target.psi is not None else ()):
        a = np.asarray(getattr(target, name), dtype=float)
        if a.ndim != 3 or a.shape[:2] != (n_cells, times.size) or a.shape[2] < 2 or \
                not np.all(np.isfinite(a)):
            raise ConfigError(f"target.{name}", f"shape {a.shape}", f"must be finite, (cells "
                              f"= {n_cells}, times = {times.size}, nodes >= 2)")
    for name in ("z", "psi"):
        a = getattr(target, name)
        if a is not None and np.shape(a) != np.shape(target.rho):
            raise ConfigError(f"target.{name}", f"shape {np.shape(a)}", "must be rho's shape")


def gradients(cells: Sequence[Cell], numerics: Numerics,
              objective: str | Sequence[str] = "speed",
              wrt: Sequence[str] = ("mu_bar", "zeta"), device: str | None = None,
              cycles: float = 1.0, rel_step: float | dict[str, float] | None = None,
              refine: int = REFINE, target: ShapeTarget | None = None
              ) -> Gradients | tuple[Gradients, ...]:
    """Each cell's ``objective`` and its derivatives by the parameters ``wrt`` (module doc).

    ``objective``: a name of :data:`OBJECTIVES`, or a sequence of them, computed from the
    same run (the cost is that of the parameters, not of the objectives) and returned as a
    tuple of :class:`Gradients` in that order. ``cycles``: the objectives are measured over
    the last ``cycles`` cycles of the run (``numerics.cycles`` long, after the preparation).
    Inputs are checked before any compute (``ConfigError`` naming the argument). ``wrt = ()``
    runs the objectives alone."""
    cells = [c.validate(f"cell[{i}]") for i, c in enumerate(cells)]
    numerics = numerics.validate()
    wrt = tuple(wrt)
    objectives = (objective,) if isinstance(objective, str) else tuple(objective)
    _check(cells, numerics, objectives, wrt, cycles, target)
    sim = Simulation(cells, numerics, device)
    b, solver = sim.batch, sim.solver
    steps = dict(REL_STEP)
    if isinstance(rel_step, dict):
        steps.update(rel_step)
    elif rel_step is not None:
        steps = dict.fromkeys(PARAMETERS, float(rel_step))
    tan = _Tangents(sim, wrt, steps, refine)
    C = b.n_cells
    ok = np.ones(C, dtype=bool)

    def advance(step, rest, max_iter=None):
        xn = b.state()
        solver.step(step, max_iter)
        ok[:] &= solver.status.numpy() == CONVERGED
        tan.step(step, xn, rest)

    _relax_rest_shape(sim, tan, lambda: advance(REST_STEP, True, REST_MAX_ITER))
    n_prep, n_run = sim.n_prep, sim.n_run
    spc = numerics.steps_per_cycle
    last = n_prep + n_run - 1
    start = last - int(round(cycles * spc))       # the state after this step opens the window
    snaps = {}
    marks = {start, last}
    if target is not None:                # the state after step j is at (j + 1 − n_prep)·Δt
        shape_steps = [n_prep + int(round(t * spc)) - 1 for t in target.times]
        marks |= set(shape_steps)
    for j in sorted(m for m in marks if m < 0):
        snaps[j] = (b.state(), tan.s.copy())
    energy = np.zeros(C)                          # "power": dissipated in the window
    denergy = np.zeros((C, len(wrt)))
    series = {name: [] for name in objectives if name in SERIES}   # per step of the window
    for j in range(n_prep + n_run):
        advance(j, False)
        if j in marks:
            snaps[j] = (b.state(), tan.s.copy())
        if j > start:
            if "power" in objectives:
                energy += step_dissipation(solver)
                if wrt:
                    denergy += tan.dissipation()
            if series:
                x = b.state()
                for name, points in series.items():
                    points.append(_series_point(name, sim, x, tan.s))
    period = np.array([c.activation.period for c in cells])
    span = cycles * period
    tshape = table_shape(cells) if "table" in wrt else ()
    out = []
    for name in objectives:
        resid = rjac = None
        if name == "speed":
            (xa, sa), (xb, sb) = snaps[start], snaps[last]
            za, ga = centroid_and_grad(b.quad, xa)
            zb, gb = centroid_and_grad(b.quad, xb)
            value = (zb - za) / span
            dvalue = (np.einsum("cn,ckn->ck", gb, sb) - np.einsum("cn,ckn->ck", ga, sa)) / span[:, None]
        elif name == "power":
            value = energy / span
            dvalue = denergy / span[:, None]
        elif name in SERIES:
            value, dvalue, resid, rjac = _series_objective(name, series[name])
        else:
            value, dvalue, resid, rjac = _shape_misfit(b, target, [snaps[j] for j in shape_steps])
        out.append(_assemble(name, value, dvalue, resid, rjac, ok, tan, wrt, tshape, period))
    return out[0] if isinstance(objective, str) else tuple(out)


def _assemble(objective, value, dvalue, resid, rjac, ok, tan, wrt, tshape, period) -> Gradients:
    """One objective's :class:`Gradients` from its value and derivatives by u (and, for
    "shape" and the series objectives, its residuals and their derivatives)."""
    C = value.shape[0]
    out = Gradients(objective, np.where(ok, value, np.nan), valid=ok.copy())
    dtheta = np.where(ok[:, None], dvalue / tan.scale, np.nan) if wrt else dvalue
    if resid is not None:
        out.residual = resid
        rtheta = np.where(ok[:, None, None], rjac / tan.scale[:, None, :], np.nan) if wrt else rjac
    for name in wrt:
        k = [i for i, (n, _) in enumerate(tan.wrt) if n == name]
        if resid is not None:
            out.jacobian[name] = (rtheta[:, :, k].reshape((C, -1) + tshape)
                                  if name == "table" else rtheta[:, :, k[0]])
        if name == "table":
            out.grad[name] = dtheta[:, k].reshape((C,) + tshape)
            continue
        g = dtheta[:, k[0]]
        if name == "activation.period" and objective in ("speed", "power"):   # their 1/(cycles·T)
            g = g - np.where(ok, value, np.nan) / period
        out.grad[name] = g
    return out


def area_and_grad(quad: geometry.Quadrature, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(C,) surface areas A = Σ 2πρ √(ρ′² + z′²) ω of the states ``x`` (C, n_dof), the
    observable ``area`` of ``k_observe``, and (C, n_dof) their gradients by the controls."""
    N, N1, xc, rho, dz = _at_points(quad, x)
    C = x.shape[0]
    drho = xc[:, :, geometry.RHO] @ N1.T
    w = 2.0 * np.pi * quad.weight
    L = np.sqrt(drho * drho + dz * dz)
    g = np.zeros_like(xc)
    g[:, :, geometry.RHO] = (w * L) @ N + (w * rho * drho / L) @ N1
    g[:, :, geometry.Z] = (w * rho * dz / L) @ N1
    return np.sum(w * rho * L, axis=1), g.reshape(C, -1)


def _series_point(objective: str, sim: Simulation, x: np.ndarray, s: np.ndarray):
    """One step's (C,) value of a series objective and (C, P) its derivatives by u."""
    if objective == "area":
        a, g = area_and_grad(sim.batch.quad, x)
        return a, np.einsum("cn,ckn->ck", g, s)
    node, rmax = geometry.max_radius(sim._Bn, x)
    sr = s.reshape(x.shape[0], s.shape[1], sim.batch.n_ctrl, geometry.N_FIELDS)[..., geometry.RHO]
    return rmax, np.einsum("cj,ckj->ck", sim._Bn[node], sr)


def _series_objective(objective: str, series):
    """The window's series (module doc, "area" and "radius"): (C,) value, (C, P) its
    derivatives, (C, n_k) the series and (C, n_k, P) its derivatives."""
    v = np.stack([a for a, _ in series], axis=1)
    dv = np.stack([d for _, d in series], axis=1)
    if objective == "area":
        mean, dmean = v.mean(axis=1), dv.mean(axis=1)
        r = v / mean[:, None] - 1.0
        dr = (dv - (v / mean[:, None])[:, :, None] * dmean[:, None, :]) / mean[:, None, None]
        k = np.argmax(np.abs(r), axis=1)
        C = np.arange(v.shape[0])
        return np.abs(r[C, k]), np.sign(r[C, k])[:, None] * dr[C, k], r, dr
    k = np.argmax(v, axis=1)
    C = np.arange(v.shape[0])
    return v[C, k], dv[C, k], v, dv


def _shape_residuals(b, target: ShapeTarget, snaps) -> tuple[np.ndarray, np.ndarray]:
    """(C, R) residuals ρ − ρ*, z − z* (and ρ*(ψ − ψ*)) at the target's times and nodes (per
    time: the ρ, the z, the ψ nodes) and (C, R, P) their derivatives by u; Σ r² over
    times × nodes is the shape misfit."""
    rho_t, z_t = np.asarray(target.rho, float), np.asarray(target.z, float)
    psi_t = None if target.psi is None else np.asarray(target.psi, float)
    C, nt, nn = rho_t.shape
    Bn = geometry.basis_matrices(b.quad.knots, geometry.node_grid(nn))[0]     # (nodes, ctrl)
    res, jac = [], []
    for k, (x, s) in enumerate(snaps):
        xc = x.reshape(C, b.n_ctrl, geometry.N_FIELDS)
        sc = s.reshape(C, -1, b.n_ctrl, geometry.N_FIELDS)
        r_rho = xc[:, :, geometry.RHO] @ Bn.T - rho_t[:, k]
        z = xc[:, :, geometry.Z] @ Bn.T
        dz = np.einsum("nj,ckj->ckn", Bn, sc[..., geometry.Z])
        if target.frame == "cell":
            zc, gzc = centroid_and_grad(b.quad, x)
            z = z - zc[:, None]
            dz = dz - np.einsum("cn,ckn->ck", gzc, s)[:, :, None]
        r_z = z - z_t[:, k]
        drho = np.einsum("nj,ckj->cnk", Bn, sc[..., geometry.RHO])
        res += [r_rho, r_z]
        jac += [drho, np.moveaxis(dz, 1, 2)]
        if psi_t is not None:
            psi = xc[:, :, geometry.PSI] @ Bn.T
            dpsi = np.einsum("nj,ckj->ckn", Bn, sc[..., geometry.PSI])
            if target.frame == "cell":
                psi = psi - psi.mean(axis=1, keepdims=True)
                dpsi = dpsi - dpsi.mean(axis=2, keepdims=True)
            res.append(rho_t[:, k] * (psi - psi_t[:, k]))
            jac.append(rho_t[:, k][:, :, None] * np.moveaxis(dpsi, 1, 2))
    return np.concatenate(res, axis=1), np.concatenate(jac, axis=1)


def _shape_misfit(b, target: ShapeTarget, snaps):
    """(C,) mean over times and nodes of (ρ − ρ*)² + (z − z*)² [+ (ρ*(ψ − ψ*))²] (µm²), (C, P)
    its derivatives by u, and the residuals and their derivatives it is made of
    (:func:`_shape_residuals`)."""
    r, J = _shape_residuals(b, target, snaps)
    n = np.asarray(target.rho).shape[1] * np.asarray(target.rho).shape[2]
    return np.sum(r * r, axis=1) / n, 2.0 * np.einsum("cr,crk->ck", r, J) / n, r, J


def _relax_rest_shape(sim: Simulation, tan: _Tangents, advance) -> None:
    """[D10] :meth:`Simulation.relax_rest_shape`, each step by ``advance`` so that the
    sensitivities follow it; then the derivatives of V̄ and of the squeeze's start radius."""
    sim.relax_rest_shape(step=advance)
    r = sim.batch["cellp"].numpy()[:, A.P_R]
    finite = np.isfinite(r)
    tan.rest_outputs(sim._Bn[sim.rest_node], finite, SQUEEZE_CLEARANCE * sim.rest_radius > r)
