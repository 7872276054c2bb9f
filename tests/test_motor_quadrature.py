"""[D12] The motor term on its own rule (``numerics.motor_panels``): panels whose weights
1/|v⁰|_ε and v⁰/|v⁰|_ε are integrated in closed form (``warp_metaboly.motor_rule``).

The rule against adaptive quadrature, its Warp form against its NumPy form, the kernels
against the NumPy reference and finite differences, the motor term's convergence, and the
gradients through it.
"""
import numpy as np
import pytest
import warp as wp

from warp_metaboly.kernels import terms
from warp_metaboly import Cell, Numerics, geometry, motor_rule
from warp_metaboly.errors import ConfigError
from warp_metaboly.motor_bench import adaptive_integrals
from warp_metaboly.params import Activation

from helpers import STEP, numerics, pair
from test_kernels import (NOCOMP, R_TOUCH, _reference_compare, fd_projected_gradient,
                          hessian_mismatch, states)


def _rule(f, v, eps, n_el, panels):
    u = np.concatenate([np.linspace(e / n_el, (e + 1) / n_el, 2 * panels + 1)
                        for e in range(n_el)])
    om, ka = motor_rule.node_weights(v(u), eps, panels)
    h = 1.0 / (n_el * panels)
    return np.array([np.sum(h * om * f(u)), np.sum(h * ka * f(u))])


def test_nodes_keep_the_surface_layout():
    q0 = geometry.quadrature(6, 4)
    q = geometry.quadrature(6, 4, 0.0, 3)
    assert q0.n_surface == q0.nq == 24 and q0.motor_weight is q0.weight
    assert q.n_surface == 24 and q.nq == 24 + 6 * 7
    # the surface's points first, exactly as without the motor's rule (κ's cumulative order)
    ns = q.n_surface
    assert np.array_equal(q.u[:ns], q0.u) and np.array_equal(q.N[:ns], q0.N)
    assert np.array_equal(q.first[ns:], np.repeat(np.arange(6), 7))
    nodes = q.u[ns:].reshape(6, 7)
    assert np.allclose(nodes[1:, 0], nodes[:-1, -1]) and np.all(np.diff(nodes, axis=1) > 0.0)
    assert 0.0 < nodes[0, 0] <= geometry.POLE_INSET and 1.0 - nodes[-1, -1] <= geometry.POLE_INSET
    assert np.allclose(q.motor_weight[ns:], 1.0 / 18.0, rtol=0, atol=1e-15)
    assert np.all(q.weight[ns:] == 0.0) and np.all(q.motor_weight[:ns] == 0.0)
    ref = geometry.reference(6, 4, 0.0, 30.0, 9.0, motor_panels=3)
    ref0 = geometry.reference(6, 4, 0.0, 30.0, 9.0)
    assert np.array_equal(ref.dS0[:ns], ref0.dS0) and np.all(ref.dS0[ns:] == 0.0)
    assert ref.volume == pytest.approx(ref0.volume, rel=1e-14)
    assert np.all(ref.volume_weight[ns:] == 0.0)


@pytest.mark.parametrize("eps", [1e-3, 1e-7])
def test_a_panel_is_exact_for_linear_v0_and_quadratic_densities(eps):
    """Through a root (the closed form) and away from it (Gauss–Legendre, smooth)."""
    f = lambda x: 1.0 + 2.0 * x - 3.0 * x * x
    for v in (lambda x: 0.7 * (x - 0.37), lambda x: 2.0 + 0.05 * x, lambda x: -0.3 * (x - 2e-3)):
        ex = adaptive_integrals(f, v, eps)
        got = _rule(f, v, eps, 1, 1)
        assert np.allclose(got, ex, rtol=1e-10, atol=1e-13 * np.abs(ex).max()), (got, ex)


@pytest.mark.parametrize("eps", [1e-2, 1e-3, 1e-6])
def test_the_rule_converges_whatever_v_eps(eps):
    """A smooth v⁰ with two roots over the body: second order in the panel width, the same
    whatever v_ε; a 4096-point Gauss rule is 1.3e-3 off at v_ε 1e-3 and 26 % at 1e-4."""
    v = lambda u: 0.8 * np.sin(2 * np.pi * u / 1.1 + 0.3) + 0.1 * np.cos(5 * u)
    f = lambda u: np.exp(-u) * (1 + u ** 3)
    ex = adaptive_integrals(f, v, eps)
    e64 = np.abs(_rule(f, v, eps, 16, 4) / ex - 1.0)
    e256 = np.abs(_rule(f, v, eps, 64, 4) / ex - 1.0)
    assert e64.max() < 2.5e-4 and e256.max() < 1e-5, (e64, e256)


