"""warp_metaboly.adjoint: each parameter's gradient of each objective (speed, power, area
change, bulge radius, shape misfit) against central differences of the forward run (f64, n_el 16, one cycle after a short
preparation) at d = 0.875, 1.0, 1.375 and unconfined, the four confinements in one batch; the
objectives against the simulation's centroid, stored shapes and the power budget; table values;
bad input refused before compute."""
import dataclasses

import numpy as np
import pytest

from warp_metaboly import gradient_check
from warp_metaboly.adjoint import REL_STEP, SCALARS, gradients, parameter_value
from warp_metaboly.budget import power_budget
from warp_metaboly.errors import ConfigError
from warp_metaboly.fit import with_value
from warp_metaboly.params import Activation, Cell
from warp_metaboly.simulate import simulate

# the check's scene (tight Newton tolerances, so that the forward run's differences resolve
# 1e-5 of a gradient), steps and tolerances: warp_metaboly.gradient_check
NUM = gradient_check.NUMERICS
ACT = gradient_check.ACTIVATION
CONFINEMENTS = gradient_check.CONFINEMENTS
CELLS = gradient_check.cells()
FD_STEP, TOL = gradient_check.FD_STEP, gradient_check.TOL


def _central(objective: str, shrink: float) -> dict:
    return gradient_check.central(objective, shrink, "cpu")


@pytest.fixture(scope="module", params=("speed", "power", "area", "radius"))   # "shape": below
def objective(request):
    return request.param


@pytest.fixture(scope="module")
def result(objective):
    return gradients(CELLS, NUM, objective=objective, wrt=SCALARS, device="cpu")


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


@pytest.mark.parametrize("name", SCALARS)
def test_gradient_matches_differences(objective, result, differences, name):
    """|g − fd| ≤ 1e-5 of max(|fd|, 1 % of |J|/|θ|) (the floor: a parameter the objective
    hardly depends on, K, is compared on the scale of a 1 % change of J per unit change of
    ln θ), plus twice the differences' own spread between steps h and h/2 (their error);
    :data:`ROUGH` where that is not reached."""
    fd, fd2 = differences[0][name], differences[1][name]
    g = result.grad[name]
    c = gradient_check.compare(objective, g, result.value, fd, fd2, name)
    assert np.all(c["ok"]), (name, c["error"], c["spread"])
    if name in ("mu_bar", "zeta"):
        assert g[-1] == 0.0             # no wall, no friction, no plug: exactly no effect


