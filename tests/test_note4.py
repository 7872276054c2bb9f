"""Simulated gaits measured as SI Note 4's idealized power phase (θ*, c, ξ → Eq. 41)."""
import math

import numpy as np

from warp_metaboly.note4 import measure_note4, note4_table
from warp_metaboly.params import Cell, Numerics
from warp_metaboly.simulate import simulate


def test_note4_quantities_of_a_crawling_cell(tmp_path):
    store = str(tmp_path / "n4.zarr")
    num = Numerics(n_el=10, steps_per_cycle=50, cycles=2.0, output_every=5)
    simulate([Cell(confinement=1.0), Cell()], num, store=store, device="cpu")
    m = measure_note4(store)
    # the confined cell: the bulge runs backwards in the frame of the tip (c < 0), the cell
    # forwards; Note 4's speed from the measured θ*, c, ξ has the simulated sign and order
    assert m["contact_frames"][0] >= 3
    assert m["c"][0] < 0 and m["v_sim"][0] > 0
    assert 0 < m["theta_star"][0] < math.pi / 2 and m["xi"][0] > 0
    assert m["v_note4"][0] > 0
    # the ratio is a finding, not a test (docs/status.md: 0.49 at d = 1.0, n_el 20)
    # unconfined: nothing to compare
    assert all(math.isnan(m[k][1]) for k in ("c", "theta_star", "v_note4"))
    table = note4_table(store)
    assert table.count("\n") == 2 and "cell0" in table


def test_gait_analysis_writes_the_note4_quantities(tmp_path):
    from warp_metaboly.gait import analyze
    from warp_metaboly.store import read_store
    store = str(tmp_path / "g.zarr")
    num = Numerics(n_el=12, steps_per_cycle=40, cycles=1.0, output_every=4,
                   squeeze_cycles=0.25, ramp_cycles=0.25)
    simulate([Cell(confinement=1.0), Cell()], num, store=store, device="cpu")
    g = analyze(store)
    d = read_store(store)
    for k, unit in (("theta_star", "rad"), ("bulge_speed", "um/s"), ("xi", "1")):
        assert d["var_attrs"][k]["units"] == unit
        np.testing.assert_array_equal(d[k], g[k])
    assert g["bulge_speed"][0] < 0 and np.isnan(g["xi"][1])
