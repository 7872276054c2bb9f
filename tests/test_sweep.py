"""Sweeps: spec validation, the point layout, in-process vs Dask, kill and resume, locks."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from warp_metaboly.params import ConfigError
from warp_metaboly.sweep import load_sweep, plan_batches, point_coords, run_sweep

from helpers import TINY_SWEEP_NUMERICS, load_benchmark

TINY = """
description = "tiny sweep for the tests"
""" + TINY_SWEEP_NUMERICS + """[sweep]
batch_size = 1
trajectories = "centroid"
[grid]
confinement = [0.875, 1.0]
mu_bar = [1e-5, 1e-4]
"""
# wall_time, session and device say how and when a point was computed, not what it is
BOOKKEEPING = ("wall_time", "session", "device")


def _arrays(path):
    import zarr
    g = zarr.open_group(path, mode="r", zarr_format=3)
    return {k: a[...] for k, a in g.arrays()}


def assert_same_points(a_path, b_path, skip=BOOKKEEPING):
    a, b = _arrays(a_path), _arrays(b_path)
    assert sorted(a) == sorted(b)
    for k in a:
        if k in skip:
            continue
        if a[k].dtype.kind == "f":
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        else:
            assert np.array_equal(a[k], b[k]), k


@pytest.fixture(scope="module")
def spec_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("spec") / "tiny.toml"
    p.write_text(TINY)
    return str(p)


@pytest.fixture(scope="module")
def reference_store(spec_file, tmp_path_factory):
    """The uninterrupted, in-process run every other run is compared with."""
    out = str(tmp_path_factory.mktemp("ref") / "ref.zarr")
    res = run_sweep(load_sweep(spec_file), out, device="cpu")
    assert res.computed == 4 and res.skipped == 0
    return out


# ---------------------------------------------------------------------------------------
# spec and layout

@pytest.mark.parametrize("table, field", [
    ("[sweep]\nbatch_size = 0\n", "sweep.batch_size"),
    ("[sweep]\nbatch_size = \"big\"\n", "sweep.batch_size"),
    ("[sweep]\ntrajectories = \"all\"\n", "sweep.trajectories"),
    ("[sweep]\ngait_tol = 2.0\n", "sweep.gait_tol"),
    ("[sweep]\nworkers = 2\n", "sweep.workers"),
    ("sweep = 3\n", "sweep"),
])
def test_bad_sweep_options_name_the_field(table, field):
    with pytest.raises(ConfigError) as e:
        load_sweep(table + "[grid]\nconfinement = [1.0]\n")
    assert e.value.field == field


def test_points_coordinates_and_batches():
    spec = load_sweep("[grid]\nconfinement = [0.875, \"none\"]\nmu_bar = [1e-5, 1e-4]\n"
                      "[grid.activation]\nshear = [2.0, 3.5]\n")
    c = point_coords(spec)
    assert spec.n_points == 8
    # swept keys first, then the phase-diagram axes that are always there
    assert list(c)[:5] == ["point", "name", "mu_bar", "confinement", "activation_shear"]
    assert set(c) >= {"zeta", "activation_period"}
    assert c["confinement"][1] == "1" and c["mu_bar"][1] == "s/um"
    assert c["activation_period"][1] == "s"
    np.testing.assert_array_equal(c["confinement"][0], [0.875] * 4 + [np.inf] * 4)
    np.testing.assert_array_equal(c["activation_shear"][0], [2.0, 3.5] * 4)
    assert plan_batches(8, 3) == [(0, 3), (3, 6), (6, 8)]
    rep = load_sweep("[[cell]]\nconfinement = 1.0\nreplicates = 3\n")
    np.testing.assert_array_equal(point_coords(rep)["replicate"][0], [0, 1, 2])


def test_store_opens_in_xarray_and_unstacks(reference_store):
    xr = pytest.importorskip("xarray")
    ds = xr.open_zarr(reference_store).load()
    assert ds.sizes["point"] == 4 and ds.speed.dims == ("point",)
    assert ds.confinement.attrs["units"] == "1" and ds.mu_bar.attrs["units"] == "s/um"
    assert ds.speed.attrs["units"] == "um/s"
    assert {"confinement", "mu_bar", "name", "zeta"} <= set(ds.coords)
    grid = ds.set_index(point=["confinement", "mu_bar"]).unstack("point")
    assert grid.speed.shape == (2, 2)
    assert grid.speed.sel(confinement=1.0, mu_bar=1e-4).item() == \
        ds.speed.values[3]
    assert (ds.status.values >= 1).all() and ds.attrs["complete"] is True
    assert ds.attrs["layout"] == "sweep" and ds.attrs["spec_digest"]
    assert ds.centroid_z.dims == ("point", "time")


# ---------------------------------------------------------------------------------------
# execution paths

def test_dask_local_cluster_gives_identical_points(spec_file, reference_store, tmp_path):
    pytest.importorskip("distributed")
    out = str(tmp_path / "dask.zarr")
    res = run_sweep(load_sweep(spec_file), out, device="cpu", workers=2)
    assert res.computed == 4
    assert_same_points(reference_store, out)


@pytest.mark.parametrize("threads", [1, 2])
def test_an_existing_scheduler_gives_identical_points(spec_file, reference_store, tmp_path,
                                                      threads, capsys):
    # threads = 2 is `dask worker`'s default kind: two batches at once in one process, which
    # before warpinit.device_lock recorded into each other's captured graphs
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=threads, processes=True,
                                  dashboard_address=None, silence_logs=50) as cluster:
        out = str(tmp_path / "sched.zarr")
        res = run_sweep(load_sweep(spec_file), out, device="cpu",
                        scheduler=cluster.scheduler_address)
        assert res.computed == 4
    assert ("--nthreads 1" in capsys.readouterr().err) == (threads > 1)
    import zarr
    assert zarr.open_group(out, mode="r").attrs["sessions"][0]["scheduler"].startswith("tcp://")
    assert_same_points(reference_store, out)


def _sweep_cmd(spec, out, *extra):
    # run from a scratch cwd (the caller's cwd=tmp_path): from a source checkout, python -m
    # would import the unbuilt package (kernels/ is mapped into it only when installed)
    return [sys.executable, "-m", "warp_metaboly.cli", "sweep", spec, "--out", out,
            "--device", "cpu", *extra]


def _done_points(out):
    import zarr
    try:
        g = zarr.open_group(out, mode="r", zarr_format=3)
        return int(np.sum(g["status"][...] >= 0))
    except Exception:   # noqa: BLE001 - not created yet
        return 0


def _wait_for(cond, proc, timeout=300.0):
    t0 = time.time()
    while not cond():
        if proc.poll() is not None:
            raise AssertionError(f"sweep ended (rc {proc.returncode}) before the kill")
        if time.time() - t0 > timeout:
            raise AssertionError("timed out waiting for the sweep")
        time.sleep(0.05)


def test_sigkill_driver_then_resume_completes_without_recomputing(spec_file, reference_store,
                                                                  tmp_path):
    out = str(tmp_path / "killed.zarr")
    proc = subprocess.Popen(_sweep_cmd(spec_file, out), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True, cwd=tmp_path)
    _wait_for(lambda: _done_points(out) >= 1, proc)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    before = _arrays(out)
    done_before = before["status"] >= 0
    assert 1 <= done_before.sum() < 4, "the kill must land partway"
    assert os.path.exists(out + ".lock"), "a killed driver leaves its (stale) lock"

    res = run_sweep(load_sweep(spec_file), out, device="cpu", resume=True)
    assert res.skipped == int(done_before.sum()) and res.computed == 4 - res.skipped
    after = _arrays(out)
    # the points finished before the kill were not computed again: same session, same
    # wall time; the others were computed once, by the resumed session
    np.testing.assert_array_equal(after["session"][done_before], 0)
    np.testing.assert_array_equal(after["session"][~done_before], 1)
    np.testing.assert_array_equal(after["wall_time"][done_before],
                                  before["wall_time"][done_before])
    assert_same_points(reference_store, out)
    assert not os.path.exists(out + ".lock")


def test_sigkill_one_worker_the_sweep_still_completes(spec_file, reference_store, tmp_path):
    psutil = pytest.importorskip("psutil")
    pytest.importorskip("distributed")
    out = str(tmp_path / "worker.zarr")
    proc = subprocess.Popen(_sweep_cmd(spec_file, out, "--workers", "2"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True, cwd=tmp_path)
    try:
        def workers():
            # a child may exit between the listing and its cmdline (Dask and Warp start
            # short-lived helpers): skip it rather than fail the enumeration
            found = []
            try:
                children = psutil.Process(proc.pid).children(recursive=True)
            except psutil.Error:
                return found
            for p in children:
                try:
                    if "spawn_main" in " ".join(p.cmdline()):
                        found.append(p)
                except psutil.Error:
                    pass
            return found
        _wait_for(lambda: len(workers()) >= 2 and _done_points(out) >= 1, proc)
        victim = workers()[0]
        try:
            victim.send_signal(signal.SIGKILL)
        except psutil.NoSuchProcess:
            pytest.fail("the worker chosen to be killed had already exited")
        rc = proc.wait(timeout=600)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    if rc != 0:     # Dask gave up on the lost task: the resume path completes it
        run_sweep(load_sweep(spec_file), out, device="cpu", resume=True)
    assert _arrays(out)["status"].min() >= 0
    assert_same_points(reference_store, out)


# ---------------------------------------------------------------------------------------
# refusals: other spec, other version, a second writer

def _snapshot(path):
    out = {}
    for root, _, files in os.walk(path):
        for f in files:
            p = os.path.join(root, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, path)] = fh.read()
    return out


def test_resume_refuses_another_spec_and_version(spec_file, reference_store, tmp_path):
    import shutil
    from warp_metaboly.sweep import SweepSpecError
    out = str(tmp_path / "copy.zarr")
    shutil.copytree(reference_store, out)
    snap = _snapshot(out)
    other = load_sweep(TINY.replace("mu_bar = [1e-5, 1e-4]", "mu_bar = [1e-5, 2e-4]"))
    with pytest.raises(SweepSpecError, match="different spec"):
        run_sweep(other, out, device="cpu", resume=True)
    assert _snapshot(out) == snap
    meta = os.path.join(out, "zarr.json")
    doc = json.loads(open(meta).read())
    doc["attributes"]["package_version"] = "0.0.0-other"
    open(meta, "w").write(json.dumps(doc))
    snap = _snapshot(out)
    with pytest.raises(SweepSpecError, match="0.0.0-other"):
        run_sweep(load_sweep(spec_file), out, device="cpu", resume=True)
    assert _snapshot(out) == snap
    # the CLI says the same on stderr with the store's exit code
    from warp_metaboly.cli import main
    from warp_metaboly.exitcodes import ExitCode
    assert main(["sweep", spec_file, "--out", out, "--resume", "--device", "cpu"]) \
        == ExitCode.STORE


def test_a_second_writer_is_refused_and_a_stale_lock_is_taken_over(spec_file, reference_store,
                                                                   tmp_path):
    import socket
    import shutil
    from warp_metaboly.store import StoreLockedError, store_lock
    out = str(tmp_path / "locked.zarr")
    shutil.copytree(reference_store, out)
    with store_lock(out):
        with pytest.raises(StoreLockedError, match=str(os.getpid())):
            run_sweep(load_sweep(spec_file), out, device="cpu", resume=True)
        with pytest.raises(StoreLockedError):
            with store_lock(out):
                pass
    assert not os.path.exists(out + ".lock")
    # a lock left by a process that no longer exists
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    with open(out + ".lock", "w") as f:
        json.dump({"host": socket.gethostname(), "pid": dead.pid}, f)
    res = run_sweep(load_sweep(spec_file), out, device="cpu", resume=True)
    assert res.computed == 0 and res.skipped == 4


def test_cli_refuses_bad_spec_and_existing_store_before_compute(spec_file, tmp_path, capsys):
    from warp_metaboly.cli import main
    bad = tmp_path / "bad.toml"
    bad.write_text(TINY.replace("batch_size = 1", "batch_size = -3"))
    out = str(tmp_path / "never.zarr")
    assert main(["sweep", str(bad), "--out", out]) == 2
    assert "sweep.batch_size" in capsys.readouterr().err
    assert not os.path.exists(out)
    os.makedirs(out)
    assert main(["sweep", spec_file, "--out", out]) == 2
    assert "exists" in capsys.readouterr().err


def test_phase_diagram_from_a_sweep_store(reference_store, tmp_path, capsys):
    from warp_metaboly.cli import main
    out = tmp_path / "figs"
    assert main(["plot", reference_store, "--out", str(out), "--kind", "phase"]) == 0
    png = out / "ref_phase.png"
    assert png.stat().st_size > 10_000
    assert main(["plot", reference_store, "--out", str(out), "--kind", "kymograph"]) == 2
    assert "sweep store" in capsys.readouterr().err


@pytest.mark.parametrize("name", sorted(n for n in os.listdir(
    os.path.join(os.path.dirname(__file__), "..", "sweeps")) if n.endswith(".toml")))
def test_shipped_sweep_specs_are_valid(name):
    spec = load_sweep(os.path.join(os.path.dirname(__file__), "..", "sweeps", name))
    assert spec.n_points >= 1
    if name == "phase_confinement_friction.toml":
        c = point_coords(spec)
        assert spec.n_points >= 1000
        assert c["confinement"][0].min() == 0.6 and c["confinement"][0].max() == 2.0
        mu = c["mu_bar"][0]
        assert mu.max() / mu.min() >= 1e4 - 1e-6 and len(np.unique(c["zeta"][0])) == 3


def test_readme_xarray_snippet_runs_on_a_sweep_store(reference_store, tmp_path, monkeypatch):
    pytest.importorskip("xarray")
    import matplotlib
    matplotlib.use("Agg")
    readme = open(os.path.join(os.path.dirname(__file__), "..", "README.md")).read()
    block = readme.split("Five lines to a slice of the grid:")[1].split("```python")[1]
    block = block.split("```")[0]
    assert len([ln for ln in block.strip().splitlines() if ln.strip()]) == 5
    monkeypatch.chdir(tmp_path)
    exec(compile(block.replace('"quick.zarr"', repr(reference_store)), "README", "exec"), {})
    assert (tmp_path / "slice.png").stat().st_size > 5_000


NUMGRID = """
[numerics]
steps_per_cycle = 20
cycles = 1.0
output_every = 2
squeeze_cycles = 0.25
ramp_cycles = 0.25
[sweep]
batch_size = 3
trajectories = "centroid"
[grid]
confinement = [0.875, 1.0]
[grid.numerics]
n_el = [6, 8]
steps_per_cycle = [20, 40]
"""


def test_a_numerics_grid_runs_each_block_as_its_own_numerics(tmp_path):
    from warp_metaboly.params import Cell, Numerics
    from warp_metaboly.simulate import simulate
    spec = load_sweep(NUMGRID)
    assert spec.n_points == 8 and len(spec.blocks) == 4
    c = point_coords(spec)
    np.testing.assert_array_equal(c["n_el"][0], [6, 6, 6, 6, 8, 8, 8, 8])
    np.testing.assert_array_equal(c["steps_per_cycle"][0], [20, 20, 40, 40] * 2)
    np.testing.assert_array_equal(c["confinement"][0], [0.875, 1.0] * 4)
    out = str(tmp_path / "ng.zarr")
    res = run_sweep(spec, out, device="cpu")
    assert res.batch_size == 2                 # 3 cut to a divisor of the block size (2)
    a = _arrays(out)
    assert np.all(a["status"] >= 1)
    # block 3 (n_el 8, T/40): the same numbers as a direct run with those numerics
    num = Numerics(n_el=8, steps_per_cycle=40, cycles=1.0, output_every=2,
                   squeeze_cycles=0.25, ramp_cycles=0.25)
    fr = simulate([Cell(confinement=0.875), Cell(confinement=1.0)], num, device="cpu")
    np.testing.assert_array_equal(a["centroid_z"][6:8], fr["centroid_z"])
    # the T/20 blocks have 11 frames of the 21: NaN after their end
    assert np.all(np.isfinite(a["centroid_z"][0, :11])) and np.all(np.isnan(a["centroid_z"][0, 11:]))
    xr = pytest.importorskip("xarray")
    ds = xr.open_zarr(out)
    grid = ds.set_index(point=["n_el", "steps_per_cycle", "confinement"]).unstack("point")
    assert grid.speed.shape == (2, 2, 2)


@pytest.mark.parametrize("table, field", [
    ("[grid.numerics]\nwidth = [1, 2]\n", "grid.numerics.width"),
    ("[grid.numerics]\nn_el = 6\n", "grid.numerics.n_el"),
    ("[grid.numerics]\nn_el = [2, 6]\n", "numerics.n_el"),
    ("[sweep]\ntrajectories = \"frames\"\n[grid.numerics]\nn_nodes = [33, 65]\n",
     "grid.numerics.n_nodes"),
])
def test_bad_numerics_grids_name_the_field(table, field):
    with pytest.raises(ConfigError) as e:
        load_sweep("[[cell]]\nconfinement = 1.0\n" + table)
    assert e.value.field == field


def test_run_refuses_a_numerics_grid(tmp_path, capsys):
    from warp_metaboly.cli import main
    p = tmp_path / "ng.toml"
    p.write_text(NUMGRID)
    assert main(["run", str(p), "--out", str(tmp_path / "x.zarr")]) == 2
    assert "grid.numerics" in capsys.readouterr().err and not (tmp_path / "x.zarr").exists()


def test_task_device_per_worker(monkeypatch):
    """Worker k of a plain LocalCluster takes cuda:(k mod n); a dask-cuda worker its first
    visible GPU; cpu stays cpu."""
    import warp as wp
    from warp_metaboly import sweep as S
    assert S._task_device("cpu") == "cpu"
    monkeypatch.setattr(wp, "get_cuda_device_count", lambda: 4)

    class W:
        name = 6
    import distributed
    monkeypatch.setattr(distributed, "get_worker", lambda: W())
    monkeypatch.delenv("WM_DASK_CUDA", raising=False)
    assert S._task_device("cuda") == "cuda:2"
    monkeypatch.setenv("WM_DASK_CUDA", "1")
    assert S._task_device("cuda") == "cuda:0"


def test_cli_counts_points_still_changing(spec_file, reference_store, tmp_path, capsys,
                                          monkeypatch):
    import shutil
    from warp_metaboly import phase
    from warp_metaboly.cli import main
    out = str(tmp_path / "copy.zarr")
    shutil.copytree(reference_store, out)
    assert main(["sweep", spec_file, "--out", out, "--resume", "--device", "cpu"]) == 0
    assert "still changing" not in capsys.readouterr().out      # one cycle: nothing judged
    monkeypatch.setattr(phase, "still_changing", lambda sc, *a, **k: np.ones(len(sc), bool))
    assert main(["sweep", spec_file, "--out", out, "--resume", "--device", "cpu"]) == 0
    n_walled = phase.changing_points(out).size
    assert n_walled > 0
    assert f"{n_walled} points have a speed still changing" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------
# --dry-run

def test_dry_run_plans_a_new_store_without_writing(spec_file, tmp_path, capsys):
    from warp_metaboly.cli import main
    out = tmp_path / "new.zarr"
    assert main(["sweep", spec_file, "--out", str(out), "--dry-run", "--device", "cpu"]) == 0
    text = capsys.readouterr().out
    assert "points: 4 = confinement 2 × mu_bar 2" in text
    assert "batches: 4 of ≤ 1 points (given, on cpu)" in text
    assert f"store: {out}: new" in text and not out.exists()


def test_dry_run_reads_a_partial_store_and_its_measured_rate(spec_file, reference_store,
                                                             tmp_path, capsys):
    import shutil
    import zarr
    from warp_metaboly.cli import main
    from warp_metaboly.sweep_store import NOT_COMPUTED
    out = str(tmp_path / "part.zarr")
    shutil.copytree(reference_store, out)
    g = zarr.open_group(out, mode="r+", zarr_format=3)
    g["status"][2:] = NOT_COMPUTED            # as a sweep killed after two batches leaves it
    per_point = float(np.mean(g["wall_time"][:2]))
    snap = _snapshot(out)
    assert main(["sweep", spec_file, "--out", out, "--dry-run", "--device", "cpu"]) == 0
    text = capsys.readouterr().out
    assert "exists, 2 of 4 points done; --resume computes the 2 left" in text
    assert f"at its measured {per_point:.3g} s per point, the 2 left take ≈ " \
           f"{2 * per_point:.0f} s" in text
    assert _snapshot(out) == snap
    assert main(["sweep", spec_file, "--out", reference_store, "--dry-run",
                 "--device", "cpu"]) == 0
    assert "4 of 4 points done; complete" in capsys.readouterr().out
    other = TINY.replace("mu_bar = [1e-5, 1e-4]", "mu_bar = [1e-5, 2e-4]")
    p = tmp_path / "other.toml"
    p.write_text(other)
    assert main(["sweep", str(p), "--out", out, "--dry-run", "--device", "cpu"]) == 0
    assert "--resume would refuse it: " in capsys.readouterr().out


def test_dry_run_lists_each_numerics_block_and_the_resolution_note(tmp_path, capsys):
    from warp_metaboly.cli import main
    p = tmp_path / "conv.toml"
    p.write_text("[numerics]\ncycles = 2.0\n[grid]\nconfinement = [1.0, 1.6]\n"
                 "[grid.numerics]\nn_el = [20, 32]\n")
    assert main(["sweep", str(p), "--out", str(tmp_path / "c.zarr"), "--dry-run",
                 "--device", "cpu"]) == 0
    text = capsys.readouterr().out
    assert "points: 4 = numerics.n_el 2 × confinement 2" in text
    # 20 rest steps + 1.5 preparation cycles + 2 cycles at T/100
    assert "block 0: n_el 20" in text and "block 1: n_el 32" in text
    # the work counts the error-bar twin's steps too (¾ n_el, T/50: 20 + 75 + 100)
    assert text.count("= 370 steps per point, and 195 of its error-bar twin") == 2, text
    assert "work: 2.26e+03 cell-steps" in text, text
    assert "note: 1 point(s) at d_cap/d_cell 1.6 run at n_el 20" in text
    q = tmp_path / "quad.toml"
    q.write_text("[numerics]\ncycles = 2.0\n[grid]\nconfinement = [1.6]\n"
                 "[grid.numerics]\nn_el = [32]\nn_gauss = [4, 8]\n")
    assert main(["sweep", str(q), "--out", str(tmp_path / "q.zarr"), "--dry-run",
                 "--device", "cpu"]) == 0
    text = capsys.readouterr().out     # blocks that differ only in n_gauss say so
    assert "block 0: n_el 32, Δt = T/100, f64, newton, n_gauss 4:" in text
    assert "block 1: n_el 32, Δt = T/100, f64, newton, n_gauss 8:" in text


def test_cpu_hint_only_where_other_cores_would_help():
    from warp_metaboly.sweep_plan import cpu_hint
    spec = load_sweep(TINY)                     # 4 points, batch_size 1: 4 batches
    assert "--workers 4 runs 4 of the 4 batches" in cpu_hint(spec, "cpu", None, cores=8)
    assert "--workers 2 runs 2 of the 4" in cpu_hint(spec, "cpu", None, cores=2)
    assert cpu_hint(spec, "cpu", 2, cores=8) is None           # workers already
    assert cpu_hint(spec, "cpu", None, "tcp://x:8786", cores=8) is None
    assert cpu_hint(spec, "cuda", None, cores=8) is None
    assert cpu_hint(spec, "cpu", None, cores=1) is None
    one = load_sweep(TINY.replace("batch_size = 1", "batch_size = 4"))
    assert cpu_hint(one, "cpu", None, cores=8) is None          # one batch: nothing to share


def test_the_device_is_checked_here_only_when_the_batches_run_here():
    from warp_metaboly.sweep import default_device as _default_device
    with pytest.raises(ValueError, match="cuda:99"):
        _default_device("cuda:99")
    # --scheduler: the workers' GPUs, not the submitting machine's (a login node)
    assert _default_device("cuda:99", local=False) == "cuda:99"
    assert _default_device("cpu") == "cpu"


def test_dry_run_counts_cell_entries_and_replicates(tmp_path):
    from warp_metaboly.sweep_plan import describe
    spec = load_sweep("[[cell]]\nconfinement = 1.0\n[[cell]]\nconfinement = 1.375\n"
                      "replicates = 2\n[grid]\nmu_bar = [1e-5, 1e-4]\n")
    text = describe(spec, str(tmp_path / "r.zarr"), "cpu")
    assert "points: 6 = mu_bar 2 × 3 cells ([[cell]] entries, replicates included)" in text


def test_every_shipped_spec_loads_and_plans_as_its_table_row_says():
    """Each spec in sweeps/ parses, plans on the CPU without computing, and has the point
    count that sweeps/README.md's table gives for it."""
    import re
    from warp_metaboly.sweep_plan import describe
    here = os.path.join(os.path.dirname(__file__), os.pardir, "sweeps")
    table = open(os.path.join(here, "README.md"), encoding="utf-8").read()
    specs = sorted(f for f in os.listdir(here) if f.endswith(".toml"))
    assert "start_phase.toml" in specs and len(specs) >= 7
    for name in specs:
        spec = load_sweep(os.path.join(here, name))
        row = re.search(r"^\| `" + re.escape(name) + r"` \| (\d+)", table, re.M)
        assert row, f"{name} has no row in sweeps/README.md"
        assert spec.n_points == int(row.group(1)), name
        text = describe(spec, os.path.join(here, "no-such-store.zarr"), "cpu")
        assert f"points: {spec.n_points}" in text


