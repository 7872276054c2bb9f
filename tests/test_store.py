"""warp_metaboly.store: the zarr v3 store, read back by zarr, read_store and xarray."""
import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
import zarr

from warp_metaboly import units
from warp_metaboly.params import Activation, Cell
from warp_metaboly.store import (FRAME_VARIABLES, NOT_COMPUTED, VARIABLES, StoreExistsError,
                                 StoreWriter, cell_coords, last_complete_frame, open_store,
                                 read_store)

N_CELLS, N_TIMES, N_NODES = 3, 4, 5
CELLS = [Cell(confinement=0.875), Cell(confinement=1.8, mu_bar=1e-4), Cell()]
NAMES = ["d=0.875", "d=1.8 µ", "free"]
U = np.linspace(0.0, 1.0, N_NODES)
ATTRS = {"config": {"numerics": {"n_el": 16}, "cell": [{"name": "a", "r": math.inf}]},
         "package_version": "0.1.0", "device": "cpu", "precision": "f64",
         "np_float": np.float32(0.5), "np_int": np.int64(7), "nan": float("nan"),
         "arr": np.arange(3), "tup": (1, 2.0), "path": Path("/x/y")}


def make(path, **kw):
    args = dict(n_cells=N_CELLS, n_times=N_TIMES, n_nodes=N_NODES, u_nodes=U,
                cell_coords=cell_coords(CELLS, NAMES), attrs=ATTRS)
    args.update(kw)
    return StoreWriter(path, **args)


def frame(ti, n_cells=N_CELLS):
    f = {name: np.full((n_cells,), 10.0 * ti + 1.0) + np.arange(n_cells)
         for name in FRAME_VARIABLES if VARIABLES[name][0] == ("cell", "time")}
    f["iterations"] = np.arange(n_cells) + ti
    f["status"] = np.zeros(n_cells, dtype=int)
    for name in ("rho", "z", "psi", "gamma"):
        f[name] = np.arange(n_cells * N_NODES, dtype=float).reshape(n_cells, N_NODES) + ti
    return f


@pytest.fixture
def store(tmp_path):
    path = tmp_path / "run.zarr"
    w = make(path)
    for ti in range(N_TIMES):
        w.write_frame(ti, frame(ti))
    w.write_cell_summary("final_status", np.array([0, 0, 1]))
    w.close()
    return path


def test_initial_fill_and_incomplete(tmp_path):
    path = tmp_path / "s.zarr"
    w = make(path)
    d = read_store(path)
    assert d["attrs"]["complete"] is False
    assert np.isnan(d["rho"]).all() and d["rho"].shape == (N_CELLS, N_TIMES, N_NODES)
    assert np.isnan(d["t"]).all() and np.isnan(d["energy"]).all()
    assert (d["status"] == NOT_COMPUTED).all() and d["status"].dtype == np.int8
    assert (d["iterations"] == -1).all() and d["iterations"].dtype == np.int32
    assert last_complete_frame(path) == -1
    w.write_frame(0, frame(0))
    w.write_frame(2, frame(2))
    assert last_complete_frame(path) == 0        # frame 1 missing: prefix ends at 0
    w.close()
    assert read_store(path)["attrs"]["complete"] is True


def test_values_round_trip(store):
    d = read_store(store)
    for ti in range(N_TIMES):
        f = frame(ti)
        for name, v in f.items():
            np.testing.assert_array_equal(d[name][:, ti], v, err_msg=name)
    np.testing.assert_array_equal(d["u"], U)
    np.testing.assert_array_equal(d["final_status"], [0, 0, 1])
    assert d["final_status"].dtype == np.int8
    assert last_complete_frame(store) == N_TIMES - 1


def test_cell_coordinates(store):
    d = read_store(store)
    np.testing.assert_array_equal(d["confinement"], [0.875, 1.8, np.nan])
    np.testing.assert_allclose(d["capillary_radius"][:2], [0.875 * 4.5, 1.8 * 4.5])
    assert np.isnan(d["capillary_radius"][2])          # inf (no wall) stored as NaN
    np.testing.assert_array_equal(d["mu_bar"], [1e-5, 1e-4, 1e-5])
    np.testing.assert_array_equal(d["zeta"], [5e-5] * 3)
    np.testing.assert_array_equal(d["period"], [Activation().period] * 3)
    assert d["activation"].dtype.kind == "U" and list(d["activation"]) == ["euglena"] * 3
    assert list(d["name"]) == NAMES


