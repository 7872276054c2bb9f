"""Knot vectors, Gauss quadrature, B-spline tables and the fitted reference shape (NumPy).

The one piece of discretization shared by the kernels and the reference implementation:
both evaluate the same discrete functional (docs/model.md) on these tables.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.interpolate import BSpline

from .rest_shape import meridian_radius

DEGREE = 3
N_FIELDS = 4          # rho, z, psi, gamma, interleaved as DOF 4*I + f
RHO, Z, PSI, GAMMA = range(N_FIELDS)


def graded(u: np.ndarray, g: float) -> np.ndarray:
    """[D2] Map of [0, 1] onto itself that concentrates points at both ends (g = 0: identity)."""
    return (1.0 - g) * u + g * (u - np.sin(2.0 * np.pi * u) / (2.0 * np.pi))


def knot_vector(n_el: int, pole_grading: float = 0.0) -> np.ndarray:
    """Clamped cubic knot vector with ``n_el`` spans on [0, 1]."""
    breaks = graded(np.linspace(0.0, 1.0, n_el + 1), pole_grading)
    return np.concatenate([[0.0] * DEGREE, breaks, [1.0] * DEGREE])


def basis_matrices(knots: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, ...]:
    """Dense (len(u), n_ctrl) matrices of N, N', N'' at the points u."""
    n_ctrl = len(knots) - DEGREE - 1
    eye = np.eye(n_ctrl)
    spl = BSpline(knots, eye, DEGREE, extrapolate=False)
    u = np.clip(u, 0.0, 1.0)
    out = [np.nan_to_num(spl(u))]
    for d in (1, 2):
        out.append(np.nan_to_num(spl.derivative(d)(u)))
    # BSpline leaves u == 1 outside the last half-open span: take the left limit.
    right = u >= 1.0
    if right.any():
        for d, m in enumerate(out):
            m[right] = (spl.derivative(d) if d else spl)(np.nextafter(1.0, 0.0))
    return tuple(out)


#: how far inside a pole the motor's end nodes sit (in u) [D12]
POLE_INSET = 1e-12


