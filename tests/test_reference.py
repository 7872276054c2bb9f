"""Tests of the NumPy float64 reference implementation (warp_metaboly.reference).

Fast (n_el ≤ 16). Tags of docs/model.md: [D1] sphere, [D2] poles, [D4] motor law,
[D5] contact weights / flow rate / force balance, [D6] rigid modes and gauge, [D8] contact.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from warp_metaboly import geometry
from warp_metaboly.activation import v0 as activation_v0
from warp_metaboly.params import Activation, Cell, Numerics
from warp_metaboly.reference import (TERMS_ENERGY, TERMS_STEP, ReferenceModel,
                                     contact_potential, motor_potential)

R_WALL = 4.3          # µm, below b = 4.5: the reference cell touches the wall
T_NEW = 3.7           # s, activation on (bulge inside the body)
DT = 0.15


def perturbed(model: ReferenceModel, rng, base=None, amp=1.0):
    """A random state near ``base`` (default X⁰) respecting the BCs."""
    x = model.initial_state() if base is None else np.array(base, dtype=float)
    n = model.n_ctrl
    x[:, geometry.RHO] += amp * rng.uniform(-0.1, 0.1, n)
    x[:, geometry.Z] += amp * rng.uniform(-0.3, 0.3, n)
    x[:, geometry.PSI] += amp * rng.uniform(-0.3, 0.3, n)
    x[:, geometry.GAMMA] += amp * rng.uniform(-0.3, 0.3, n)
    return geometry.project(x)


def fd_gradient(f, x, h=1e-4):
    """Fourth-order central differences of the dict-valued f over every control DOF."""
    keys = f(x).keys()
    out = {k: np.zeros_like(x) for k in keys}
    for I in range(x.shape[0]):
        for c in range(x.shape[1]):
            e = np.zeros_like(x)
            e[I, c] = h
            fp2, fp1, fm1, fm2 = f(x + 2 * e), f(x + e), f(x - e), f(x - 2 * e)
            for k in keys:
                out[k][I, c] = (-fp2[k] + 8 * fp1[k] - 8 * fm1[k] + fm2[k]) / (12 * h)
    return out


def rel_err(a, b):
    scale = np.abs(b).max()
    return np.abs(a - b).max() / scale if scale > 0 else np.abs(a).max()


# --------------------------------------------------------------------------- gradients
@pytest.mark.parametrize("seed,n_el,n_gauss,grading", [(0, 8, 4, 0.0), (1, 10, 4, 0.0),
                                                       (2, 10, 3, 0.5)])
def test_fd_gradient_every_term(seed, n_el, n_gauss, grading):
    rng = np.random.default_rng(seed)
    cell = Cell(rest_shear=0.0, zeta=5e-3, mu_bar=1e-3)          # enlarge the small terms
    m = ReferenceModel(cell, Numerics(n_el=n_el, n_gauss=n_gauss, pole_grading=grading))
    x_old = perturbed(m, rng)
    x = perturbed(m, rng, x_old)
    kappa = m.contact_kappa(x_old, R_WALL)
    assert 0.0 < kappa.max() and (kappa > 0).sum() < m.nq     # partial contact at Xⁿ
    terms = m.step_terms(x, x_old, T_NEW, DT, R_WALL)
    assert terms["contact"] > 0 and terms["friction"] > 0 and terms["fluid"] > 0
    assert np.abs(activation_v0(m.sigma, T_NEW, cell.activation, strip_width=cell.strip_width,
                                v_max=cell.v_max, weights=m.ref.volume_weight,
                                rest_shear=cell.rest_shear)).max() > 0.1
    # kappa=None must mean kappa from x_old
    assert terms["total"] == m.step_functional(x, x_old, T_NEW, DT, R_WALL, kappa=kappa)

    fd = fd_gradient(lambda xx: m.step_terms(xx, x_old, T_NEW, DT, R_WALL, kappa=kappa), x)
    an = m.step_term_gradients(x, x_old, T_NEW, DT, R_WALL)
    for k in TERMS_STEP:
        assert rel_err(an[k], fd[k]) < 1e-6, (k, rel_err(an[k], fd[k]))
    g = m.step_gradient(x, x_old, T_NEW, DT, R_WALL)
    assert rel_err(g, fd["total"]) < 1e-6
    assert rel_err(g, sum(an.values())) < 1e-13

    fdE = fd_gradient(lambda xx: m.energy_terms(xx, R_WALL), x)
    anE = m.energy_term_gradients(x, R_WALL)
    for k in TERMS_ENERGY:
        assert rel_err(anE[k], fdE[k]) < 1e-6, k
        assert rel_err(anE[k], an[k]) < 1e-14, k
    assert rel_err(m.energy_gradient(x, R_WALL), sum(fdE[k] for k in TERMS_ENERGY)) < 1e-6


def test_contact_and_motor_scalar_derivatives():
    rho = np.linspace(4.0, 4.6, 61)
    h = 1e-6
    V, V1, V2 = contact_potential(rho, R_WALL, 1.0, 0.1)
    Vp, V1p, _ = contact_potential(rho + h, R_WALL, 1.0, 0.1)
    Vm, V1m, _ = contact_potential(rho - h, R_WALL, 1.0, 0.1)
    np.testing.assert_allclose((Vp - Vm) / (2 * h), V1, rtol=1e-7, atol=1e-7)
    away = np.abs(rho - R_WALL) > 1e-3            # 𝒱'' has a kink at ρ = r (𝒱 is C²)
    np.testing.assert_allclose(((V1p - V1m) / (2 * h))[away], V2[away], rtol=1e-6, atol=1e-5)
    assert np.all(V[rho <= R_WALL] == 0) and np.all(V1[rho <= R_WALL] == 0)
    np.testing.assert_allclose(V[-1], (1 / 3) * ((4.6 - R_WALL) / 0.1) ** 3)
    assert np.all(contact_potential(rho, math.inf, 1.0, 0.1)[1] == 0)   # no wall, no nan
    v = np.linspace(-1, 1, 11)
    a, da = motor_potential(v, 0.3, 1.0, 1e-3)
    ap, _ = motor_potential(v + h, 0.3, 1.0, 1e-3)
    am, _ = motor_potential(v - h, 0.3, 1.0, 1e-3)
    np.testing.assert_allclose((ap - am) / (2 * h), da, rtol=1e-8, atol=1e-8)


# --------------------------------------------------------------------------- energy checks
def test_initial_state_has_zero_stretch_and_volume_error():
    cell = Cell(rest_shear=0.0, shape_exponent=2.0)   # the prolate spheroid: closed forms
    m = ReferenceModel(cell, Numerics(n_el=12))
    x0 = m.initial_state()
    e = m.energy_terms(x0, math.inf)
    area = m.observables(x0, x0, 1.0, 0.0, math.inf)["area"]
    assert e["stretch"] <= 1e-24 * cell.Y * area
    assert e["volume"] <= 1e-20
    assert e["contact"] == 0.0 and e["bend"] > 0
    assert x0 is not m.initial_state() and np.array_equal(x0, m.ref.ctrl)


def test_sphere_bending_energy_tends_to_8_pi_D():
    """[D1] H = κ1 + κ2 = 2/R on a sphere: the bending energy is 8πD, independent of R."""
    cell = Cell(rest_shear=0.0, a=5.0, b=5.0, shape_exponent=2.0)   # a sphere
    errs = []
    for n_el in (4, 8, 16, 32):
        m = ReferenceModel(cell, Numerics(n_el=n_el))
        errs.append(abs(m.energy_terms(m.initial_state(), math.inf)["bend"]
                        / (8 * math.pi * cell.D) - 1))
    assert all(b < a for a, b in zip(errs, errs[1:]))
    assert errs[-1] < 1e-6


@pytest.mark.parametrize("seed", [0, 1])
def test_rigid_invariance(seed):
    """[D6] E and W_motor are invariant under z → z + ε, ψ → ψ + ε (partition of unity);
    every term of R_Δt is invariant when X and Xⁿ move together."""
    rng = np.random.default_rng(seed)
    m = ReferenceModel(Cell(rest_shear=0.0, zeta=5e-3, mu_bar=1e-3), Numerics(n_el=10))
    x_old = perturbed(m, rng)
    x = perturbed(m, rng, x_old)
    E0 = m.energy_terms(x, R_WALL)
    S0 = m.step_terms(x, x_old, T_NEW, DT, R_WALL)
    for f in (geometry.Z, geometry.PSI):
        s = np.zeros_like(x)
        s[:, f] = 0.731
        E1 = m.energy_terms(x + s, R_WALL)
        for k in TERMS_ENERGY:
            assert abs(E1[k] - E0[k]) <= 1e-12 * max(abs(E0[k]), 1.0), k
        S1 = m.step_terms(x + s, x_old, T_NEW, DT, R_WALL)
        assert abs(S1["motor"] - S0["motor"]) <= 1e-12 * abs(S0["motor"])
        S2 = m.step_terms(x + s, x_old + s, T_NEW, DT, R_WALL)
        for k in TERMS_STEP:
            assert abs(S2[k] - S0[k]) <= 1e-10 * max(abs(S0[k]), 1e-12), k


def test_pole_ratios_finite_and_converging():
    """[D2] Ratios at the poles evaluated as written: finite, and converging with grading."""
    bend = []
    for g in (0.0, 0.5, 0.9):
        m = ReferenceModel(Cell(rest_shear=0.0), Numerics(n_el=16, pole_grading=g))
        x = m.initial_state()
        e = m.energy_terms(x, math.inf)
        grad = m.energy_gradient(x, math.inf)
        assert all(np.isfinite(v) for v in e.values()) and np.all(np.isfinite(grad))
        bend.append(e["bend"])
    assert max(bend) / min(bend) - 1 < 1e-4


# --------------------------------------------------------------------------- motor law [D4]
@pytest.mark.parametrize("v0", [0.4, -0.25])
@pytest.mark.parametrize("tau", [0.0, 0.3, -0.5])
def test_motor_law_single_point(v0, tau):
    """Minimizer of a_ε(v) + τv is v = v⁰ − τ|v⁰|_ε/τ_stall → v⁰(1 − sign(v⁰) τ/τ_stall)."""
    tau_stall = 1.0
    for v_eps in (1e-2, 1e-4, 1e-7):
        res = minimize_scalar(lambda v: float(motor_potential(v, v0, tau_stall, v_eps)[0]) + tau * v,
                              bracket=(-2.0, 2.0), tol=1e-12)
        closed = v0 - tau * math.hypot(v0, v_eps) / tau_stall
        assert abs(res.x - closed) < 1e-7
        assert abs(motor_potential(closed, v0, tau_stall, v_eps)[1] + tau) < 1e-12   # τ = −∂a/∂v
    eq48 = v0 * (1 - np.sign(v0) * tau / tau_stall)
    assert abs(closed - eq48) < 1e-6
    if tau == 0.0:
        assert closed == v0     # zero load: slides at exactly v⁰ for any v_ε


@pytest.mark.parametrize("v0", [0.4, -0.25])
def test_motor_stall_and_lock(v0):
    tau_stall = 1.0
    stall = np.sign(v0) * tau_stall
    for v_eps, tol in ((1e-2, 2e-4), (1e-4, 2e-8)):
        v = v0 - stall * math.hypot(v0, v_eps) / tau_stall
        assert abs(v) < tol                            # stalls at τ_stall as v_ε → 0
    # locked motor creeps at −τ v_ε/τ_stall
    v_eps, tau = 1e-3, 0.2
    assert abs(motor_potential(-tau * v_eps / tau_stall, 0.0, tau_stall, v_eps)[1] + tau) < 1e-15


def test_motor_term_matches_density():
    """W_motor = Σ dS₀ (Δt/w) a_ε(wΔγ/Δt, v⁰(σ, t)) with v⁰ from the activation module."""
    cell = Cell(rest_shear=0.0, activation=Activation(phase=0.3))
    m = ReferenceModel(cell, Numerics(n_el=12))
    rng = np.random.default_rng(5)
    x_old = m.initial_state()
    x = x_old.copy()
    x[:, geometry.GAMMA] = rng.uniform(-0.1, 0.1, m.n_ctrl)
    v0 = activation_v0(m.sigma, 2.0, cell.activation, strip_width=cell.strip_width,
                       v_max=cell.v_max, weights=m.ref.volume_weight, rest_shear=cell.rest_shear,
                       ramp=0.7)
    v = cell.strip_width * (m.N0 @ x[:, geometry.GAMMA]) / DT
    a = cell.tau_stall / (2 * np.sqrt(v0 ** 2 + cell.v_eps ** 2)) * (v ** 2 - 2 * v * v0)
    expect = np.sum(m.dS0 * DT / cell.strip_width * a)
    got = m.step_terms(x, x_old, 2.0, DT, math.inf, ramp=0.7)
    assert abs(got["motor"] - expect) <= 1e-13 * abs(expect)
    for k in ("friction", "fluid", "gauge"):
        assert got[k] == 0.0


# --------------------------------------------------------------------------- contact [D5]
def test_contact_kappa():
    m = ReferenceModel(Cell(rest_shear=0.0), Numerics(n_el=12))
    x0 = m.initial_state()
    assert np.all(m.contact_kappa(x0, math.inf) == 0)
    assert np.all(m.contact_kappa(x0, 10.0) == 0)
    assert np.all(m.contact_kappa(x0) == 0)              # Cell(rest_shear=0.0) has no wall
    k = m.contact_kappa(x0, R_WALL)
    assert (np.all(np.diff(k) >= 0) and k[0] == -0.5 and abs(k[-1] - 0.5) < 1e-14
            and -0.5 < k[m.nq // 2] < 0.5)
    # κ_q = (Σ_{q'<q} c + c_q/2)/Σc − 1/2, c = 𝒱'(ρⁿ) dS₀: the symmetric flux's weight
    c = contact_potential(m.N0 @ x0[:, geometry.RHO], R_WALL, 1.0, 0.1)[1] * m.dS0
    np.testing.assert_allclose(k, (np.cumsum(c) - c / 2) / c.sum() - 0.5, rtol=0, atol=1e-15)
    # mirror symmetry u → 1 − u of a symmetric cell: κ is odd
    np.testing.assert_allclose(k, -k[::-1], rtol=0, atol=1e-12)


def test_rigid_translation_flow_rate():
    """A rigid translation at velocity v gives Q = π A_eff v, A_eff ≈ r² (the SI's ζr²Q)."""
    m = ReferenceModel(Cell(rest_shear=0.0), Numerics(n_el=16))
    x_old = m.initial_state()
    v = 0.2
    x = x_old.copy()
    x[:, geometry.Z] += v * DT
    t = m.step_terms(x, x_old, T_NEW, DT, R_WALL)
    assert abs(t["Q"] - math.pi * t["A_eff"] * v) <= 1e-12 * abs(t["Q"])
    assert 0.9 * R_WALL ** 2 < t["A_eff"] < 1.1 * R_WALL ** 2
    assert abs(t["hydraulic_force"] - m.cell.zeta * t["A_eff"] * t["Q"]) <= 1e-15


# --------------------------------------------------------------------------- solver
@pytest.fixture(scope="module")
def confined():
    """A cell squeezed into r = 4.3 µm (activation off), and one activated step from it."""
    cell = Cell(rest_shear=0.0, mu_bar=1e-5, zeta=5e-5)
    m = ReferenceModel(cell, Numerics(n_el=16))
    xs, info = m.solve_step(m.initial_state(), 0.0, 1.0, R_WALL, ramp=0.0)
    assert info["status"] == "converged"
    x1, info1 = m.solve_step(xs, T_NEW, DT, R_WALL)
    return m, xs, x1, info1


def test_solve_step_converges(confined):
    m, x_old, x, info = confined
    assert info["status"] == "converged" and info["iterations"] <= 15
    assert info["grad_norm"] <= 1e-10
    np.testing.assert_array_equal(geometry.project(x), x)         # BCs exactly
    R_new = m.step_functional(x, x_old, T_NEW, DT, R_WALL)
    R_old = m.step_functional(x_old, x_old, T_NEW, DT, R_WALL)
    assert R_new <= R_old
    g = m.step_gradient(x, x_old, T_NEW, DT, R_WALL).reshape(-1)
    P = geometry.constraint_projector(m.n_ctrl)
    scale = max(np.abs(gk).max() for gk in m.step_term_gradients(x, x_old, T_NEW, DT,
                                                                  R_WALL).values())
    assert np.abs(P @ g).max() <= 1e-9 * scale


def test_force_balance(confined):
    """[D5] At a converged step F_friction + F_hydraulic (+ the tiny gauge drag) = 0."""
    m, x_old, x, _ = confined
    t = m.step_terms(x, x_old, T_NEW, DT, R_WALL)
    Ff, Fh = t["friction_force"], t["hydraulic_force"]
    big = max(abs(Ff), abs(Fh))
    assert big > 1e-5 and abs(Ff) > 0.1 * big and abs(Fh) > 0.1 * big
    assert abs(Ff + Fh) <= 1e-4 * big
    mean_dz = (x - x_old)[:, geometry.Z].mean()
    F_gauge = m.cell.gauge_drag * mean_dz / DT
    assert abs(Ff + Fh + F_gauge) <= 1e-9 * big
    ob = m.observables(x, x_old, DT, T_NEW, R_WALL)
    assert ob["friction_force"] == Ff and ob["hydraulic_force"] == Fh and ob["flow_rate"] == t["Q"]


def test_translation_accuracy(confined):
    """[D6] The rigid translation of a step is resolved: gtol 1e-10 vs 1e-12 agree to 1e-6."""
    m, x_old, _, _ = confined
    cz0 = m.observables(x_old, x_old, DT, T_NEW, R_WALL)["centroid_z"]
    d = []
    for gtol in (1e-10, 1e-12):
        x, info = m.solve_step(x_old, T_NEW + DT, DT, R_WALL, gtol=gtol)
        assert info["status"] == "converged"
        d.append(m.observables(x, x_old, DT, T_NEW + DT, R_WALL)["centroid_z"] - cz0)
    assert abs(d[0]) > 1e-4
    assert abs(d[0] - d[1]) <= 1e-6 * abs(d[1])


def test_solve_from_random_state_and_unconfined_gauge():
    """Robust from a perturbed, activated state; unconfined: the gauge pins the rigid modes."""
    rng = np.random.default_rng(3)
    m = ReferenceModel(Cell(rest_shear=0.0), Numerics(n_el=12))
    x_old = perturbed(m, rng, amp=0.5)
    for r in (R_WALL, math.inf):
        x, info = m.solve_step(x_old, T_NEW, DT, r)
        assert info["status"] == "converged", info
        assert m.step_functional(x, x_old, T_NEW, DT, r) <= m.step_functional(x_old, x_old,
                                                                              T_NEW, DT, r)
    d = x - x_old
    assert abs(d[:, geometry.Z].mean()) < 1e-10 and abs(d[:, geometry.PSI].mean()) < 1e-10
    assert np.abs(d[:, geometry.GAMMA]).max() > 1e-3         # it did move


# --------------------------------------------------------------------------- observables
def test_observables_reference_state():
    cell = Cell(rest_shear=0.0, shape_exponent=2.0)   # the prolate spheroid: closed forms
    m = ReferenceModel(cell, Numerics(n_el=16))
    x0 = m.initial_state()
    ob = m.observables(x0, x0, DT, 0.0, math.inf)
    assert abs(ob["volume"] - m.V_bar) <= 1e-12 * m.V_bar
    assert abs(ob["volume"] / (4 / 3 * math.pi * cell.a * cell.b ** 2) - 1) < 1e-3
    assert abs(ob["centroid_z"]) < 1e-9 * cell.a
    assert abs(ob["max_radius"] / cell.b - 1) < 1e-3 and ob["max_radius_fine"] >= ob["max_radius"]
    assert ob["contact_length"] == 0 and ob["flow_rate"] == 0 and ob["friction_force"] == 0
    assert ob["energy"] == pytest.approx(m.energy(x0, math.inf), rel=1e-15)
    e = math.sqrt(1 - (cell.b / cell.a) ** 2)                  # prolate spheroid area
    area = 2 * math.pi * cell.b ** 2 * (1 + cell.a / (cell.b * e) * math.asin(e))
    assert abs(ob["area"] / area - 1) < 1e-3
    obc = m.observables(x0, x0, DT, 0.0, R_WALL)
    rho = m.N0 @ x0[:, geometry.RHO]
    dz = m.N1 @ x0[:, geometry.Z]
    assert obc["contact_length"] == pytest.approx(np.sum((dz * m.w)[rho > R_WALL]))
    assert 0 < obc["contact_length"] < 2 * cell.a


def test_enveloped_offset_is_volume_neutral():
    """[D7, D10] With the pole envelope e: Σ W √(1+(B+βe)²) equals the resting target and β̇
    is its time derivative (central difference)."""
    from warp_metaboly import activation as am
    cell = Cell(rest_shear_envelope=1.0)
    m = ReferenceModel(cell, Numerics(n_el=12))
    W, sig, act = m.ref.volume_weight, m.sigma, cell.activation
    env = am.envelope(sig, 1.0)
    target = np.sum(W * np.sqrt(1 + (cell.rest_shear * env) ** 2))
    B, Bt = am.bulge(sig, 3.0, act)
    beta, bdot = am.offset(B, Bt, W, cell.rest_shear, env=env)
    assert abs(np.sum(W * np.sqrt(1 + (B + beta * env) ** 2)) - target) <= 1e-12 * target
    h = 1e-5
    bp = am.offset(*am.bulge(sig, 3.0 + h, act), W, cell.rest_shear, env=env)[0]
    bm = am.offset(*am.bulge(sig, 3.0 - h, act), W, cell.rest_shear, env=env)[0]
    assert abs((bp - bm) / (2 * h) - bdot) <= 1e-6 * (1 + abs(bdot))
    x0 = m.initial_state()                                   # the compatible image: ~stress-free
    assert m.energy_terms(x0)["stretch"] < 10.0
