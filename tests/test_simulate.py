"""The time loop, the demo, the store written by a run, and the CLI."""
import dataclasses
import os

import numpy as np
import pytest

from helpers import kill_and_resume
from warp_metaboly.cli import main
from warp_metaboly.config import demo_config
from warp_metaboly.params import Numerics
from warp_metaboly.simulate import simulate
from warp_metaboly.solver import CONVERGED

xr = pytest.importorskip("xarray")


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """The embedded default, exactly as `warp-metaboly demo` runs it."""
    out = tmp_path_factory.mktemp("demo")
    cfg = demo_config()
    store = str(out / "demo.zarr")
    fr = simulate(cfg.cells, cfg.numerics, names=cfg.names, store=store, device="cpu",
                  config_raw=cfg.raw)
    return cfg, fr, store


def test_demo_converges_and_conserves_volume(demo):
    cfg, fr, _ = demo
    assert np.all(fr.status == CONVERGED)
    V = fr["volume"]
    assert np.all((V.max(1) - V.min(1)) / V[:, :1].ravel() < 0.01)


def test_demo_penetration_below_two_percent(demo):
    cfg, fr, _ = demo
    r = np.array([c.capillary_radius for c in cfg.cells])
    confined = np.isfinite(r)
    assert np.all(fr["max_radius"][confined].max(1) < 1.02 * r[confined])


def test_demo_axial_force_balance(demo):
    """|friction + hydraulic| within solver tolerance of the larger, at every output time
    where the plug exists; the remainder is the documented gauge drag [D6]."""
    cfg, fr, _ = demo
    ff, fh = fr["friction_force"], fr["hydraulic_force"]
    big = np.maximum(np.abs(ff), np.abs(fh))
    plug = np.abs(fr["flow_rate"]) > 0
    assert plug[:2].mean() > 0.8      # the two narrowest tubes are plugged nearly throughout
    # where the forces are above the gauge drag's own scale, c_g·v ≈ 1e-9 nN (at a contact's
    # first touch both are ~1e-9 nN and the gauge drag is the balance: n_el 20, d = 1.375)
    held = plug & (big > 1e-6)
    assert held[:2].mean() > 0.8
    rel = np.abs(ff + fh)[held] / big[held]
    assert np.all(rel < 1e-3), rel.max()


def test_demo_unconfined_cell_is_pinned(demo):
    """[D6] The free cell's control-point mean never moves; its centroid only oscillates
    with its shape (no drift beyond the shape's own excursion)."""
    cfg, fr, _ = demo
    free = [i for i, c in enumerate(cfg.cells) if c.confinement is None]
    assert free
    for i in free:
        z = fr["z"][i]
        zc = fr["centroid_z"][i]
        assert np.all(np.isfinite(zc))
        assert np.ptp(zc) < 0.5 * np.ptp(z[-1])


def test_store_is_xarray_readable(demo):
    cfg, fr, store = demo
    ds = xr.open_zarr(store)
    assert ds.rho.dims == ("cell", "time", "node")
    assert ds.centroid_z.dims == ("cell", "time")
    assert ds.centroid_z.attrs["units"] == "um"
    assert ds.sizes["cell"] == cfg.n_cells
    assert "confinement" in ds.coords and np.isnan(ds.confinement.values[-1])
    assert ds.attrs["complete"] is True and ds.attrs["precision"] == "f64"
    assert ds.attrs["config"]["numerics"]["n_el"] == cfg.numerics.n_el
    assert "warp_version" in ds.attrs and "preparation" in ds.attrs
    np.testing.assert_array_equal(ds.centroid_z.values, fr["centroid_z"])


TOML = """
[numerics]
n_el = 6
steps_per_cycle = 20
cycles = 0.5
output_every = 5
squeeze_cycles = 0.25
ramp_cycles = 0.25

[[cell]]
name = "tube"
confinement = 1.0

[[cell]]
name = "free"
"""


