"""Warp kernels of R_Δt: finite differences, the NumPy reference, invariances, decisions.

All float64 on the CPU device. Decision tags refer to docs/model.md.
"""
import math

import numpy as np
import pytest
import warp as wp

from warp_metaboly import geometry
from warp_metaboly.batch import features_for
from warp_metaboly.kernels import assemble as A
from warp_metaboly.kernels.terms import motor_density
from warp_metaboly.params import Activation, Cell

NOCOMP = Activation(compensate=False)

from helpers import STEP, numerics, pair, perturb, projected, step_args

R_TOUCH = 0.955   # confinement of a rest_shear = 0 cell (b = 4.5) that touches the wall


def states(b, rng, amp=1.0):
    x0 = b.initial_state().astype(float)
    xold = projected(x0 + np.stack([perturb(np.zeros((b.n_ctrl, 4)), rng, amp).ravel()
                                    for _ in range(b.n_cells)]), b.n_ctrl)
    x = projected(xold + 0.3 * np.stack([perturb(np.zeros((b.n_ctrl, 4)), rng, amp).ravel()
                                         for _ in range(b.n_cells)]), b.n_ctrl)
    return x, xold


def fd_projected_gradient(s, x, xold, step=STEP, h=1e-6):
    b = s.b
    P = geometry.constraint_projector(b.n_ctrl)
    g = np.zeros_like(x)
    for i in range(b.n_dof):
        e = np.zeros_like(x)
        e[:, i] = h
        rp, _ = s.value_and_grad(x + e, xold, step)
        rm, _ = s.value_and_grad(x - e, xold, step)
        g[:, i] = (rp - rm) / (2 * h)
    return g @ P


def test_gradient_matches_finite_differences():
    cells = [Cell(rest_shear=0.0, activation=NOCOMP, confinement=R_TOUCH, mu_bar=1e-3, zeta=1e-3),
             Cell()]
    b, s, _ = pair(cells, numerics(n_el=6))
    rng = np.random.default_rng(1)
    x, xold = states(b, rng)
    _, g = s.value_and_grad(x, xold, STEP)
    assert b["kappa"].numpy()[0].max() > 0.0            # the confined cell touches at Xⁿ
    gfd = fd_projected_gradient(s, x, xold)
    for c in range(2):
        err = np.abs(gfd[c] - g[c]).max() / np.abs(gfd[c]).max()
        assert err < 1e-6, (c, err)


TERMS = {
    "stretch": dict(D=1e-12, K=1e-12, tau_stall=1e-12, mu_bar=0.0, zeta=0.0),
    "bend": dict(Y=1e-12, K=1e-12, tau_stall=1e-12, mu_bar=0.0, zeta=0.0),
    "volume": dict(Y=1e-12, D=1e-12, tau_stall=1e-12, mu_bar=0.0, zeta=0.0),
    "motor": dict(Y=1e-12, D=1e-12, K=1e-12, mu_bar=0.0, zeta=0.0),
    "contact": dict(Y=1e-12, D=1e-12, K=1e-12, tau_stall=1e-12, mu_bar=0.0, zeta=0.0),
    "contact+friction": dict(Y=1e-12, D=1e-12, K=1e-12, tau_stall=1e-12, mu_bar=1e-2, zeta=0.0),
    "contact+fluid": dict(Y=1e-12, D=1e-12, K=1e-12, tau_stall=1e-12, mu_bar=0.0, zeta=1e-2),
}


def test_tapered_wall_gradient_and_contact():
    """[D8] r(z) = r₀ + taper·z: the gradient still matches finite differences, and the
    same cell touches more where the capillary is narrower."""
    cells = [Cell(rest_shear=0.0, activation=NOCOMP, confinement=R_TOUCH, taper=0.01,
                  mu_bar=1e-3, zeta=1e-3),
             Cell(rest_shear=0.0, activation=NOCOMP, confinement=R_TOUCH, taper=-0.01,
                  mu_bar=1e-3, zeta=1e-3)]
    from warp_metaboly.batch import make_batch
    from warp_metaboly.solver import StepSolver
    b = make_batch(cells, numerics(n_el=6), device="cpu")       # the reference has no taper
    s = StepSolver(b)
    x, xold = states(b, np.random.default_rng(9), amp=0.5)
    _, g = s.value_and_grad(x, xold, STEP)
    gfd = fd_projected_gradient(s, x, xold)
    for c in range(2):
        assert np.abs(gfd[c] - g[c]).max() <= 1e-6 * np.abs(gfd[c]).max()
    x0 = b.initial_state()
    s.value_and_grad(x0, x0, STEP)
    old, r0 = b["oldq"].numpy(), b["stepv"].numpy()[:, 1]
    zc = []
    for c, cell in enumerate(cells):      # contact-pressure-weighted axial position
        rho, z = old[c, :, 0], old[c, :, 1]
        p = np.maximum(rho - (r0[c] + cell.taper * z), 0.0) ** 2
        zc.append((p * z).sum() / p.sum())
    # taper > 0 widens the tube towards +z: the contact sits towards −z
    assert zc[0] < 0 < zc[1]


