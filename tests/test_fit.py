"""warp_metaboly.fit: synthetic recovery — speeds at the four Movie S13 confinements
(d = 0.875, 1.0, 1.375, 1.8) generated with known µ̄, ζ and activation shear are refit from
2×-perturbed starts (one shared parameter set); per-cell problems; bad input refused before
compute."""
import dataclasses

import numpy as np
import pytest

from warp_metaboly.adjoint import gradients
from warp_metaboly.errors import ConfigError
from warp_metaboly.fit import fit, with_value
from warp_metaboly.params import Activation, Cell, Numerics

NUM = Numerics(n_el=16, steps_per_cycle=20, cycles=1.0, output_every=20, squeeze_cycles=0.25,
               ramp_cycles=0.25, xtol=1e-10, translation_rtol=1e-10)
ACT = Activation(wavelength=1.1)
FREE = ("mu_bar", "zeta", "activation.shear")
TRUE = (1e-5, 5e-5, 4.0)


def _cells(values, confinements=(0.875, 1.0, 1.375, 1.8)):
    out = []
    for d in confinements:
        c = Cell(confinement=d, activation=ACT)
        for name, v in zip(FREE, values):
            c = with_value(c, name, v)
        out.append(c)
    return out


def test_speeds_recover_friction_resistance_and_shear():
    """From (2µ̄, ζ/2, shear/2) — a doubled shear (8) is not volume-compensable [D7] — to
    ≤ 1 % of the true values (the issue's acceptance; measured far below)."""
    target = gradients(_cells(TRUE), NUM, wrt=(), device="cpu").value
    start = (2 * TRUE[0], TRUE[1] / 2, TRUE[2] / 2)
    seen = []
    res = fit(_cells(start), NUM, target, free=FREE, device="cpu",
              bounds={"activation.shear": (1.0, 6.0)}, on_iteration=lambda k, r: seen.append(k))
    rel = res.values[0] / np.array(TRUE) - 1.0
    assert np.all(np.abs(rel) <= 1e-2), (rel, res.message)
    assert seen == list(range(1, len(res.history) + 1)) and res.history[-1]["misfit"] < 1e-8
    assert [c.mu_bar for c in res.cells] == [res.values[0, 0]] * 4


def test_per_cell_problems():
    """shared=False: each cell its own µ̄, from 2× and ½× starts, in one batched problem."""
    truth = [_cells(TRUE, (d,))[0] for d in (1.0, 1.375)]
    target = gradients(truth, NUM, wrt=(), device="cpu").value
    start = [with_value(truth[0], "mu_bar", 2e-5), with_value(truth[1], "mu_bar", 0.5e-5)]
    res = fit(start, NUM, target, free=("mu_bar",), shared=False, device="cpu")
    np.testing.assert_allclose(res.values[:, 0], [1e-5, 1e-5], rtol=1e-3)


@pytest.mark.parametrize("kw, field", [
    (dict(free=()), "free"),
    (dict(free=("gamma",)), "free"),
    (dict(free=("table",)), "free"),
    (dict(target=[0.1]), "target"),
    (dict(bounds={"Y": (1.0, 2.0)}), "bounds"),
    (dict(bounds={"mu_bar": (2e-5, 1e-5)}), "bounds.mu_bar"),
    (dict(bounds={"mu_bar": (2e-5, 3e-5)}), "bounds"),
    (dict(max_iter=0), "max_iter"),
])
def test_bad_input_is_refused(kw, field):
    args = dict(target=[0.1, 0.2], free=("mu_bar",))
    args.update(kw)
    with pytest.raises(ConfigError) as e:
        fit(_cells(TRUE, (1.0, 1.375)), NUM, **args)
    assert e.value.field == field


def test_shared_needs_one_start():
    cells = _cells(TRUE, (1.0, 1.375))
    cells[1] = with_value(cells[1], "mu_bar", 2e-5)
    with pytest.raises(ConfigError) as e:
        fit(cells, NUM, [0.1, 0.2], free=("mu_bar",))
    assert e.value.field == "free"


def test_shapes_recover_friction_and_shear():
    """objective "shape": µ̄ and shear of a d = 1.0 cell from its shapes at T/2 and T (lab
    frame), from (2µ̄, shear/2)."""
    from warp_metaboly.adjoint import ShapeTarget
    from warp_metaboly.simulate import simulate
    num = dataclasses.replace(NUM, output_every=10)
    truth = _cells(TRUE, (1.0,))
    frames = simulate(truth, num, device="cpu")
    target = ShapeTarget(times=(0.5, 1.0), rho=frames.fields["rho"][:, 1:],
                         z=frames.fields["z"][:, 1:])
    start = [with_value(with_value(truth[0], "mu_bar", 2e-5), "activation.shear", 2.0)]
    res = fit(start, num, target, free=("mu_bar", "activation.shear"), objective="shape",
              device="cpu", bounds={"activation.shear": (1.0, 6.0)})
    rel = res.values[0] / np.array([TRUE[0], TRUE[2]]) - 1.0
    assert np.all(np.abs(rel) <= 1e-2), (rel, res.message)
