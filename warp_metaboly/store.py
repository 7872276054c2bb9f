"""The one store format: a zarr v3 group that ``xarray.open_zarr(path)`` reads as a Dataset.

Layout (all quantities in kernel units µm, s, nN; each array has ``dimension_names``, a
``units`` attribute (absent for strings and codes) and a ``long_name``)::

    <path>/zarr.json              root attrs: the caller's attrs (JSON-safe) + store_format,
                                  complete, status_not_computed, units_system
    cell coordinates  (cell,)     confinement [1], capillary_radius [um], mu_bar [s/um],
                                  zeta [nN*s/um^5], activation (str), name (str),
                                  optionally period [s]
    node coordinate   (node,)     u [1]
    time coordinate   (cell, time)  t [s]  (per cell: Δt = T/steps_per_cycle differs)
    per frame         (cell, time)  centroid_z, volume, area, max_radius, contact_length,
                                  flow_rate, friction_force, hydraulic_force, energy,
                                  iterations (int32), status (int8)
    per frame & node  (cell, time, node)  rho, z, psi, gamma
    per cell summary  (cell,)     written by write_cell_summary (final_status, steps_done,
                                  wall_time, the error bars speed_coarse,
                                  speed_error_estimate [um/s] and settled (bool), or any
                                  name given with units and long_name)

Conventions:

* **No wall** is NaN in both ``confinement`` and ``capillary_radius`` (``Cell`` says
  ``confinement=None`` and ``capillary_radius=inf``; the writer stores inf as NaN, so one test
  ``isnan(confinement)`` finds the free cells and plots need no inf handling).
* Float arrays start as NaN; ``iterations``, ``status`` and the integer summaries start as
  :data:`NOT_COMPUTED` (−1). Codes ≥ 0 belong to the solver.
* **Commit order**: :meth:`StoreWriter.write_frame` writes ``status`` last, so a frame whose
  ``status`` is not −1 for every cell is complete; :func:`last_complete_frame` gives the end
  of the complete prefix; a resumed run restarts there, or before the first frame with a
  damaged chunk (``integrity.verify_store``).
* **Chunks**: one time index per chunk and all cells (and all nodes) in it, so each frame
  write fills whole chunks of its own; cell coordinates and summaries are one chunk.
* Coordinates are declared through the ``coordinates`` attribute of every data variable
  (the CF way xarray decodes), so ``ds.confinement``, ``ds.name``, ``ds.t``, ``ds.u`` appear
  as coords. Strings use zarr v3's variable-length ``string`` dtype.
* **Checksums**: every chunk is zstd-compressed and then carries zarr v3's ``crc32c``
  checksum (:data:`COMPRESSORS`); every chunk written is a file, fill values included, so a
  missing file is a lost chunk (:mod:`warp_metaboly.integrity` verifies a store).
* **Overwrite** replaces only a store this package wrote (its ``store_format``) or an empty
  directory (:func:`remove_store`); anything else is refused and left as it is.
* :meth:`StoreWriter.close` sets ``complete = True`` and writes zarr's consolidated metadata
  (so xarray opens the finished store without a warning); an unfinished store opens too,
  with xarray's "no consolidated metadata" RuntimeWarning (pass ``consolidated=False``).
"""
from __future__ import annotations

import dataclasses
import enum
import json
import math
import operator
import os
import shutil
import socket
import time
import warnings
from typing import Any, Mapping, Sequence

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec, ZstdCodec

from .exitcodes import ExitCode, UserFacingError
from .integrity import StoreIntegrityError, damaged_chunks
# the layout's names are re-exported: store.VARIABLES, store.CELL_COORDS, ... are public paths
from .store_layout import (CELL_COORDS, FRAME_VARIABLES, INT_CELL_COORDS,  # noqa: F401
                           NOT_COMPUTED, REQUIRED_CELL_COORDS, STORE_FORMAT, SUMMARY_VARIABLES, VARIABLES)

__all__ = ["VARIABLES", "CELL_COORDS", "REQUIRED_CELL_COORDS", "FRAME_VARIABLES",
           "SUMMARY_VARIABLES", "NOT_COMPUTED", "STORE_FORMAT", "StoreExistsError",
           "StoreWriter", "open_store", "read_store", "last_complete_frame", "cell_coords",
           "json_safe", "store_lock", "StoreLockedError", "COMPRESSORS", "WRITE_CONFIG",
           "writable", "remove_store", "check_replaceable", "ResumeOverwriteError",
           "refuse_resume_overwrite"]

