"""The per-cell error bar (warp_metaboly.error_estimate): the Richardson estimate, the
settled flag, cycles = "auto", and the store variables of runs and sweeps."""
import math
import os

import numpy as np
import pytest

from helpers import TINY_SWEEP_NUMERICS
from warp_metaboly import Cell, Numerics, load_config, simulate
from warp_metaboly import error_estimate as ee
from warp_metaboly.errors import ConfigError
from warp_metaboly.integrity import verify_store

SMALL = dict(n_el=8, steps_per_cycle=20, output_every=5)


def test_richardson_recovers_a_known_first_order_error():
    """v(h) = v* + c·h: the estimate from h and the twin's 4h/3 is the error |c·h| exactly,
    whatever the sign of c; an error of order 2 is overestimated by (r² − 1)/(r − 1)."""
    h, r = 1 / 20, 4 / 3
    for c in (3.0, -3.0):
        v_h, v_c = 2.0 + c * h, 2.0 + c * r * h
        assert ee.richardson_error(v_h, v_c, r, 1.0) == pytest.approx(abs(c) * h, rel=1e-12)
    v_h, v_c = 2.0 + 5.0 * h ** 2, 2.0 + 5.0 * (r * h) ** 2
    assert ee.richardson_error(v_h, v_c, r, 1.0) == pytest.approx(5.0 * h ** 2 * (r + 1),
                                                                  rel=1e-12)
    assert ee.richardson_error(v_h, v_c, r, 2.0) == pytest.approx(5.0 * h ** 2, rel=1e-12)
    assert np.isnan(ee.richardson_error(math.nan, 1.0, r))


def test_the_estimate_is_zero_when_the_twin_is_the_run():
    """The run's own frames as its twin (one frame per cycle, as the twin stores them, against
    the run's four): the same last whole cycle is compared, so the estimate is zero."""
    num = Numerics(cycles=2.0, **SMALL)
    cells = [Cell(confinement=1.0), Cell(confinement=0.875)]
    fr = simulate(cells, num, device="cpu", )
    F = SMALL["steps_per_cycle"] // SMALL["output_every"]
    e = ee.summarize(fr.t, fr["centroid_z"], fr.t[:, ::F], fr["centroid_z"][:, ::F],
                     [c.activation.period for c in cells], ee.coarse_ratio(num))
    assert np.all(np.isfinite(e["speed"])) and np.all(e["speed"] != 0.0)
    np.testing.assert_array_equal(e["speed_coarse"], e["speed"])
    np.testing.assert_array_equal(e["speed_error_estimate"], 0.0)
    np.testing.assert_array_equal(e["speed"], fr.error["speed"])


def test_no_twin_no_estimate():
    """n_el 4 and an odd steps_per_cycle leave nothing to coarsen: the estimate is NaN, not a
    number; with an even one the twin coarsens Δt alone and r is its ratio."""
    num = Numerics(n_el=4, steps_per_cycle=21, output_every=3, cycles=1.0,
                   squeeze_cycles=0.0, ramp_cycles=0.0)
    assert math.isnan(ee.coarse_ratio(num))
    fr = simulate([Cell(confinement=1.0)], num, device="cpu")
    assert np.isfinite(fr.error["speed"][0]) and np.isnan(fr.error["speed_error_estimate"][0])
    assert ee.coarse_ratio(Numerics(n_el=4, steps_per_cycle=20, output_every=5)) == 2.0


def test_coarse_numerics_keeps_the_physics():
    num = Numerics(n_el=20, steps_per_cycle=100, cycles=2.5)
    c = ee.coarse_numerics(num)
    assert (c.n_el, c.steps_per_cycle, c.cycles) == (15, 50, 2.0)
    assert (c.squeeze_cycles, c.ramp_cycles) == (num.squeeze_cycles, num.ramp_cycles)
    assert c.error_estimate == "none" and c.validate() is c
    assert ee.coarse_ratio(num) == pytest.approx(20 / 15)
    # an odd step count keeps the run's Δt; under one whole cycle there is nothing to estimate
    assert ee.coarse_numerics(Numerics(steps_per_cycle=101, output_every=1)).steps_per_cycle == 101
    assert ee.coarse_numerics(Numerics(cycles=0.5)) is None


def test_settled_compares_the_last_two_cycles():
    nan = np.nan
    D = [[nan, 10.0, 10.04], [nan, 10.0, 10.06], [nan, 10.0, nan], [nan, 0.0002, 0.0009],
         [5.0, 1.0, 1.004]]
    assert ee.settled(D).tolist() == [True, False, False, True, True]
    assert ee.settled([[3.0]]).tolist() == [False]


def test_run_store_holds_the_error_bars(tmp_path):
    import xarray as xr
    store = str(tmp_path / "run.zarr")
    fr = simulate([Cell(confinement=1.0), Cell()], Numerics(cycles=2.0, **SMALL), store=store,
                  device="cpu")
    ds = xr.open_zarr(store)
    for name in ("speed_coarse", "speed_error_estimate", "settled"):
        assert ds[name].dims == ("cell",), name
        np.testing.assert_array_equal(ds[name].values, fr.error[name])
    assert ds.speed_error_estimate.attrs["units"] == "um/s"
    assert ds.settled.dtype == bool
    est = ds.attrs["error_estimate"]
    assert est["richardson_order"] == ee.RICHARDSON_ORDER and est["coarse"]["n_el"] == 6
    assert np.all(fr.error["speed_error_estimate"] > 0)
    rep = verify_store(store)
    assert rep.ok and rep.complete
    # the same run resumed from its complete store gives the stored bars back
    again = simulate([Cell(confinement=1.0), Cell()], Numerics(cycles=2.0, **SMALL),
                     store=store, device="cpu", resume=True)
    np.testing.assert_array_equal(again.error["speed_error_estimate"],
                                  fr.error["speed_error_estimate"])
    off = simulate([Cell(confinement=1.0)], Numerics(cycles=2.0, error_estimate="none",
                                                     **SMALL), device="cpu")
    assert np.isnan(off.error["speed_error_estimate"][0])
    np.testing.assert_array_equal(off["centroid_z"][0], fr["centroid_z"][0])


