"""Faults and bad input end in a message and an exit code, and nothing stored is damaged.

Every case drives the command line (``warp_metaboly.cli.main`` in this process, a few as
subprocesses) and asserts the exit code of :class:`warp_metaboly.exitcodes.ExitCode`, a
message on stderr without a traceback, and that the stores already there (one run store and
one sweep store made once for the module, and the copy a case works on) are unchanged, file
for file, unless the case is a resume that must complete them. Categories: configs, paths,
stores, disk full, sizes, scheduler, interrupt, cells failed.
"""
from __future__ import annotations

import errno
import hashlib
import importlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from helpers import TINY_SWEEP_NUMERICS
from warp_metaboly.cli import main
from warp_metaboly.exitcodes import ExitCode

GOOD = """
[numerics]
n_el = 6
steps_per_cycle = 10
cycles = 0.4
output_every = 1
squeeze_cycles = 0.0
ramp_cycles = 0.0

[[cell]]
name = "tube"
confinement = 1.0
"""

SPEC = """
[grid]
confinement = [1.0, 1.375]
""" + TINY_SWEEP_NUMERICS + """[sweep]
batch_size = 1
"""

FAILING = GOOD.replace('confinement = 1.0', 'confinement = 0.7\nk_contact = 1e-6')


def snapshot(root) -> dict:
    """sha256 of every file under ``root`` (and the directory listing)."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        rel = os.path.relpath(dirpath, root)
        out[("dir", rel)] = sorted(dirnames)
        for f in filenames:
            with open(os.path.join(dirpath, f), "rb") as fh:
                out[("file", os.path.join(rel, f))] = hashlib.sha256(fh.read()).hexdigest()
    return out


def cli(argv, capsys) -> tuple[int, str, str]:
    capsys.readouterr()
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:                 # argparse's own usage errors
        rc = e.code
    out, err = capsys.readouterr()
    return int(rc), out, err


def assert_message(err: str, *needles: str, lines: int = 2) -> None:
    assert "Traceback" not in err, err
    ours = [ln for ln in err.splitlines() if ln.startswith("warp-metaboly")]
    assert ours, err
    assert len(ours) <= lines, err
    for n in needles:
        assert n in err, (n, err)


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    """A complete run store and a complete sweep store, made once."""
    d = tmp_path_factory.mktemp("stores")
    (d / "good.toml").write_text(GOOD, encoding="utf-8")
    (d / "spec.toml").write_text(SPEC, encoding="utf-8")
    run, sweep = d / "run.zarr", d / "sweep.zarr"
    assert main(["run", str(d / "good.toml"), "--out", str(run), "--device", "cpu"]) == 0
    assert main(["sweep", str(d / "spec.toml"), "--out", str(sweep), "--device", "cpu"]) == 0
    return {"dir": d, "run": run, "sweep": sweep, "good": d / "good.toml",
            "spec": d / "spec.toml"}


@pytest.fixture
def guard(stores):
    """The module's stores must come out of every case unchanged."""
    before = {k: snapshot(stores[k]) for k in ("run", "sweep")}
    yield stores
    for k in ("run", "sweep"):
        assert snapshot(stores[k]) == before[k], k


def _copy(src, tmp_path, name):
    dst = tmp_path / name
    shutil.copytree(src, dst)
    return dst


# --------------------------------------------------------------------------- configs
def _write(tmp_path, name, data):
    p = tmp_path / name
    p.write_bytes(data if isinstance(data, bytes) else data.encode("utf-8"))
    return p


CONFIG_CASES = [
    # (id, file bytes or None for "no file", argv tail beyond the command, needles)
    ("binary", b"\x00\x01\x02\xff binary", ["is a binary file"]),
    ("latin-1", 'description = "caf\xe9"\n[[cell]]\n'.encode("latin-1"),
     ["is not UTF-8", "0xe9", "line 1"]),
    ("invalid-toml", "[[cell]\n", ["invalid TOML"]),
    ("empty", "", ["at least one [[cell]]"]),
    ("unknown-keys", "foo = 1\nbar = 2\n[[cell]]\n", ["foo = 1", "bar = 2", "2 problems"]),
    ("several-problems", "[numerics]\nn_el = 2\n[[cell]]\nY = -1.0\n[[cell]]\n"
                         "confinement = 0.1\n",
     ["3 problems", "numerics.n_el", "cell[0].Y", "cell[1].confinement"]),
    ("sweep-options-and-cell", "[sweep]\nbatch_size = -1\n[[cell]]\nY = -1.0\n",
     ["2 problems", "sweep.batch_size", "cell[0].Y"]),
    ("grid-negative", "[grid]\nmu_bar = [1e-5, -1.0]\n", ["grid.mu_bar[1]"]),
    ("grid-duplicate", "[grid]\nmu_bar = [1e-5, 1e-5]\n", ["grid.mu_bar[1]", "distinct"]),
    ("replicates-zero", "[[cell]]\nreplicates = 0\n", ["cell[0].replicates"]),
    ("cell-table", "[cell]\nY = 1.0\n", ["write [[cell]]"]),
    ("unit-wrong", "[[cell]]\nzeta = \"5e16 Pa\"\n", ["cell[0].zeta"]),
    ("wall-profile-file", "[[cell]]\n[cell.wall_profile]\nfile = \"missing.npz\"\n",
     ["wall_profile", "missing.npz"]),
    ("device-in-config", "device = \"gpu\"\n[[cell]]\n", ["device = 'gpu'"]),
]


@pytest.mark.parametrize("command", ["run", "sweep"])
@pytest.mark.parametrize("data, needles", [c[1:] for c in CONFIG_CASES],
                         ids=[c[0] for c in CONFIG_CASES])