def test_inf_capillary_radius_is_stored_as_nan(tmp_path):
    cc = cell_coords(CELLS, NAMES)
    cc["capillary_radius"] = np.array([1.0, 2.0, np.inf])
    make(tmp_path / "s.zarr", cell_coords=cc).close()
    assert np.isnan(read_store(tmp_path / "s.zarr")["capillary_radius"][2])


def test_attrs_json_safe(store):
    a = read_store(store)["attrs"]
    assert a["config"] == {"numerics": {"n_el": 16}, "cell": [{"name": "a", "r": "inf"}]}
    assert a["np_float"] == 0.5 and a["np_int"] == 7 and a["nan"] == "nan"
    assert a["arr"] == [0, 1, 2] and a["tup"] == [1, 2.0] and a["path"] == "/x/y"
    assert a["store_format"] == "warp_metaboly.store/1" and a["status_not_computed"] == -1
    raw = json.loads((store / "zarr.json").read_text())
    json.dumps(raw, allow_nan=False)       # strict JSON, no NaN/Infinity tokens in attrs


def test_chunks_one_time_index_all_cells(tmp_path):
    path = tmp_path / "s.zarr"
    w = make(path)
    w.write_frame(2, frame(2))
    g = zarr.open_group(path, mode="r")
    assert g["rho"].chunks == (N_CELLS, 1, N_NODES)
    assert g["energy"].chunks == (N_CELLS, 1)
    assert g["t"].chunks == (N_CELLS, 1)
    # only frame 2's chunks exist on disk
    assert sorted(p.name for p in (path / "rho" / "c" / "0").iterdir()) == ["2"]
    assert sorted(p.name for p in (path / "status" / "c" / "0").iterdir()) == ["2"]
    w.close()


def test_xarray_reads_dims_coords_units(store):
    with warnings.catch_warnings():
        warnings.simplefilter("error")           # consolidated: no fallback warning
        ds = xr.open_zarr(store)
    assert ds.rho.dims == ("cell", "time", "node")
    assert ds.energy.dims == ("cell", "time")
    assert dict(ds.sizes) == {"cell": N_CELLS, "time": N_TIMES, "node": N_NODES}
    for c in ("confinement", "capillary_radius", "mu_bar", "zeta", "activation", "name",
              "period", "u", "t"):
        assert c in ds.coords and c not in ds.data_vars, c
    for v in ("rho", "z", "psi", "gamma", "energy", "status", "iterations", "final_status"):
        assert v in ds.data_vars, v
    assert [str(x) for x in ds.activation.values] == ["euglena"] * 3
    assert all(isinstance(x, str) for x in ds.activation.values)
    assert list(ds["name"].values) == NAMES
    assert ds.rho.attrs["units"] == "um" and ds.t.attrs["units"] == "s"
    assert ds.zeta.attrs["units"] == "nN*s/um^5" and ds.psi.attrs["units"] == "rad"
    assert ds.t.dtype == np.float64 and ds.status.dtype == np.int8   # no CF decoding
    assert "units" not in ds.status.attrs and "long_name" in ds.status.attrs
    assert ds.attrs["complete"] is True
    np.testing.assert_array_equal(ds.rho.isel(time=1).values, frame(1)["rho"])
    sel = ds.rho.where(ds.confinement.isnull().compute(), drop=True)   # dask-backed if installed
    assert list(sel["name"].values) == ["free"]


def test_variable_attrs_match_VARIABLES(store):
    d = read_store(store)
    for name, attrs in d["var_attrs"].items():
        dims, unit, long_name = VARIABLES[name]
        assert attrs.get("units", "") == unit and attrs["long_name"] == long_name
        assert list(open_store(store)[name].metadata.dimension_names) == list(dims)
        assert d[name].ndim == len(dims)


def test_every_unit_string_is_a_known_unit():
    for name, (_, unit, _) in VARIABLES.items():
        if unit:
            units.unit_quantity(unit)          # raises if the table lacks it