@pytest.mark.parametrize("kw, field", [
    (dict(objective="volume"), "objective"),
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


def test_a_per_cell_resolution_is_refused():
    with pytest.raises(ConfigError) as e:
        gradients(CELLS[:1], dataclasses.replace(NUM, speed_rtol=0.01))
    assert e.value.field == "numerics.speed_rtol"


def test_float32_is_refused():
    with pytest.raises(ConfigError) as e:
        gradients(CELLS[:1], dataclasses.replace(NUM, precision="f32"))
    assert e.value.field == "numerics.precision"


def test_gradients_is_public():
    import warp_metaboly
    from warp_metaboly import adjoint
    assert "gradients" in warp_metaboly.__all__
    assert warp_metaboly.gradients is adjoint.gradients


def _bulge_table(sigma, t_frac):
    """The travelling bulge, sampled onto a coarse table (8 times × 9 points)."""
    x = (1.0 - sigma - t_frac) % 1.0
    return np.sin(np.pi * sigma) * (np.exp(-x ** 2 / 0.045) + np.exp(-(x - 1.0) ** 2 / 0.045))


TABLE_PICKS = ((0, 4), (3, 2), (5, 7), (7, 1))
TABLE_FD = 2e-6


@pytest.fixture(scope="module")
def table_cells(tmp_path_factory):
    from warp_metaboly.pattern import write_pattern
    path = write_pattern(str(tmp_path_factory.mktemp("adjoint") / "bulge.npz"), _bulge_table,
                         n_s=9, n_t=8)
    act = Activation(kind="table", table=path, shear=4.0)
    return [Cell(confinement=d, activation=act) for d in CONFINEMENTS]


def _table_differences(cells, P, shrink, tmp):
    """Central differences of the speed by the picked table values (absolute step
    TABLE_FD·max|P|), every perturbed pattern its own file, in one batch."""
    step = TABLE_FD * shrink * np.max(np.abs(P))
    batch = []
    for i, j in TABLE_PICKS:
        for s in (1, -1):
            Q = P.copy()
            Q[i, j] += s * step
            path = str(tmp / f"p{i}_{j}_{s}_{shrink}.npy")
            np.save(path, Q)
            act = dataclasses.replace(cells[0].activation, table=path)
            batch += [dataclasses.replace(c, activation=act) for c in cells]
    run = gradients(batch, NUM, wrt=(), device="cpu")
    assert run.valid.all()
    v = run.value.reshape(len(TABLE_PICKS), 2, len(cells))
    return (v[:, 0] - v[:, 1]) / (2 * step)


def test_table_gradient_matches_differences(table_cells, tmp_path):
    """Every value of a ``table`` pattern is a parameter: the gradient (cells, n_t, n_s) at
    four picked values against central differences, on the test's scale (1 % of |J| per
    unit change of the pattern's largest value as the floor) and the differences' spread."""
    from warp_metaboly.pattern import load_pattern
    P = load_pattern(table_cells[0].activation.table)
    res = gradients(table_cells, NUM, wrt=("table", "mu_bar"), device="cpu")
    assert res.valid.all() and res.grad["table"].shape == (len(CONFINEMENTS),) + P.shape
    # the tangent's own differences at twice their step: its rounding, as fd − fd2 is theirs
    # (the free cell's table derivatives scatter by ~2e-5 relative with the CPU's rounding)
    res2 = gradients(table_cells, NUM, wrt=("table",), device="cpu",
                     rel_step={"table": 2.0 * REL_STEP["table"]})
    fd = _table_differences(table_cells, P, 1.0, tmp_path)
    fd2 = _table_differences(table_cells, P, 0.5, tmp_path)
    g = np.array([res.grad["table"][:, i, j] for i, j in TABLE_PICKS])
    g2 = np.array([res2.grad["table"][:, i, j] for i, j in TABLE_PICKS])
    scale = np.maximum(np.abs(fd), 1e-2 * np.abs(res.value) / np.max(np.abs(P)))
    err = np.abs(g - fd) / scale
    spread = (np.abs(fd - fd2) + np.abs(g - g2)) / scale
    assert np.all(err <= TOL + 2 * spread), (err, spread)


def test_table_needs_table_cells():
    with pytest.raises(ConfigError) as e:
        gradients(CELLS[:1], NUM, wrt=("table",))
    assert e.value.field == "wrt"


SHAPE_NAMES = ("mu_bar", "activation.shear", "Y", "activation.period")
SHAPE_NUM = dataclasses.replace(NUM, output_every=20)


@pytest.fixture(scope="module")
def shape_frames():
    return simulate(CELLS, SHAPE_NUM, device="cpu")


def _shape_target(frames, frame, copies=1):
    """The run's own shapes at T/2 and T; frame "twist": the cell's frame with the pellicle's
    rotation ψ (less its node mean) in the target too."""
    from warp_metaboly.adjoint import ShapeTarget
    z = frames.fields["z"][:, 1:]
    psi = None
    if frame in ("cell", "twist"):
        z = z - frames.obs["centroid_z"][:, 1:, None]
    if frame == "twist":
        psi = frames.fields["psi"][:, 1:]
        psi = np.concatenate([psi - psi.mean(axis=2, keepdims=True)] * copies)
    rho = frames.fields["rho"][:, 1:]
    return ShapeTarget(times=(0.5, 1.0), rho=np.concatenate([rho] * copies),
                       z=np.concatenate([z] * copies), frame="lab" if frame == "lab" else "cell",
                       psi=psi)


@pytest.mark.parametrize("frame", ("lab", "cell", "twist"))
def test_shape_misfit_and_its_gradient(shape_frames, frame):
    """The misfit to the run's own stored shapes (t = T/2, T; with the twist ψ too) vanishes;
    from µ̄ = 1.3e-5 and shear 3.6 its gradients match central differences as the other
    objectives'."""
    tg = _shape_target(shape_frames, frame)
    truth = gradients(CELLS, SHAPE_NUM, objective="shape", target=tg, wrt=(), device="cpu")
    assert np.all(truth.value < 1e-20)                    # µm²: the stored fields themselves
    cells = [with_value(with_value(c, "mu_bar", 1.3e-5), "activation.shear", 3.6) for c in CELLS]
    res = gradients(cells, SHAPE_NUM, objective="shape", target=tg, wrt=SHAPE_NAMES,
                    device="cpu")
    assert np.all(res.value > 1e-4)
    tg2 = _shape_target(shape_frames, frame, copies=2 * len(SHAPE_NAMES))
    fds = []
    for shrink in (1.0, 0.5):
        batch = [with_value(c, n, parameter_value(c, n) * (1 + s * FD_STEP[n] * shrink))
                 for n in SHAPE_NAMES for s in (1, -1) for c in cells]
        v = gradients(batch, SHAPE_NUM, objective="shape", target=tg2, wrt=(),
                      device="cpu").value.reshape(len(SHAPE_NAMES), 2, len(cells))
        fds.append({n: (v[k, 0] - v[k, 1]) / (2 * FD_STEP[n] * shrink *
                                              np.array([parameter_value(c, n) for c in cells]))
                    for k, n in enumerate(SHAPE_NAMES)})
    for n in SHAPE_NAMES:
        theta = np.array([parameter_value(c, n) for c in cells])
        scale = np.maximum(np.abs(fds[0][n]), 1e-2 * np.abs(res.value) / np.abs(theta))
        err = np.abs(res.grad[n] - fds[0][n]) / scale
        spread = np.abs(fds[0][n] - fds[1][n]) / scale
        assert np.all(err <= TOL + 2 * spread), (n, err, spread)


@pytest.mark.parametrize("field, bad", [("rho", np.full((1, 2, 5), np.nan)),
                                        ("z", np.zeros((1, 2, 4))), ("psi", np.zeros((1, 3, 5))),
                                        ("times", (0.5, 0.51))])
def test_bad_shape_targets_name_their_field(field, bad):
    from warp_metaboly.adjoint import ShapeTarget
    ok = dict(times=(0.5, 1.0), rho=np.ones((1, 2, 5)), z=np.zeros((1, 2, 5)),
              psi=np.zeros((1, 2, 5)))
    with pytest.raises(ConfigError) as e:
        gradients(CELLS[:1], NUM, objective="shape", target=ShapeTarget(**{**ok, field: bad}))
    assert e.value.field == f"target.{field}", e.value


def test_shape_needs_a_target():
    with pytest.raises(ConfigError) as e:
        gradients(CELLS[:1], NUM, objective="shape")
    assert e.value.field == "target"


def test_shape_residuals_give_the_gauss_newton_model_and_the_tables_null_space(tmp_path):
    """``objective = "shape"`` returns the residuals and their Jacobian by every parameter:
    the misfit is mean r², its gradient 2/n·Jᵀr. For a ``table`` pattern (compensate off) the
    Jacobian has the null space the model implies: v⁰ = w·A·∂P/∂t, so adding a constant to a
    σ-column of P (its time mean) changes no shape — exactly n_s zero singular values."""
    from warp_metaboly.adjoint import ShapeTarget
    from warp_metaboly.pattern import write_pattern
    path = write_pattern(str(tmp_path / "bulge.npz"), _bulge_table, n_s=9, n_t=8)
    P = np.load(path)["pattern"]
    act = Activation(kind="table", table=path, shear=4.0, compensate=False)
    num = dataclasses.replace(NUM, output_every=10)
    fr = simulate([Cell(activation=act)], num, device="cpu")
    z = fr.fields["z"][:, 1:] - fr.obs["centroid_z"][:, 1:, None]
    tg = ShapeTarget(times=(0.25, 0.5, 0.75, 1.0), rho=fr.fields["rho"][:, 1:], z=z, frame="cell")
    Q = P * (1.0 + 0.1 * np.cos(np.arange(P.size)).reshape(P.shape))
    qpath = str(tmp_path / "q.npy")
    np.save(qpath, Q)
    cell = Cell(activation=dataclasses.replace(act, table=qpath))
    res = gradients([cell], num, objective="shape", target=tg, wrt=("table", "mu_bar", "Y"),
                    device="cpu")
    r = res.residual[0]
    n = r.size // 2
    assert r.shape == (2 * 4 * tg.rho.shape[2],) and np.isclose(res.value[0], np.sum(r * r) / n)
    for name in ("table", "Y"):
        J = res.jacobian[name][0].reshape(r.size, -1)
        np.testing.assert_allclose(2.0 / n * J.T @ r, np.ravel(res.grad[name][0]), rtol=1e-10,
                                   atol=1e-14 * np.max(np.abs(res.grad[name][0])))
    J = res.jacobian["table"][0].reshape(r.size, -1)
    sv = np.linalg.svd(J, compute_uv=False)
    # the table's copies are central differences (REL_STEP 1e-6): their rounding is ~1e-8 of J
    # (measured: the n_s smallest ≤ 9.4e-10 of the largest, the next 5.9e-6)
    assert np.all(sv[-P.shape[1]:] <= 1e-7 * sv[0]) and sv[-P.shape[1] - 1] > 1e-6 * sv[0], sv / sv[0]
    for j in range(P.shape[1]):
        column = np.zeros(P.shape)
        column[:, j] = 1.0
        # (measured ≤ 1.1e-7: the rounding of the copies' gradients over their 2h)
        assert np.linalg.norm(J @ column.ravel()) <= 1e-6 * sv[0] * np.linalg.norm(column)


# "area" and "radius": the per-step series of the window, what the gaits design constrains
SERIES_CELLS = [Cell(confinement=d, activation=ACT) for d in (1.0, None)]
SERIES_WRT = ("activation.shear", "activation.width", "activation.wavelength", "D")
SERIES_NUM = dataclasses.replace(NUM, output_every=1)


@pytest.mark.parametrize("obj", ("area", "radius"))
def test_series_objectives_are_the_stores_and_their_gradients_match_differences(obj):
    frames = simulate(SERIES_CELLS, SERIES_NUM, device="cpu")
    res = gradients(SERIES_CELLS, SERIES_NUM, objective=obj, wrt=SERIES_WRT, device="cpu")
    assert res.valid.all()
    if obj == "area":
        a = frames.obs["area"][:, 1:]
        series = a / a.mean(axis=1, keepdims=True) - 1.0
        value = np.abs(series).max(axis=1)
    else:
        series = frames.obs["max_radius"][:, 1:]
        value = series.max(axis=1)
    np.testing.assert_allclose(res.residual, series, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(res.value, value, rtol=1e-12)
    h = 1e-6
    cells = [with_value(c, name, parameter_value(c, name) * (1 + s * h))
             for name in SERIES_WRT for s in (1, -1) for c in SERIES_CELLS]
    fd = gradients(cells, SERIES_NUM, objective=obj, wrt=(), device="cpu")
    assert fd.valid.all()
    n = len(SERIES_CELLS)
    for k, name in enumerate(SERIES_WRT):
        p = np.array([parameter_value(c, name) for c in SERIES_CELLS])
        lo, hi = slice(2 * k * n, (2 * k + 1) * n), slice((2 * k + 1) * n, (2 * k + 2) * n)
        dv = (fd.value[lo] - fd.value[hi]) / (2 * h * p)
        dr = (fd.residual[lo] - fd.residual[hi]) / (2 * h * p[:, None])
        np.testing.assert_allclose(res.grad[name], dv, rtol=TOL, err_msg=name)
        assert np.abs(res.jacobian[name] - dr).max() <= TOL * np.abs(dr).max(), name


def test_several_objectives_from_one_run_equal_each_alone():
    both = gradients(SERIES_CELLS, SERIES_NUM, objective=("speed", "area", "radius"),
                     wrt=("activation.shear",), device="cpu")
    assert [g.objective for g in both] == ["speed", "area", "radius"]
    for g in both:
        alone = gradients(SERIES_CELLS, SERIES_NUM, objective=g.objective,
                          wrt=("activation.shear",), device="cpu")
        np.testing.assert_array_equal(g.value, alone.value)
        np.testing.assert_array_equal(g.grad["activation.shear"], alone.grad["activation.shear"])
    with pytest.raises(ConfigError, match="objective"):
        gradients(SERIES_CELLS, SERIES_NUM, objective=("area", "area"), device="cpu")