def test_a_bad_config_is_named_and_nothing_is_written(guard, tmp_path, capsys, command, data,
                                                      needles):
    cfg = _write(tmp_path, "c.toml", data)
    out = tmp_path / "out.zarr"
    rc, _, err = cli([command, cfg, "--out", out, "--device", "cpu"], capsys)
    assert rc == ExitCode.BAD_INPUT
    assert_message(err, *needles, lines=1)
    assert not out.exists()


def test_garbage_pattern_table_gets_a_message_not_numpys_hint(guard, tmp_path, capsys):
    bad = tmp_path / "p.npy"
    with open(bad, "wb") as f:                # a pickled object where an array belongs
        np.lib.format.write_array(f, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    cfg = _write(tmp_path, "c.toml", f'[[cell]]\n[cell.activation]\nkind = "table"\n'
                                     f'table = "{bad}"\n')
    rc, _, err = cli(["run", cfg, "--out", tmp_path / "o.zarr", "--device", "cpu"], capsys)
    assert rc == ExitCode.BAD_INPUT
    assert_message(err, "cell[0].activation.table", "p.npy")
    assert "allow_pickle" not in err


@pytest.mark.parametrize("arg, needles", [
    ("grid.confinement=[1.0]", ["no such file", "grid.confinement=[1.0]"]),
    ("goood.toml", ["no such file", "did you mean"]),
    ("nodir/c.toml", ["no such file", "no directory"]),
], ids=["toml-text", "typo", "missing-dir"])
@pytest.mark.parametrize("command", ["run", "sweep"])
def test_a_config_argument_is_a_path_never_toml_text(guard, tmp_path, capsys, monkeypatch,
                                                     command, arg, needles):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "good.toml").write_text(GOOD)
    rc, _, err = cli([command, arg, "--out", "o.zarr", "--device", "cpu"], capsys)
    assert rc == ExitCode.BAD_INPUT
    assert_message(err, *needles, lines=1)
    assert sorted(os.listdir(tmp_path)) == ["good.toml"]


def test_a_directory_as_config(guard, tmp_path, capsys):
    rc, _, err = cli(["run", tmp_path, "--out", tmp_path / "o.zarr"], capsys)
    assert rc == ExitCode.BAD_INPUT
    assert_message(err, "is a directory")


def test_a_numerics_grid_is_refused_by_run(guard, tmp_path, capsys):
    cfg = _write(tmp_path, "c.toml", "[[cell]]\n[grid.numerics]\nn_el = [6, 8]\n")
    rc, _, err = cli(["run", cfg, "--out", tmp_path / "o.zarr", "--device", "cpu"], capsys)
    assert rc == ExitCode.BAD_INPUT
    assert_message(err, "grid.numerics", "warp-metaboly sweep")


@pytest.mark.parametrize("flags, needles", [
    (["--workers", "0"], ["--workers = 0"]),
    (["--batch-size", "0"], ["--batch-size = 0"]),
], ids=["workers", "batch-size"])
def test_bad_sweep_flags(guard, tmp_path, capsys, flags, needles):
    rc, _, err = cli(["sweep", guard["spec"], "--out", tmp_path / "o.zarr"] + flags, capsys)
    assert rc == ExitCode.BAD_INPUT
    assert_message(err, *needles)
    assert not (tmp_path / "o.zarr").exists()


def test_a_bad_sweep_option(guard, tmp_path, capsys):
    cfg = _write(tmp_path, "s.toml", SPEC.replace("batch_size = 1", "batch_size = -3"))
    rc, _, err = cli(["sweep", cfg, "--out", tmp_path / "o.zarr", "--dry-run"], capsys)
    assert rc == ExitCode.BAD_INPUT
    assert_message(err, "sweep.batch_size")


def test_an_unknown_precision_is_argparses_usage_error(guard, tmp_path, capsys):
    rc, _, err = cli(["run", guard["good"], "--out", tmp_path / "o.zarr", "--precision",
                      "f16"], capsys)
    assert rc == 2 and "Traceback" not in err and "invalid choice" in err


def test_a_device_this_machine_lacks(guard, tmp_path, capsys):
    rc, _, err = cli(["run", guard["good"], "--out", tmp_path / "o.zarr", "--device",
                      "cuda:99"], capsys)
    assert rc == ExitCode.BAD_INPUT
    assert_message(err, "cuda:99")
    assert not (tmp_path / "o.zarr").exists()


# --------------------------------------------------------------------------- paths
@pytest.mark.parametrize("command", ["run", "sweep"])
def test_a_missing_output_parent(guard, tmp_path, capsys, command):
    src = guard["good"] if command == "run" else guard["spec"]
    rc, _, err = cli([command, src, "--out", tmp_path / "no" / "such" / "o.zarr",
                      "--device", "cpu"], capsys)
    assert rc == ExitCode.BAD_INPUT
    assert_message(err, "does not exist", "mkdir")
    assert not (tmp_path / "no").exists()


@pytest.mark.parametrize("command", ["run", "sweep"])
def test_a_read_only_output_parent(guard, tmp_path, capsys, monkeypatch, command):
    ro = tmp_path / "ro"
    ro.mkdir()
    real = os.access
    # root passes chmod checks, so the denial is the file system's answer made by hand
    monkeypatch.setattr(os, "access",
                        lambda p, mode, **kw: False if os.path.abspath(p) == str(ro)
                        else real(p, mode, **kw))
    src = guard["good"] if command == "run" else guard["spec"]
    rc, _, err = cli([command, src, "--out", ro / "o.zarr", "--device", "cpu"], capsys)
    assert rc == ExitCode.BAD_INPUT
    assert_message(err, "not writable", str(ro))
    assert os.listdir(ro) == []


