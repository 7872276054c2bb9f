"""warp_metaboly.gait, figures and cli_plot on a tiny two-cell simulation (CPU)."""
import math
import os
import warnings

import numpy as np
import pytest
import xarray as xr
import zarr

from warp_metaboly import cli_plot, figures, gait
from warp_metaboly.params import Cell, Numerics
from warp_metaboly.store import read_store

NUM = Numerics(n_el=6, steps_per_cycle=20, cycles=2, output_every=2, squeeze_cycles=0.25,
               ramp_cycles=0.25)
F = NUM.steps_per_cycle // NUM.output_every   # 10 frames per cycle


@pytest.fixture(scope="module")
def store(tmp_path_factory, device):
    from warp_metaboly.simulate import simulate
    path = str(tmp_path_factory.mktemp("gait") / "tiny.zarr")
    simulate([Cell(confinement=1.0), Cell()], NUM, store=path, device=device)
    return path


@pytest.fixture(scope="module")
def analyzed(store):
    before = read_store(store)
    res = gait.analyze(store, write=True)
    return before, res


# --- array-level ------------------------------------------------------------------------

def _periodic_shapes(n_cycles=4, F=8, n_nodes=11, decay=0.1, drift=3.0):
    """A shape that converges geometrically onto a periodic one, translating by ``drift``
    per cycle; error of cycle k ∝ decay**k."""
    u = np.linspace(0, 1, n_nodes)
    nt = n_cycles * F + 1
    tt = np.arange(nt) / F                       # in cycles
    amp = decay ** tt                            # transient amplitude
    rho = (np.sin(np.pi * u)[None, :] * (1 + 0.2 * np.sin(2 * np.pi * tt)[:, None])
           + amp[:, None] * np.sin(2 * np.pi * u)[None, :])
    z = (10 * (u - 0.5))[None, :] + drift * tt[:, None] + 0.5 * np.sin(2 * np.pi * tt)[:, None]
    centroid = z.mean(axis=1)
    return rho, z, centroid, F


def test_shape_errors_and_cycles_to_limit_synthetic():
    rho, z, zc, Fs = _periodic_shapes(decay=0.1)
    L = np.ptp(z[0])
    err = gait.shape_errors(rho, z, zc, Fs)
    # cycle k: max |Δρ| = (0.1^k − 0.1^(k+1)) · max over the grid of |sin 2πu|; z − centroid is constant
    s = np.max(np.abs(np.sin(2 * np.pi * np.linspace(0, 1, 11))))
    expect = (0.1 ** np.arange(4) - 0.1 ** np.arange(1, 5)) * s / L
    np.testing.assert_allclose(err, expect, rtol=1e-12)
    # tolerance between cycle 1 and 2 errors → 2
    tol = 0.5 * (expect[1] + expect[2])
    assert gait.cycles_to_limit(rho, z, zc, Fs, tol=tol) == 2.0
    assert gait.cycles_to_limit(rho, z, zc, Fs, tol=1.0) == 0.0
    assert math.isnan(gait.cycles_to_limit(rho, z, zc, Fs, tol=1e-12))
    # exactly periodic (decay 0 after t = 0 … use decay → amplitude 0): limit at cycle 0
    rho_p, z_p, zc_p, _ = _periodic_shapes(decay=0.0)
    rho_p[0] = rho_p[Fs]                          # 0**0 = 1 at t = 0 only: remove it
    assert gait.cycles_to_limit(rho_p, z_p, zc_p, Fs, tol=1e-12) == 0.0
    # the drift is a translation: it does not count as a shape change
    v = gait.cycle_speeds(np.arange(z.shape[0]) * 0.5, zc, Fs)
    np.testing.assert_allclose(v, 3.0 / (Fs * 0.5), rtol=1e-12)


def test_wall_sliding_synthetic():
    t = np.arange(5) * 0.5
    z = np.tile(np.linspace(0, 4, 5), (5, 1)) + 0.3 * t[:, None]   # uniform 0.3 µm/s
    rho = np.array([0.0, 1.0, 2.0, 1.0, 0.0])[None, :].repeat(5, axis=0)
    v, frac = gait.wall_sliding(t, rho, z, radius=2.0)
    assert v == pytest.approx(0.3) and frac == pytest.approx(1 / 5)
    v, frac = gait.wall_sliding(t, rho, z, radius=5.0)
    assert math.isnan(v) and frac == 0.0
    assert math.isnan(gait.wall_sliding(t, rho, z, radius=float("nan"))[0])


# --- store level ------------------------------------------------------------------------

