"""Property-based tests (hypothesis) of invariants of the discrete functional (docs/model.md).

Random admissible states (ρ > 0 at every control point, hence at every quadrature point;
the BCs imposed by ``geometry.project``) and random valid parameters, at small resolution
(n_el 6–8), on the NumPy float64 reference and, for one property, on the Warp kernels:

(a) the terms that are sums of squares or of (·)₊³ are ≥ 0 — stretch, bend (D/2)H², volume
    (K/2)(V − V̄)², contact, friction, fluid, gauge — and vanish exactly on their zero sets
    (contact = 0 ⇔ no ρ_q > r; no friction without contact; no plug without contact at
    Xⁿ; no gauge term without a mean Δz or Δψ); the motor term, which may be negative, is
    the completed square (c/2)(v − v⁰)² − (c/2)v⁰², minimal exactly at v = v⁰ [D4];
(b) invariances: axial translation z → z + c and uniform twist ψ → ψ + c of E (uniform tube
    or no wall) and of every term of R_Δt when X and Xⁿ move together; for an unconfined
    cell moving X alone changes R_Δt only through the gauge drag [D6]; the improper
    symmetries mirror (u → 1 − u, z → −z, γ → −γ) and chirality (ψ → −ψ, γ → −γ) of E;
(c) every term's analytic gradient equals its central finite-difference gradient, and the
    kernels' R_Δt and projected gradient equal the reference's;
(d) one backward-Euler step (``solve_step``) decreases R_Δt from its value at Xⁿ, keeps the
    BCs, and a converged step is stationary (projected gradient ≈ 0) and a local minimum
    along random admissible directions;
and, in place of a motor bound on the pattern (none is meaningful, see ``params.Activation``):
|v⁰| ≤ ramp·v_max everywhere, and v⁰ is T-periodic.

By default the examples are derandomized (the same every run, no example database, so
the suite is reproducible); ``HYPOTHESIS_PROFILE=explore`` draws 10× more, random ones.
"""
from __future__ import annotations

import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from warp_metaboly import geometry
from warp_metaboly.activation import check_compensable, v0 as activation_v0
from warp_metaboly.geometry import GAMMA, PSI, RHO, Z
from warp_metaboly.params import Activation, Cell, ConfigError, Numerics
from warp_metaboly.reference import TERMS_ENERGY, TERMS_STEP, ReferenceModel