@dataclass(frozen=True)
class Quadrature:
    """Gauss points of all spans, with the 4 nonzero basis functions at each point.

    With ``motor_panels`` = m > 0 the motor term has a rule of its own [D12]: the ``n_gauss``
    points of every span (span by span, as without it) carry every other term, and after
    them each span's m panels carry the motor, by their 2m + 1 nodes (ends and middles,
    ascending; ``warp_metaboly.motor_rule``); ``weight`` is zero at the motor's nodes and
    ``motor_weight`` (the panel's width in u) at the others. Without, both weights are the
    one rule's."""
    knots: np.ndarray      # (n_ctrl + 4,)
    u: np.ndarray          # (nq,) quadrature points, ascending within each span and rule
    weight: np.ndarray     # (nq,) Gauss weights times span length, of the surface's rule
    first: np.ndarray      # (nq,) int index of the first of the 4 nonzero basis functions
    N: np.ndarray          # (nq, 4, 3): N, N', N'' of basis first+j
    n_el: int
    n_gauss: int
    motor_weight: np.ndarray = None  # (nq,) the motor's rule (``weight`` itself without one)
    motor_panels: int = 0

    @property
    def n_surface(self) -> int:
        """Points of the surface's rule: the first n_el·n_gauss."""
        return self.n_el * self.n_gauss

    @property
    def n_slots(self) -> int:
        """Energy slots a cell's R sums: the surface's points, then with the motor's own rule
        one per span (its nodes are summed into their span's moments, once a step) [D12]."""
        return self.n_surface + (self.n_el if self.motor_panels else 0)

    @property
    def n_ctrl(self) -> int:
        return self.n_el + DEGREE

    @property
    def nq(self) -> int:
        return len(self.u)

    def dense(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Dense (nq, n_ctrl) N, N', N'' (for tests and NumPy code)."""
        mats = [np.zeros((self.nq, self.n_ctrl)) for _ in range(3)]
        for j in range(4):
            for d in range(3):
                mats[d][np.arange(self.nq), self.first + j] = self.N[:, j, d]
        return tuple(mats)


def _gauss_on_spans(breaks: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    xg, wg = np.polynomial.legendre.leggauss(n)
    lo, hi = breaks[:-1], breaks[1:]
    u = (0.5 * (hi - lo)[:, None] * (xg[None, :] + 1.0) + lo[:, None]).ravel()
    return u, (0.5 * (hi - lo)[:, None] * wg[None, :]).ravel()


@lru_cache(maxsize=64)
def quadrature(n_el: int, n_gauss: int = 4, pole_grading: float = 0.0,
               motor_panels: int = 0) -> Quadrature:
    knots = knot_vector(n_el, pole_grading)
    breaks = knots[DEGREE:DEGREE + n_el + 1]
    u, weight = _gauss_on_spans(breaks, n_gauss)
    span = np.repeat(np.arange(n_el), n_gauss)
    motor_weight = weight
    if motor_panels:
        k = 2 * motor_panels + 1
        lo, hi = breaks[:-1], breaks[1:]
        um = (lo[:, None] + (hi - lo)[:, None] * np.linspace(0.0, 1.0, k)[None]).ravel()
        # the poles' nodes 1e-12 inside: the NumPy reference evaluates every term at every
        # point (by zero weights), and a pole's z′/ρ is 0/0; the motor's weight 2πρ₀a₀h
        # vanishes there either way
        um = np.clip(um, POLE_INSET, 1.0 - POLE_INSET)
        wm = np.repeat((hi - lo) / motor_panels, k)
        motor_weight = np.concatenate([np.zeros_like(weight), wm])
        u = np.concatenate([u, um])
        weight = np.concatenate([weight, np.zeros_like(wm)])
        span = np.concatenate([span, np.repeat(np.arange(n_el), k)])
    first = span  # clamped knots: span e has basis functions e .. e+3
    Nd = basis_matrices(knots, u)
    N = np.empty((len(u), 4, 3))
    for j in range(4):
        for d in range(3):
            N[:, j, d] = Nd[d][np.arange(len(u)), first + j]
    for arr in (u, weight, motor_weight, first, N, knots):
        arr.setflags(write=False)
    return Quadrature(knots, u, weight, first, N, n_el, n_gauss, motor_weight, motor_panels)


def constraint_projector(n_ctrl: int) -> np.ndarray:
    """Dense orthogonal projector P on the interleaved DOFs enforcing the BCs.

    ρ_0 = ρ_{n−1} = 0 and z_0 = z_1, z_{n−2} = z_{n−1} (z'(0) = z'(1) = 0 for clamped cubics).
    """
    n = N_FIELDS * n_ctrl
    P = np.eye(n)
    for I in (0, n_ctrl - 1):
        i = N_FIELDS * I + RHO
        P[i, i] = 0.0
    for I, J in ((0, 1), (n_ctrl - 2, n_ctrl - 1)):
        a, b = N_FIELDS * I + Z, N_FIELDS * J + Z
        P[a, a] = P[b, b] = P[a, b] = P[b, a] = 0.5
    return P


def project(x: np.ndarray) -> np.ndarray:
    """Apply the BC projector to (..., n_ctrl, 4) control arrays (copy)."""
    x = np.array(x, dtype=float, copy=True)
    x[..., 0, RHO] = 0.0
    x[..., -1, RHO] = 0.0
    for a, b in ((0, 1), (-2, -1)):
        m = 0.5 * (x[..., a, Z] + x[..., b, Z])
        x[..., a, Z] = m
        x[..., b, Z] = m
    return x


@dataclass(frozen=True)
class Reference:
    """The fitted prolate reference: control points and the reference fields at the qps."""
    ctrl: np.ndarray      # (n_ctrl, 4) reference state X⁰ = (ρ₀, z₀, 0, 0)
    rho0: np.ndarray      # (nq,)
    a0: np.ndarray        # (nq,) |x₀'|
    dS0: np.ndarray       # (nq,) 2π ρ₀ a₀ ω
    sigma: np.ndarray     # (nq,) reference arc length fraction from the posterior pole
    volume: float         # V[Γ] with the discrete volume
    volume_weight: np.ndarray  # (nq,) W_q = π ρ₀² z₀' ω, the volume per point of Γ [D7]
    dS0_motor: np.ndarray = None  # (nq,) 2π ρ₀ a₀ ω of the motor's rule (``dS0`` without one)


def prolate_controls(quad: Quadrature, a: float, b: float, n: float = 2.0) -> np.ndarray:
    """Constrained least-squares fit of (ρ(−cos πu), −a cos πu), ρ of :func:`meridian_radius`
    (n = 2: (b sin πu, −a cos πu)), with the BCs built in."""
    us = np.linspace(0.0, 1.0, 40 * quad.n_el + 1)
    c = -np.cos(np.pi * us)
    rho = b * np.sin(np.pi * us) if n == 2.0 else meridian_radius(c, b, n)
    return fit_meridian(quad, us, rho, a * c)


def fit_meridian(quad: Quadrature, us: np.ndarray, rho_s: np.ndarray, z_s: np.ndarray) -> np.ndarray:
    """Constrained least-squares fit of samples (ρ, z) at ``us``, the BCs built in (ψ, γ = 0)."""
    n = quad.n_ctrl
    B = basis_matrices(quad.knots, us)[0]
    ctrl = np.zeros((n, N_FIELDS))
    # ρ: free controls 1..n-2 (ends fixed at zero)
    c_rho, *_ = np.linalg.lstsq(B[:, 1:-1], rho_s, rcond=None)
    ctrl[1:-1, RHO] = c_rho
    # z: tied pairs merge their basis functions
    T = np.zeros((n, n - 2))
    T[0, 0] = T[1, 0] = 1.0
    T[2:n - 2, 1:n - 3] = np.eye(n - 4)
    T[n - 2, n - 3] = T[n - 1, n - 3] = 1.0
    c_z, *_ = np.linalg.lstsq(B @ T, z_s, rcond=None)
    ctrl[:, Z] = T @ c_z
    return ctrl


@lru_cache(maxsize=64)
def reference(n_el: int, n_gauss: int, pole_grading: float, a: float, b: float,
              n: float = 2.0, motor_panels: int = 0) -> Reference:
    """The unsheared reference Γ: semi-axes a, b, meridian exponent n [D10]."""
    quad = quadrature(n_el, n_gauss, pole_grading, motor_panels)
    ctrl = prolate_controls(quad, a, b, n)
    N, N1, _ = quad.dense()
    rho0 = N @ ctrl[:, RHO]
    drho0 = N1 @ ctrl[:, RHO]
    dz0 = N1 @ ctrl[:, Z]
    a0 = np.sqrt(drho0**2 + dz0**2)
    dS0 = 2.0 * np.pi * rho0 * a0 * quad.weight
    # arc length at the qps: an 8-point Gauss rule over [0, u_q], normalized by the total
    # (each span on its own rule). The derivative basis is built once and evaluated in
    # chunks: a basis per point costs O(nq·n_ctrl²) (minutes from n_el 512 on), and the
    # arithmetic per point stays the same, bit for bit.
    xg, wg = np.polynomial.legendre.leggauss(8)
    d1_basis = BSpline(quad.knots, np.eye(len(quad.knots) - DEGREE - 1), DEGREE,
                       extrapolate=False).derivative(1)

    def arc(uu):           # (m, 8) points -> (m,) Σ wg·|X'|, in chunks of ≤ 2^22 basis values
        out = np.empty(uu.shape[0])
        step = max(1, (1 << 22) // (8 * d1_basis.c.shape[1]))
        for k in range(0, uu.shape[0], step):
            d1 = np.nan_to_num(d1_basis(np.clip(uu[k:k + step].ravel(), 0.0, 1.0)))
            sp = np.hypot(d1 @ ctrl[:, RHO], d1 @ ctrl[:, Z]).reshape(-1, 8)
            out[k:k + step] = np.sum(wg * sp, axis=1)
        return out
    s = 0.5 * quad.u * arc(0.5 * quad.u[:, None] * (xg + 1.0))
    lo, hi = quad.knots[DEGREE:DEGREE + quad.n_el], quad.knots[DEGREE + 1:DEGREE + quad.n_el + 1]
    per_span = arc(0.5 * (hi - lo)[:, None] * (xg + 1.0) + lo[:, None])
    total = 0.0
    for e in range(quad.n_el):
        total += 0.5 * (hi[e] - lo[e]) * per_span[e]
    W = np.pi * rho0**2 * dz0 * quad.weight
    dS0_motor = dS0 if motor_panels == 0 else 2.0 * np.pi * rho0 * a0 * quad.motor_weight
    out = Reference(ctrl, rho0, a0, dS0, s / total, float(np.sum(W)), W, dS0_motor)
    for arr in (ctrl, rho0, a0, dS0, dS0_motor, out.sigma, W):
        arr.setflags(write=False)
    return out


def max_radius(Bn: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(C,) index of the node where ρ is largest, and that ρ, for the states ``x`` ((C, n_dof)
    or (C, n_ctrl, N_FIELDS)) on the node basis ``Bn`` (nodes, n_ctrl): the stores'
    ``max_radius``."""
    C = x.shape[0]
    rho = np.einsum("nk,ck->cn", Bn, x.reshape(C, -1, N_FIELDS)[:, :, RHO])
    node = np.argmax(rho, axis=1)
    return node, rho[np.arange(C), node]


def node_grid(n_nodes: int) -> np.ndarray:
    """The fixed u-grid, pole to pole, on which stored fields are sampled."""
    return np.linspace(0.0, 1.0, n_nodes)