#: the bytes→bytes codecs of every array: zstd, then the crc32c checksum of the compressed
#: chunk (a flipped byte or a cut file is found when the chunk is read or verified)
COMPRESSORS = (ZstdCodec(), Crc32cCodec())
#: every chunk written becomes a file, also one equal to the fill value, so that a chunk file
#: that is missing is a chunk lost, not one left at its fill (integrity.verify_store)
WRITE_CONFIG = {"write_empty_chunks": True}
_STRING_VARS = ("activation", "name")
_BOOL_VARS = ("settled",)
_COORDS = CELL_COORDS + ("u", "t")
_INT_DTYPES = {"iterations": np.int32, "status": np.int8, "final_status": np.int8,
               "steps_done": np.int64}
_RESERVED_NAMES = ("attrs", "var_attrs")
_RESERVED_ATTRS = ("store_format", "complete", "status_not_computed", "units_system")


class StoreExistsError(FileExistsError, UserFacingError):
    """The store path exists and ``overwrite`` was not requested, or it is not a store this
    package wrote (which ``overwrite`` never deletes)."""

    code = ExitCode.STORE


class ResumeOverwriteError(ValueError, UserFacingError):
    """``resume`` and ``overwrite`` were both asked for."""

    code = ExitCode.BAD_INPUT


def refuse_resume_overwrite(resume: bool, overwrite: bool) -> None:
    """Raise :class:`ResumeOverwriteError` when both are set (before anything is touched)."""
    if resume and overwrite:
        raise ResumeOverwriteError("resume and overwrite exclude each other (--resume "
                                   "completes the store, --overwrite replaces it): give one "
                                   "of them; nothing was changed")


def writable(arr: zarr.Array) -> zarr.Array:
    """``arr`` with :data:`WRITE_CONFIG` (zarr takes the write config when an array is
    opened, not from its metadata)."""
    return arr.with_config(WRITE_CONFIG)


def check_replaceable(path) -> None:
    """Raise :class:`StoreExistsError` naming ``path`` unless it is an empty directory or a
    store this package wrote: a directory whose root ``zarr.json`` carries a
    ``warp_metaboly.store/`` format and whose entries are all zarr nodes (a file of the
    user's beside the arrays is refused too)."""
    p = os.fspath(path)
    why = _foreign(p)
    if why:
        raise StoreExistsError(f"{p!r} {why}; refusing to replace it (nothing was changed). "
                               f"Choose another output path, or move it away yourself.")


def _foreign(p: str) -> str | None:
    if os.path.islink(p):
        return "is a symbolic link"
    if not os.path.isdir(p):
        return "is not a directory"
    entries = os.listdir(p)
    if not entries:
        return None
    meta = os.path.join(p, "zarr.json")
    if not os.path.isfile(meta):
        return "is a directory that is not a zarr store (no zarr.json)"
    try:
        with open(meta, encoding="utf-8") as f:
            fmt = json.load(f).get("attributes", {}).get("store_format")
    except (OSError, ValueError, AttributeError) as e:
        return f"has an unreadable zarr.json ({type(e).__name__}), so it is not known to be " \
               f"a warp_metaboly store"
    if not (isinstance(fmt, str) and fmt.startswith(STORE_FORMAT.split("/")[0] + "/")):
        return f"is a zarr store that warp_metaboly did not write (store_format {fmt!r})"
    for name in entries:
        sub = os.path.join(p, name)
        if name == "zarr.json":
            continue
        if os.path.islink(sub) or not os.path.isdir(sub) or not (
                set(os.listdir(sub)) <= {"zarr.json", "c"}):
            return f"holds {name!r}, which is not part of a warp_metaboly store"
    return None


def remove_store(path) -> None:
    """Delete ``path`` after :func:`check_replaceable`."""
    check_replaceable(path)
    shutil.rmtree(os.fspath(path))


# ---------------------------------------------------------------------------------------

