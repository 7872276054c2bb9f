"""[D7] User activation patterns (kind "table"): sampling, interpolation, kernels = reference,
a sampled Euglena-like pattern crawls like the formula, and bad patterns are refused."""
import numpy as np
import pytest

from warp_metaboly.activation import bulge, load_pattern, write_pattern
from warp_metaboly.params import Activation, Cell, ConfigError, Numerics

EUG = Activation()


def _euglena_samples(sig, tf):
    return np.stack([bulge(sig.ravel(), t * EUG.period, EUG)[0] / EUG.shear for t in tf.ravel()])


@pytest.fixture(scope="module")
def eug_table(tmp_path_factory):
    return write_pattern(str(tmp_path_factory.mktemp("pat") / "eug.npz"), _euglena_samples,
                         n_s=129, n_t=200)


def test_table_interpolates_periodically_with_its_time_derivative(eug_table):
    act = Activation(kind="table", table=eug_table)
    P = load_pattern(eug_table)
    assert P.shape == (200, 129)
    sig = np.linspace(0.0, 1.0, 129)
    # at the grid nodes the pattern is the samples themselves (times i·T/n_t)
    np.testing.assert_allclose(bulge(sig, 7 * EUG.period / 200, act)[0], EUG.shear * P[7], atol=1e-12)
    rng = np.random.default_rng(1)
    s = rng.uniform(0, 1, 40)
    for t in (0.3, 5.0, 11.1):
        B, Bt = bulge(s, t, act)
        np.testing.assert_allclose(bulge(s, t + act.period, act)[0], B, atol=1e-12)
        h = 1e-5
        fd = (bulge(s, t + h, act)[0] - bulge(s, t - h, act)[0]) / (2 * h)
        np.testing.assert_allclose(Bt, fd, atol=1e-6)
        # close to the formula it was sampled from (cubic interpolation, 129 × 200 samples)
        Be, Bte = bulge(s, t, EUG)
        assert np.max(np.abs(B - Be)) < 5e-4 and np.max(np.abs(Bt - Bte)) < 1e-3
    mirrored = Activation(kind="table", table=eug_table, direction=-1)
    np.testing.assert_allclose(bulge(s, 4.0, mirrored)[0], bulge(1.0 - s, 4.0, act)[0])


def test_kernels_match_reference_for_a_table_pattern(tmp_path):
    from test_kernels import _reference_compare
    from helpers import numerics
    path = write_pattern(str(tmp_path / "p.npz"),
                         lambda s, tf: np.sin(np.pi * s) ** 2 * (1 + np.cos(2 * np.pi * (tf - s))),
                         n_s=33, n_t=24)
    cells = [Cell(confinement=1.0, activation=Activation(kind="table", table=path, shear=1.5,
                                                         period=12.0, phase=0.2)),
             Cell(confinement=1.0, activation=Activation(kind="table", table=path, shear=1.0,
                                                         period=12.0, direction=-1))]
    _reference_compare(cells, numerics(n_el=10), np.random.default_rng(3))


def test_a_sampled_euglena_pattern_crawls_like_the_formula(eug_table):
    from warp_metaboly.simulate import simulate
    num = Numerics(n_el=10, steps_per_cycle=50, cycles=1.0, output_every=5)
    cells = [Cell(confinement=1.0), Cell(confinement=1.0,
                                         activation=Activation(kind="table", table=eug_table))]
    fr = simulate(cells, num, device="cpu")
    dz = fr["centroid_z"][:, -1] - fr["centroid_z"][:, 0]
    assert dz[0] > 1.0
    assert abs(dz[1] - dz[0]) <= 1e-3 * abs(dz[0]), dz      # measured: 2e-5 relative


@pytest.mark.parametrize("make, match", [
    (None, "needs the path"),
    ("missing", "existing"),
    ("shape", "shape"),
    ("nan", "finite"),
    ("big", "<= 10"),
])
def test_bad_patterns_are_refused(tmp_path, make, match):
    table = None
    if make == "missing":
        table = str(tmp_path / "nope.npz")
    elif make is not None:
        P = {"shape": np.zeros((3, 10)), "nan": np.full((8, 8), np.nan),
             "big": np.full((8, 8), 5.0)}[make]
        table = str(tmp_path / f"{make}.npy")
        np.save(table, P)
    with pytest.raises(ConfigError, match=match) as e:
        Activation(kind="table", table=table).validate()
    assert e.value.field == "activation.table"


def test_table_only_with_kind_table(eug_table):
    with pytest.raises(ConfigError, match="only used with kind"):
        Activation(table=eug_table).validate()


def test_config_takes_a_table_pattern(eug_table):
    from warp_metaboly.config import load_config
    cfg = load_config(f'[[cell]]\nconfinement = 1.0\n[cell.activation]\nkind = "table"\n'
                      f'table = "{eug_table}"\nshear = 2.0\n')
    assert cfg.cells[0].activation.table == eug_table
    assert cfg.raw["cell"][0]["activation"]["table"] == eug_table


def test_stores_and_sweeps_record_the_pattern_file(tmp_path):
    from warp_metaboly.sweep import load_sweep
    path = write_pattern(str(tmp_path / "p.npz"), lambda s, tf: np.sin(np.pi * s) * 0 + 0.1,
                         n_s=9, n_t=8)
    text = f'[grid]\nconfinement = [1.0]\n[defaults.activation]\nkind = "table"\ntable = "{path}"\n'
    d1 = load_sweep(text).digest()
    write_pattern(path, lambda s, tf: np.sin(np.pi * s) * 0 + 0.2, n_s=9, n_t=8)
    import os
    os.utime(path, (1, 1))                       # a new mtime: the cache reloads it
    assert load_sweep(text).digest() != d1       # same spec text, other pattern: other digest