def test_a_write_the_file_system_refuses(guard, tmp_path, capsys, monkeypatch):
    from warp_metaboly import store as store_mod

    def refuse(self, *a, **k):
        raise OSError(errno.EROFS, "Read-only file system", str(tmp_path / "o.zarr"))
    monkeypatch.setattr(store_mod.StoreWriter, "write_frame", refuse)
    rc, _, err = cli(["run", guard["good"], "--out", tmp_path / "o.zarr", "--device", "cpu"],
                     capsys)
    assert rc == ExitCode.BAD_INPUT
    assert_message(err, "cannot write", "Read-only file system")


def test_an_output_that_is_a_file(guard, tmp_path, capsys):
    f = tmp_path / "o.zarr"
    f.write_text("mine")
    rc, _, err = cli(["run", guard["good"], "--out", f, "--overwrite", "--device", "cpu"],
                     capsys)
    assert rc == ExitCode.BAD_INPUT
    assert_message(err, "is a file")
    assert f.read_text() == "mine"


@pytest.mark.parametrize("command", ["run", "sweep"])
def test_an_existing_store_without_resume_or_overwrite(guard, capsys, command):
    src = guard["good"] if command == "run" else guard["spec"]
    rc, _, err = cli([command, src, "--out", guard[command], "--device", "cpu"], capsys)
    assert rc == ExitCode.BAD_INPUT
    assert_message(err, "exists", "--resume")


def test_demo_into_a_file(guard, tmp_path, capsys):
    f = tmp_path / "demo_out"
    f.write_text("mine")
    rc, _, err = cli(["demo", "--out", f, "--device", "cpu"], capsys)
    assert rc == ExitCode.BAD_INPUT
    assert_message(err, str(f), "choose another --out")
    assert f.read_text() == "mine"


@pytest.mark.parametrize("command", ["run", "sweep"])
def test_overwrite_refuses_a_users_directory(guard, tmp_path, capsys, command):
    d = tmp_path / "mine"
    d.mkdir()
    (d / "notes.txt").write_text("keep")
    before = snapshot(d)
    src = guard["good"] if command == "run" else guard["spec"]
    rc, _, err = cli([command, src, "--out", d, "--overwrite", "--device", "cpu"], capsys)
    assert rc == ExitCode.STORE
    assert_message(err, "refusing to replace")
    assert snapshot(d) == before


@pytest.mark.parametrize("command", ["run", "sweep"])
def test_resume_and_overwrite_together(guard, capsys, command):
    src = guard["good"] if command == "run" else guard["spec"]
    rc, _, err = cli([command, src, "--out", guard[command], "--overwrite", "--resume",
                      "--device", "cpu"], capsys)
    assert rc == ExitCode.BAD_INPUT
    assert_message(err, "exclude each other")


def test_workers_without_dask(guard, tmp_path, capsys, monkeypatch):
    import builtins
    real = builtins.__import__

    def no_dask(name, *a, **k):
        if name == "distributed" or name.startswith("distributed."):
            raise ImportError("No module named 'distributed'")
        return real(name, *a, **k)
    monkeypatch.setattr(builtins, "__import__", no_dask)
    out = tmp_path / "o.zarr"
    rc, _, err = cli(["sweep", guard["spec"], "--out", out, "--workers", "2", "--device",
                      "cpu"], capsys)
    assert rc == ExitCode.RESOURCES
    assert_message(err, "need Dask", "pip install")
    assert not out.exists()


# --------------------------------------------------------------------------- stores
def test_run_resume_with_another_config_names_the_fields(guard, tmp_path, capsys):
    store = _copy(guard["run"], tmp_path, "r.zarr")
    before = snapshot(store)
    cfg = _write(tmp_path, "c.toml", GOOD.replace("confinement = 1.0", "confinement = 1.1"))
    rc, _, err = cli(["run", cfg, "--out", store, "--resume", "--device", "cpu"], capsys)
    assert rc == ExitCode.STORE
    assert_message(err, "different config", "it differs in cell[0].confinement")
    assert snapshot(store) == before


def test_sweep_resume_with_another_spec_names_the_fields(guard, tmp_path, capsys):
    store = _copy(guard["sweep"], tmp_path, "s.zarr")
    before = snapshot(store)
    cfg = _write(tmp_path, "s.toml", SPEC.replace("[1.0, 1.375]", "[1.0, 1.5]"))
    rc, _, err = cli(["sweep", cfg, "--out", store, "--resume", "--device", "cpu"], capsys)
    assert rc == ExitCode.STORE
    assert_message(err, "different spec", "grid.confinement[1]")
    assert snapshot(store) == before


def _set_attr(store, key, value):
    import json
    meta = os.path.join(store, "zarr.json")
    doc = json.loads(open(meta, encoding="utf-8").read())
    doc["attributes"][key] = value
    with open(meta, "w", encoding="utf-8") as f:
        json.dump(doc, f)


@pytest.mark.parametrize("command", ["run", "sweep"])
def test_resume_of_another_version(guard, tmp_path, capsys, command):
    store = _copy(guard[command], tmp_path, "v.zarr")
    _set_attr(store, "package_version", "0.0.0-other")
    before = snapshot(store)
    src = guard["good"] if command == "run" else guard["spec"]
    rc, _, err = cli([command, src, "--out", store, "--resume", "--device", "cpu"], capsys)
    assert rc == ExitCode.STORE
    assert_message(err, "0.0.0-other" if command == "sweep" else "package_version")
    assert snapshot(store) == before


