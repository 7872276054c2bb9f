"""Store integrity: every chunk checksummed; a deleted, cut or changed chunk of any array of a
run or sweep store is found by ``check`` and by ``--resume``, and the resume then gives the
arrays of an uninterrupted run (or refuses); overwrite replaces only this package's stores."""
import os
import shutil

import numpy as np
import pytest
import zarr

from helpers import TINY_SWEEP_NUMERICS, Killed, kill_at
from warp_metaboly.cli import main
from warp_metaboly.exitcodes import ExitCode
from warp_metaboly.integrity import StoreIntegrityError, verify_store
from warp_metaboly.params import Cell, Numerics
from warp_metaboly.simulate import simulate
from warp_metaboly.store import (CELL_COORDS, FRAME_VARIABLES, StoreExistsError, read_store)
from warp_metaboly.store_layout import ERROR_SUMMARIES
from warp_metaboly.sweep import load_sweep, point_coords, run_sweep
from warp_metaboly.sweep_store import SUMMARIES

# a run of 3 frames (0, 1, 2), no preparation stages beyond the rest shape
CELLS = [Cell(confinement=1.0), Cell()]
NUM = Numerics(n_el=6, steps_per_cycle=10, cycles=0.4, output_every=2, squeeze_cycles=0.0,
               ramp_cycles=0.0)
# a backward-Euler run: no state_prev (a BDF2 run's, tests/test_time_scheme.py)
RUN_FRAME_VARIABLES = tuple(v for v in FRAME_VARIABLES if v != "state_prev")
RUN_ARRAYS = sorted(CELL_COORDS + ("u",) + RUN_FRAME_VARIABLES
                    + ("rest_volume", "squeeze_radius", "final_status", "steps_done",
                       "wall_time") + ERROR_SUMMARIES)
# a sweep of 2 points in 2 batches, every trajectory kept
SPEC = """
description = "tiny sweep for the integrity tests"
""" + TINY_SWEEP_NUMERICS + """[sweep]
batch_size = 1
trajectories = "frames"
[grid]
confinement = [0.875, 1.0]
"""
SWEEP_ARRAYS = sorted(list(point_coords(load_sweep(SPEC))) + list(SUMMARIES)
                      + ["speed_cycle", "cycle", "t", "centroid_z", "rho", "z", "u", "status"])
# how and when a point was computed, not what it is
BOOKKEEPING = ("wall_time", "session", "device")
# what check calls each damage: a changed byte inside a zstd block header reads as a frame
# that ends beyond the file, i.e. as a cut file (a tiny chunk is mostly header)
KINDS = {"delete": ("missing",), "truncate": ("truncated",), "flip": ("corrupt", "truncated")}


def _arrays(path):
    g = zarr.open_group(str(path), mode="r", zarr_format=3)
    return {k: a[...] for k, a in g.arrays()}


_REF_ARRAYS = {}


def _assert_same(ref, out, skip):
    if str(ref) not in _REF_ARRAYS:          # the module's reference stores, read once
        _REF_ARRAYS[str(ref)] = _arrays(ref)
    a, b = _REF_ARRAYS[str(ref)], _arrays(out)
    assert sorted(a) == sorted(b)
    for k in a:
        if k in skip:
            continue
        assert a[k].dtype == b[k].dtype, k
        if a[k].dtype.kind == "f":
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        else:
            assert np.array_equal(a[k], b[k]), k


def _chunk_files(store, array):
    """(chunk index, file) of an array, in index order."""
    base = os.path.join(str(store), array, "c")
    out = []
    for d, _, files in os.walk(base):
        for f in files:
            rel = os.path.relpath(os.path.join(d, f), base)
            out.append((tuple(int(i) for i in rel.split(os.sep)), os.path.join(d, f)))
    return sorted(out)