def test_speed_matches_independent_centroid(analyzed):
    before, res = analyzed
    t, zc = before["t"], before["centroid_z"]
    assert t.shape == (2, 2 * F + 1)
    np.testing.assert_array_equal(res["frames_per_cycle"], [F, F])
    for c in range(2):
        for k in range(2):
            a, b = k * F, (k + 1) * F
            assert t[c, b] - t[c, a] == pytest.approx(before["period"][c], rel=1e-9)
            v = (zc[c, b] - zc[c, a]) / (t[c, b] - t[c, a])
            assert res["speed"][c, k] == pytest.approx(v, rel=1e-12, abs=1e-15)
        assert res["speed_last"][c] == res["speed"][c, -1]
        L = np.mean([np.ptp(before["z"][c, j]) for j in range(F, 2 * F)])   # last cycle
        assert res["body_length"][c] == pytest.approx(L, rel=1e-12)
        assert res["body_lengths_per_cycle"][c] == pytest.approx(
            (zc[c, 2 * F] - zc[c, F]) / L, rel=1e-12)


def test_mean_body_length_synthetic():
    z = np.array([[0.0, 2.0], [0.0, 4.0], [1.0, 4.0], [0.0, 6.0], [0.0, 9.0]])  # lengths 2 4 3 6 9
    assert gait.mean_body_length(z, 2) == pytest.approx(4.5)    # last whole cycle: frames 2, 3
    assert gait.mean_body_length(z, 4) == pytest.approx(3.75)    # frames 0 … 3
    assert gait.mean_body_length(z, 5) == pytest.approx(4.8)    # no whole cycle: every frame


def test_body_lengths_per_cycle_do_not_depend_on_the_start_phase(device):
    """One limit cycle entered at two phases of the pattern: the same speed, the same body
    length and the same body lengths per cycle, although the cells' lengths at t = 0 (the
    old body length) differ by more than 10 %."""
    from warp_metaboly.params import Activation
    from warp_metaboly.simulate import simulate
    # 6 cycles: the phase-0 cell settles by cycle 5 (a one-cycle excursion of 0.4 % in
    # cycle 4), the phase-0.5 cell by cycle 3; both to 0.546710 µm/s
    num = Numerics(n_el=8, steps_per_cycle=20, cycles=6, output_every=2,
                   squeeze_cycles=0.25, ramp_cycles=0.5)
    cells = [Cell(confinement=1.0, activation=Activation(phase=p)) for p in (0.0, 0.5)]
    fr = simulate(cells, num, device=device)
    res = gait.measure(gait.frames_dict(fr, cells))
    z0 = [np.ptp(fr.fields["z"][c, 0]) for c in range(2)]
    assert abs(z0[1] - z0[0]) > 0.1 * z0[0]
    assert res["speed_last"][1] == pytest.approx(res["speed_last"][0], rel=1e-3)
    assert res["body_length"][1] == pytest.approx(res["body_length"][0], rel=1e-3)
    assert res["body_lengths_per_cycle"][1] == pytest.approx(
        res["body_lengths_per_cycle"][0], rel=2e-3)


def test_direction_and_validity(analyzed):
    before, res = analyzed
    v = res["speed_last"]
    expect = np.where(np.abs(v) < gait.SPEED_ZERO, 0.0, np.sign(v))
    np.testing.assert_array_equal(res["direction"], expect)
    assert res["gait_valid"].all()
    assert np.all(np.isin(before["status"], gait.OK_STATUS))
    # the free cell: no wall contact at all
    assert math.isnan(res["wall_sliding_velocity"][1])
    assert res["contact_length_mean"][1] == 0.0
    for q in ("volume_variation", "area_variation"):
        assert np.all(np.isfinite(res[q])) and np.all(res[q] >= 0)


def test_failed_cell_is_masked(store, tmp_path):
    d = dict(read_store(store))
    d["status"] = d["status"].copy()
    worst = max(2, int(d["status"][0].max()))    # the fixture's own frames may be recovered (5)
    d["status"][0, 3] = 2                        # max_iter in one frame of cell 0
    m = gait.measure(d)
    assert list(m["gait_valid"]) == [False, True]
    assert m["worst_status"][0] == worst
    # analyze masks it: fake it through a copy of the store
    import shutil
    p = str(tmp_path / "copy.zarr")
    shutil.copytree(store, p)
    zarr.open_group(p, mode="r+", use_consolidated=False)["status"][0, 3] = 2
    res = gait.analyze(p, write=False)
    assert not res["gait_valid"][0] and res["gait_valid"][1]
    assert math.isnan(res["speed_last"][0]) and np.all(np.isnan(res["speed"][0]))
    assert math.isnan(res["direction"][0]) and np.isfinite(res["speed_last"][1])