CORRUPT_ACTIONS = {
    "run-resume": lambda s, st: ["run", s["good"], "--out", st, "--resume", "--device", "cpu"],
    "sweep-resume": lambda s, st: ["sweep", s["spec"], "--out", st, "--resume",
                                   "--device", "cpu"],
    "sweep-dry-run": lambda s, st: ["sweep", s["spec"], "--out", st, "--dry-run",
                                    "--device", "cpu"],
    "plot": lambda s, st: ["plot", st, "--out", os.path.join(os.path.dirname(st), "figs")],
}


@pytest.mark.parametrize("action", list(CORRUPT_ACTIONS))
def test_a_corrupt_zarr_json_is_named(guard, tmp_path, capsys, action):
    kind = "run" if action.startswith("run") or action == "plot" else "sweep"
    store = _copy(guard[kind], tmp_path, "c.zarr")
    with open(store / "zarr.json", "w") as f:
        f.write('{"zarr_format": 3, "node_type": "gro')
    before = snapshot(store)
    rc, _, err = cli(CORRUPT_ACTIONS[action](guard, str(store)), capsys)
    assert rc == ExitCode.STORE
    assert_message(err, os.path.join(str(store), "zarr.json"), "corrupt")
    assert snapshot(store) == before


@pytest.mark.parametrize("command", ["run", "sweep", "plot"])
def test_a_foreign_directory_is_not_taken_for_a_store(guard, tmp_path, capsys, command):
    d = tmp_path / "mine"
    d.mkdir()
    (d / "thesis.tex").write_text("years of work")
    before = snapshot(d)
    argv = {"run": ["run", guard["good"], "--out", d, "--resume", "--device", "cpu"],
            "sweep": ["sweep", guard["spec"], "--out", d, "--resume", "--device", "cpu"],
            "plot": ["plot", d, "--out", tmp_path / "figs"]}[command]
    rc, _, err = cli(argv, capsys)
    assert rc == ExitCode.STORE
    assert "Traceback" not in err and str(d) in err
    assert snapshot(d) == before


def test_a_run_store_given_to_sweep_resume(guard, tmp_path, capsys):
    store = _copy(guard["run"], tmp_path, "r.zarr")
    before = snapshot(store)
    rc, _, err = cli(["sweep", guard["spec"], "--out", store, "--resume", "--device", "cpu"],
                     capsys)
    assert rc == ExitCode.STORE
    assert "Traceback" not in err and str(store) in err
    assert snapshot(store) == before


def test_a_sweep_store_given_to_run_resume(guard, tmp_path, capsys):
    store = _copy(guard["sweep"], tmp_path, "s.zarr")
    before = snapshot(store)
    rc, _, err = cli(["run", guard["good"], "--out", store, "--resume", "--device", "cpu"],
                     capsys)
    assert rc == ExitCode.STORE
    assert "Traceback" not in err and str(store) in err
    assert snapshot(store) == before


def test_a_locked_store(guard, tmp_path, capsys):
    from warp_metaboly.store import store_lock
    store = _copy(guard["run"], tmp_path, "l.zarr")
    before = snapshot(store)
    with store_lock(str(store)):
        rc, _, err = cli(["run", guard["good"], "--out", store, "--resume", "--device",
                          "cpu"], capsys)
    assert rc == ExitCode.STORE
    assert_message(err, str(store))
    assert snapshot(store) == before


def test_a_read_only_store(guard, tmp_path, capsys, monkeypatch):
    store = _copy(guard["run"], tmp_path, "ro.zarr")
    before = snapshot(store)
    real = os.access
    monkeypatch.setattr(os, "access",
                        lambda p, mode, **kw: False if os.path.abspath(p) == str(store)
                        else real(p, mode, **kw))
    rc, _, err = cli(["run", guard["good"], "--out", store, "--resume", "--device", "cpu"],
                     capsys)
    assert rc == ExitCode.BAD_INPUT
    assert_message(err, "read-only")
    assert snapshot(store) == before


def test_plot_of_a_missing_store(guard, tmp_path, capsys):
    rc, _, err = cli(["plot", tmp_path / "none.zarr", "--out", tmp_path / "f"], capsys)
    assert rc == ExitCode.STORE
    assert_message(err, "no store")


@pytest.mark.parametrize("flags, needle", [(["--cell", "7"], "--cell 7"),
                                           (["--kind", "phase"], "needs a sweep store")],
                         ids=["cell", "kind"])
def test_plot_flags_that_do_not_fit_the_store(guard, tmp_path, capsys, flags, needle):
    rc, _, err = cli(["plot", guard["run"], "--out", tmp_path / "f"] + flags, capsys)
    assert rc == ExitCode.BAD_INPUT
    assert_message(err, needle)


def test_plot_of_an_incomplete_store_says_so(guard, tmp_path, capsys):
    store = _copy(guard["run"], tmp_path, "part.zarr")
    _set_attr(store, "complete", False)
    rc, _, err = cli(["plot", store, "--out", tmp_path / "f", "--kind", "shapes"], capsys)
    assert rc == ExitCode.OK
    assert "Traceback" not in err
    assert "incomplete" in err and "--resume" in err
    rc, _, err = cli(["plot", guard["run"], "--out", tmp_path / "g", "--kind", "shapes"],
                     capsys)
    assert rc == ExitCode.OK and "incomplete" not in err