def test_auto_cycles_stop_when_settled_and_leave_a_complete_store(tmp_path):
    """cycles = "auto" runs whole cycles until every cell's displacement per cycle settles
    (here after 3 of at most 6); its frames are those of a fixed run of that many cycles."""
    import xarray as xr
    cells = [Cell(confinement=1.0), Cell(confinement=0.875)]
    store = str(tmp_path / "auto.zarr")
    fr = simulate(cells, Numerics(cycles="auto", max_cycles=6, **SMALL), store=store,
                  device="cpu")
    F = SMALL["steps_per_cycle"] // SMALL["output_every"]
    n_cycles = (fr.t.shape[1] - 1) // F
    assert 2 <= n_cycles < 6 and fr.t.shape[1] == n_cycles * F + 1
    assert fr.error["settled"].all()
    fixed = simulate(cells, Numerics(cycles=float(n_cycles), **SMALL), device="cpu")
    np.testing.assert_array_equal(fr["centroid_z"], fixed["centroid_z"])
    ds = xr.open_zarr(store)
    assert ds.t.shape == fr.t.shape and ds.settled.values.all()
    assert ds.steps_done.values.tolist() == [n_cycles * SMALL["steps_per_cycle"]] * 2
    rep = verify_store(store)
    assert rep.ok and rep.complete


def test_auto_cycles_capped(tmp_path):
    fr = simulate([Cell()], Numerics(cycles="auto", max_cycles=2, **SMALL), device="cpu")
    assert fr.t.shape[1] == 2 * 4 + 1


@pytest.mark.parametrize("text, field, allowed", [
    ('cycles = "auto"\nmax_cycles = 1', "numerics.max_cycles", "integer in [2, 10000]"),
    ('cycles = "forever"', "numerics.cycles", '"auto"'),
    ('error_estimate = "richardson"', "numerics.error_estimate", "('embedded', 'none')"),
])
def test_bad_numerics_are_named(text, field, allowed):
    with pytest.raises(ConfigError) as ei:
        load_config(f"[numerics]\n{text}\n[[cell]]\n")
    assert ei.value.field == field and allowed in str(ei.value), str(ei.value)


@pytest.fixture(scope="module")
def sweep_store(tmp_path_factory):
    from warp_metaboly import load_sweep, run_sweep
    spec = load_sweep(TINY_SWEEP_NUMERICS.replace("cycles = 1.0", "cycles = 2.0") + """
[sweep]
batch_size = 2
[grid]
confinement = [0.875, 1.0]
""")
    store = str(tmp_path_factory.mktemp("sweep") / "s.zarr")
    run_sweep(spec, store, device="cpu")
    return store


def test_sweep_store_holds_the_bars_and_the_figure_marks_them(sweep_store):
    from warp_metaboly.phase import _figure, over_target
    from warp_metaboly.sweep_store import load_points
    d = load_points(sweep_store)
    assert np.all(d["speed_error_estimate"] > 0) and d["settled"].dtype == bool
    assert d["attrs"]["error_estimate"]["coarse"]["n_el"] == 4
    # n_el 6: far from a 1 % error at either confinement; d = 0.875 barely crawls, so its
    # estimate is under the floor of what the figure marks (0.005 body lengths per cycle)
    assert over_target(d, floor=0.0).all()
    est_bl = d["speed_error_estimate"] * d["activation_period"] / d["body_length"]
    assert np.array_equal(over_target(d), est_bl > 0.005)
    assert over_target(d)[d["confinement"] == 1.0].all()
    labels = [t.get_text() for ax in _figure(sweep_store).axes if ax.get_legend()
              for t in ax.get_legend().get_texts()]
    assert any("speed error estimate > 1%" in t for t in labels), labels


def test_a_store_without_the_bars_opens_and_verifies(sweep_store, tmp_path):
    """A sweep store of an earlier version (no speed_coarse, speed_error_estimate, settled)
    verifies, loads and draws, with no point marked over the target."""
    import json
    import shutil
    from warp_metaboly.phase import _figure, over_target
    from warp_metaboly.store_layout import OPTIONAL_SUMMARIES
    from warp_metaboly.sweep_store import load_points
    old = str(tmp_path / "old.zarr")
    shutil.copytree(sweep_store, old)
    meta_path = os.path.join(old, "zarr.json")
    with open(meta_path, encoding="utf-8") as f:
        meta = json.load(f)
    for name in OPTIONAL_SUMMARIES:
        shutil.rmtree(os.path.join(old, name))
        meta["consolidated_metadata"]["metadata"].pop(name)
    with open(meta_path, "w", encoding="utf-8") as f:
        json.dump(meta, f)
    rep = verify_store(old)
    assert rep.ok and rep.complete, rep.problems
    d = load_points(old)
    assert "speed_error_estimate" not in d and not over_target(d).any()
    labels = [t.get_text() for ax in _figure(old).axes if ax.get_legend()
              for t in ax.get_legend().get_texts()]
    assert not any("error estimate" in t for t in labels), labels