def _compare_stores():
    """benchmarks/compare_stores.py as a module (a script, not part of the package)."""
    return load_benchmark("compare_stores")


HERE = os.path.join(os.path.dirname(__file__), "..")


def _committed_phase_store(tmp_path):
    """The committed CPU reference of the phase spec, unpacked under tmp_path, in xarray."""
    import xarray as xr
    return xr.open_zarr(_compare_stores().unpacked(
        os.path.join(HERE, "benchmarks", "results", "phase_confinement_friction_cpu.zarr.tar.gz"),
        tmp_path))


def test_compare_stores_finds_a_slice_inside_its_full_store(reference_store, tmp_path, capsys):
    """benchmarks/compare_stores.py (how a GPU store is checked against the CPU one) matches a
    slice of the spec inside the full store by the swept values, and says where they differ."""
    import shutil
    import zarr
    cs = _compare_stores()
    sl = str(tmp_path / "slice.zarr")
    run_sweep(load_sweep(TINY.replace("confinement = [0.875, 1.0]", "confinement = [1.0]")),
              sl, device="cpu")
    assert cs.main(sl, reference_store) == 0
    out = capsys.readouterr().out
    assert "2 points of" in out and "bit-identical" in out, out
    bad = str(tmp_path / "bad.zarr")
    shutil.copytree(sl, bad)
    g = zarr.open_group(bad, mode="r+")
    v = g["speed"][...]
    v[1] *= 1.0 + 1e-6
    g["speed"][...] = v
    cs.main(bad, reference_store)
    out = capsys.readouterr().out
    assert "speed: differs, max relative difference 1.000e-06" in out and "not identical" in out, out
    # packed, as a GPU call returns a store: the same verdict
    import tarfile
    packed = str(tmp_path / "bad.zarr.tar.gz")
    with tarfile.open(packed, "w:gz") as t:
        t.add(bad, arcname="bad.zarr")
    cs.main(packed, reference_store)
    out = capsys.readouterr().out
    assert "speed: differs, max relative difference 1.000e-06" in out and "not identical" in out, out


