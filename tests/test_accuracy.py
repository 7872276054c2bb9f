"""numerics.speed_rtol: each cell's resolution from the measured table, cells of different
resolution in one run and one store."""
import dataclasses

import numpy as np
import pytest

from helpers import Killed, kill_at
from warp_metaboly import accuracy
from warp_metaboly.errors import ConfigError
from warp_metaboly.params import Cell, Numerics
from warp_metaboly.simulate import simulate


def test_the_packaged_table_chooses_finer_levels_for_tighter_targets_and_the_edge():
    tab = accuracy.table()
    assert tab.levels[0] == accuracy.Level(20, 100, 4)      # level 0: the package default
    assert np.all(np.diff(tab.confinement) > 0)
    base = Numerics()
    k = {}
    for rtol in (0.2, 0.05, 0.02, 0.01, 0.005):
        num = dataclasses.replace(base, speed_rtol=rtol)
        k[rtol] = [accuracy.choose(Cell(confinement=d), num).n_el for d in (1.0, 1.7)]
    n_el = np.array([k[r] for r in sorted(k, reverse=True)])
    assert np.all(np.diff(n_el, axis=0) >= 0)                # tighter: never coarser
    assert np.all(n_el[:, 1] >= n_el[:, 0])                  # the edge needs more than d = 1
    # at d = 1.7 the default level is far off (the table's measurement)
    assert accuracy.level_errors(1.7)[0] > 0.2


def test_each_time_scheme_chooses_from_its_own_table():
    """BDF2's table reaches 1 % at d = 1.75 at n_el 256 (256 → 512 changes it 0.14 %), where
    backward Euler's finest level is still 1.58 % from its own change and the run says so."""
    cell = Cell(confinement=1.75)
    euler = Numerics(speed_rtol=0.02)
    bdf2 = Numerics(speed_rtol=0.02, time_scheme="bdf2")
    assert accuracy.protocol(bdf2)["table"] == accuracy.TABLE_FILES["bdf2"]
    assert accuracy.protocol(euler)["table"] == accuracy.TABLE_FILES["euler"]
    assert accuracy.table("bdf2").protocol["time_scheme"] == "bdf2"
    assert accuracy.choose(cell, bdf2).n_el < accuracy.choose(cell, euler).n_el
    tight_euler, tight_bdf2 = (dataclasses.replace(m, speed_rtol=0.01) for m in (euler, bdf2))
    assert "d 1.75" in accuracy.notes([cell], tight_euler)
    assert accuracy.notes([cell], tight_bdf2) is None
    assert not np.array_equal(accuracy.table("bdf2").error, accuracy.table("euler").error,
                              equal_nan=True)


def test_a_coarse_level_that_meets_the_reference_by_chance_is_not_chosen():
    """A row's level error is the largest of its own and every finer level's: a coarse level
    whose speed happens to match the reference does not stand for a converged one."""
    tab = accuracy.Table(levels=(accuracy.Level(6, 20, 2), accuracy.Level(8, 40, 3),
                                 accuracy.Level(10, 80, 3), accuracy.Level(12, 160, 3)),
                         confinement=np.array([1.0]),
                         error=np.array([[0.5, 0.001, 0.03, np.nan]]), protocol={})
    np.testing.assert_array_equal(tab.row(0), [0.5, 0.03, 0.03, 0.03])


def test_choice_keeps_the_runs_own_resolution_as_a_floor_and_its_frames():
    num = Numerics(n_el=48, n_gauss=8, steps_per_cycle=150, output_every=3, speed_rtol=0.01)
    for cell in (Cell(confinement=1.0), Cell(confinement=1.8), Cell()):
        m = accuracy.choose(cell, num)
        lv_err = accuracy.level_errors(cell.wall_confinement if cell.has_wall else None)
        assert m.n_el >= 48 and m.n_gauss >= 8
        f = m.steps_per_cycle // num.steps_per_cycle
        assert m.steps_per_cycle == f * 150 and f & (f - 1) == 0       # a power of 2
        assert m.output_every == 3 * f                                  # the same frame times
        assert m.steps_per_cycle // m.output_every == 50
        assert np.isfinite(lv_err).any()
    assert accuracy.choose(Cell(), Numerics()) == Numerics()             # speed_rtol 0: as given


def test_between_rows_the_larger_error_is_taken():
    tab = accuracy.table()
    i = int(np.argmax(tab.confinement > 1.6))
    lo, hi = tab.confinement[i - 1], tab.confinement[i]
    e = accuracy.level_errors(0.5 * (lo + hi))
    np.testing.assert_array_equal(e, np.maximum(tab.row(i - 1), tab.row(i)))
    assert np.all(np.diff(tab.row(i)) <= 0)                               # non-increasing


def test_notes_name_confinements_the_table_cannot_bring_within_the_target():
    cells = [Cell(confinement=1.0), Cell(confinement=1.85)]
    note = accuracy.notes(cells, Numerics(speed_rtol=1e-4))
    assert note is not None and "d 1.85" in note and "finest level measured" in note
    assert accuracy.notes(cells, Numerics()) is None