@pytest.mark.parametrize("term", sorted(TERMS))
def test_every_term_gradient_matches_finite_differences(term):
    """Each density alone (the others scaled to 1e-12, compiled out where they can be)."""
    cell = Cell(rest_shear=0.0, activation=NOCOMP, confinement=R_TOUCH, **TERMS[term])
    b, s, _ = pair([cell], numerics(n_el=5))
    rng = np.random.default_rng(2)
    x, xold = states(b, rng)
    _, g = s.value_and_grad(x, xold, STEP)
    gfd = fd_projected_gradient(s, x, xold)
    err = np.abs(gfd - g).max() / np.abs(gfd).max()
    assert err < 1e-6, err


def _reference_compare(cells, num, rng, amp=1.0, bdf2=False):
    b, s, refs = pair(cells, num)
    x, xold = states(b, rng, amp)
    if bdf2:
        s.set_bdf2(True)      # [D11] increments from xold (X̂) over Δt_w, the clock at t^{n+1}
    R, g = s.value_and_grad(x, xold, STEP)
    P = geometry.constraint_projector(b.n_ctrl)
    s.observe(obs := wp.zeros((b.n_cells, 14), dtype=wp.float64, device="cpu"))
    obs = obs.numpy()
    for c, (cell, ref) in enumerate(zip(cells, refs)):
        t_new, dt = step_args(cell, num)
        if bdf2:
            from warp_metaboly.solver import BDF2_DTW
            dt = dt * BDF2_DTW
        xc, xo = x[c].reshape(-1, 4), xold[c].reshape(-1, 4)
        Rr = ref.step_functional(xc, xo, t_new, dt)
        gr = P @ ref.step_gradient(xc, xo, t_new, dt).ravel()
        assert abs(R[c] - Rr) <= 1e-10 * abs(Rr), (c, R[c], Rr)
        assert np.abs(g[c] - gr).max() <= 1e-10 * np.abs(gr).max(), (c, np.abs(g[c] - gr).max())
        terms = ref.step_terms(xc, xo, t_new, dt)
        for k, name in ((9, "stretch"), (10, "bend"), (11, "contact"), (12, "friction"), (13, "motor")):
            scale = max(abs(terms[name]), 1e-12 * abs(Rr))
            assert abs(obs[c, k] - terms[name]) <= 1e-10 * scale + 1e-14 * abs(Rr), (name, obs[c, k], terms[name])
        for k, name in ((5, "Q"), (6, "friction_force"), (7, "hydraulic_force"), (8, "A_eff")):
            assert abs(obs[c, k] - terms[name]) <= 1e-10 * max(abs(terms[name]), 1e-300) + 1e-18, name


@pytest.mark.parametrize("seed,bdf2", [(3, False), (4, False), (3, True)])
def test_kernels_match_reference(seed, bdf2):
    """Energy, gradient and every term agree with the independent NumPy reference (under
    BDF2 too: the reference's step from X̂ over Δt_w = 2Δt/3 at the clock's t^{n+1})."""
    act = Activation(period=12.0, width=0.2, compensate=False)
    cells = [Cell(rest_shear=0.0, confinement=R_TOUCH, mu_bar=1e-3, zeta=1e-3, activation=act),
             Cell(rest_shear=0.6, confinement=1.0, activation=act, D=2.0),
             Cell(rest_shear=0.3, activation=act),
             Cell(confinement=1.0, activation=Activation(period=12.0)),   # compensated [D7]
             Cell(confinement=1.0, rest_shear_envelope=0.5, activation=Activation(period=12.0))]
    _reference_compare(cells, numerics(n_el=10, pole_grading=0.3 * (seed - 3)),
                       np.random.default_rng(seed), bdf2=bdf2)


