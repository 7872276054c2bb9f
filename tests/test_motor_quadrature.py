"""[D12] The motor term on its own Gauss rule (``numerics.motor_gauss``).

The rules, the kernels against the NumPy reference and finite differences, and the
consistency check that needs no reference: with the motor's rule equal to the surface's,
the split functional is the unsplit one, value, gradient, band and trajectory.
"""
import numpy as np
import pytest
import warp as wp

from warp_metaboly import Cell, Numerics, geometry, simulate
from warp_metaboly.errors import ConfigError
from warp_metaboly.params import Activation

from helpers import STEP, numerics, pair
from test_kernels import (NOCOMP, R_TOUCH, _reference_compare, fd_projected_gradient,
                          hessian_mismatch, states)


def test_rules_integrate_their_polynomials_and_keep_the_surface_layout():
    q0 = geometry.quadrature(6, 4)
    q = geometry.quadrature(6, 4, 0.0, 9)
    assert q0.n_surface == q0.nq == 24 and q0.motor_weight is q0.weight
    assert q.n_surface == 24 and q.nq == 6 * 13
    # the surface's points first, exactly as without the motor's rule (κ's cumulative order)
    ns = q.n_surface
    assert np.array_equal(q.u[:ns], q0.u) and np.array_equal(q.N[:ns], q0.N)
    assert np.array_equal(q.first[ns:], np.repeat(np.arange(6), 9))
    assert np.all(np.diff(q.u[ns:].reshape(6, 9), axis=1) > 0.0)
    for k in range(8):                                 # 4 points: exact to degree 7
        assert abs(np.sum(q.weight * q.u ** k) - 1.0 / (k + 1)) < 1e-14
    for k in range(18):                                # 9 points: degree 17
        assert abs(np.sum(q.motor_weight * q.u ** k) - 1.0 / (k + 1)) < 1e-14
    assert np.all(q.weight[ns:] == 0.0) and np.all(q.motor_weight[:ns] == 0.0)
    ref = geometry.reference(6, 4, 0.0, 30.0, 9.0, motor_gauss=9)
    ref0 = geometry.reference(6, 4, 0.0, 30.0, 9.0)
    assert np.array_equal(ref.dS0[:ns], ref0.dS0) and np.all(ref.dS0[ns:] == 0.0)
    assert ref.volume == pytest.approx(ref0.volume, rel=1e-14)
    assert np.all(ref.volume_weight[ns:] == 0.0)


@pytest.mark.parametrize("value", [1, -2, 129, 2.5, True])
def test_bad_motor_gauss_is_refused(value):
    with pytest.raises(ConfigError, match=r"numerics\.motor_gauss.*0 \(the motor on the "
                                          r"n_gauss points\) or an integer in \[2, 128\]"):
        Numerics(motor_gauss=value).validate()


def test_kernels_match_reference_on_the_motor_rule():
    """Every term and observable, the split functional, kernels against NumPy."""
    act = Activation(period=12.0, width=0.2, compensate=False)
    cells = [Cell(rest_shear=0.0, confinement=R_TOUCH, mu_bar=1e-3, zeta=1e-3, activation=act),
             Cell(rest_shear=0.6, confinement=1.0, activation=act, D=2.0),
             Cell(confinement=1.0, activation=Activation(period=12.0))]
    _reference_compare(cells, numerics(n_el=10, motor_gauss=7), np.random.default_rng(3))
    _reference_compare(cells, numerics(n_el=10, motor_gauss=12), np.random.default_rng(4),
                       bdf2=True)


def test_split_gradient_and_hessian_match_finite_differences():
    cells = [Cell(rest_shear=0.0, activation=NOCOMP, confinement=R_TOUCH, mu_bar=1e-3, zeta=1e-2)]
    b, s, _ = pair(cells, numerics(n_el=6, motor_gauss=11))
    assert b.features.motor_split
    x, xold = states(b, np.random.default_rng(5), amp=0.5)
    _, g = s.value_and_grad(x, xold, STEP)
    v0 = b["v0q"].numpy()[0]
    assert v0.min() < 0.0 < v0.max()                 # the motor's weight peaks between
    gfd = fd_projected_gradient(s, x, xold)
    assert np.abs(gfd[0] - g[0]).max() <= 1e-6 * np.abs(gfd[0]).max()
    assert hessian_mismatch(b, s, x, xold) <= 1e-6


def _band(b):
    return b["band"].numpy().copy()


