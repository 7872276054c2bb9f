"""The JAX baseline's step functional is the reference's (bench throughput, optional)."""
import numpy as np
import pytest

pytest.importorskip("jax")


def test_jax_functional_equals_the_reference():
    from warp_metaboly.jaxstep import JaxStep
    from warp_metaboly.params import Activation, Cell, Numerics
    num = Numerics(n_el=8, steps_per_cycle=40)
    cells = [Cell(confinement=0.95, mu_bar=1e-3, zeta=1e-3,
                  activation=Activation(period=12.0, width=0.2)), Cell()]
    js = JaxStep(cells, num)
    rng = np.random.default_rng(0)
    xold = np.stack([r.from_reduced(r.to_reduced(r.initial_state())) for r in js.refs])
    ys = np.stack([r.to_reduced(xold[c]) + rng.normal(0, 0.05, r.n_free)
                   for c, r in enumerate(js.refs)])
    vbar = np.array([r.V_bar for r in js.refs])
    dt = np.array([c.activation.period / 40 for c in cells])
    rw = np.array([c.capillary_radius for c in cells])
    data = js.step_data(xold.reshape(2, -1), t_new=[3.0, 3.0], r_wall=rw, ramp=[1.0, 1.0],
                        dt=dt, vbar=vbar)
    got = np.asarray(js.functional(ys, data, xold, vbar))
    for c, ref in enumerate(js.refs):
        want = ref.step_functional(ref.from_reduced(ys[c]), xold[c], 3.0, dt[c], r_wall=rw[c])
        assert abs(got[c] - want) <= 1e-11 * abs(want), (c, got[c], want)


def test_throughput_with_the_jax_baseline(tmp_path):
    from warp_metaboly.throughput import run_throughput
    rep = run_throughput(sizes=(2,), precisions=("f64",), device="cpu", steps=2, warm=2,
                         out_dir=str(tmp_path), ref_cells=0, log=lambda *_: None, jax_steps=1)
    row = rep["rows"][0]
    assert row["jax_cell_steps_per_s"] > 0
    # JAX's plain L-BFGS solves the same step, to its own (looser) accuracy
    assert 0 <= row["jax_max_state_difference"] < 0.5