def test_cli_run_writes_a_store(tmp_path, capsys):
    cfg = tmp_path / "run.toml"
    cfg.write_text(TOML)
    out = tmp_path / "run.zarr"
    assert main(["run", str(cfg), "--out", str(out), "--device", "cpu"]) == 0
    ds = xr.open_zarr(out)
    assert ds.sizes["time"] == 3 and list(ds.name.values) == ["tube", "free"]
    assert "store:" in capsys.readouterr().out
    # an existing store is refused and left untouched
    before = sorted(os.listdir(out))
    assert main(["run", str(cfg), "--out", str(out), "--device", "cpu"]) == 2
    assert sorted(os.listdir(out)) == before


@pytest.mark.parametrize("bad, field", [
    ("[[cell]]\nconfinement = -1.0\n", "confinement"),
    ("[[cell]]\ncolour = 3\n", "colour"),
    ("[numerics]\nn_el = 2\n[[cell]]\n", "n_el"),
    ("[[cell]]\n[cell.activation]\nperiod = \"long\"\n", "period"),
])
def test_cli_rejects_bad_config_before_writing(tmp_path, capsys, bad, field):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(bad)
    out = tmp_path / "bad.zarr"
    assert main(["run", str(cfg), "--out", str(out), "--device", "cpu"]) == 2
    assert field in capsys.readouterr().err
    assert not out.exists()


def test_simulate_validates_before_compute(tmp_path):
    from warp_metaboly.params import Cell, ConfigError
    with pytest.raises(ConfigError, match="Y"):
        simulate([Cell(Y=-1.0)], Numerics(), store=str(tmp_path / "x.zarr"))
    assert not (tmp_path / "x.zarr").exists()


def test_killed_run_resumes_bit_identical(tmp_path):
    """A run interrupted mid-way and resumed gives exactly the uninterrupted numbers, and
    a store of another config is refused untouched."""
    from warp_metaboly.params import Cell
    from warp_metaboly.simulate import ResumeError
    cells = [Cell(confinement=1.0), Cell()]
    num = Numerics(n_el=6, steps_per_cycle=20, cycles=1.0, output_every=2,
                   squeeze_cycles=0.25, ramp_cycles=0.25)
    store = str(tmp_path / "cut.zarr")
    full, res, _, b = kill_and_resume(tmp_path, cells, num, 22, (
        "centroid_z", "rho", "gamma", "status", "iterations", "state", "t"))
    np.testing.assert_array_equal(res["centroid_z"], full["centroid_z"])
    assert b["attrs"]["complete"] is True
    before = sorted(os.listdir(store))
    with pytest.raises(ResumeError, match="config"):
        simulate([Cell(confinement=0.9), Cell()], num, store=store, device="cpu", resume=True)
    assert sorted(os.listdir(store)) == before


def test_reciprocal_pattern_barely_moves():
    """SI Note 6: a Peranema-like standing (reciprocal) bulge gives a net speed far below the
    Euglena-like travelling one in the same tube (measured at the demo's resolution: 0.04
    against 10.8 µm per cycle at d = 1.0)."""
    from warp_metaboly.params import Activation, Cell
    cells = [Cell(confinement=1.0), Cell(confinement=1.0, activation=Activation(kind="peranema"))]
    num = Numerics(n_el=10, steps_per_cycle=50, cycles=2.0, output_every=5)
    fr = simulate(cells, num, device="cpu")
    F = num.steps_per_cycle // num.output_every
    last = fr["centroid_z"][:, 2 * F] - fr["centroid_z"][:, F]
    assert np.all(np.isin(fr.status, (CONVERGED, 5)))      # converged or recovered
    assert last[0] > 1.0                                   # the travelling bulge crawls
    assert abs(last[1]) < 0.05 * abs(last[0]), last


def test_two_writers_of_one_store_are_refused(tmp_path):
    """A second process (here: a second writer) on a store being written is refused with
    the owner named, and the first run completes unaffected."""
    from warp_metaboly.params import Cell
    from warp_metaboly.store import StoreLockedError, read_store
    num = Numerics(n_el=6, steps_per_cycle=10, cycles=0.4, output_every=2,
                   squeeze_cycles=0.0, ramp_cycles=0.0)
    store = str(tmp_path / "s.zarr")
    seen = []

    def second_writer(done, total):
        if done == 2 and not seen:
            with pytest.raises(StoreLockedError, match="being written by pid"):
                simulate([Cell()], num, store=store, device="cpu", resume=True)
            seen.append(True)
    simulate([Cell()], num, store=store, device="cpu", on_progress=second_writer)
    assert seen and read_store(store)["attrs"]["complete"] is True
    assert not os.path.exists(store + ".lock")


