"""Resolution studies of a sweep store: the table and figure per numerics block."""
import os

import numpy as np
import pytest

from warp_metaboly.convergence import convergence_table, format_table, numerics_keys
from warp_metaboly.phase import SETTLE_FLOOR
from warp_metaboly.sweep import load_sweep, run_sweep

from helpers import TINY_SWEEP_NUMERICS

SPEC = TINY_SWEEP_NUMERICS + """[sweep]
trajectories = "none"
[grid]
confinement = [0.875, 1.0]
mu_bar = [1e-5, 1e-4]
[grid.numerics]
n_el = [6, 8]
"""


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("conv") / "conv.zarr")
    run_sweep(load_sweep(SPEC), out, device="cpu")
    return out


def _points(store):
    import zarr
    g = zarr.open_group(store, mode="r", zarr_format=3)
    return {k: np.asarray(g[k][...]) for k in ("n_el", "confinement", "mu_bar",
                                               "body_lengths_per_cycle", "gait_valid")}


def test_table_is_the_median_over_the_other_axes_per_block(store):
    tab = convergence_table(store)
    p = _points(store)
    assert p["gait_valid"].all()
    assert tab["labels"] == ["n_el 6", "n_el 8"] and tab["keys"] == ["n_el"]
    np.testing.assert_array_equal(tab["x"], [0.875, 1.0])
    for b, n in enumerate((6, 8)):
        for j, d in enumerate((0.875, 1.0)):
            sel = (p["n_el"] == n) & (p["confinement"] == d)
            assert sel.sum() == 2             # the two µ̄
            assert tab["median"][b, j] == np.median(p["body_lengths_per_cycle"][sel])
    ref = tab["median"][1]
    np.testing.assert_allclose(tab["rel"][0], np.abs(tab["median"][0] - ref)
                               / np.maximum(np.abs(ref), SETTLE_FLOOR))
    assert np.all(np.isnan(tab["rel"][1]))        # the last block is the reference
    text = format_table(tab)
    assert "n_el 8" in text.splitlines()[0] and "against the last block (n_el 8)" in text


def test_plot_makes_both_figures_and_refuses_convergence_without_a_numerics_grid(
        store, tmp_path, capsys):
    from warp_metaboly.cli_plot import main
    assert main([store, "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "d_cap/d_cell" in out
    for name in ("conv_phase.png", "conv_convergence.png"):
        assert os.path.getsize(tmp_path / name) > 10_000
    plain = str(tmp_path / "plain.zarr")
    run_sweep(load_sweep(SPEC.split("[grid.numerics]")[0]), plain, device="cpu")
    assert main([plain, "--out", str(tmp_path), "--kind", "convergence"]) == 2
    assert "[grid.numerics]" in capsys.readouterr().err
    with pytest.raises(ValueError, match="grid.numerics"):
        convergence_table(plain)


def test_numerics_keys_follow_the_spec():
    assert numerics_keys({"spec": {"grid": {"numerics": {"n_el": [1], "precision": ["f32"]}}}}) \
        == ["n_el", "precision"]
    assert numerics_keys({"spec": {"grid": {"confinement": [1.0]}}}) == []
    assert numerics_keys({}) == []


def test_string_numerics_axes_label_their_blocks(tmp_path):
    out = str(tmp_path / "prec.zarr")
    run_sweep(load_sweep(SPEC.replace("n_el = [6, 8]", 'precision = ["f32", "f64"]')
                         .replace("mu_bar = [1e-5, 1e-4]", "mu_bar = [1e-5]")), out, device="cpu")
    assert convergence_table(out)["labels"] == ["precision f32", "precision f64"]


LEVELS = SPEC.split("[grid.numerics]")[0].replace("mu_bar = [1e-5, 1e-4]", "mu_bar = [1e-5]") + """
[[grid.numerics]]
n_el = 6
steps_per_cycle = 20
[[grid.numerics]]
n_el = 8
steps_per_cycle = 40
n_gauss = 6
"""


def test_levels_refine_several_numerics_keys_together(tmp_path):
    """``[[grid.numerics]]`` lists the blocks one by one (a refinement that halves h and Δt at
    once), not their product: 2 levels, not 2 × 2 × 2 blocks; a key one level leaves out
    takes the spec's [numerics] value; each block runs exactly its own numerics."""
    spec = load_sweep(LEVELS)
    assert [(b.n_el, b.steps_per_cycle, b.n_gauss) for b in spec.blocks] == [(6, 20, 4), (8, 40, 6)]
    assert [k for k, _ in spec.numerics_axes] == ["n_el", "steps_per_cycle", "n_gauss"]
    out = str(tmp_path / "levels.zarr")
    run_sweep(spec, out, device="cpu")
    p = _points(out)
    assert p["gait_valid"].all() and p["n_el"].tolist() == [6, 6, 8, 8]
    tab = convergence_table(out)
    assert tab["labels"] == ["n_el 6, steps_per_cycle 20, n_gauss 4",
                             "n_el 8, steps_per_cycle 40, n_gauss 6"]
    # the coarse level is the same cell run alone at those numerics (nothing else mixed in)
    alone = str(tmp_path / "alone.zarr")
    run_sweep(load_sweep(LEVELS.split("[[grid.numerics]]")[0]), alone, device="cpu")
    import zarr
    bl = np.asarray(zarr.open_group(alone, mode="r", zarr_format=3)["body_lengths_per_cycle"][...])
    np.testing.assert_array_equal(bl, p["body_lengths_per_cycle"][:2])
    assert numerics_keys({"spec": {"grid": {"numerics": [{"n_el": 6}, {"n_el": 8, "n_gauss": 6}]}}}) \
        == ["n_el", "n_gauss"]


@pytest.mark.parametrize("levels,field,msg", [
    ([], "grid.numerics", "at least one level"),
    ([{"n_el": 6}, {"n_el": 6}], "grid.numerics", "distinct"),
    ([{"n_el": 6}, {"nel": 8}], "grid.numerics[1].nel", "unknown key"),
    ([{"n_el": 6}, {"n_el": 2}], "numerics.n_el", "integer in [4, 2048]"),
])
def test_bad_levels_name_the_field(levels, field, msg):
    from warp_metaboly.params import ConfigError
    from warp_metaboly.sweep import sweep_from_dict
    import tomllib
    doc = tomllib.loads(LEVELS.split("[[grid.numerics]]")[0])
    doc["grid"]["numerics"] = levels
    with pytest.raises(ConfigError) as e:
        sweep_from_dict(doc)
    assert e.value.field == field and msg in str(e.value)