def test_existing_store_untouched_without_overwrite(store):
    before = read_store(store)
    files = sorted(str(p.relative_to(store)) for p in store.rglob("*"))
    with pytest.raises(StoreExistsError) as e:
        make(store)
    assert isinstance(e.value, FileExistsError) and "overwrite" in str(e.value)
    after = read_store(store)
    assert sorted(str(p.relative_to(store)) for p in store.rglob("*")) == files
    np.testing.assert_array_equal(after["rho"], before["rho"])
    assert after["attrs"] == before["attrs"]


def test_overwrite_replaces_but_never_deletes_foreign_dirs(store, tmp_path):
    w = make(store, overwrite=True)
    assert np.isnan(read_store(store)["rho"]).all()
    w.close()
    other = tmp_path / "not_a_store"
    other.mkdir()
    (other / "precious.txt").write_text("keep")
    with pytest.raises(FileExistsError):
        make(other, overwrite=True)
    assert (other / "precious.txt").read_text() == "keep"


def test_float32(tmp_path):
    w = make(tmp_path / "s.zarr", dtype=np.float32)
    w.write_frame(0, frame(0))
    w.close()
    d = read_store(tmp_path / "s.zarr")
    assert d["rho"].dtype == np.float32 and d["energy"].dtype == np.float32
    assert d["t"].dtype == np.float64 and d["u"].dtype == np.float64


def test_partial_frame_keeps_fill(tmp_path):
    w = make(tmp_path / "s.zarr")
    w.write_frame(1, {"t": np.ones(N_CELLS), "status": np.array([0, 3, 0])})
    d = read_store(tmp_path / "s.zarr")
    np.testing.assert_array_equal(d["status"][:, 1], [0, 3, 0])
    assert np.isnan(d["rho"][:, 1]).all() and (d["iterations"][:, 1] == -1).all()


@pytest.mark.parametrize("bad, exc", [
    ({"rho": np.zeros((N_CELLS, N_NODES + 1))}, ValueError),
    ({"energy": np.zeros(N_CELLS + 1)}, ValueError),
    ({"speed": np.zeros(N_CELLS)}, KeyError),
    ({"iterations": np.array([1.0, np.nan, 2.0])}, ValueError),
    ({"iterations": np.array([1.5, 1.0, 2.0])}, ValueError),
    ({"status": np.array([0, 300, 0])}, ValueError),
    ({"energy": np.array(["a", "b", "c"])}, ValueError),
])
def test_write_frame_checks_before_writing(tmp_path, bad, exc):
    w = make(tmp_path / "s.zarr")
    f = {"t": np.ones(N_CELLS), "status": np.zeros(N_CELLS, int)}
    f.update(bad)
    with pytest.raises(exc):
        w.write_frame(0, f)
    d = read_store(tmp_path / "s.zarr")
    assert np.isnan(d["t"]).all() and (d["status"] == -1).all()   # nothing written


def test_write_frame_requires_status_and_index(tmp_path):
    w = make(tmp_path / "s.zarr")
    with pytest.raises(KeyError, match="status"):
        w.write_frame(0, {"t": np.ones(N_CELLS)})
    with pytest.raises(IndexError):
        w.write_frame(N_TIMES, frame(0))
    w.close()
    with pytest.raises(RuntimeError):
        w.write_frame(0, frame(0))


def test_context_manager_marks_incomplete_on_error(tmp_path):
    with pytest.raises(ZeroDivisionError):
        with make(tmp_path / "s.zarr") as w:
            w.write_frame(0, frame(0))
            1 / 0
    assert read_store(tmp_path / "s.zarr")["attrs"]["complete"] is False


