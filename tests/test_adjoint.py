"""warp_metaboly.adjoint: each parameter's gradient of each objective (speed, power) against
central differences of the forward run (f64, n_el 16, one cycle after a short preparation) at
d = 0.875, 1.0, 1.375 and unconfined, the four confinements in one batch; the objectives
against the simulation's centroid and the power budget; bad input refused before compute."""
import dataclasses

import numpy as np
import pytest

from warp_metaboly.adjoint import OBJECTIVES, PARAMETERS, gradients, parameter_value
from warp_metaboly.budget import power_budget
from warp_metaboly.errors import ConfigError
from warp_metaboly.params import Activation, Cell, Numerics
from warp_metaboly.simulate import simulate

# tight Newton tolerances, so that the forward run's differences resolve 1e-5 of a gradient
NUM = Numerics(n_el=16, steps_per_cycle=40, cycles=1.0, output_every=40, squeeze_cycles=0.25,
               ramp_cycles=0.25, xtol=1e-10, translation_rtol=1e-10)
# wavelength 1.1: the default 1.0 is the lower bound, where a central difference cannot go
ACT = Activation(wavelength=1.1)
CONFINEMENTS = (0.875, 1.0, 1.375, None)
CELLS = [Cell(confinement=d, activation=ACT) for d in CONFINEMENTS]
# relative steps of the forward differences: small where the pattern moves the motor's clip
# point (v⁰ = clip(…, ±v_max) makes the run piecewise smooth in the pattern), larger for K
# (its effect on the speed is ~1e-5 of it, under the run's rounding at 1e-4)
FD_STEP = {**dict.fromkeys(PARAMETERS, 1e-4), "K": 1e-3, "activation.shear": 1e-6, "activation.width": 1e-6,
           "activation.wavelength": 1e-6}
TOL = 1e-5
# The power at d = 1.375, in and out of a stiff contact (δ = 0.1 µm) every cycle, is resolved
# to ~1e-3 only: its tangent moves by 3e-4 between relative steps 3e-6 and 3e-5, its forward
# differences by up to 4e-3 between h and h/2 (docs/model.md, "Gradients")
ROUGH = {("power", 1.375): 2e-3}


def _with(cell, name, value):
    if name.startswith("activation."):
        act = dataclasses.replace(cell.activation, **{name.split(".", 1)[1]: value})
        return dataclasses.replace(cell, activation=act)
    return dataclasses.replace(cell, **{name: value})


def _central(objective: str, shrink: float) -> dict:
    """Central differences of the forward run for every parameter, in one batch."""
    cells = [_with(c, name, parameter_value(c, name) * (1 + s * FD_STEP[name] * shrink))
             for name in PARAMETERS for s in (1, -1) for c in CELLS]
    run = gradients(cells, NUM, objective=objective, wrt=(), device="cpu")
    assert run.valid.all()
    v = run.value.reshape(len(PARAMETERS), 2, len(CELLS))
    return {name: (v[k, 0] - v[k, 1]) / (2 * FD_STEP[name] * shrink *
                                         np.array([parameter_value(c, name) for c in CELLS]))
            for k, name in enumerate(PARAMETERS)}


@pytest.fixture(scope="module", params=OBJECTIVES)
def objective(request):
    return request.param


@pytest.fixture(scope="module")
def result(objective):
    return gradients(CELLS, NUM, objective=objective, wrt=PARAMETERS, device="cpu")


@pytest.fixture(scope="module")
def differences(objective):
    return _central(objective, 1.0), _central(objective, 0.5)


def test_speed_is_the_runs_centroid_speed():
    res = gradients(CELLS, NUM, wrt=(), device="cpu")
    frames = simulate(CELLS, NUM, device="cpu")
    zc = frames.obs["centroid_z"]
    speed = (zc[:, -1] - zc[:, 0]) / ACT.period
    assert res.valid.all()
    np.testing.assert_allclose(res.value, speed, rtol=1e-12, atol=1e-14)


def test_power_is_the_budgets_dissipation():
    res = gradients(CELLS, NUM, objective="power", wrt=(), device="cpu")
    b = power_budget(CELLS, NUM)
    dissipated = sum(b[f"D_{t}"][:, -1] for t in ("friction", "fluid", "motor", "gauge"))
    np.testing.assert_allclose(res.value, dissipated / ACT.period, rtol=1e-12)


@pytest.mark.parametrize("name", PARAMETERS)
def test_gradient_matches_differences(objective, result, differences, name):
    """|g − fd| ≤ 1e-5 of max(|fd|, 1 % of |J|/|θ|) (the floor: a parameter the objective
    hardly depends on, K, is compared on the scale of a 1 % change of J per unit change of
    ln θ), plus twice the differences' own spread between steps h and h/2 (their error);
    :data:`ROUGH` where that is not reached."""
    fd, fd2 = differences[0][name], differences[1][name]
    g = result.grad[name]
    theta = np.array([parameter_value(c, name) for c in CELLS])
    scale = np.maximum(np.abs(fd), 1e-2 * np.abs(result.value) / np.abs(theta))
    err = np.abs(g - fd) / scale
    spread = np.abs(fd - fd2) / scale
    tol = np.array([ROUGH.get((objective, d), TOL) for d in CONFINEMENTS])
    assert np.all(err <= tol + 2 * spread), (name, err, spread)
    if name in ("mu_bar", "zeta"):
        assert g[-1] == 0.0             # no wall, no friction, no plug: exactly no effect


@pytest.mark.parametrize("kw, field", [
    (dict(objective="shape"), "objective"),
    (dict(wrt=("mu_bar", "gamma")), "wrt"),
    (dict(wrt=("Y", "Y")), "wrt"),
    (dict(cycles=2.0), "cycles"),
    (dict(cycles=0.33), "cycles"),
])
def test_bad_input_is_refused(kw, field):
    with pytest.raises(ConfigError) as e:
        gradients(CELLS[:1], NUM, **kw)
    assert e.value.field == field


def test_auto_cycles_are_refused():
    with pytest.raises(ConfigError) as e:
        gradients(CELLS[:1], dataclasses.replace(NUM, cycles="auto"))
    assert e.value.field == "numerics.cycles"


def test_float32_is_refused():
    with pytest.raises(ConfigError) as e:
        gradients(CELLS[:1], dataclasses.replace(NUM, precision="f32"))
    assert e.value.field == "numerics.precision"


def test_gradients_is_public():
    import warp_metaboly
    from warp_metaboly import adjoint
    assert "gradients" in warp_metaboly.__all__
    assert warp_metaboly.gradients is adjoint.gradients