def test_a_sweep_store_whose_creation_stopped_is_planned_and_resumed(guard, tmp_path,
                                                                      capsys):
    store = _copy(guard["sweep"], tmp_path, "sk.zarr")
    shutil.rmtree(store / "status")          # created last: a kill before it
    rc, out, err = cli(["sweep", guard["spec"], "--out", store, "--dry-run", "--device",
                        "cpu"], capsys)
    assert rc == ExitCode.OK and "Traceback" not in err
    assert "creation was interrupted" in out
    rc, out, err = cli(["sweep", guard["spec"], "--out", store, "--resume", "--device",
                        "cpu"], capsys)
    assert rc == ExitCode.OK and "Traceback" not in err and "made anew" in err
    _same_sweep(store, guard["sweep"])


def test_a_run_store_whose_creation_stopped_is_resumed(guard, tmp_path, capsys):
    store = _copy(guard["run"], tmp_path, "sk.zarr")
    shutil.rmtree(store / "status")
    rc, _, err = cli(["run", guard["good"], "--out", store, "--resume", "--device", "cpu"],
                     capsys)
    assert rc == ExitCode.OK and "Traceback" not in err and "made anew" in err
    _same_run(store, guard["run"])


def _same_run(a, b):
    from warp_metaboly.store import read_store
    A, B = read_store(str(a)), read_store(str(b))
    assert A["attrs"]["complete"] is True
    for k in ("volume", "centroid_z", "rho", "status", "state"):
        assert np.array_equal(A[k], B[k], equal_nan=True), k


def _same_sweep(a, b):
    import zarr
    A, B = zarr.open_group(str(a), mode="r"), zarr.open_group(str(b), mode="r")
    assert A.attrs["complete"] is True
    for k in ("status", "speed", "volume_variation"):
        assert np.array_equal(np.asarray(A[k][:]), np.asarray(B[k][:]), equal_nan=True), k


# --------------------------------------------------------------------------- disk full
def _enospc(path):
    return OSError(errno.ENOSPC, "No space left on device", str(path))


def test_a_full_disk_during_a_run_leaves_it_resumable(guard, tmp_path, capsys, monkeypatch):
    from warp_metaboly import store as store_mod
    real = store_mod.StoreWriter.write_frame
    out = tmp_path / "full.zarr"

    def full(self, j, frame):
        if j >= 2:
            raise _enospc(out / "volume" / "c" / "0")
        return real(self, j, frame)
    monkeypatch.setattr(store_mod.StoreWriter, "write_frame", full)
    rc, _, err = cli(["run", guard["good"], "--out", out, "--device", "cpu"], capsys)
    assert rc == ExitCode.RESOURCES
    assert_message(err, "no space left", "--resume")
    monkeypatch.setattr(store_mod.StoreWriter, "write_frame", real)
    rc, _, err = cli(["run", guard["good"], "--out", out, "--resume", "--device", "cpu"],
                     capsys)
    assert rc == ExitCode.OK, err
    _same_run(out, guard["run"])


def test_a_full_disk_during_a_sweep_leaves_it_resumable(guard, tmp_path, capsys,
                                                         monkeypatch):
    from warp_metaboly import sweep_store
    real = sweep_store.write_batch
    out = tmp_path / "full.zarr"

    def full(path, lo, hi, values, status):
        if lo >= 1:
            raise _enospc(out / "speed" / "c" / "1")
        return real(path, lo, hi, values, status)
    monkeypatch.setattr(sweep_store, "write_batch", full)
    rc, _, err = cli(["sweep", guard["spec"], "--out", out, "--device", "cpu"], capsys)
    assert rc == ExitCode.RESOURCES
    assert_message(err, "no space left", "--resume")
    monkeypatch.setattr(sweep_store, "write_batch", real)
    rc, _, err = cli(["sweep", guard["spec"], "--out", out, "--resume", "--device", "cpu"],
                     capsys)
    assert rc == ExitCode.OK, err
    _same_sweep(out, guard["sweep"])


def test_a_full_disk_while_a_sweep_store_is_made(guard, tmp_path, capsys, monkeypatch):
    import zarr
    real = zarr.Group.create_array
    out = tmp_path / "full.zarr"

    def full(self, name, *a, **k):
        if name == "status":
            raise _enospc(out / "status")
        return real(self, name, *a, **k)
    monkeypatch.setattr(zarr.Group, "create_array", full)
    rc, _, err = cli(["sweep", guard["spec"], "--out", out, "--device", "cpu"], capsys)
    assert rc == ExitCode.RESOURCES
    assert_message(err, "no space left")
    monkeypatch.setattr(zarr.Group, "create_array", real)
    # what is left (nothing, or a store without results) is planned and resumed
    rc, out_, err = cli(["sweep", guard["spec"], "--out", out, "--dry-run", "--device",
                         "cpu"], capsys)
    assert rc == ExitCode.OK and "Traceback" not in err
    rc, _, err = cli(["sweep", guard["spec"], "--out", out, "--resume", "--device", "cpu"],
                     capsys)
    assert rc == ExitCode.OK, err
    _same_sweep(out, guard["sweep"])


def test_a_full_disk_while_a_run_store_is_made(guard, tmp_path, capsys, monkeypatch):
    from warp_metaboly import store as store_mod
    out = tmp_path / "full.zarr"

    def full(self, *a, **k):
        raise _enospc(out)
    monkeypatch.setattr(store_mod.StoreWriter, "__init__", full)
    rc, _, err = cli(["run", guard["good"], "--out", out, "--device", "cpu"], capsys)
    assert rc == ExitCode.RESOURCES
    assert_message(err, "no space left")