@pytest.mark.parametrize("value", [-0.01, 5e-5, 0.6, "1%", float("nan")])
def test_bad_speed_rtol_is_refused_naming_the_field(value):
    with pytest.raises(ConfigError, match=r"numerics\.speed_rtol"):
        Numerics(speed_rtol=value).validate()


@pytest.fixture
def cheap_table(monkeypatch):
    """A two-level table cheap enough for the suite: d ≤ 1.0 needs level 1."""
    tab = accuracy.Table(levels=(accuracy.Level(6, 20, 2), accuracy.Level(8, 40, 3)),
                         confinement=np.array([0.9, 1.0, 1.2]),
                         error=np.array([[0.5, 0.01], [0.5, 0.01], [0.001, 0.0005]]),
                         protocol={"what": "test"})
    monkeypatch.setattr(accuracy, "table", lambda time_scheme="euler": tab)
    return tab


_NUM = Numerics(n_el=6, n_gauss=2, steps_per_cycle=20, cycles=1.0, output_every=2,
                squeeze_cycles=0.25, ramp_cycles=0.25, speed_rtol=0.05)
_CELLS = [Cell(confinement=1.0), Cell(confinement=1.3), Cell(confinement=0.95)]


def test_cells_of_different_resolution_run_side_by_side_as_if_alone(cheap_table, tmp_path):
    """Each cell of a speed_rtol run gives the numbers of a run of its group alone, bit for
    bit; the store holds every cell's resolution and error bar."""
    from warp_metaboly.store import read_store
    groups = accuracy.groups(_CELLS, _NUM)
    assert [idx for _, idx in groups] == [[0, 2], [1]]
    assert [m.n_el for m, _ in groups] == [8, 6]
    store = str(tmp_path / "mixed.zarr")
    fr = simulate(_CELLS, _NUM, store=store, device="cpu")
    for m, idx in groups:
        alone = simulate([_CELLS[i] for i in idx], dataclasses.replace(m, speed_rtol=0.0),
                         device="cpu")
        for name in ("centroid_z", "area"):
            np.testing.assert_array_equal(fr[name][idx], alone[name], err_msg=name)
        np.testing.assert_array_equal(fr.fields["rho"][idx], alone.fields["rho"])
        np.testing.assert_array_equal(fr.t[idx], alone.t)
        for name in ("speed", "speed_coarse", "speed_error_estimate"):
            np.testing.assert_array_equal(fr.error[name][idx], alone.error[name], err_msg=name)
    s = read_store(store)
    np.testing.assert_array_equal(s["n_el"], [8, 6, 8])
    np.testing.assert_array_equal(s["steps_per_cycle"], [40, 20, 40])
    np.testing.assert_array_equal(s["n_gauss"], [3, 2, 3])
    np.testing.assert_array_equal(s["steps_done"], [40, 20, 40])
    assert s["attrs"]["accuracy"]["speed_rtol"] == 0.05
    assert np.isnan(s["state"][1, -1, -1]) and np.isfinite(s["state"][0, -1, -1])


def test_a_killed_speed_rtol_run_resumes_to_the_uninterrupted_store(cheap_table, tmp_path):
    from warp_metaboly.store import last_complete_frame, read_store
    full = str(tmp_path / "full.zarr")
    simulate(_CELLS, _NUM, store=full, device="cpu")
    cut = str(tmp_path / "cut.zarr")
    with pytest.raises(Killed):
        simulate(_CELLS, _NUM, store=cut, device="cpu", on_progress=kill_at(70))
    j = last_complete_frame(cut)
    assert 0 <= j < read_store(full)["t"].shape[1] - 1
    simulate(_CELLS, _NUM, store=cut, device="cpu", resume=True)
    a, b = read_store(full), read_store(cut)
    for name in ("centroid_z", "rho", "status", "iterations", "state", "t", "n_el",
                 "speed_error_estimate"):
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert b["attrs"]["complete"] is True


def test_the_power_budget_is_refused_with_speed_rtol():
    with pytest.raises(ValueError, match="speed_rtol"):
        simulate([Cell(confinement=1.0)], _NUM, device="cpu", budget=True)


_SPEC = """description = "speed_rtol"
[numerics]
n_el = 6
n_gauss = 2
steps_per_cycle = 20
cycles = 1.0
output_every = 2
squeeze_cycles = 0.25
ramp_cycles = 0.25
speed_rtol = 0.05
[[cell]]
name = "tight"
confinement = 1.0
[[cell]]
name = "wide"
confinement = 1.3
"""