def test_rest_shape_does_not_depend_on_the_run_time_step():
    """[D10] The rest-shape relaxation uses Δt = T/100 whatever the run's Δt: runs at T/20
    and T/100 start from the same rest cell, and the T/20 run (n_el = 12, which failed every
    step when the relaxation used the run's Δt) steps from it."""
    from warp_metaboly.params import Cell
    from warp_metaboly.simulate import Simulation
    from warp_metaboly.solver import CONVERGED
    sims = {}
    for spc in (20, 100):
        num = Numerics(n_el=12, steps_per_cycle=spc, cycles=0.2, output_every=1, squeeze_cycles=0.0,
                       ramp_cycles=0.0, substeps=0)
        sims[spc] = Simulation([Cell()], num, device="cpu")
        sims[spc].relax_rest_shape()
    a, b = sims[20].batch.state(), sims[100].batch.state()
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-8)
    np.testing.assert_allclose(sims[20].rest_volume, sims[100].rest_volume, rtol=1e-12)
    s = sims[20]
    for k in range(3):
        s.solver.step(k)
        assert s.solver.status.numpy()[0] == CONVERGED, k


def test_rest_shape_steps_converge_and_do_not_depend_on_K():
    """[D10] The relaxation runs with K = 0 in the functional and in the Newton model's
    rank-one volume term: every step converges, and the rest cell (hence V̄) is the same
    whatever the cell's K (it was 783 µm³ at K = 1000 against 2105 at K = 10 when the
    rank-one term kept K)."""
    from warp_metaboly.params import Cell
    from warp_metaboly.simulate import Simulation
    from warp_metaboly.solver import CONVERGED, RECOVERED
    out = {}
    for K in (10.0, 1000.0):
        num = Numerics(n_el=8, steps_per_cycle=20, cycles=0.2, output_every=1,
                       squeeze_cycles=0.0, ramp_cycles=0.0)
        sim = Simulation([Cell(K=K)], num, device="cpu")
        codes = []
        step = sim.solver.step

        def spy(k, max_iter=None):
            step(k, max_iter)
            codes.append(int(sim.solver.status.numpy()[0]))
        sim.solver.step = spy
        sim.relax_rest_shape()
        sim.solver.step = step
        assert codes == [CONVERGED] * 20, codes
        out[K] = (sim.batch.state(), sim.rest_volume)
        sim.solver.step(0)       # Newton steps from it (at T/20, the activation switched on
        # at full strength at once, by sub-steps if need be)
        assert sim.solver.status.numpy()[0] in (CONVERGED, RECOVERED)
    np.testing.assert_allclose(out[10.0][1], out[1000.0][1], rtol=1e-10)
    np.testing.assert_allclose(out[10.0][0], out[1000.0][0], rtol=0, atol=1e-9)


def test_distigma_like_pattern_has_two_bulges_in_flight_and_crawls():
    """SI Note 6: a Distigma-like variant (ours: bulges Λ/2 apart, each crossing the cell in
    T) — two bulges at once, a pattern of period T/2 — is non-reciprocal and crawls forward,
    in the Euglena-like direction (slower: the volume compensation shares the shear between
    two bulges)."""
    from warp_metaboly.activation import bulge
    from warp_metaboly.params import Activation, Cell
    act = Activation(kind="distigma")
    sig = np.linspace(0.0, 1.0, 401)
    for frac in (0.25, 0.3, 0.4):       # both bulges away from the poles (sin πσ envelope)
        t = frac * act.period
        B, Bt = bulge(sig, t, act)
        peaks = np.nonzero((B[1:-1] > B[:-2]) & (B[1:-1] > B[2:]) & (B[1:-1] > 0.3 * B.max()))[0]
        assert len(peaks) == 2, (t, peaks)
        np.testing.assert_allclose(bulge(sig, t + act.period / 2, act)[0], B, atol=1e-12)
        h = 1e-6
        np.testing.assert_allclose(Bt, (bulge(sig, t + h, act)[0] - bulge(sig, t - h, act)[0])
                                   / (2 * h), atol=1e-5)
    cells = [Cell(confinement=1.0), Cell(confinement=1.0, activation=act)]
    num = Numerics(n_el=10, steps_per_cycle=50, cycles=2.0, output_every=5)
    fr = simulate(cells, num, device="cpu")
    F = num.steps_per_cycle // num.output_every
    last = fr["centroid_z"][:, 2 * F] - fr["centroid_z"][:, F]
    assert np.all(np.isin(fr.status, (CONVERGED, 5)))
    # measured (n_el 10, T/50, d = 1.0): 1.57 against 9.49 µm per cycle for the Euglena-like
    assert last[1] > 1.0 and last[0] > 1.0, last


