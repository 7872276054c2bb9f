"""The per-cycle power budget closes to the backward-Euler error, first order in Δt."""
import numpy as np

from warp_metaboly.budget import TERMS, power_budget
from warp_metaboly.params import Cell, Numerics


def test_power_budget_closes_first_order_in_dt():
    """The closure falls about as Δt (n_el 10, d = 1.0 and free, 1 cycle); the motors
    dissipate nearly all the active work (at T/100: 1788 nN·µm per cycle, motors 1688,
    friction 0.019, plug 0.0016; closure 5.2 %, free cell 2.4 %; docs/status.md)."""
    out = {}
    for spc in (25, 50):
        out[spc] = power_budget([Cell(confinement=1.0), Cell()],
                                Numerics(n_el=10, steps_per_cycle=spc, cycles=1.0,
                                         output_every=spc // 5))
    b = out[50]
    assert np.all(b["work"] > 0)
    for t in TERMS:
        assert np.all(b[f"D_{t}"] >= 0), t                 # every dissipation is one
    assert b["D_friction"][0, 0] > 0 and b["D_fluid"][0, 0] > 0
    assert b["D_friction"][1, 0] == 0 and b["D_fluid"][1, 0] == 0   # no wall: none
    assert np.all(out[50]["closure"] < 0.12)
    # halving Δt roughly halves the error (first order), for both cells
    assert np.all(out[50]["closure"] < 0.7 * out[25]["closure"]), (out[25]["closure"],
                                                                    out[50]["closure"])


def test_simulate_with_budget_writes_it_into_the_store(tmp_path):
    from warp_metaboly.simulate import simulate
    from warp_metaboly.store import read_store
    num = Numerics(n_el=8, steps_per_cycle=25, cycles=1.0, output_every=5,
                   squeeze_cycles=0.2, ramp_cycles=0.2)
    store = str(tmp_path / "b.zarr")
    fr = simulate([Cell(confinement=1.0)], num, store=store, device="cpu", budget=True)
    d = read_store(store)
    assert d["budget_work"].shape == (1, 1) and d["var_attrs"]["budget_work"]["units"] == "nN*um"
    np.testing.assert_array_equal(d["budget_work"], fr.budget["work"])
    # the same numbers as the stand-alone analysis of the same run
    alone = power_budget([Cell(confinement=1.0)], num)
    np.testing.assert_allclose(fr.budget["closure"], alone["closure"], rtol=1e-12)
    assert 0 < fr.budget["closure"][0, 0] < 0.4     # first order in Δt: 0.33 at T/25
    import pytest
    with pytest.raises(ValueError, match="resume"):
        simulate([Cell()], num, store=store, device="cpu", budget=True, resume=True)