def hessian_mismatch(b, s, x, xold) -> float:
    """max |J − H| / max |J| of cell 0 on the BC subspace: H the band plus the rank-one terms
    the solver assembles at (x, xold), J central differences of its gradient."""
    s.value_and_grad(x, xold, STEP)
    s.hessian()
    n = b.n_dof
    band = b["band"].numpy()[0]
    H = np.zeros((n, n))
    for i in range(n):
        for k in range(A.NBAND):
            if i - k >= 0:
                H[i, i - k] = H[i - k, i] = band[i, k]
    U, S = b["U"].numpy()[0], b["S"].numpy()[0]
    H += (U.T * S) @ U
    P = geometry.constraint_projector(b.n_ctrl)
    h = 1e-6
    J = np.zeros((n, n))
    for i in range(n):
        e = np.zeros_like(x)
        e[0, i] = h
        _, gp = s.value_and_grad(x + e, xold, STEP)
        _, gm = s.value_and_grad(x - e, xold, STEP)
        J[:, i] = (gp[0] - gm[0]) / (2 * h)
    J, Hp = J @ P, P @ H @ P
    return float(np.abs(J - Hp).max() / np.abs(J).max())


def test_hessian_matches_finite_differences():
    """The band plus the rank-one terms is the Hessian of R_Δt on the BC subspace."""
    cells = [Cell(rest_shear=0.0, activation=NOCOMP, confinement=R_TOUCH, mu_bar=1e-3, zeta=1e-2)]
    b, s, _ = pair(cells, numerics(n_el=6))
    x, xold = states(b, np.random.default_rng(5), amp=0.5)
    assert hessian_mismatch(b, s, x, xold) <= 1e-6


def test_rigid_invariance_of_energy():
    """[D6] Uniform tube: E is unchanged by z → z + ε and ψ → ψ + ε."""
    cells = [Cell(rest_shear=0.0, activation=NOCOMP, confinement=R_TOUCH), Cell()]
    b, s, _ = pair(cells, numerics(n_el=8))
    x, _ = states(b, np.random.default_rng(6))
    E, _ = s.value_and_grad(x, x, STEP)          # Δ = 0: R = E
    for field, eps in ((geometry.Z, 3.7), (geometry.PSI, 0.9)):
        y = x.copy()
        y[:, field::4] += eps
        E2, _ = s.value_and_grad(y, y, STEP)
        assert np.allclose(E2, E, rtol=1e-12, atol=0), (field, E2 - E)


def test_sphere_bending_energy_is_8_pi_D():
    """[D1] H = κ₁ + κ₂: a sphere of any radius costs 8πD."""
    cells = [Cell(rest_shear=0.0, activation=NOCOMP, a=5.0, b=5.0, shape_exponent=2.0), Cell(rest_shear=0.0, activation=NOCOMP, a=12.0, b=12.0, D=2.0, shape_exponent=2.0)]
    b, s, _ = pair(cells, numerics(n_el=24))
    x = b.initial_state()
    s.value_and_grad(x, x, STEP)
    obs = wp.zeros((2, 14), dtype=wp.float64)
    s.observe(obs)
    bend = obs.numpy()[:, 10]
    assert np.allclose(bend, [8 * math.pi * 5.0, 8 * math.pi * 2.0], rtol=1e-5)


def test_poles_stay_finite_and_converge():
    """[D2] No clamp at the poles: energy and gradient finite as the end spans shrink, and
    the energy of a smooth state converges under refinement. The state is Γ with the uniform
    γ₀ (smooth, every term active, stretch ≈ 6.5e6 nN·µm); not X⁰, whose compatible image is
    clipped at the poles (z′ = 0 there), a kink that converges only slowly."""
    from warp_metaboly.geometry import GAMMA
    energies = {}
    for grading in (0.0, 0.6, 0.95):
        for n_el in (16, 32, 64):
            cell = Cell()
            b, s, _ = pair([cell], numerics(n_el=n_el, pole_grading=grading))
            x = np.array(b.refs[0].ctrl, dtype=float, copy=True)
            x[:, GAMMA] = cell.rest_shear
            x = x.reshape(1, -1)
            E, g = s.value_and_grad(x, x, STEP)
            assert np.isfinite(E).all() and np.isfinite(g).all()
            energies[grading, n_el] = E[0]
    for grading in (0.0, 0.6, 0.95):
        d1 = abs(energies[grading, 32] - energies[grading, 16])
        d2 = abs(energies[grading, 64] - energies[grading, 32])
        assert d2 < 0.5 * d1 + 1e-9 * abs(energies[grading, 64]), (grading, d1, d2)
    # graded and uniform knots converge to the same continuum energy
    assert abs(energies[0.95, 64] - energies[0.0, 64]) < 1e-4 * abs(energies[0.0, 64])