# --------------------------------------------------------------------------- sizes
BIG_GRID = """[numerics]
n_el = 6
steps_per_cycle = 10
cycles = 0.2
output_every = 2
[grid]
confinement = [{c}]
mu_bar = [{m}]
zeta = [{z}]
"""


def _big_grid(tmp_path):
    c = ", ".join(f"{x:.4f}" for x in np.linspace(0.9, 3.0, 100))
    m = ", ".join(f"{x:.4e}" for x in np.geomspace(1e-6, 1e-3, 100))
    z = ", ".join(f"{x:.4e}" for x in np.geomspace(1e-6, 1e-2, 100))
    return _write(tmp_path, "big.toml", BIG_GRID.format(c=c, m=m, z=z))


def test_dry_run_of_a_million_point_grid_is_quick_and_has_the_estimate(guard, tmp_path,
                                                                         capsys):
    spec = _big_grid(tmp_path)
    t0 = time.perf_counter()
    rc, out, err = cli(["sweep", spec, "--out", tmp_path / "b.zarr", "--dry-run", "--device",
                        "cpu"], capsys)
    wall = time.perf_counter() - t0
    assert rc == ExitCode.OK, err
    assert "points: 1000000 = confinement 100 × mu_bar 100 × zeta 100" in out
    assert "memory:" in out and "time:" in out and "warning: this takes" in out
    assert wall < 5.0, wall
    assert not (tmp_path / "b.zarr").exists()


def test_dry_run_of_a_million_point_grid_reads_a_store_there(guard, tmp_path, capsys):
    store = _copy(guard["sweep"], tmp_path, "s.zarr")
    before = snapshot(store)
    rc, out, err = cli(["sweep", _big_grid(tmp_path), "--out", store, "--dry-run",
                        "--device", "cpu"], capsys)
    assert rc == ExitCode.OK and "Traceback" not in err
    assert "2 of 2 points done; --resume would refuse it: it holds 2 points" in out
    assert snapshot(store) == before


def test_dry_run_of_a_million_point_grid_finds_a_bad_value(guard, tmp_path, capsys):
    spec = _big_grid(tmp_path)
    text = spec.read_text().replace("confinement = [0.9000", "confinement = [0.1000")
    spec.write_text(text)
    rc, _, err = cli(["sweep", spec, "--out", tmp_path / "b.zarr", "--dry-run"], capsys)
    assert rc == ExitCode.BAD_INPUT
    assert_message(err, "grid.confinement[0]", ">= 0.3")


def test_a_million_replicates_print_at_once(guard, tmp_path, capsys):
    spec = _write(tmp_path, "rep.toml", GOOD.replace('name = "tube"',
                                                     'name = "tube"\nreplicates = 1000000'))
    t0 = time.perf_counter()
    rc, out, err = cli(["sweep", spec, "--out", tmp_path / "r.zarr", "--dry-run",
                        "--device", "cpu"], capsys)
    assert rc == ExitCode.OK and time.perf_counter() - t0 < 5.0
    assert "points: 1000000" in out and "memory:" in out


def test_a_run_that_does_not_fit_is_refused_before_any_allocation(guard, tmp_path, capsys,
                                                                   monkeypatch):
    import warp_metaboly.batch as batch
    simulate = importlib.import_module("warp_metaboly.simulate")  # the module, not the function
    spec = _write(tmp_path, "rep.toml", GOOD.replace('name = "tube"',
                                                     'name = "tube"\nreplicates = 1000000'))

    def never(*a, **k):
        raise AssertionError("a batch was allocated")
    for mod in (batch, simulate):
        monkeypatch.setattr(mod, "make_batch", never)
    t0 = time.perf_counter()
    rc, _, err = cli(["run", spec, "--out", tmp_path / "r.zarr", "--device", "cpu"], capsys)
    assert rc == ExitCode.RESOURCES and time.perf_counter() - t0 < 5.0
    assert_message(err, "does not fit", "GiB", "--force")
    assert not (tmp_path / "r.zarr").exists()


@pytest.mark.parametrize("command", ["run", "sweep"])
def test_little_memory_refuses_and_force_insists(guard, tmp_path, capsys, monkeypatch,
                                                 command):
    from warp_metaboly import resources
    monkeypatch.setattr(resources, "available_memory", lambda: 1000)
    src = guard["good"] if command == "run" else guard["spec"]
    out = tmp_path / "o.zarr"
    rc, _, err = cli([command, src, "--out", out, "--device", "cpu"], capsys)
    assert rc == ExitCode.RESOURCES
    assert_message(err, "does not fit", "1 kB is available")
    assert not out.exists()
    rc, _, err = cli([command, src, "--out", out, "--device", "cpu", "--force"], capsys)
    assert rc == ExitCode.OK, err
    assert "warning (--force)" in err


def test_run_dry_run_prints_the_estimate_and_writes_nothing(guard, tmp_path, capsys):
    rc, out, err = cli(["run", guard["good"], "--out", tmp_path / "o.zarr", "--dry-run",
                        "--device", "cpu"], capsys)
    assert rc == ExitCode.OK and "Traceback" not in err
    assert "memory:" in out and "time:" in out and "nothing was computed" in out
    assert not (tmp_path / "o.zarr").exists()


def test_a_long_run_is_warned_of(guard, tmp_path, capsys):
    cfg = _write(tmp_path, "long.toml", "[numerics]\ncycles = 1000\noutput_every = 100\n"
                                        "[[cell]]\nreplicates = 100\n")
    rc, out, err = cli(["run", cfg, "--out", tmp_path / "o.zarr", "--dry-run", "--device",
                        "cpu"], capsys)
    assert rc == ExitCode.OK and "warning: this takes" in out and " h " in out