def _damage(store, array, how):
    """Damage the middle chunk of ``array`` (frame 1 of 3, batch 1 of 2, else the only one);
    returns its index."""
    files = _chunk_files(store, array)
    idx, path = files[len(files) // 2]
    data = bytearray(open(path, "rb").read())
    if how == "delete":
        os.remove(path)
    elif how == "truncate":
        open(path, "wb").write(bytes(data[:len(data) // 2]))
    else:
        data[len(data) // 2] ^= 0xFF
        open(path, "wb").write(bytes(data))
    return idx


def _check(store, capsys):
    rc = main(["check", str(store)])
    cap = capsys.readouterr()
    return rc, cap.out + cap.err


def _assert_found(store, array, idx, how, capsys):
    """verify_store and check name exactly the damaged chunk."""
    rep = verify_store(store)
    assert [(p.array, p.chunk) for p in rep.problems] == [(array, idx)]
    kind = rep.problems[0].kind
    assert kind in KINDS[how]
    rc, text = _check(store, capsys)
    assert rc == ExitCode.STORE and f"{array} chunk ({', '.join(map(str, idx))}): {kind}" in text


@pytest.fixture(scope="module")
def run_ref(tmp_path_factory):
    path = tmp_path_factory.mktemp("run") / "ref.zarr"
    simulate(CELLS, NUM, store=str(path), device="cpu")
    return path


@pytest.fixture(scope="module")
def sweep_ref(tmp_path_factory):
    base = tmp_path_factory.mktemp("sweep")
    (base / "spec.toml").write_text(SPEC)
    out = base / "ref.zarr"
    res = run_sweep(load_sweep(SPEC), str(out), device="cpu")
    assert res.computed == 2
    return out


def test_every_array_is_checksummed_and_xarray_reads_the_stores(run_ref, sweep_ref):
    import xarray as xr
    for store, names in ((run_ref, RUN_ARRAYS), (sweep_ref, SWEEP_ARRAYS)):
        g = zarr.open_group(str(store), mode="r", zarr_format=3)
        assert sorted(k for k, _ in g.arrays()) == names
        for k, a in g.arrays():
            codecs = [c.to_dict()["name"] for c in a.metadata.codecs]
            assert codecs[-2:] == ["zstd", "crc32c"], (k, codecs)
        ds = xr.open_zarr(str(store))
        assert set(names) <= set(ds.variables)
        rep = verify_store(store)
        assert rep.ok and rep.complete and not rep.unchecked and rep.pending == 0


@pytest.mark.parametrize("how", list(KINDS))
@pytest.mark.parametrize("array", RUN_ARRAYS)
def test_run_store_damage_is_found_and_resume_recomputes_it(run_ref, tmp_path, capsys,
                                                            array, how):
    out = tmp_path / "run.zarr"
    shutil.copytree(run_ref, out)
    idx = _damage(out, array, how)
    _assert_found(out, array, idx, how, capsys)
    simulate(CELLS, NUM, store=str(out), device="cpu", resume=True)
    assert f"{array} chunk" in capsys.readouterr().err        # the resume said what it found
    _assert_same(run_ref, out, skip=("wall_time",))
    rep = verify_store(out)
    assert rep.ok and rep.complete


@pytest.mark.parametrize("how", list(KINDS))
@pytest.mark.parametrize("array", SWEEP_ARRAYS)
def test_sweep_store_damage_is_found_and_resume_recomputes_it(sweep_ref, tmp_path, capsys,
                                                              array, how):
    out = tmp_path / "sweep.zarr"
    shutil.copytree(sweep_ref, out)
    idx = _damage(out, array, how)
    _assert_found(out, array, idx, how, capsys)
    res = run_sweep(load_sweep(SPEC), str(out), device="cpu", resume=True)
    assert f"{array} chunk" in capsys.readouterr().err
    per_batch = array in SUMMARIES or array in ("speed_cycle", "t", "centroid_z", "rho", "z",
                                                "status")
    assert res.computed == (1 if per_batch else 0)
    _assert_same(sweep_ref, out, skip=BOOKKEEPING)
    rep = verify_store(out)
    assert rep.ok and rep.complete


def test_an_unfinished_run_store_tells_unwritten_chunks_from_lost_ones(run_ref, tmp_path,
                                                                       capsys):
    """Killed after frame 1: frame 2's chunks are 'not written yet' (check passes); a frame
    whose status is recorded but whose chunk is gone is damage; resume restarts from the frame
    before it and ends as the uninterrupted run."""
    out = str(tmp_path / "cut.zarr")
    with pytest.raises(Killed):
        simulate(CELLS, NUM, store=out, device="cpu", on_progress=kill_at(3))
    rep = verify_store(out)
    assert rep.ok and not rep.complete and rep.recorded == 2 and rep.units == 3
    assert rep.pending == len(RUN_FRAME_VARIABLES)       # frame 2 (end summaries: none yet)
    rc, text = _check(out, capsys)
    assert rc == ExitCode.OK and "incomplete, 2 of 3 frames recorded" in text
    os.remove(dict(_chunk_files(out, "rho"))[(0, 1, 0)])
    rep = verify_store(out)
    assert [str(p) for p in rep.problems] == ["rho chunk (0, 1, 0): missing"]
    assert rep.resume_frame == 0
    assert _check(out, capsys)[0] == ExitCode.STORE
    simulate(CELLS, NUM, store=out, device="cpu", resume=True)
    _assert_same(run_ref, out, skip=("wall_time",))


def test_an_unfinished_sweep_store_tells_unwritten_chunks_from_lost_ones(sweep_ref, tmp_path,
                                                                         capsys):
    out = str(tmp_path / "cut.zarr")

    def kill(info):
        raise Killed
    with pytest.raises(Killed):
        run_sweep(load_sweep(SPEC), out, device="cpu", on_batch=kill)
    rep = verify_store(out)
    assert rep.ok and not rep.complete and rep.recorded == 1 and rep.units == 2
    assert _check(out, capsys)[0] == ExitCode.OK
    os.remove(dict(_chunk_files(out, "speed"))[(0,)])
    rep = verify_store(out)
    assert [str(p) for p in rep.problems] == ["speed chunk (0): missing"]
    assert rep.bad_batches == [0]
    res = run_sweep(load_sweep(SPEC), out, device="cpu", resume=True)
    assert res.computed == 2 and res.skipped == 0
    _assert_same(sweep_ref, out, skip=BOOKKEEPING)


@pytest.mark.parametrize("kind", ["run", "sweep"])
def test_resume_refuses_lost_metadata_and_changes_nothing(run_ref, sweep_ref, tmp_path, kind,
                                                          capsys):
    out = tmp_path / "s.zarr"
    shutil.copytree(run_ref if kind == "run" else sweep_ref, out)
    with open(out / "zarr.json") as f:          # drop the consolidated copy: the array's own
        import json                             # metadata is then the only one
        meta = json.load(f)
    meta.pop("consolidated_metadata", None)
    meta["attributes"]["complete"] = False
    with open(out / "zarr.json", "w") as f:
        json.dump(meta, f)
    (out / "status" / "zarr.json").write_text("{ not json")
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(StoreIntegrityError, match="status: zarr.json missing or unreadable"):
        if kind == "run":
            simulate(CELLS, NUM, store=str(out), device="cpu", resume=True)
        else:
            run_sweep(load_sweep(SPEC), str(out), device="cpu", resume=True)
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert not os.path.exists(str(out) + ".lock")
    assert _check(out, capsys)[0] == ExitCode.STORE


def test_a_chunk_lost_during_the_run_keeps_the_store_incomplete(tmp_path):
    """Never complete with a chunk missing: a frame chunk deleted behind the writer's back is
    found before the store is marked complete."""
    out = str(tmp_path / "s.zarr")

    def lose(done, total):
        if done == 4:
            os.remove(dict(_chunk_files(out, "energy"))[(0, 0)])
    with pytest.raises(StoreIntegrityError, match="energy chunk"):
        simulate(CELLS, NUM, store=out, device="cpu", on_progress=lose)
    assert read_store(out)["attrs"]["complete"] is False


def test_finalize_of_a_damaged_sweep_store_leaves_it_incomplete(sweep_ref, tmp_path):
    from warp_metaboly.sweep_store import finalize
    out = tmp_path / "s.zarr"
    shutil.copytree(sweep_ref, out)
    g = zarr.open_group(str(out), mode="r+")
    g.attrs["complete"] = False
    _damage(out, "xi", "flip")
    with pytest.raises(StoreIntegrityError, match="xi chunk"):
        finalize(str(out))
    assert zarr.open_group(str(out), mode="r").attrs["complete"] is False


# ---------------------------------------------------------------------------------------
# overwrite and resume + overwrite

def _user_dir(tmp_path):
    d = tmp_path / "mine"
    d.mkdir()
    (d / "thesis.tex").write_text("keep")
    return d


def test_overwrite_refuses_what_this_package_did_not_write(tmp_path, run_ref):
    user = _user_dir(tmp_path)
    foreign = tmp_path / "foreign.zarr"
    zarr.open_group(str(foreign), mode="w", zarr_format=3).attrs["x"] = 1
    inside = tmp_path / "inside.zarr"
    shutil.copytree(run_ref, inside)
    (inside / "notes.txt").write_text("keep")
    for target, why in ((user, "not a zarr store"), (foreign, "did not write"),
                        (inside, "notes.txt")):
        files = sorted(p for p in target.rglob("*"))
        with pytest.raises(StoreExistsError, match=why) as e:
            simulate(CELLS, NUM, store=str(target), device="cpu", overwrite=True)
        assert str(target) in str(e.value) and e.value.code == ExitCode.STORE
        with pytest.raises(StoreExistsError, match=why):
            run_sweep(load_sweep(SPEC), str(target), device="cpu", overwrite=True)
        assert sorted(p for p in target.rglob("*")) == files
        assert not os.path.exists(str(target) + ".lock")
    assert (user / "thesis.tex").read_text() == "keep"


def test_overwrite_replaces_this_packages_stores_and_reuses_an_empty_dir(tmp_path, run_ref,
                                                                         sweep_ref):
    empty = tmp_path / "empty"
    empty.mkdir()
    simulate(CELLS, NUM, store=str(empty), device="cpu", overwrite=True)
    _assert_same(run_ref, empty, skip=("wall_time",))
    out = tmp_path / "s.zarr"
    shutil.copytree(run_ref, out)                 # a run store replaced by a sweep
    run_sweep(load_sweep(SPEC), str(out), device="cpu", overwrite=True)
    _assert_same(sweep_ref, out, skip=BOOKKEEPING)


def test_resume_with_overwrite_is_refused_before_anything_is_touched(tmp_path, run_ref,
                                                                     sweep_ref, capsys):
    spec_file = tmp_path / "spec.toml"
    spec_file.write_text(SPEC)
    for ref in (run_ref, sweep_ref):
        out = tmp_path / f"{ref.name}-{ref.parent.name}"
        shutil.copytree(ref, out)
        before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
        with pytest.raises(ValueError, match="resume and overwrite"):
            simulate(CELLS, NUM, store=str(out), device="cpu", resume=True, overwrite=True)
        with pytest.raises(ValueError, match="resume and overwrite"):
            run_sweep(load_sweep(SPEC), str(out), device="cpu", resume=True, overwrite=True)
        for cmd in ("run", "sweep"):
            rc = main([cmd, str(spec_file), "--out", str(out), "--device", "cpu", "--resume",
                       "--overwrite"])
            assert rc == ExitCode.BAD_INPUT
            assert "resume and overwrite" in capsys.readouterr().err
        assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
        assert not os.path.exists(str(out) + ".lock")


@pytest.mark.parametrize("kind", ["run", "sweep"])
def test_several_damaged_arrays_at_once(run_ref, sweep_ref, tmp_path, kind, capsys):
    """A coordinate, a frame or batch array and a summary damaged together: all named, all
    recomputed."""
    ref = run_ref if kind == "run" else sweep_ref
    out = tmp_path / "s.zarr"
    shutil.copytree(ref, out)
    arrays = ("name", "rho", "final_status") if kind == "run" else ("point", "speed", "u")
    for array, how in zip(arrays, KINDS):
        _damage(out, array, how)
    assert sorted(p.array for p in verify_store(out).problems) == sorted(arrays)
    if kind == "run":
        simulate(CELLS, NUM, store=str(out), device="cpu", resume=True)
        _assert_same(ref, out, skip=("wall_time",))
    else:
        run_sweep(load_sweep(SPEC), str(out), device="cpu", resume=True)
        _assert_same(ref, out, skip=BOOKKEEPING)
    assert verify_store(out).ok


def test_cli_resume_of_damaged_stores(tmp_path, sweep_ref, capsys):
    """The same from the shell: check exits 3 naming the chunk, run --resume and sweep
    --resume recompute it (exit 0, the arrays of the uninterrupted store), and a store whose
    metadata is lost is refused with exit 3 and left as it was."""
    spec_file = tmp_path / "spec.toml"
    spec_file.write_text(SPEC)
    ref, out = str(tmp_path / "ref.zarr"), str(tmp_path / "out.zarr")
    assert main(["run", str(spec_file), "--out", ref, "--device", "cpu"]) == ExitCode.OK
    shutil.copytree(ref, out)
    idx = _damage(out, "psi", "flip")
    capsys.readouterr()
    _assert_found(out, "psi", idx, "flip", capsys)
    assert main(["run", str(spec_file), "--out", out, "--device", "cpu", "--resume"]) == 0
    _assert_same(ref, out, skip=("wall_time",))
    sweep_out = tmp_path / "sweep.zarr"
    shutil.copytree(sweep_ref, sweep_out)
    os.remove(_chunk_files(sweep_out, "rho")[1][1])
    assert main(["sweep", str(spec_file), "--out", str(sweep_out), "--device", "cpu",
                 "--resume"]) == 0
    _assert_same(sweep_ref, sweep_out, skip=BOOKKEEPING)
    (sweep_out / "speed" / "zarr.json").write_text("")
    before = {p: p.read_bytes() for p in sweep_out.rglob("*") if p.is_file()}
    capsys.readouterr()
    assert main(["sweep", str(spec_file), "--out", str(sweep_out), "--device", "cpu",
                 "--resume"]) == ExitCode.STORE
    assert "speed" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in sweep_out.rglob("*") if p.is_file()} == before


def test_an_analysis_array_that_a_resume_cannot_recompute_is_refused(run_ref, tmp_path,
                                                                      capsys):
    """gait.analyze's arrays are found damaged like any other; a resume refuses them (it
    recomputes the run, not analyses) and changes nothing."""
    from warp_metaboly import gait
    out = tmp_path / "s.zarr"
    shutil.copytree(run_ref, out)
    gait.analyze(str(out))
    assert verify_store(out).ok
    idx = _damage(out, "speed_last", "flip")
    _assert_found(out, "speed_last", idx, "flip", capsys)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(StoreIntegrityError, match="cannot recompute speed_last"):
        simulate(CELLS, NUM, store=str(out), device="cpu", resume=True)
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