def test_summaries(tmp_path):
    w = make(tmp_path / "s.zarr")
    w.write_cell_summary("wall_time", np.array([1.0, 2.0, 3.0]))
    w.write_cell_summary("speed", np.array([0.1, 0.2, 0.3]), units="um/s", long_name="speed")
    with pytest.raises(ValueError):
        w.write_cell_summary("speed2", np.zeros(N_CELLS))          # undocumented
    with pytest.raises(ValueError):
        w.write_cell_summary("rho", np.zeros(N_CELLS))             # not a summary
    with pytest.raises(ValueError):
        w.write_cell_summary("attrs", np.zeros(N_CELLS), units="", long_name="x")
    with pytest.raises(ValueError):
        w.write_cell_summary("final_status", np.zeros(N_CELLS + 1, int))
    w.close()
    ds = xr.open_zarr(tmp_path / "s.zarr")
    assert ds.speed.attrs["units"] == "um/s" and ds.speed.dims == ("cell",)
    assert "confinement" in ds.speed.coords


def test_reopen_resumes(tmp_path):
    path = tmp_path / "s.zarr"
    w = make(path)
    w.write_frame(0, frame(0))
    w.write_frame(1, frame(1))
    w.close(complete=False)
    assert last_complete_frame(path) == 1
    w = StoreWriter.reopen(path)
    assert read_store(path)["attrs"]["complete"] is False
    for ti in range(last_complete_frame(path) + 1, N_TIMES):
        w.write_frame(ti, frame(ti))
    w.close()
    d = read_store(path)
    assert d["attrs"]["complete"] is True and last_complete_frame(path) == N_TIMES - 1
    np.testing.assert_array_equal(d["rho"][:, 3], frame(3)["rho"])


@pytest.mark.parametrize("change", [
    {"cell_coords": {k: v for k, v in cell_coords(CELLS, NAMES).items() if k != "zeta"}},
    {"cell_coords": {**cell_coords(CELLS, NAMES), "foo": np.zeros(N_CELLS)}},
    {"cell_coords": {**cell_coords(CELLS, NAMES), "name": np.array(["a", "a", "b"])}},
    {"cell_coords": {**cell_coords(CELLS, NAMES), "mu_bar": np.zeros(N_CELLS + 1)}},
    {"cell_coords": {**cell_coords(CELLS, NAMES), "activation": np.array([1, 2, 3])}},
    {"cell_coords": {**cell_coords(CELLS, NAMES), "capillary_radius": np.ones(N_CELLS)}},
    {"u_nodes": U[::-1]},
    {"u_nodes": U[:-1]},
    {"attrs": {"complete": True}},
    {"attrs": {"obj": object()}},
    {"dtype": np.int32},
    {"n_times": 0},
])
def test_constructor_validates_before_touching_disk(tmp_path, change):
    path = tmp_path / "s.zarr"
    with pytest.raises((ValueError, TypeError)):
        make(path, **change)
    assert not path.exists()


def test_open_store_missing(tmp_path):
    with pytest.raises(FileNotFoundError):
        open_store(tmp_path / "nothing.zarr")


def test_status_is_written_last(tmp_path):
    """A crash while writing a frame's arrays leaves that frame's status at −1."""
    path = tmp_path / "s.zarr"
    w = make(path)
    order = []

    class Spy:
        def __init__(self, group):
            self.group = group

        def __getitem__(self, name):
            arr = self.group[name]

            class A:
                ndim = arr.ndim

                def with_config(self, config):
                    return self

                def __setitem__(self, key, value):
                    order.append(name)
                    if name == "gamma":
                        raise OSError("disk full")
                    arr[key] = value
            return A()

    w._group = Spy(w._group)
    with pytest.raises(OSError):
        w.write_frame(0, {"status": np.zeros(N_CELLS, int), "gamma": np.zeros((N_CELLS, N_NODES)),
                          "t": np.ones(N_CELLS)})
    assert "status" not in order
    assert last_complete_frame(path) == -1
    w._group = w._group.group
    w.write_frame(0, frame(0))
    assert last_complete_frame(path) == 0


def test_read_store_names_a_damaged_chunk(store):
    """A changed byte is a checksum error named by array and chunk, not another number."""
    from warp_metaboly.exitcodes import ExitCode
    from warp_metaboly.integrity import StoreIntegrityError
    chunk = store / "rho" / "c" / "0" / "2" / "0"
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x01
    chunk.write_bytes(bytes(data))
    with pytest.raises(StoreIntegrityError, match=r"rho chunk \(0, 2, 0\)") as e:
        read_store(store)
    assert e.value.code == ExitCode.STORE