def test_device_bytes_are_what_warp_allocates():
    """resources.device_bytes_per_cell adds up the shapes of batch.py's and solver.py's
    arrays; measured here as the bytes two cells take beyond one."""
    import warp as wp
    from warp_metaboly.batch import make_batch
    from warp_metaboly.params import Cell, Numerics
    from warp_metaboly.resources import device_bytes_per_cell, snapshot_bytes_per_cell
    from warp_metaboly.solver import StepSolver

    def total(*objs):
        seen, n = set(), 0
        for o in objs:
            for v in list(vars(o).values()) + list(getattr(o, "arrays", {}).values()):
                if isinstance(v, wp.array) and id(v) not in seen:
                    seen.add(id(v))
                    n += v.capacity
        return n
    for num in (Numerics(n_el=6), Numerics(n_el=12, precision="f32"),
                Numerics(n_el=8, solver="lbfgs"), Numerics(n_el=6, motor_panels=3)):
        sizes = []
        for c in (1, 2):
            b = make_batch([Cell()] * c, num, device="cpu")
            sizes.append(total(b, StepSolver(b)))
        assert sizes[1] - sizes[0] == device_bytes_per_cell(num) - snapshot_bytes_per_cell(
            num), num


def test_the_rates_are_the_measured_files():
    import json
    from warp_metaboly.resources import RATES
    root = os.path.join(os.path.dirname(__file__), "..", "benchmarks", "results")
    for kind, name in (("cpu", "throughput_cpu.json"), ("cuda", "throughput_gpu_h200.json")):
        rows = json.load(open(os.path.join(root, name)))["rows"]
        for prec in ("f64", "f32"):
            want = tuple((r["batch"], round(r["cell_steps_per_s"], 1)) for r in rows
                         if r["precision"] == prec)
            assert RATES[(kind, prec)] == want, (kind, prec)


def test_the_whole_run_share_is_the_work_precision_files():
    """resources.WHOLE_RUN: a whole run's cell-steps per second over the steady rate, from
    the work-precision benchmark's n_el runs (one cell, the default scene)."""
    import dataclasses
    import json
    from warp_metaboly.batch import prep_steps, run_steps
    from warp_metaboly.params import Numerics
    from warp_metaboly.resources import WHOLE_RUN, rate
    from warp_metaboly.simulate import REST_STEPS
    root = os.path.join(os.path.dirname(__file__), "..", "benchmarks", "results")
    names = {f.name for f in dataclasses.fields(Numerics)}
    for kind, name in (("cpu", "work_precision_cpu.json"),
                       ("cuda", "work_precision_gpu_h200.json")):
        d = json.load(open(os.path.join(root, name)))
        base = {k: v for k, v in d["base"].items() if k in names}
        shares = []
        for r in d["runs"]:
            if r["knob"] == "n_el" and r["n_el"] >= 16:
                n = Numerics(**dict(base, n_el=r["n_el"]))
                steps = REST_STEPS + prep_steps(n) + run_steps(n)
                shares.append(steps / r["wall_time"] / rate(kind, "f64", 1, r["n_el"]))
        assert shares and all(abs(x / WHOLE_RUN[kind] - 1) < 0.25 for x in shares), shares


# --------------------------------------------------------------------------- scheduler
def _closed_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_an_unreachable_scheduler_leaves_no_store(guard, tmp_path, capsys):
    out = tmp_path / "o.zarr"
    rc, _, err = cli(["sweep", guard["spec"], "--out", out, "--scheduler",
                      f"tcp://127.0.0.1:{_closed_port()}", "--device", "cpu"], capsys)
    assert rc == ExitCode.RESOURCES
    assert_message(err, "no Dask scheduler answers", "nothing was written")
    assert not out.exists()


def test_a_scheduler_address_that_is_not_one(guard, tmp_path, capsys):
    rc, _, err = cli(["sweep", guard["spec"], "--out", tmp_path / "o.zarr", "--scheduler",
                      "tcp://127.0.0.1:notaport", "--device", "cpu"], capsys)
    assert rc == ExitCode.BAD_INPUT
    assert_message(err, "not an address")


def test_a_scheduler_lost_after_the_store_was_made(guard, tmp_path, capsys, monkeypatch):
    from warp_metaboly import cli_errors, sweep
    monkeypatch.setattr(cli_errors, "probe_scheduler", lambda a, timeout=5.0: None)

    def lost(*a, **k):
        raise OSError("Timed out trying to connect to tcp://10.0.0.1:8786 after 30 s")
        yield  # noqa: unreachable - a generator, as sweep._execute is
    monkeypatch.setattr(sweep, "_execute", lost)
    out = tmp_path / "o.zarr"
    rc, _, err = cli(["sweep", guard["spec"], "--out", out, "--scheduler",
                      "tcp://10.0.0.1:8786", "--device", "cpu"], capsys)
    assert rc in (ExitCode.RESOURCES, ExitCode.STORE)
    assert "Traceback" not in err and "Timed out" in err
    assert not out.exists()                 # nothing computed: the skeleton is removed


# --------------------------------------------------------------------------- interrupt
def test_ctrl_c_in_a_run_is_resumable(guard, tmp_path, capsys, monkeypatch):
    from warp_metaboly import store as store_mod
    real = store_mod.StoreWriter.write_frame
    out = tmp_path / "int.zarr"

    def stop(self, j, frame):
        if j == 2:
            raise KeyboardInterrupt
        return real(self, j, frame)
    monkeypatch.setattr(store_mod.StoreWriter, "write_frame", stop)
    rc, _, err = cli(["run", guard["good"], "--out", out, "--device", "cpu"], capsys)
    assert rc == ExitCode.INTERRUPTED
    assert_message(err, "interrupted", "--resume", lines=1)
    monkeypatch.setattr(store_mod.StoreWriter, "write_frame", real)
    rc, _, err = cli(["run", guard["good"], "--out", out, "--resume", "--device", "cpu"],
                     capsys)
    assert rc == ExitCode.OK, err
    _same_run(out, guard["run"])