def test_warp_panel_weights_equal_numpy():
    @wp.kernel
    def k(v: wp.array2d(dtype=wp.float64), out: wp.array2d(dtype=wp.float64)):
        i = wp.tid()
        w = terms.motor_panel_weights(v[i, 0], v[i, 1], v[i, 2], v[i, 3])
        for j in range(6):
            out[i, j] = w[j]

    rng = np.random.default_rng(11)
    va = rng.normal(size=400)
    dv = rng.choice([1e-6, 1e-3, 0.05, 0.1, 0.2, 1.0], size=400) * rng.normal(size=400)
    eps = rng.choice([1e-6, 1e-3, 1e-1], size=400)
    v = np.stack([va, va + dv, va + 2.0 * dv + 1e-4 * rng.normal(size=400), eps], axis=1)
    out = wp.zeros((400, 6), dtype=wp.float64, device="cpu")
    wp.launch(k, dim=400, inputs=[wp.array(v, dtype=wp.float64, device="cpu"), out],
              device="cpu")
    om, ka = motor_rule.panel_weights(v[:, 0], v[:, 1], v[:, 2], v[:, 3])
    want = np.concatenate([om, ka]).T
    assert np.allclose(out.numpy(), want, rtol=1e-12, atol=1e-12 * np.abs(want).max())


@pytest.mark.parametrize("value", [-1, 65, 2.5, True])
def test_bad_motor_panels_is_refused(value):
    with pytest.raises(ConfigError, match=r"numerics\.motor_panels.*0 \(the motor on the "
                                          r"n_gauss points\) or an integer in \[1, 64\]"):
        Numerics(motor_panels=value).validate()


def test_kernels_match_reference_on_the_motor_rule():
    """Every term and observable, the split functional, kernels against NumPy."""
    act = Activation(period=12.0, width=0.2, compensate=False)
    cells = [Cell(rest_shear=0.0, confinement=R_TOUCH, mu_bar=1e-3, zeta=1e-3, activation=act),
             Cell(rest_shear=0.6, confinement=1.0, activation=act, D=2.0),
             Cell(confinement=1.0, activation=Activation(period=12.0))]
    _reference_compare(cells, numerics(n_el=10, motor_panels=2), np.random.default_rng(3))
    _reference_compare(cells, numerics(n_el=10, motor_panels=3), np.random.default_rng(4),
                       bdf2=True)


def test_split_gradient_and_hessian_match_finite_differences():
    cells = [Cell(rest_shear=0.0, activation=NOCOMP, confinement=R_TOUCH, mu_bar=1e-3, zeta=1e-2)]
    b, s, _ = pair(cells, numerics(n_el=6, motor_panels=3))
    assert b.features.motor_split
    x, xold = states(b, np.random.default_rng(5), amp=0.5)
    _, g = s.value_and_grad(x, xold, STEP)
    v0 = b["v0q"].numpy()[0]
    assert v0.min() < 0.0 < v0.max()                 # the motor's weight peaks between
    gfd = fd_projected_gradient(s, x, xold)
    assert np.abs(gfd[0] - g[0]).max() <= 1e-6 * np.abs(gfd[0]).max()
    assert hessian_mismatch(b, s, x, xold) <= 1e-6


def test_the_motor_rule_converges_where_the_surface_rule_does_not():
    """The motor's weight τ/(2|v⁰|_ε) peaks where v⁰ changes sign, about 1e-4 of the body
    wide (v_ε = 1e-3 v_max): at n_el 64 its term on the 16 points of the surface's rule is
    9 % off; on its own rule it converges as the panels resolve v⁰'s own shape (its roots
    are integrated exactly): 4 and 8 panels per span are 3.7e-4 and 8e-5 from 16."""
    from warp_metaboly.batch import make_batch
    from warp_metaboly.solver import StepSolver
    motor = []
    cell = Cell(confinement=1.0)
    for mp in (0, 4, 8, 16):
        num = numerics(n_el=64, n_gauss=16, motor_panels=mp, squeeze_cycles=0.0)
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
    m0, m4, m8, m16 = motor
    assert abs(m4 - m16) < 1e-3 * abs(m16) and abs(m8 - m16) < 2e-4 * abs(m16), motor
    assert abs(m0 - m16) > 0.05 * abs(m16), motor


def test_gradients_through_the_motor_rule_match_differences():
    """The adjoint [Gradients] steps the batch the solver steps, so the motor's own rule is
    in its Hessian and its parameter derivatives (β̇ on the surface's points alone)."""
    import dataclasses
    from warp_metaboly import gradient_check as G
    from warp_metaboly.adjoint import gradients
    num = dataclasses.replace(G.NUMERICS, motor_panels=2)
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