EXPLORE = os.environ.get("HYPOTHESIS_PROFILE") == "explore"
SCALE = 10 if EXPLORE else 1
# local settings (no global profile: other modules' hypothesis tests are not affected)
BASE = settings(derandomize=not EXPLORE, database=None, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

EPS = np.finfo(float).eps
NONNEG_ENERGY = ("stretch", "bend", "volume", "contact")
NONNEG_STEP = ("friction", "fluid", "gauge")


# --------------------------------------------------------------------------- strategies
def logs(lo, hi):
    return st.floats(math.log(lo), math.log(hi)).map(math.exp)


@st.composite
def activations(draw):
    kind = draw(st.sampled_from(["euglena", "euglena", "peranema", "distigma", "none"]))
    wavelength = draw(st.floats(1.0, 2.0))
    # params: width ≤ spacing / 3 (just inside: Λ/6 and (1/3)·0.5·Λ differ in the last bit)
    top = wavelength / 6.0 * (1.0 - 1e-12) if kind == "distigma" else 0.3
    return Activation(kind=kind,
                      shear=draw(st.floats(0.0, 5.0)), period=draw(st.floats(5.0, 30.0)),
                      width=draw(st.floats(0.08, top)), wavelength=wavelength,
                      direction=draw(st.sampled_from([1, -1])), phase=draw(st.floats(0.0, 1.0)),
                      compensate=draw(st.booleans()))


@st.composite
def cells(draw, max_rest_shear=2.0):
    a = draw(st.floats(10.0, 40.0))
    cell = Cell(Y=draw(logs(50.0, 2000.0)), D=draw(logs(0.5, 20.0)), K=draw(logs(0.1, 100.0)),
                k_contact=draw(logs(0.2, 5.0)), delta=draw(st.floats(0.05, 0.3)),
                mu_bar=draw(logs(1e-6, 1e-2)), zeta=draw(logs(1e-6, 1e-2)),
                tau_stall=draw(logs(0.2, 5.0)), v_max=draw(st.floats(0.1, 2.0)),
                strip_width=draw(st.floats(0.3, 1.5)), gauge_drag=draw(logs(1e-9, 1e-3)),
                gauge_drag_free=draw(logs(1e-4, 1e-2)), a=a,
                b=draw(st.floats(2.0, min(8.0, a))),
                rest_shear=draw(st.floats(0.0, max_rest_shear)),
                rest_shear_envelope=draw(st.sampled_from([0.0, 0.0, 0.5, 1.0])),
                activation=draw(activations()))
    return cell.validate()


@st.composite
def numerics(draw):
    return Numerics(n_el=draw(st.integers(6, 8)), n_gauss=draw(st.integers(2, 4)),
                    pole_grading=draw(st.sampled_from([0.0, 0.0, 0.3, 0.6])),
                    squeeze_cycles=0.0, ramp_cycles=0.0).validate()


@st.composite
def setups(draw, wall_choices=("none", "touch")):
    """(model, x_old, x, t_new, dt, ramp, r): a random step of a random valid cell."""
    cell = draw(cells())
    num = draw(numerics())
    m = ReferenceModel(cell, num)
    _assume_compensable(m)
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    x_old = random_state(m, rng, draw(st.floats(0.05, 1.0)))
    x = random_state(m, rng, draw(st.floats(0.0, 0.5)), base=x_old)
    spc = draw(st.integers(10, 200))
    dt = cell.activation.period / spc
    t_new = draw(st.floats(0.0, 2.0)) * cell.activation.period
    ramp = draw(st.sampled_from([1.0, 1.0, 0.5, 0.0]))
    wall = draw(st.sampled_from(wall_choices))
    rho_max = max((m.N0 @ x_old[:, RHO]).max(), (m.N0 @ x[:, RHO]).max())
    r = math.inf if wall == "none" else draw(st.floats(0.85, 1.05)) * rho_max
    return m, x_old, x, t_new, dt, ramp, r


def _assume_compensable(m: ReferenceModel) -> None:
    c = m.cell
    try:
        check_compensable(c.activation, m.sigma, m.ref.volume_weight, c.rest_shear,
                          envelope_p=c.rest_shear_envelope)
    except ConfigError:
        assume(False)


def random_state(m: ReferenceModel, rng, amp: float, base=None) -> np.ndarray:
    """An admissible state near ``base`` (default X⁰): ρ controls scaled by 1 ± 0.3·amp
    (positive, so ρ > 0 at every quadrature point), z, ψ, γ moved by ±0.3·amp, BCs imposed."""
    x = (m.initial_state() if base is None else base).astype(float).copy()
    n = m.n_ctrl
    assume(np.all(x[1:-1, RHO] > 0.0))
    x[:, RHO] *= 1.0 + amp * rng.uniform(-0.3, 0.3, n)
    for f in (Z, PSI, GAMMA):
        x[:, f] += amp * rng.uniform(-0.3, 0.3, n)
    x = geometry.project(x)
    assume(np.all(m.N0 @ x[:, RHO] > 0.0))
    return x


FD_H = 1e-4


def fd_terms(f, x, h=FD_H):
    """Fourth-order central differences of the dict-valued f over every control DOF, and
    per key the rounding floor of those differences, 1e2·eps·max|f| / h over the stencil."""
    f0 = f(x)
    out = {k: np.zeros_like(x) for k in f0}
    big = {k: abs(v) for k, v in f0.items()}
    for I in range(x.shape[0]):
        for c in range(x.shape[1]):
            e = np.zeros_like(x)
            e[I, c] = h
            fs = f(x + 2 * e), f(x + e), f(x - e), f(x - 2 * e)
            for k in f0:
                out[k][I, c] = (-fs[0][k] + 8 * fs[1][k] - 8 * fs[2][k] + fs[3][k]) / (12 * h)
                big[k] = max([big[k]] + [abs(v[k]) for v in fs])
    return out, {k: 1e2 * EPS * v / h for k, v in big.items()}


def rigid(x, field, c):
    y = x.copy()
    y[:, field] += c
    return y


def close(a, b, rtol, scale=None):
    s = max(abs(a), abs(b)) if scale is None else scale
    return abs(a - b) <= rtol * s + 1e-300


# --------------------------------------------------------------------------- (a)
@settings(BASE, max_examples=150 * SCALE)
@given(setups(wall_choices=("none", "touch", "touch")))
def test_nonnegative_terms_and_their_zero_sets(setup):
    m, x_old, x, t_new, dt, ramp, r = setup
    E = m.energy_terms(x, r)
    S = m.step_terms(x, x_old, t_new, dt, r, ramp)
    for k in NONNEG_ENERGY:
        assert E[k] >= 0.0, (k, E[k])
        assert S[k] == E[k], k                      # R_Δt contains E unchanged
    for k in NONNEG_STEP:
        assert S[k] >= 0.0, (k, S[k])
    # zero sets, up to the rounding of ρ_q (the reference evaluates ρ by its own GEMM)
    tol = 1e-12 * (m.N0 @ np.abs(x[:, RHO])).max()
    rho = m.N0 @ x[:, RHO]
    if E["contact"] > 0.0:
        assert np.any(rho > r - tol)
    if np.any(rho > r + tol):
        assert E["contact"] > 0.0
    if not np.any(m.N0 @ x_old[:, RHO] > r - tol):  # no contact at Xⁿ: no plug [D5]
        assert S["fluid"] == 0.0 and S["Q"] == 0.0
    if not np.any(rho > r - tol):
        assert S["friction"] == 0.0 and E["contact"] == 0.0
    d = x - x_old
    assert (S["gauge"] == 0.0) == (d[:, Z].mean() == 0.0 and d[:, PSI].mean() == 0.0)
    # [D4] the motor term may be negative, but it is a completed square: with
    # c = τ/|v⁰|_ε, a_ε(v) = (c/2)(v − v⁰)² − (c/2)v⁰², minimal exactly at v = v⁰
    c = m.cell
    v0 = activation_v0(m.sigma, t_new, c.activation, strip_width=c.strip_width,
                       v_max=c.v_max, weights=m.ref.volume_weight, rest_shear=c.rest_shear,
                       ramp=ramp, envelope_p=c.rest_shear_envelope)
    v = c.strip_width * (m.N0 @ d[:, GAMMA]) / dt
    w = dt / c.strip_width * c.tau_stall / np.sqrt(v0 ** 2 + c.v_eps ** 2) * m.dS0
    lower = -np.sum(0.5 * w * v0 ** 2)
    square = np.sum(0.5 * w * (v - v0) ** 2)
    assert S["motor"] - lower >= -1e-12 * abs(lower)
    assert close(S["motor"] - lower, square, 1e-8, max(square, 1e-12 * abs(lower))), \
        (S["motor"], lower, square)


# --------------------------------------------------------------------------- (b)
@settings(BASE, max_examples=150 * SCALE)
@given(setups(), st.floats(-100.0, 100.0), st.floats(-10.0, 10.0))
def test_rigid_translation_and_twist_invariance(setup, cz, cpsi):
    m, x_old, x, t_new, dt, ramp, r = setup
    E0 = m.energy_terms(x, r)
    S0 = m.step_terms(x, x_old, t_new, dt, r, ramp)
    tot = sum(abs(E0[k]) for k in E0)
    for field, c in ((Z, cz), (PSI, cpsi)):
        E1 = m.energy_terms(rigid(x, field, c), r)
        for k in TERMS_ENERGY:                       # uniform tube or no wall
            assert close(E1[k], E0[k], 1e-9, max(abs(E0[k]), 1e-12 * tot)), (field, k)
        S2 = m.step_terms(rigid(x, field, c), rigid(x_old, field, c), t_new, dt, r, ramp)
        for k in TERMS_STEP:                         # X and Xⁿ together: every term
            assert close(S2[k], S0[k], 1e-9, max(abs(S0[k]), 1e-12 * tot)), (field, k)
        if math.isinf(r):                            # X alone, no wall: only the gauge
            S1 = m.step_terms(rigid(x, field, c), x_old, t_new, dt, r, ramp)
            for k in TERMS_STEP:
                if k != "gauge":
                    assert close(S1[k], S0[k], 1e-9, max(abs(S0[k]), 1e-12 * tot)), (field, k)
            mean = (x - x_old)[:, field].mean()
            other = (x - x_old)[:, PSI if field == Z else Z].mean()
            cg = m.cell.gauge_drag_free              # never touching: the free drag [D6]
            got = math.sqrt(2 * dt * S1["gauge"] / cg)
            expect = math.hypot(mean + c, other)
            slack = 1e2 * EPS * (abs(c) + np.abs(x).max() + np.abs(x_old).max())
            assert abs(got - expect) <= 1e-9 * expect + slack, (got, expect)


@settings(BASE, max_examples=100 * SCALE)
@given(setups())
def test_mirror_and_chirality_symmetry_of_the_energy(setup):
    m, _, x, _, _, _, r = setup
    E0 = m.energy_terms(x, r)
    tot = sum(abs(E0[k]) for k in E0)
    mirror = x[::-1].copy()              # u → 1 − u (symmetric knots, Gauss points, Γ)
    mirror[:, Z] *= -1.0
    mirror[:, GAMMA] *= -1.0
    chiral = x.copy()
    chiral[:, PSI] *= -1.0
    chiral[:, GAMMA] *= -1.0
    for y in (mirror, chiral):
        E1 = m.energy_terms(y, r)
        for k in TERMS_ENERGY:
            assert close(E1[k], E0[k], 1e-9, max(abs(E0[k]), 1e-12 * tot)), k


# --------------------------------------------------------------------------- (c)
@settings(BASE, max_examples=60 * SCALE)
@given(setups(wall_choices=("none", "touch", "touch")))
def test_gradient_of_every_term_equals_central_differences(setup):
    m, x_old, x, t_new, dt, ramp, r = setup
    # 𝒱 is C² only: finite differences hold where no quadrature point crosses ρ = r within
    # the stencil (±2h moves ρ_q by ≤ 2h); there the contact terms are polynomials in x
    assume(np.all(np.abs(m.N0 @ x[:, RHO] - r) > 2.5 * FD_H))
    kappa = m.contact_kappa(x_old, r)
    an = m.step_term_gradients(x, x_old, t_new, dt, r, ramp)
    fd, noise = fd_terms(lambda y: {k: v for k, v in m.step_terms(
        y, x_old, t_new, dt, r, ramp, kappa).items() if k in TERMS_STEP}, x)
    for k in TERMS_STEP:
        err = np.abs(an[k] - fd[k]).max()
        assert err <= 1e-6 * np.abs(fd[k]).max() + noise[k], (k, err, np.abs(fd[k]).max())
    g = m.step_gradient(x, x_old, t_new, dt, r, ramp)
    total = sum(fd[k] for k in TERMS_STEP)
    assert np.abs(g - total).max() <= 1e-6 * np.abs(total).max() + sum(noise.values())


@settings(BASE, max_examples=40 * SCALE)
@given(st.data())
def test_kernels_equal_the_reference(data):
    """The batched Warp kernels (CPU, f64) and the NumPy reference: R_Δt and its projected
    gradient, at random states of a random confined and a random free cell."""
    from helpers import pair, step_args
    num = data.draw(numerics())
    touching = data.draw(cells(max_rest_shear=0.8))
    free = data.draw(cells())
    b0 = geometry.reference(num.n_el, num.n_gauss, num.pole_grading,
                            *touching.reference_axes).ctrl[:, RHO].max()
    d = data.draw(st.floats(0.9, 1.05)) * b0 / touching.b
    assume(d >= touching.min_confinement)
    touching = Cell(**{**_fields(touching), "confinement": d,
                       "mu_bar": max(touching.mu_bar, 1e-5),
                       "zeta": max(touching.zeta, 1e-5)}).validate()
    cs = [touching, free]
    try:
        b, s, refs = pair(cs, num)        # refuses a pattern that cannot be compensated
    except ConfigError:
        assume(False)
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    step = data.draw(st.integers(0, 300))
    xo = [random_state(ref, rng, 0.5) for ref in refs]
    xs = [random_state(ref, rng, 0.3, base=o) for ref, o in zip(refs, xo)]
    R, g = s.value_and_grad(np.stack([y.ravel() for y in xs]),
                            np.stack([y.ravel() for y in xo]), step)
    P = geometry.constraint_projector(b.n_ctrl)
    for c, (cell, ref) in enumerate(zip(cs, refs)):
        t_new, dt = step_args(cell, num, step)
        Rr = ref.step_functional(xs[c], xo[c], t_new, dt)
        gr = P @ ref.step_gradient(xs[c], xo[c], t_new, dt).ravel()
        assert abs(R[c] - Rr) <= 1e-10 * abs(Rr), (c, R[c], Rr)
        assert np.abs(g[c] - gr).max() <= 1e-9 * np.abs(gr).max(), c


def _fields(cell: Cell) -> dict:
    import dataclasses
    return {f.name: getattr(cell, f.name) for f in dataclasses.fields(cell)}


# --------------------------------------------------------------------------- (d)
@settings(BASE, max_examples=50 * SCALE)
@given(setups(), st.integers(0, 2**32 - 1))
def test_backward_euler_step_decreases_the_step_functional(setup, seed):
    m, x_old, _, t_new, dt, ramp, r = setup
    R_old = m.step_functional(x_old, x_old, t_new, dt, r, ramp)
    x_new, info = m.solve_step(x_old, t_new, dt, r, ramp, max_iter=60)
    R_new = m.step_functional(x_new, x_old, t_new, dt, r, ramp)
    np.testing.assert_array_equal(geometry.project(x_new), x_new)          # BCs exactly
    # the line search admits 1e3·eps·|R| of rounding per iteration; X⁰ is never stationary
    slack = info["iterations"] * 1e3 * EPS * max(abs(R_old), 1.0)
    assert R_new <= R_old + slack, (R_new, R_old, info)
    assert R_new < R_old, (R_new, R_old, info)
    assert R_new == pytest.approx(info["R"], rel=1e-12, abs=1e-300)
    if info["status"] == "converged":
        # first order: the BC-projected gradient vanishes against the largest term's
        P = geometry.constraint_projector(m.n_ctrl)
        g = P @ m.step_gradient(x_new, x_old, t_new, dt, r, ramp).ravel()
        scale = max(np.abs(P @ gk.ravel()).max()
                    for gk in m.step_term_gradients(x_new, x_old, t_new, dt, r, ramp).values())
        assert np.abs(g).max() <= 1e-8 * scale, (np.abs(g).max(), scale)
        # second order: no lower value along random admissible directions
        rng = np.random.default_rng(seed)
        for _ in range(3):
            dx = geometry.project(rng.uniform(-1.0, 1.0, x_new.shape))
            for eps in (1e-3, -1e-3):
                Rt = m.step_functional(x_new + eps * dx, x_old, t_new, dt, r, ramp)
                assert Rt >= R_new - 1e3 * EPS * max(abs(R_new), 1.0), (Rt - R_new, info)


# --------------------------------------------------------------------------- activation
@settings(BASE, max_examples=100 * SCALE)
@given(cells(), numerics(), st.floats(-3.0, 3.0), st.sampled_from([1.0, 0.7, 0.0]))
def test_motor_target_is_bounded_and_periodic(cell, num, tau, ramp):
    m = ReferenceModel(cell, num)
    _assume_compensable(m)
    act = cell.activation
    kw = dict(strip_width=cell.strip_width, v_max=cell.v_max, weights=m.ref.volume_weight,
              rest_shear=cell.rest_shear, ramp=ramp, envelope_p=cell.rest_shear_envelope)
    t = tau * act.period
    v = activation_v0(m.sigma, t, act, **kw)
    assert np.all(np.isfinite(v))
    assert np.abs(v).max() <= ramp * cell.v_max * (1 + 1e-15)
    for k in (1, -2):
        w = activation_v0(m.sigma, t + k * act.period, act, **kw)
        assert np.abs(w - v).max() <= 1e-7 * cell.v_max, (k, np.abs(w - v).max())