def test_ctrl_c_in_a_sweep_is_resumable(guard, tmp_path, capsys, monkeypatch):
    from warp_metaboly import sweep_store
    real = sweep_store.write_batch
    out = tmp_path / "int.zarr"

    def stop(path, lo, hi, values, status):
        if lo >= 1:
            raise KeyboardInterrupt
        return real(path, lo, hi, values, status)
    monkeypatch.setattr(sweep_store, "write_batch", stop)
    rc, _, err = cli(["sweep", guard["spec"], "--out", out, "--device", "cpu"], capsys)
    assert rc == ExitCode.INTERRUPTED
    assert_message(err, "interrupted", "--resume", lines=1)
    monkeypatch.setattr(sweep_store, "write_batch", real)
    rc, _, err = cli(["sweep", guard["spec"], "--out", out, "--resume", "--device", "cpu"],
                     capsys)
    assert rc == ExitCode.OK, err
    _same_sweep(out, guard["sweep"])


def _cmd(*args):
    return [sys.executable, "-m", "warp_metaboly", *map(str, args)]


def test_sigint_ends_a_run_with_one_line_and_130(guard, tmp_path):
    cfg = _write(tmp_path, "long.toml", GOOD.replace("cycles = 0.4", "cycles = 2000.0")
                 .replace("output_every = 1", "output_every = 10"))
    out = tmp_path / "sig.zarr"
    # from a scratch cwd, as every child here: from a source checkout python -m would import
    # the unbuilt tree (kernels/ is mapped into the package only when installed)
    # SIGINT at its default in the child, as in a terminal's foreground job: a suite started
    # in the background without job control (`nohup pytest &`) ignores SIGINT, and a child
    # inherits that, so the run would never see the signal
    p = subprocess.Popen(_cmd("run", cfg, "--out", out, "--device", "cpu"), cwd=tmp_path,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    line = p.stdout.readline()                # the first progress line: the run is under way
    assert "step" in line, line
    time.sleep(0.5)
    assert p.poll() is None, "the run ended before it could be interrupted"
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == ExitCode.INTERRUPTED, err
    assert "Traceback" not in err
    ours = [ln for ln in err.splitlines() if ln.startswith("warp-metaboly")]
    assert len(ours) == 1 and "interrupted" in ours[0] and "--resume" in ours[0]
    from warp_metaboly.store import read_store
    st = read_store(str(out))
    assert st["attrs"]["complete"] is False and (st["status"][:, 0] >= 0).all()


@pytest.mark.parametrize("argv, code, needle", [
    (["run", "grid.confinement=[1.0]", "--out", "x.zarr"], 2, "no such file"),
    (["sweep", "nofile.toml", "--out", "x.zarr", "--dry-run"], 2, "no such file"),
], ids=["run-toml-text", "sweep-missing"])
def test_as_a_subprocess(tmp_path, argv, code, needle):
    r = subprocess.run(_cmd(*argv), cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert r.returncode == code and needle in r.stderr and "Traceback" not in r.stderr
    assert os.listdir(tmp_path) == []


# --------------------------------------------------------------------------- cells failed
def test_a_run_whose_cell_failed_exits_cells_failed(guard, tmp_path, capsys):
    cfg = _write(tmp_path, "fail.toml", FAILING.replace("cycles = 0.4", "cycles = 0.25")
                 .replace("steps_per_cycle = 10", "steps_per_cycle = 20")
                 .replace("squeeze_cycles = 0.0", "squeeze_cycles = 0.25"))
    out = tmp_path / "f.zarr"
    rc, _, err = cli(["run", cfg, "--out", out, "--device", "cpu"], capsys)
    assert rc == ExitCode.CELLS_FAILED, err
    assert_message(err, "1 of 1 cells failed", "'tube'")
    from warp_metaboly.store import read_store
    assert read_store(str(out))["attrs"]["complete"] is True


def test_a_sweep_with_a_failed_point_exits_cells_failed(guard, tmp_path, capsys):
    spec = _write(tmp_path, "fail.toml", TINY_SWEEP_NUMERICS
                  + '[[cell]]\nname = "ok"\nconfinement = 1.0\n'
                    '[[cell]]\nname = "soft"\nconfinement = 0.7\nk_contact = 1e-6\n')
    out = tmp_path / "f.zarr"
    rc, _, err = cli(["sweep", spec, "--out", out, "--device", "cpu"], capsys)
    assert rc == ExitCode.CELLS_FAILED, err
    assert_message(err, "1 of 2 cells failed", "'soft'")


def test_failed_cells_are_counted_from_the_status():
    from warp_metaboly.cli import _failed_cells
    from warp_metaboly.solver import CONVERGED, FAILED, PENETRATED, RECOVERED
    assert _failed_cells("run", np.array([[CONVERGED, RECOVERED]]), ["a"], "s") == 0
    st = np.array([[CONVERGED, FAILED], [CONVERGED, CONVERGED], [PENETRATED, CONVERGED]])
    assert _failed_cells("run", st, ["a", "b", "c"], "s") == ExitCode.CELLS_FAILED
    assert _failed_cells("sweep", np.array([CONVERGED, -1]), ["a", "b"], "s") == 0