def test_run_plans_and_prints_each_cells_resolution(cheap_table, tmp_path, capsys):
    from warp_metaboly.cli import main
    cfg = tmp_path / "rtol.toml"
    cfg.write_text(_SPEC, encoding="utf-8")
    out = str(tmp_path / "rtol.zarr")
    assert main(["run", str(cfg), "--out", out, "--device", "cpu", "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert ("speed_rtol 0.05: 1 at n_el 6, T/20, 2 Gauss points; 1 at n_el 8, T/40, "
            "3 Gauss points") in text
    assert main(["run", str(cfg), "--out", out, "--device", "cpu"]) == 0
    printed = capsys.readouterr()
    assert "speed_rtol 0.05: 1 at n_el 6" in printed.err
    assert ("resolution: tight n_el 8, T/40, 3 Gauss points; wide n_el 6, T/20, 2 Gauss "
            "points") in printed.out


def test_a_sweep_stores_the_resolution_of_each_point(cheap_table, tmp_path, capsys):
    import tomllib
    import xarray as xr
    from warp_metaboly.cli import main
    from warp_metaboly.config import dump_toml
    doc = tomllib.loads(_SPEC.replace('[[cell]]\nname = "tight"\nconfinement = 1.0\n'
                                      '[[cell]]\nname = "wide"\nconfinement = 1.3\n',
                                      "[grid]\nconfinement = [0.95, 1.3, 1.0]\n"))
    spec_file = tmp_path / "sw.toml"
    spec_file.write_text(dump_toml(doc), encoding="utf-8")
    store = str(tmp_path / "sw.zarr")
    assert main(["sweep", str(spec_file), "--out", store, "--device", "cpu",
                 "--batch-size", "3"]) == 0
    assert "speed_rtol 0.05: 1 at n_el 6, T/20, 2 Gauss points; 2 at n_el 8" in \
        capsys.readouterr().err
    ds = xr.open_zarr(store)
    np.testing.assert_array_equal(ds["n_el_used"].values, [8, 6, 8])
    np.testing.assert_array_equal(ds["steps_per_cycle_used"].values, [40, 20, 40])
    np.testing.assert_array_equal(ds["n_gauss_used"].values, [3, 2, 3])
    # the same points alone at their resolution give the same speeds
    alone = simulate([Cell(confinement=0.95), Cell(confinement=1.0)],
                     dataclasses.replace(accuracy.choose(Cell(confinement=1.0), _NUM),
                                         speed_rtol=0.0), device="cpu")
    np.testing.assert_array_equal(ds["speed"].values[[0, 2]], alone.error["speed"])


@pytest.mark.parametrize("scheme, tag", [("euler", ""), ("bdf2", "_bdf2")])
def test_the_packaged_table_is_what_the_committed_stores_give(scheme, tag):
    """data/resolution_table*.json is benchmarks/resolution_table.py over the committed
    stores of its sweeps, not numbers typed in, one table per time scheme."""
    import os
    from helpers import load_benchmark
    from warp_metaboly.phase import ERROR_FLOOR
    rt = load_benchmark("resolution_table")
    here = os.path.join(os.path.dirname(__file__), os.pardir, "benchmarks", "results")
    stores = [os.path.join(here, f"{name}{tag}_cpu.zarr.tar.gz") for name in (
        "resolution_table", "resolution_table_tail", "edge_convergence")]
    meas, _, measured_scheme = rt.measurements(stores)
    assert measured_scheme == scheme
    conf, _, err = rt.errors(meas, ERROR_FLOOR)
    tab = accuracy.table(scheme)
    np.testing.assert_array_equal(tab.confinement, conf)
    np.testing.assert_array_equal(np.isnan(tab.error), np.isnan(err))
    np.testing.assert_allclose(tab.error[np.isfinite(err)], err[np.isfinite(err)], rtol=1e-12)
    assert [(lv.n_el, lv.steps_per_cycle, lv.n_gauss) for lv in tab.levels] == \
        [lv[:3] for lv in rt.LADDER]


def test_phase_figures_mark_points_against_the_stores_own_target():
    from warp_metaboly.error_estimate import SPEED_RTOL
    from warp_metaboly.phase import over_target, store_target
    assert store_target({"numerics": {"speed_rtol": 0.0}}) == SPEED_RTOL
    assert store_target({"numerics": {"speed_rtol": 0.05}}) == 0.05
    assert store_target({"numerics": {}, "numerics_blocks": [{"speed_rtol": 0.05},
                                                            {"speed_rtol": 0.02}]}) == 0.02
    d = {"status": np.zeros(2), "speed": np.array([1.0, 1.0]),
         "speed_error_estimate": np.array([0.03, 0.06]), "activation_period": np.ones(2),
         "body_length": np.ones(2)}
    np.testing.assert_array_equal(over_target(d, store_target({"numerics": {"speed_rtol": 0.05}})),
                                  [False, True])


def test_a_plan_too_large_to_expand_says_its_estimate_is_a_lower_bound(tmp_path):
    from warp_metaboly.sweep_plan import FULL_PLAN_POINTS, describe, outline
    n = FULL_PLAN_POINTS + 1
    doc = {"numerics": {"speed_rtol": 0.01},
           "grid": {"confinement": [0.6 + 1.4 * i / n for i in range(n)]}}
    text = describe(outline(doc), str(tmp_path / "big.zarr"), "cpu")
    assert "speed_rtol 0.01: the resolution is chosen per point" in text
    assert "(a lower bound)" in text