def test_reversing_the_pattern_reverses_the_crawl():
    """direction = −1 crawls the other way at the same speed to resolution (the difference
    is discretization error: 4.5 % at n_el 10, T/50, falling to 0.87 % at n_el 64, T/400,
    docs/status.md)."""
    from warp_metaboly.gait import cycle_speeds
    from warp_metaboly.params import Activation, Cell
    num = Numerics(n_el=10, steps_per_cycle=50, cycles=2.0, output_every=5)
    cells = [Cell(confinement=1.0, activation=Activation(direction=s)) for s in (1, -1)]
    fr = simulate(cells, num, device="cpu")
    v = [cycle_speeds(fr.t[c], fr["centroid_z"][c], 10)[-1] for c in range(2)]
    assert v[0] > 0.1 and v[1] < -0.1
    assert abs(v[0] + v[1]) <= 0.06 * abs(v[0]), v


def test_float32_runs_start_from_the_float64_rest_cell():
    """[D10] The rest shape is relaxed in float64 whatever the run's precision, and cast."""
    from warp_metaboly.params import Cell
    from warp_metaboly.simulate import Simulation
    num = Numerics(n_el=8, steps_per_cycle=20, cycles=0.2, output_every=1,
                   squeeze_cycles=0.0, ramp_cycles=0.0)
    s64 = Simulation([Cell(), Cell(D=50.0)], num, device="cpu")
    s32 = Simulation([Cell(), Cell(D=50.0)], dataclasses.replace(num, precision="f32"),
                     device="cpu")
    s64.relax_rest_shape()
    s32.relax_rest_shape()
    np.testing.assert_array_equal(s32.rest_volume, s64.rest_volume)
    np.testing.assert_array_equal(s32.batch.state(),
                                  s64.batch.state().astype(np.float32).astype(np.float64))


def test_sigkill_during_run_then_resume_gives_the_uninterrupted_store(tmp_path):
    """A real SIGKILL of `warp-metaboly run` partway; `--resume` completes the store to the
    numbers of an uninterrupted run (stale lock taken over)."""
    import signal
    import subprocess
    import sys
    import time
    import zarr
    from warp_metaboly.store import read_store
    cfg = tmp_path / "k.toml"
    cfg.write_text("[numerics]\nn_el = 8\nsteps_per_cycle = 40\ncycles = 2.0\noutput_every = 2\n"
                   "squeeze_cycles = 0.25\nramp_cycles = 0.25\n"
                   "[[cell]]\nconfinement = 1.0\n[[cell]]\nconfinement = 0.875\n")
    full, cut = str(tmp_path / "full.zarr"), str(tmp_path / "cut.zarr")
    assert main(["run", str(cfg), "--out", full, "--device", "cpu"]) == 0
    proc = subprocess.Popen([sys.executable, "-m", "warp_metaboly.cli", "run", str(cfg),
                             "--out", cut, "--device", "cpu"], cwd=tmp_path,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)

    def frames_done():
        try:
            st = zarr.open_group(cut, mode="r", zarr_format=3)["status"][...]
            return int((st >= 0).all(axis=0).sum())
        except Exception:   # noqa: BLE001 - not created yet
            return 0
    t0 = time.time()
    while frames_done() < 5:
        assert proc.poll() is None, "the run ended before the kill"
        assert time.time() - t0 < 300
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert frames_done() < 41                    # partway (41 frames in all)
    assert main(["run", str(cfg), "--out", cut, "--device", "cpu", "--resume"]) == 0
    a, b = read_store(full), read_store(cut)
    for name in ("centroid_z", "rho", "state", "status", "iterations", "t"):
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert b["attrs"]["complete"] is True
