"""[D10] The rest-shape relaxation is well posed: every step converges, and its result (the
target volume V̄ and the rest cell) depends continuously on X⁰ and hardly on the resolution.

X⁰ = Γ itself with γ = γ₀ and ψ = 0 (E ≈ 1e6 nN·µm) is not used: its first step ends at
max_iter, and where it lands depends on rounding. Measured at n_el 20: a relative
perturbation of 1e-8 of X⁰ sent V̄ from 2626.6 to 3414 or 3422 µm³ (cells no later step
converged from); n_el 24 landed at 2556 µm³ (the work-precision outlier). A device with other
rounding (a GPU) would have started from another rest cell.
"""
import numpy as np
import pytest

from warp_metaboly.kernels import assemble as A
from warp_metaboly.params import Cell, Numerics
from warp_metaboly.simulate import Simulation
from warp_metaboly.solver import CONVERGED


def _relax(n_el, eps=0.0, n=1):
    """Relax n copies of the default cell, copy i's X⁰ scaled by 1 + eps·N(0,1) (i > 0);
    returns V̄ per cell and the status of every relaxation step."""
    sim = Simulation([Cell(confinement=1.0)] * n, Numerics(n_el=n_el), device="cpu")
    x = sim.batch.state().copy()
    for i in range(1, n):
        x[i] *= 1.0 + eps * np.random.default_rng(i).standard_normal(x.shape[1])
    sim.batch.set_state(x)
    sim.batch.set_state(x, "xold")
    codes, step = [], sim.solver.step

    def spy(k, max_iter=None):
        step(k, max_iter)
        codes.append(sim.solver.status.numpy().copy())
    sim.solver.step = spy
    sim.relax_rest_shape()
    return sim.rest_volume, np.array(codes)


def test_rest_relaxation_steps_converge_and_perturbations_propagate_in_proportion():
    v, codes = _relax(20, eps=1e-6, n=4)
    assert (codes == CONVERGED).all(), codes
    # the old start moved V̄ by up to 30 % for eps = 1e-8; here a 1e-6 perturbation moves
    # it by about 1e-6 relative (measured at n_el 32: eps 1e-5 → 5e-6, 1e-3 → 5e-4)
    assert np.ptp(v) / v[0] < 2e-5, v


@pytest.mark.parametrize("n_el", [12, 24])
def test_rest_volume_does_not_depend_on_the_resolution(n_el):
    """V̄ = 2628.31 (n_el 12), 2628.44 (16, 20), 2628.45 (24), 2628.47 (32) µm³: within
    1e-4; the old start gave 2556 µm³ at n_el 24."""
    v16, _ = _relax(16)
    v, codes = _relax(n_el)
    assert (codes == CONVERGED).all()
    assert abs(v[0] - v16[0]) / v16[0] < 1e-4, (v, v16)