def json_safe(obj: Any) -> Any:
    """A JSON-serializable copy of ``obj``: numpy scalars/arrays → Python numbers/lists,
    tuples → lists, non-finite floats → "nan"/"inf"/"-inf" (the params.to_dict spelling),
    dataclasses → dicts, Paths → str, enums → their value. Other objects raise TypeError."""
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, np.generic):
        return json_safe(obj.item())
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        if math.isnan(obj):
            return "nan"
        if math.isinf(obj):
            return "inf" if obj > 0 else "-inf"
        return float(obj)
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, Mapping):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return json_safe(dataclasses.asdict(obj))
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, enum.Enum):
        return json_safe(obj.value)
    raise TypeError(f"cannot store {type(obj).__name__} {obj!r} in the store attrs")


def cell_coords(cells: Sequence, names: Sequence[str],
                numerics: Sequence | None = None) -> dict[str, np.ndarray]:
    """The cell coordinates of :class:`StoreWriter` for a list of ``params.Cell`` (with
    ``numerics``, one ``params.Numerics`` per cell: its resolution too)."""
    if len(cells) != len(names):
        raise ValueError(f"{len(cells)} cells but {len(names)} names")
    nan = float("nan")
    res = {} if numerics is None else {
        k: np.array([getattr(m, k) for m in numerics], dtype=np.int64) for k in INT_CELL_COORDS}
    return {
        "confinement": np.array([nan if not c.has_wall else c.wall_confinement
                                 for c in cells], dtype=np.float64),
        "capillary_radius": np.array([nan if not c.has_wall else c.capillary_radius
                                      for c in cells], dtype=np.float64),
        "mu_bar": np.array([c.mu_bar for c in cells], dtype=np.float64),
        "zeta": np.array([c.zeta for c in cells], dtype=np.float64),
        "activation": np.array([c.activation.kind for c in cells], dtype=str),
        "name": np.array(list(names), dtype=str),
        "period": np.array([c.activation.period for c in cells], dtype=np.float64),
        **res,
    }


def _var_attrs(name: str, units: str, long_name: str, coords: Sequence[str]) -> dict:
    attrs: dict[str, Any] = {"long_name": long_name}
    if units:
        attrs["units"] = units
    if name in _INT_DTYPES:
        attrs["not_computed"] = NOT_COMPUTED
    if coords:
        attrs["coordinates"] = " ".join(coords)
    return attrs