@wp.kernel(enable_backward=False)
def _motor_force(v: wp.array(dtype=wp.float64), v0: wp.array(dtype=wp.float64),
                 veps: wp.float64, tau: wp.array(dtype=wp.float64)):
    i = wp.tid()
    w = wp.float64(0.7)
    dt = wp.float64(0.2)
    dgam = v[i] * dt / w
    # τ = −∂a/∂v = −∂m/∂Δγ for m = (Δt/w)·a(wΔγ/Δt)
    gd, g0, gt, gw, ge, gdt = wp.grad(motor_density)(dgam, v0[i], wp.float64(1.3), w, veps, dt)
    tau[i] = -gd


def _tau(v, v0, veps):
    out = wp.zeros(len(v), dtype=wp.float64)
    wp.launch(_motor_force, dim=len(v), inputs=[wp.array(v, dtype=wp.float64),
              wp.array(v0, dtype=wp.float64), veps, out], device="cpu")
    return out.numpy()


def test_motor_law_eq_48():
    """[D4] The implemented potential gives Eq. (48): zero load at v⁰, stall at τ_stall
    (approached as v_ε → 0 with error v_ε²/(2v⁰²)), affine in between."""
    v0 = np.array([0.5, -0.3, 0.2, -0.05])
    tau_stall = 1.3
    assert np.allclose(_tau(v0, v0, 1e-4), 0.0, atol=1e-14)              # zero load → v⁰
    errs = []
    for veps in (1e-2, 1e-3, 1e-4):
        stall = _tau(np.zeros(4), v0, veps)
        assert np.all(np.sign(stall) == np.sign(v0))
        errs.append(np.abs(np.abs(stall) / tau_stall - 1).max())
        exact = tau_stall * v0 / np.sqrt(v0**2 + veps**2)
        assert np.allclose(stall, exact, rtol=1e-12)
    assert errs[0] > errs[1] > errs[2] and errs[2] < 1e-5                 # smooth limit
    v = np.linspace(-0.4, 0.6, 4)
    affine = np.sign(v0) * tau_stall * (1 - v / v0)                       # Eq. (48)
    assert np.allclose(_tau(v, v0, 1e-7), affine, rtol=1e-6)


def test_unneeded_terms_are_compiled_out():
    """An unconfined batch builds the variant without wall, friction and plug, and gives the
    same numbers as the full variant for the same cell."""
    free = [Cell(rest_shear=1.5)]
    assert features_for(free) == A.Features(wall=False, friction=False, plug=False, activity=True)
    assert features_for([Cell(confinement=1.0, zeta=0.0)]).plug is False
    assert features_for([Cell(confinement=1.0, mu_bar=0.0)]).friction is False
    assert features_for([Cell(activation=Activation(kind="none"))]).activity is False
    from warp_metaboly.batch import make_batch
    from warp_metaboly.solver import StepSolver
    num = numerics(n_el=6)
    rng = np.random.default_rng(7)
    b1 = make_batch(free, num, device="cpu")
    b2 = make_batch(free, num, device="cpu", features=A.Features())
    assert A.build(wp.float64, b1.features) is not A.build(wp.float64, b2.features)
    x, xold = states(b1, rng)
    R1, g1 = StepSolver(b1).value_and_grad(x, xold, STEP)
    R2, g2 = StepSolver(b2).value_and_grad(x, xold, STEP)
    assert np.allclose(R1, R2, rtol=1e-13) and np.allclose(g1, g2, rtol=1e-11, atol=1e-12)


def test_gradient_matches_finite_differences_on_a_run_state():
    """FD check at a state the solver produced (rest shape, squeeze, activation on)."""
    from warp_metaboly.simulate import Simulation
    num = numerics(n_el=6, squeeze_cycles=0.1, ramp_cycles=0.1)
    sim = Simulation([Cell(confinement=1.0, zeta=1e-3, mu_bar=1e-3)], num, device="cpu")
    sim.relax_rest_shape(n_steps=3)
    for k in range(12):
        sim.solver.step(k)
    s, b = sim.solver, sim.batch
    x = b.state()
    xold = x.copy()
    b.set_state(xold, "xold")
    s.prepare(12)
    assert b["kappa"].numpy().max() > 0 and np.abs(b["v0q"].numpy()).max() > 0
    # a trial point of the next step: the state moved by a small random amount
    y = projected(x + 0.01 * np.stack([perturb(np.zeros((b.n_ctrl, 4)), np.random.default_rng(8)).ravel()]), b.n_ctrl)
    _, g = s.value_and_grad(y, xold, 12)
    gfd = fd_projected_gradient(s, y, xold, step=12)
    assert np.abs(gfd - g).max() <= 1e-6 * np.abs(gfd).max()