def test_committed_cpu_phase_store_is_of_the_current_spec(tmp_path):
    """The CPU reference of the phase spec (the store a GPU sweep is compared with) is a store
    of the spec as it stands: same digest, every point stored, the spec's points in order.
    A change of the spec must remake it (30 min on two CPU workers, docs/status.md)."""
    spec = load_sweep(os.path.join(HERE, "sweeps", "phase_confinement_friction.toml"))
    ds = _committed_phase_store(tmp_path)
    assert ds.attrs["spec_digest"] == spec.digest()
    for name, (values, _, _) in point_coords(spec).items():
        assert np.array_equal(ds[name].values.astype(values.dtype), values), name
    assert ds.attrs["complete"] and ds.sizes["point"] == spec.n_points == 2223
    assert (ds.status.values >= 0).all()
    assert np.isfinite(ds.body_lengths_per_cycle.values).all()


def test_progress_line_of_a_resumed_store_has_no_nan(capsys):
    """The first report of a resumed sweep (points already stored, none new yet) gives no
    rate and no ETA rather than nan; later reports give both."""
    from warp_metaboly.cli_sweep import _progress
    report = _progress()
    report(5, 8, 0, 0.0)
    report(8, 8, 1, 2.0)
    lines = capsys.readouterr().out.splitlines()
    assert "nan" not in lines[0] and "- points/s, ETA       - s" in lines[0], lines[0]
    assert "1.50 points/s, ETA     0.0 s, 1 failed" in lines[1], lines[1]