def _as_int(name: str, values: Any, dtype, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(values)
    if arr.shape != shape:
        raise ValueError(f"{name}: shape {arr.shape}, expected {shape}")
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
            raise ValueError(f"{name}: must hold integers, got {arr!r}")
    elif arr.dtype.kind not in "iub":
        raise ValueError(f"{name}: must hold integers, got dtype {arr.dtype}")
    info = np.iinfo(dtype)
    if arr.size and (arr.min() < info.min or arr.max() > info.max):
        raise ValueError(f"{name}: values outside [{info.min}, {info.max}] of {np.dtype(dtype)}")
    return arr.astype(dtype)


def _as_float(name: str, values: Any, dtype, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(values)
    if arr.dtype.kind not in "iuf":
        raise ValueError(f"{name}: must be numeric, got dtype {arr.dtype}")
    if arr.shape != shape:
        raise ValueError(f"{name}: shape {arr.shape}, expected {shape}")
    return arr.astype(dtype)


def quiet_consolidate(path: str) -> None:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Consolidated metadata is currently not")
        zarr.consolidate_metadata(path)


class StoreWriter:
    """Creates a store and fills it frame by frame (see the module doc for the layout).

    ``cell_coords`` holds arrays of shape (n_cells,) for every name of
    :data:`REQUIRED_CELL_COORDS` (optionally ``period``); :func:`cell_coords` builds them
    from ``params.Cell`` objects. ``attrs`` (e.g. the validated config dict, versions,
    device, precision, preparation protocol) becomes the root attributes, JSON-safe.
    ``dtype`` (float64 or float32) is that of the per-frame float arrays; coordinates and
    ``t`` are always float64. All arguments are checked before the file system is touched;
    an existing ``path`` raises :class:`StoreExistsError` unless ``overwrite``, and
    ``overwrite`` only ever deletes a store this package wrote or an empty directory
    (:func:`check_replaceable`). ``n_dof`` > 0 keeps the solver state per frame (``state``)
    and ``history`` the state a step before it as well (``state_prev``: a BDF2 run resumes
    from both).
    """

    def __init__(self, path, *, n_cells: int, n_times: int, n_nodes: int,
                 u_nodes: np.ndarray, cell_coords: dict[str, np.ndarray], attrs: dict,
                 overwrite: bool = False, dtype=np.float64, n_dof: int = 0,
                 history: bool = False):
        path = os.fspath(path)
        n_cells, n_times, n_nodes = (operator.index(n) for n in (n_cells, n_times, n_nodes))
        if n_cells < 1 or n_times < 1 or n_nodes < 2:
            raise ValueError(f"need n_cells >= 1, n_times >= 1, n_nodes >= 2; got "
                             f"{n_cells}, {n_times}, {n_nodes}")
        dtype = np.dtype(dtype)
        if dtype not in (np.dtype(np.float64), np.dtype(np.float32)):
            raise ValueError(f"dtype must be float64 or float32, not {dtype}")
        u = np.asarray(u_nodes, dtype=np.float64)
        if u.shape != (n_nodes,) or not np.all(np.isfinite(u)) or np.any(np.diff(u) <= 0):
            raise ValueError(f"u_nodes must be {n_nodes} finite increasing values")
        coords = self._check_coords(cell_coords, n_cells)
        if not isinstance(attrs, Mapping):
            raise TypeError("attrs must be a mapping")
        clash = [k for k in attrs if k in _RESERVED_ATTRS]
        if clash:
            raise ValueError(f"attrs may not set the store's own keys {clash}")
        root_attrs = json_safe(dict(attrs))
        json.dumps(root_attrs, allow_nan=False)   # proves it is JSON
        root_attrs.update(store_format=STORE_FORMAT, complete=False,
                          status_not_computed=NOT_COMPUTED, units_system="um, s, nN")

        if os.path.lexists(path):
            if not overwrite:
                raise StoreExistsError(f"store {path!r} exists; pass overwrite=True to "
                                       f"replace it")
            remove_store(path)

        self.path = path
        self.n_cells, self.n_times, self.n_nodes = n_cells, n_times, n_nodes
        self.n_dof = operator.index(n_dof)
        self.dtype = dtype
        self._closed = False
        g = zarr.open_group(path, mode="w-", zarr_format=3, attributes=root_attrs)
        self._group = g
        cell_names = [k for k in CELL_COORDS if k in coords]
        self._cell_coord_names = cell_names
        for name in cell_names:
            self._create(name, coords[name])
        self._create("u", u)
        for name in FRAME_VARIABLES:
            if name not in ("state", "state_prev"):
                self._create(name, None)
        if self.n_dof > 0:
            self._create("state", None, dtype=np.float64)
            if history:
                self._create("state_prev", None, dtype=np.float64)
        self.history = bool(history and self.n_dof > 0)

    # -- creation helpers ---------------------------------------------------------------
    @staticmethod
    def _check_coords(cell_coords: Mapping, n_cells: int) -> dict[str, np.ndarray]:
        if not isinstance(cell_coords, Mapping):
            raise TypeError("cell_coords must be a mapping name -> array")
        unknown = [k for k in cell_coords if k not in CELL_COORDS]
        if unknown:
            raise ValueError(f"unknown cell coordinates {unknown}; known: {CELL_COORDS}")
        missing = [k for k in REQUIRED_CELL_COORDS if k not in cell_coords]
        if missing:
            raise ValueError(f"missing cell coordinates {missing}")
        out = {}
        for k, v in cell_coords.items():
            vals = list(v) if not isinstance(v, np.ndarray) else v
            if len(vals) != n_cells or (isinstance(vals, np.ndarray) and vals.ndim != 1):
                raise ValueError(f"cell coordinate {k!r}: need shape ({n_cells},)")
            if k in _STRING_VARS:
                if not all(isinstance(x, str) for x in vals):
                    raise ValueError(f"cell coordinate {k!r} must hold strings")
                out[k] = np.array([str(x) for x in vals], dtype=object)
            else:
                arr = np.array([np.nan if x is None else x for x in vals], dtype=object)
                try:
                    arr = arr.astype(np.float64)
                except (TypeError, ValueError):
                    raise ValueError(f"cell coordinate {k!r} must be numeric") from None
                if k == "capillary_radius":
                    arr[np.isinf(arr)] = np.nan
                if k != "confinement" and k != "capillary_radius" and not np.all(np.isfinite(arr)):
                    raise ValueError(f"cell coordinate {k!r} must be finite")
                if k in INT_CELL_COORDS:
                    if np.any(arr != np.round(arr)):
                        raise ValueError(f"cell coordinate {k!r} must hold whole numbers")
                    arr = arr.astype(np.int64)
                out[k] = arr
        if not np.array_equal(np.isnan(out["confinement"]), np.isnan(out["capillary_radius"])):
            raise ValueError("confinement and capillary_radius disagree on which cells have "
                             "no wall (NaN)")
        if len(set(out["name"])) != n_cells:
            raise ValueError("cell names must be unique")
        return out

    def _coords_for(self, dims: tuple[str, ...]) -> list[str]:
        c = list(self._cell_coord_names) if "cell" in dims else []
        if "time" in dims:
            c.append("t")
        if "node" in dims:
            c.append("u")
        return c

    def _create(self, name: str, data: np.ndarray | None, units: str | None = None,
                long_name: str | None = None, dtype=None):
        if name in VARIABLES:
            dims, units, long_name = VARIABLES[name]
        else:
            dims = ("cell",)
        shape = tuple({"cell": self.n_cells, "time": self.n_times, "node": self.n_nodes,
                       "dof": self.n_dof}[d] for d in dims)
        chunks = tuple(1 if d == "time" else s for d, s in zip(dims, shape))
        if dtype is None:
            if name in _STRING_VARS:
                dtype = str
            elif name in _INT_DTYPES:
                dtype = _INT_DTYPES[name]
            elif name in INT_CELL_COORDS:
                dtype = np.int64
            elif name in _COORDS:
                dtype = np.float64
            else:
                dtype = self.dtype
        dt = np.dtype(dtype) if dtype is not str else None
        if dtype is str:
            fill = ""
        elif dt.kind in "iu":
            fill = NOT_COMPUTED if dt.kind == "i" else 0
        elif dt.kind == "b":
            fill = False
        else:
            fill = np.nan
        coords = [] if name in _COORDS else self._coords_for(dims)
        arr = self._group.create_array(
            name, shape=shape, dtype=dtype, chunks=chunks, fill_value=fill,
            compressors=COMPRESSORS, config=WRITE_CONFIG,
            dimension_names=list(dims), attributes=_var_attrs(name, units, long_name, coords),
            overwrite=True)
        if data is not None:
            arr[...] = data
        return arr

    # -- writing -------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"store {self.path!r} is closed")

    def write_frame(self, time_index: int, frame: dict[str, np.ndarray]) -> None:
        """Store frame ``time_index``: each value of shape (n_cells,) or (n_cells, n_nodes)
        for the names of :data:`FRAME_VARIABLES` (``t``, observables, fields). ``status`` is
        required and written last (the frame's commit mark); names left out keep NaN / −1.
        Everything is checked before anything is written."""
        self._check_open()
        ti = operator.index(time_index)
        if not 0 <= ti < self.n_times:
            raise IndexError(f"time_index {ti} outside [0, {self.n_times})")
        unknown = [k for k in frame if k not in FRAME_VARIABLES]
        if unknown:
            raise KeyError(f"unknown frame variables {unknown}; known: {FRAME_VARIABLES}")
        if "status" not in frame:
            raise KeyError("a frame must contain 'status' (written last, it marks the frame "
                           "complete)")
        if "state" in frame and self.n_dof == 0:
            raise KeyError("this store keeps no solver state (created with n_dof = 0)")
        if "state_prev" in frame and not self.history:
            raise KeyError("this store keeps no previous state (created without history)")
        ready = {}
        sizes = {"cell": self.n_cells, "node": self.n_nodes, "dof": self.n_dof}
        for name, values in frame.items():
            dims = VARIABLES[name][0]
            shape = tuple(sizes[d] for d in dims if d != "time")
            if name in _INT_DTYPES:
                ready[name] = _as_int(name, values, _INT_DTYPES[name], shape)
            else:
                wide = name in ("t", "state", "state_prev")
                ready[name] = _as_float(name, values, np.float64 if wide else self.dtype, shape)
        for name in sorted(ready, key=lambda n: n == "status"):
            arr = writable(self._group[name])
            if arr.ndim == 3:
                arr[:, ti, :] = ready[name]
            else:
                arr[:, ti] = ready[name]

    def write_cell_summary(self, name: str, values: np.ndarray, *, units: str | None = None,
                           long_name: str | None = None) -> None:
        """A per-cell array (n_cells,) such as ``final_status``. Names outside
        :data:`VARIABLES` need ``units`` ("" for none) and ``long_name``; writing a name
        again replaces it."""
        self._check_open()
        if name in VARIABLES:
            if name not in SUMMARY_VARIABLES:
                raise ValueError(f"{name!r} is not a per-cell summary variable; known: "
                                 f"{SUMMARY_VARIABLES}")
            if units is not None or long_name is not None:
                raise ValueError(f"{name!r} has documented units/long_name (VARIABLES)")
            dtype = _INT_DTYPES.get(name, np.bool_ if name in _BOOL_VARS else np.float64)
        else:
            if not isinstance(name, str) or not name.isidentifier() or name in _RESERVED_NAMES:
                raise ValueError(f"summary name {name!r} must be an identifier, not "
                                 f"{_RESERVED_NAMES}")
            if not isinstance(units, str) or not isinstance(long_name, str) or not long_name:
                raise ValueError(f"summary {name!r} is not in VARIABLES: give units= and "
                                 f"long_name=")
            dtype = None
        arr = np.asarray(values)
        if arr.shape != (self.n_cells,):
            raise ValueError(f"{name}: shape {arr.shape}, expected ({self.n_cells},)")
        if dtype is None:
            if arr.dtype.kind in "iu":
                dtype = np.int64
            elif arr.dtype.kind == "b":
                dtype = np.bool_
            elif arr.dtype.kind == "f":
                dtype = np.float64
            elif arr.dtype.kind in "UT" or arr.dtype == object:
                if not all(isinstance(x, str) for x in arr):
                    raise ValueError(f"{name}: object arrays must hold strings")
                dtype = str
            else:
                raise ValueError(f"{name}: unsupported dtype {arr.dtype}")
        if dtype is str:
            data = arr.astype(object)
        elif np.dtype(dtype).kind in "iu":
            data = _as_int(name, arr, dtype, (self.n_cells,))
        else:
            data = arr.astype(dtype)
        self._create(name, data, units=units, long_name=long_name, dtype=dtype)

    def write_cycle_arrays(self, arrays: Mapping[str, tuple[np.ndarray, str, str]]) -> None:
        """Arrays of dims (cell, cycle), ``{name: (data, units, long_name)}``, with the
        ``cycle`` coordinate (the cycle index k: t in [kT, (k+1)T]); writing a name again
        replaces it (gait analysis, power budget)."""
        self._check_open()
        g = self._group
        n_cyc = next(iter(arrays.values()))[0].shape[1]
        cyc = g.create_array("cycle", shape=(n_cyc,), dtype=np.int64, chunks=(max(n_cyc, 1),),
                             fill_value=-1, dimension_names=["cycle"], overwrite=True,
                             compressors=COMPRESSORS, config=WRITE_CONFIG,
                             attributes={"units": "1",
                                         "long_name": "cycle index k: t in [kT, (k+1)T]"})
        if n_cyc:
            cyc[...] = np.arange(n_cyc)
        coords = " ".join(self._cell_coord_names + ["cycle"])
        for name, (values, units, long_name) in arrays.items():
            data = np.asarray(values, dtype=np.float64)
            if data.shape != (self.n_cells, n_cyc):
                raise ValueError(f"{name}: shape {data.shape}, expected ({self.n_cells}, {n_cyc})")
            arr = g.create_array(name, shape=data.shape, dtype=np.float64,
                                 chunks=tuple(max(k, 1) for k in data.shape), fill_value=np.nan,
                                 dimension_names=["cell", "cycle"], overwrite=True,
                                 compressors=COMPRESSORS, config=WRITE_CONFIG,
                                 attributes={"units": units, "long_name": long_name,
                                             "coordinates": coords})
            if data.size:
                arr[...] = data

    def close(self, complete: bool = True) -> None:
        """Finish: set ``attrs['complete']`` (True unless told otherwise) and consolidate
        the metadata. Further writes raise; closing twice is a no-op."""
        if self._closed:
            return
        self._group.attrs["complete"] = bool(complete)
        quiet_consolidate(self.path)
        self._closed = True

    def __enter__(self) -> "StoreWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(complete=exc_type is None)

    def truncate_time(self, n_times: int) -> None:
        """Cut every array with a ``time`` axis to its first ``n_times`` frames (a run of
        ``cycles = "auto"`` that settled before its cap); the frames cut must not have been
        written."""
        self._check_open()
        n_times = operator.index(n_times)
        if not 1 <= n_times <= self.n_times:
            raise ValueError(f"n_times {n_times} outside [1, {self.n_times}]")
        for name, arr in list(self._group.arrays()):
            dims = arr.metadata.dimension_names or ()
            if len(dims) > 1 and dims[1] == "time":
                arr.resize((arr.shape[0], n_times) + arr.shape[2:])
        self.n_times = n_times

    @classmethod
    def reopen(cls, path) -> "StoreWriter":
        """A writer on an existing store (e.g. to resume after
        :func:`last_complete_frame`); ``complete`` goes back to False until :meth:`close`."""
        g = _open(path, mode="r+")
        self = cls.__new__(cls)
        self.path = os.fspath(path)
        self._group = g
        self.n_cells, self.n_times, self.n_nodes = (g["rho"].shape[0], g["rho"].shape[1],
                                                    g["rho"].shape[2])
        self.dtype = np.dtype(g["rho"].dtype)
        self.n_dof = g["state"].shape[2] if "state" in g else 0
        self.history = "state_prev" in g
        self._cell_coord_names = [k for k in CELL_COORDS if k in g]
        self._closed = False
        g.attrs["complete"] = False
        return self


# ---------------------------------------------------------------------------------------

def _open(path, mode: str) -> zarr.Group:
    p = os.fspath(path)
    if not os.path.isfile(os.path.join(p, "zarr.json")):
        raise FileNotFoundError(f"no zarr store at {p!r}")
    g = zarr.open_group(p, mode=mode, zarr_format=3)
    if g.attrs.get("store_format") != STORE_FORMAT:
        raise ValueError(f"{p!r} is not a {STORE_FORMAT} store "
                         f"(store_format = {g.attrs.get('store_format')!r})")
    if g.attrs.get("layout", "run") != "run":
        raise ValueError(f"{p!r} is a {g.attrs.get('layout')} store, not a run store "
                         f"(read it with xarray.open_zarr or warp_metaboly.sweep)")
    return g


def open_store(path) -> zarr.Group:
    """The store's zarr group, read-only."""
    return _open(path, mode="r")


def read_store(path) -> dict:
    """Everything in the store as plain numpy: ``{name: array, ..., "attrs": root attrs,
    "var_attrs": {name: attrs}}``; strings come back as numpy ``str_`` arrays. A truncated or
    corrupt chunk raises :class:`~warp_metaboly.integrity.StoreIntegrityError` naming it."""
    g = open_store(path)
    bad = damaged_chunks(path)       # named here, not a checksum error from inside zarr
    if bad:
        p = os.fspath(path)
        named = ", ".join(map(str, bad[:3])) + (", ..." if len(bad) > 3 else "")
        raise StoreIntegrityError(f"store {p!r} has damaged chunks ({named}); 'warp-metaboly "
                                  f"check {p}' lists them, --resume recomputes them")
    out: dict[str, Any] = {}
    var_attrs = {}
    for name, arr in g.arrays():
        data = arr[...]
        if data.dtype.kind in "OT":
            data = np.array(data.tolist(), dtype=str).reshape(data.shape)
        out[name] = data
        var_attrs[name] = dict(arr.attrs)
    out["attrs"] = dict(g.attrs)
    out["var_attrs"] = var_attrs
    return out


def last_complete_frame(store) -> int:
    """Index of the last frame of the complete prefix (every cell's status ≠ −1 in frames
    0..k), −1 if frame 0 is incomplete. ``store``: a path or a zarr group."""
    g = store if isinstance(store, zarr.Group) else open_store(store)
    status = np.asarray(g["status"][...])
    done = np.all(status != NOT_COMPUTED, axis=0)
    return int(np.argmin(done)) - 1 if not done.all() else len(done) - 1


# ---------------------------------------------------------------------------------------
# one writer at a time

class StoreLockedError(RuntimeError, UserFacingError):
    """Another writer holds the store's lock (or a lock it cannot prove stale)."""

    code = ExitCode.STORE


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _read_owner(fd: int) -> dict:
    try:
        raw = os.pread(fd, 4096, 0)
        owner = json.loads(raw.decode("utf-8")) if raw else {}
    except (OSError, ValueError):
        return {}
    if not isinstance(owner, dict) or not isinstance(owner.get("pid"), int):
        return {}
    return owner


class store_lock:
    """``with store_lock(path):`` — the one writer's claim on a store: an exclusive
    ``fcntl.flock`` on the file ``<path>.lock`` beside it (beside, so that replacing the store
    never removes its own lock), which also records the owner's host and pid.

    The kernel gives the flock to one process at a time and drops it when that process ends,
    however it ends. A second writer is refused at once with :class:`StoreLockedError`
    naming the owner. Taking the flock of a file that another process left behind is a
    takeover, allowed only when the owner is provably gone: the file records no owner (its
    writer died before writing it) or a pid of this host that no longer runs. A recorded pid
    that runs, or another host (whose locks a shared file system need not pass on), is
    refused: delete the lock file by hand once that owner is known to be gone. The holder
    removes the file on exit; a writer that opened the file just before it was removed
    notices (the path no longer names the file it locked) and tries again."""

    def __init__(self, path):
        self.path = os.fspath(path).rstrip("/\\") + ".lock"
        self._fd: int | None = None

    @property
    def _store(self) -> str:
        return self.path[:-5]

    def __enter__(self) -> "store_lock":
        import fcntl   # POSIX only: taking the lock needs it, reading a store does not
        me = {"host": socket.gethostname(), "pid": os.getpid()}
        for _ in range(100):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                owner = self._wait_owner(fd)
                os.close(fd)
                raise StoreLockedError(
                    f"{self._store!r} is being written by pid {owner.get('pid', '?')} on "
                    f"{owner.get('host', '?')} (lock file {self.path}); refusing to write it "
                    f"at the same time") from None
            except OSError as e:
                os.close(fd)
                raise StoreLockedError(f"cannot lock {self.path}: {e.strerror} (does its "
                                       f"file system support flock?)") from None
            try:
                current = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                current = False
            if not current:          # removed by the holder between our open and flock
                os.close(fd)
                continue
            owner = _read_owner(fd)
            why = self._not_stale(owner, me)
            if why:
                os.close(fd)
                raise StoreLockedError(
                    f"{self._store!r} is locked by pid {owner['pid']} on {owner.get('host')} "
                    f"(lock file {self.path}), {why}; refusing to write it. Delete the lock "
                    f"file once that process is known to be gone.")
            data = json.dumps(me).encode("utf-8")
            os.ftruncate(fd, 0)
            os.pwrite(fd, data, 0)
            self._fd = fd
            return self
        raise StoreLockedError(f"could not take the lock {self.path} (it was replaced 100 "
                               f"times while trying)")

    @staticmethod
    def _not_stale(owner: dict, me: dict) -> str | None:
        """Why a left-behind record cannot be taken over (None: it can)."""
        if not owner:
            return None
        if owner.get("host") != me["host"]:
            return "a process of another host, which this one cannot see"
        pid = owner["pid"]
        if pid != me["pid"] and _pid_alive(pid):
            return "a process that is running (without holding the lock: not a writer of " \
                   "this version, or its pid was reused)"
        return None

    @staticmethod
    def _wait_owner(fd: int) -> dict:
        """The holder's record; it writes it right after taking the flock."""
        for _ in range(50):
            owner = _read_owner(fd)
            if owner and _pid_alive(owner["pid"]):
                return owner
            time.sleep(0.01)
        return owner

    def __exit__(self, *exc) -> None:
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            if os.path.samestat(os.fstat(fd), os.stat(self.path)):
                os.remove(self.path)
        except FileNotFoundError:
            pass
        finally:
            os.close(fd)
