"""[D8] The contact stiffness chosen per cell (warp_metaboly.contact): the auto rule keeps the
penetration within 2 %, explicit values win, and the store records what was used."""
import dataclasses
import math

import numpy as np
import pytest

from warp_metaboly import contact
from warp_metaboly.config import cell_config, load_config
from warp_metaboly.params import Cell, ConfigError, Numerics, WallProfile
from warp_metaboly.simulate import Simulation, simulate
from warp_metaboly.store import open_store

# the squeeze and the start of the crawl, at the stress matrix's resolution
SHORT = Numerics(n_el=12, squeeze_cycles=0.25, ramp_cycles=0.25, cycles=0.25, n_nodes=33,
                 steps_per_cycle=100, output_every=5, error_estimate="none")


def worst_penetration(cells, numerics=SHORT):
    sim = Simulation(cells, numerics, "cpu")
    worst = np.full(len(cells), -np.inf)

    def on_frame(j, obs, fields, status, iters):
        np.maximum(worst, obs["max_radius"], out=worst)
    sim.run(on_frame)
    r = np.array([c.capillary_radius for c in cells])
    return (worst - r) / r


def test_auto_rule_keeps_penetration_within_2_percent():
    auto = [Cell(confinement=0.6), Cell(confinement=0.875)]
    today = Cell(confinement=0.6, k_contact=contact.K0)     # the fixed default it replaces
    pen = worst_penetration(auto + [today])
    assert auto[0].contact == "auto" and auto[0].k_contact > 100.0
    assert auto[1].k_contact == contact.K0      # today's k where it already holds ≤ 2 %
    assert np.all(pen[:2] <= 0.02), pen
    assert pen[2] > 0.05, pen                   # the measurement sees what k₀ did at d = 0.6


def test_rule_is_continuous_monotone_and_keeps_k0_in_wide_tubes():
    d = np.linspace(0.59, 1.2, 611)
    k = np.array([contact.stiffness_for(x) for x in d])
    assert np.all(np.diff(k) <= 1e-12 * k[:-1])               # stiffer in narrower tubes
    assert np.max(np.abs(np.diff(np.log(k)))) < 0.06          # no jump between rows
    assert np.all(k[d >= 0.86] == contact.K0)
    assert contact.stiffness_for(None) == contact.K0
    assert Cell().k_contact == contact.K0                     # no wall
    # only k/δ³ enters the model: another δ gets the same stiffness C
    c1, c2 = Cell(confinement=0.7), Cell(confinement=0.7, delta=0.2)
    assert math.isclose(c2.k_contact / 0.2 ** 3, c1.k_contact / 0.1 ** 3, rel_tol=1e-12)


def test_narrowest_radius_of_taper_and_profile():
    tapered = Cell(confinement=0.8, taper=0.002)              # r(±a) = 3.6 ∓ 0.06 µm
    assert math.isclose(contact.narrowest_confinement(tapered), (3.6 - 0.06) / 4.5)
    assert tapered.k_contact > Cell(confinement=0.8).k_contact
    prof = WallProfile(z=(-100.0, 0.0, 20.0, 100.0), r=(4.5, 4.5, 3.15, 3.15))
    c = Cell(wall_profile=prof)
    r_min, _ = prof.min_radius(-c.a, c.a)
    assert math.isclose(contact.narrowest_confinement(c), r_min / c.b)
    assert math.isclose(c.k_contact, contact.stiffness_for(r_min / c.b))


def test_explicit_values_override():
    c = Cell(confinement=0.6, k_contact=2.0)
    assert (c.contact, c.k_contact) == ("fixed", 2.0)
    assert Cell(confinement=0.6, contact="fixed").k_contact == contact.K0
    auto = Cell(confinement=0.6)
    wider = dataclasses.replace(auto, confinement=0.875)      # an auto cell chooses again
    assert wider.k_contact == contact.K0
    cfg = load_config('[defaults]\nconfinement = 0.6\n[[cell]]\nk_contact = 3.0\n'
                      '[[cell]]\ndelta = 0.05\n[[cell]]\ncontact = "fixed"\n')
    assert [(x.contact, x.k_contact) for x in cfg.cells] == [
        ("fixed", 3.0), ("auto", auto.k_contact / 8), ("fixed", contact.K0)]
    with pytest.raises(ConfigError) as e:
        load_config('[[cell]]\nconfinement = 0.6\ncontact = "auto"\nk_contact = 3.0\n')
    assert e.value.field == "cell[0].k_contact" and "contact = \"fixed\"" in str(e.value)
    with pytest.raises(ConfigError) as e:
        load_config('[[cell]]\nconfinement = 0.6\ncontact = "soft"\n')
    assert e.value.field == "cell[0].contact" and "auto" in e.value.allowed


def test_store_records_the_values_used(tmp_path):
    cfg = load_config('[[cell]]\nname = "auto"\nconfinement = 0.6\n'
                      '[[cell]]\nname = "fixed"\nconfinement = 0.6\nk_contact = 5.0\n')
    tiny = Numerics(n_el=6, squeeze_cycles=0.05, ramp_cycles=0.05, cycles=0.1,
                    steps_per_cycle=20, output_every=2, error_estimate="none")
    store = str(tmp_path / "run.zarr")
    simulate(cfg.cells, tiny, names=cfg.names, store=store, device="cpu", config_raw=cfg.raw)
    attrs = dict(open_store(store).attrs)
    rec = [(c["contact"], c["k_contact"], c["delta"]) for c in attrs["config"]["cell"]]
    assert rec == [("auto", cfg.cells[0].k_contact, 0.1), ("fixed", 5.0, 0.1)]
    assert rec[0][1] > 100.0
    # the record reads back as the cells that ran
    assert [cell_config(attrs, i)[0] for i in range(2)] == cfg.cells


def test_sweep_records_the_chosen_k_per_point():
    from warp_metaboly.config import parse_toml
    from warp_metaboly.sweep import point_coords, sweep_from_dict
    spec = sweep_from_dict(parse_toml('[grid]\nconfinement = [0.6, 0.8, 1.0]\n', "spec"))
    k, units, _ = point_coords(spec)["k_contact"]
    assert units == "nN/um"
    assert list(k) == [contact.stiffness_for(d) for d in (0.6, 0.8, 1.0)]
    assert k[0] > k[1] > k[2] == contact.K0