def test_the_code_still_computes_the_committed_cpu_phase_store(tmp_path):
    """Two points of the phase spec (d = 1.0 and, with wall contact, friction and plug, 1.6)
    computed now equal the committed CPU reference: a kernel or solver change that moves the
    phase numbers fails here, and the reference (docs/status.md) must then be remade.
    Bit-identical on this machine; the bound is 1e-9 relative because Warp compiles CPU
    kernels for the host (-march=native, FMA contraction), so another CPU model may round
    differently, while a change of the numerics moves them by far more."""
    import xarray as xr
    text = open(os.path.join(HERE, "sweeps", "phase_confinement_friction.toml")).read()
    two = text[:text.index("[grid]")] + ("[grid]\nconfinement = [1.0, 1.6]\n"
                                         "mu_bar = [1e-05]\nzeta = [5e-05]\n")
    (tmp_path / "two.toml").write_text(two)
    out = str(tmp_path / "two.zarr")
    res = run_sweep(load_sweep(str(tmp_path / "two.toml")), out, device="cpu")
    assert res.computed == 2 and res.failed == 0
    now = xr.open_zarr(out).load()
    ref = _committed_phase_store(tmp_path).load()
    pick = [int(np.flatnonzero((ref.confinement.values == d) & (ref.mu_bar.values == 1e-5)
                               & (ref.zeta.values == 5e-5))[0]) for d in (1.0, 1.6)]
    old = ref.isel(point=pick)
    assert np.array_equal(now.status.values, old.status.values)
    assert np.all(old.body_lengths_per_cycle.values > 0.2)     # both crawl: a real check
    for name in ("speed", "body_lengths_per_cycle", "xi", "contact_length", "speed_cycle"):
        np.testing.assert_allclose(now[name].values, old[name].values, rtol=1e-9, err_msg=name)