def test_the_surface_rule_as_the_motor_rule_is_the_unsplit_functional():
    """motor_gauss = n_gauss duplicates every point, one copy per rule: the same sums in
    another order (value, gradient, band to 1e-12), so the same run to 1e-9 µm."""
    cells = [Cell(confinement=R_TOUCH, rest_shear=0.0, activation=NOCOMP, mu_bar=1e-3, zeta=1e-2),
             Cell(confinement=1.0, mu_bar=1e-4, zeta=1e-3),
             Cell(confinement=1.375, taper=0.01)]
    from warp_metaboly.batch import make_batch
    from warp_metaboly.solver import StepSolver
    b0 = make_batch(cells, numerics(n_el=8), device="cpu")      # the reference has no taper
    b1 = make_batch(cells, numerics(n_el=8, motor_gauss=4), device="cpu")
    s0, s1 = StepSolver(b0), StepSolver(b1)
    assert b1.nq == 2 * b0.nq
    x, xold = states(b0, np.random.default_rng(7), amp=0.5)
    R0, g0 = s0.value_and_grad(x, xold, STEP)
    R1, g1 = s1.value_and_grad(x, xold, STEP)
    assert np.all(np.abs(R1 - R0) <= 1e-12 * np.abs(R0))
    assert np.abs(g1 - g0).max() <= 1e-12 * np.abs(g0).max()
    s0.hessian()
    s1.hessian()
    assert np.abs(_band(b1) - _band(b0)).max() <= 1e-11 * np.abs(_band(b0)).max()
    num = Numerics(n_el=10, steps_per_cycle=40, cycles=1.0, output_every=10,
                   squeeze_cycles=0.25, ramp_cycles=0.25, error_estimate="none")
    cells = [Cell(confinement=1.0), Cell(confinement=1.375)]
    f0 = simulate(cells, num, device="cpu")
    f1 = simulate(cells, Numerics(**{**num.__dict__, "motor_gauss": 4}), device="cpu")
    assert np.abs(f1["centroid_z"] - f0["centroid_z"]).max() < 1e-9
    assert (f0.status == 1).all() and (f1.status == 1).all()


def test_the_motor_rule_converges_where_the_surface_rule_does_not():
    """The motor's weight τ/(2|v⁰|_ε) peaks where v⁰ changes sign, about 1e-4 of the body
    wide (v_ε = 1e-3 v_max): at n_el 64 its term on the 16 points of the surface's rule is
    9 % off, on its own rule of 64 and 128 points it has settled to a quarter percent."""
    from warp_metaboly.batch import make_batch
    from warp_metaboly.solver import StepSolver
    cell = Cell(confinement=1.0)
    motor = []
    for mg in (0, 64, 128):
        num = numerics(n_el=64, n_gauss=16, motor_gauss=mg, squeeze_cycles=0.0)
        b = make_batch([cell], num, device="cpu")
        s = StepSolver(b)
        x0 = b.initial_state()
        x = x0 + 0.02 * np.tile([0.0, 0.0, 0.0, 1.0], b.n_ctrl)[None]
        s.value_and_grad(x, x0, STEP)
        v0 = b["v0q"].numpy()[0]
        assert v0.min() < 0.0 < v0.max()
        out = wp.zeros((1, 14), dtype=wp.float64, device="cpu")
        s.observe(out)
        motor.append(out.numpy()[0, 13])
    m0, m64, m128 = motor
    assert abs(m128 - m64) < 5e-3 * abs(m128), motor
    assert abs(m0 - m128) > 0.05 * abs(m128), motor


def test_gradients_through_the_motor_rule_match_differences():
    """The adjoint [Gradients] steps the batch the solver steps, so the motor's own points
    are in its Hessian and its parameter derivatives (β̇ on the surface's points alone)."""
    import dataclasses
    from warp_metaboly import gradient_check as G
    from warp_metaboly.adjoint import gradients
    num = dataclasses.replace(G.NUMERICS, motor_gauss=24)
    base = [Cell(confinement=1.0, activation=G.ACTIVATION)]
    names = ("tau_stall", "v_max", "activation.shear")
    res = gradients(base, num, objective="speed", wrt=names, device="cpu")
    fds = []
    for shrink in (1.0, 0.5):
        batch = [G.with_value(base[0], n, G.parameter_value(base[0], n)
                              * (1 + s * G.FD_STEP[n] * shrink)) for n in names for s in (1, -1)]
        v = gradients(batch, num, objective="speed", wrt=(), device="cpu").value.reshape(-1, 2)
        fds.append({n: (v[k, 0] - v[k, 1]) / (2 * G.FD_STEP[n] * shrink
                                              * G.parameter_value(base[0], n))
                    for k, n in enumerate(names)})
    for n in names:
        theta = G.parameter_value(base[0], n)
        scale = max(abs(fds[0][n]), 1e-2 * abs(res.value[0]) / abs(theta))
        err = abs(res.grad[n][0] - fds[0][n]) / scale
        spread = abs(fds[0][n] - fds[1][n]) / scale
        assert err <= G.TOL + 2 * spread, (n, err, spread)


def test_a_sparse_motor_rule_gets_a_note():
    """[D12] Too few motor points for the weight's peak (which narrows with v_ε) is said
    before a run, with the motor_gauss that would do."""
    from warp_metaboly.resolution import cells_note, motor_note
    cells = [Cell(confinement=1.0)]
    assert motor_note(cells, Numerics(n_el=64, motor_gauss=64)) is None
    assert motor_note(cells, Numerics(n_el=64)) is None            # the rule is off
    note = motor_note(cells, Numerics(n_el=8, motor_gauss=64))
    assert "n_el·motor_gauss = 512" in note and "motor_gauss >= 512 at n_el 8" in note
    fine = [Cell(confinement=1.0, motor_v_eps=2.5e-4)]               # half the default v_ε
    note = cells_note(fine, Numerics(n_el=64, motor_gauss=64))
    assert "needs about 8192" in note and "motor_gauss >= 128 at n_el 64" in note