def test_written_variables_xarray(store, analyzed):
    _, res = analyzed
    with warnings.catch_warnings():
        warnings.simplefilter("error")            # consolidated: no warning
        ds = xr.open_zarr(store)
    assert ds.attrs["complete"] is True
    for name, (units, long_name) in gait.SUMMARY_META.items():
        assert ds[name].dims == ("cell",), name
        assert ds[name].attrs["long_name"] == long_name
        if units:
            assert ds[name].attrs["units"] == units
    assert ds.speed.dims == ("cell", "cycle") and ds.speed.attrs["units"] == "um/s"
    assert ds.shape_error.dims == ("cell", "cycle")
    np.testing.assert_allclose(ds.speed.values, res["speed"])
    np.testing.assert_array_equal(ds.cycle.values, [0, 1])
    assert ds.speed_last.attrs["units"] == "um/s"
    assert ds.gait_valid.dtype == bool and bool(ds.gait_valid.all())
    assert "confinement" in ds.speed.coords
    np.testing.assert_allclose(ds.speed_last.values, res["speed_last"])
    # the original data is untouched
    assert ds.centroid_z.shape == (2, 2 * F + 1)


# --- figures and CLI --------------------------------------------------------------------

PNG = b"\x89PNG\r\n\x1a\n"


def _is(path, magic):
    assert os.path.getsize(path) > 1000, path
    with open(path, "rb") as fh:
        return fh.read(len(magic)) == magic


def test_figures(store, tmp_path):
    d = figures.load(store)
    for c in range(2):
        assert _is(figures.kymograph(d, tmp_path / f"k{c}.png", c), PNG)
        assert _is(figures.activation_map(d, tmp_path / f"a{c}.png", c), PNG)
    assert _is(figures.speed_vs_confinement(d, tmp_path / "s.png"), PNG)
    gif = figures.animation(d, tmp_path / "a.gif", 0)
    assert _is(gif, b"GIF8")
    from PIL import Image
    with Image.open(gif) as im:
        assert im.n_frames == 2 * F + 1
    with pytest.raises(IndexError):
        figures.kymograph(d, tmp_path / "x.png", 5)


def test_rho_on_z_grid():
    z = np.array([0.0, 1.0, 2.0, 1.5])            # folds back: outer value wins
    rho = np.array([0.0, 1.0, 0.5, 2.0])
    out = figures.rho_on_z_grid(rho, z, np.array([-1.0, 0.5, 1.75, 3.0]))
    assert math.isnan(out[0]) and math.isnan(out[3])
    assert out[1] == pytest.approx(0.5) and out[2] == pytest.approx(1.25)


def test_cli_plot(store, tmp_path, capsys):
    out = tmp_path / "figs"
    assert cli_plot.main([store, "--out", str(out), "--cell", "0"]) == 0
    printed = capsys.readouterr().out.split()
    names = sorted(os.listdir(out))
    assert len(names) == 5 and len(printed) == 5
    for p in printed:
        assert os.path.getsize(p) > 1000
    assert cli_plot.main([store, "--out", str(out / "k"), "--kind", "kymograph"]) == 0
    assert len(os.listdir(out / "k")) == 2          # both cells without --cell


def test_cli_plot_errors(tmp_path, capsys):
    assert cli_plot.main([str(tmp_path / "missing.zarr"), "--out", str(tmp_path)]) == 3
    assert "no store" in capsys.readouterr().err


def test_cli_plot_bad_cell(store, tmp_path, capsys):
    assert cli_plot.main([store, "--out", str(tmp_path), "--cell", "7"]) == 2
    assert "--cell 7" in capsys.readouterr().err


def test_a_tapered_capillary_run_end_to_end(tmp_path):
    """r(z) = r0 + τz: run → store → gait (contact against r(z) at the nodes) → every figure."""
    from warp_metaboly.cli import main
    from warp_metaboly.gait import analyze
    cfg = tmp_path / "taper.toml"
    cfg.write_text("[numerics]\nn_el = 8\nsteps_per_cycle = 40\ncycles = 1.0\n"
                   "squeeze_cycles = 0.25\nramp_cycles = 0.25\n"
                   "[defaults]\nconfinement = 1.0\n[grid]\ntaper = [-2e-4, 2e-4]\n")
    store = str(tmp_path / "t.zarr")
    assert main(["run", str(cfg), "--out", store, "--device", "cpu"]) == 0
    g = analyze(store)
    assert np.all(g["gait_valid"]) and np.all(g["contact_fraction"] > 0)
    assert g["speed_last"][1] > g["speed_last"][0]          # the drift towards the wide end
    out = tmp_path / "figs"
    assert main(["plot", store, "--out", str(out)]) == 0
    assert len(list(out.glob("*.png"))) >= 5 and len(list(out.glob("*.gif"))) == 2


def test_a_cell_with_broken_frame_times_is_invalid_not_fatal(store):
    """A cell whose frame times do not increase gets gait_valid False and a warning; the
    other cells of the store are measured as before (a sweep batch is not lost)."""
    d = dict(read_store(store))
    good = gait.measure(d)
    t = np.array(d["t"], dtype=float)
    t[1, 5] = t[1, 4]
    d["t"] = t
    with pytest.warns(UserWarning, match="cell 1: need at least two increasing frame times"):
        m = gait.measure(d)
    assert not m["gait_valid"][1]
    assert m["gait_valid"][0] == good["gait_valid"][0]
    np.testing.assert_array_equal(m["speed"][0], good["speed"][0])
