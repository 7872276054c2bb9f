"""The sweep layout of the store: one flat ``point`` dimension, written batch by batch.

Same conventions as :mod:`warp_metaboly.store` (zarr v3, ``dimension_names``, ``units`` and
``long_name`` on every array, CF ``coordinates`` attributes, NaN / −1 for "not computed",
consolidated metadata once complete); root attrs ``store_format`` (the same
:data:`~warp_metaboly.store.STORE_FORMAT`) and ``layout = "sweep"`` tell it from a run store.

Arrays::

    point              (point,)        index of the point in the spec's expansion order
    name               (point,)        the point's label (config labels)
    <swept parameters> (point,)        one coordinate per parameter the spec varies, with
                                       units (plus confinement, mu_bar, zeta, shear and
                                       period of the activation, always: the phase diagrams')
    replicate          (point,)        replicate index (only when the spec has replicates)
    <summaries>        (point,)        :data:`SUMMARIES` (speed, body lengths per cycle, …)
    speed_cycle        (point, cycle)  mean speed of each cycle
    t, centroid_z      (point, time)   with ``trajectories = "centroid"`` or ``"frames"``
    rho, z             (point, time, node)   with ``trajectories = "frames"``
    status             (point,)        worst solver status over the point's steps; −1: not
                                       computed. **Written last**: a point whose status is
                                       ≥ 0 is complete, everything else of it is written.

Every array has the run store's zstd + ``crc32c`` codecs and writes every chunk as a file
(:data:`~warp_metaboly.store.COMPRESSORS`, :data:`~warp_metaboly.store.WRITE_CONFIG`);
:func:`finalize` marks a store complete only after :func:`warp_metaboly.integrity.verify_store`
found every chunk present and intact.

Chunks: the ``point`` axis is chunked by the sweep's batch size, and a batch is always the
points of one chunk, so each task writes whole chunks of its own and no two tasks touch the
same chunk file; the small 1-D arrays of the driver (coordinates) are written once at
creation. Root attrs are written by the driver only.
"""
from __future__ import annotations

import json
import os
from typing import Any, Mapping, Sequence

import numpy as np
import zarr

from .integrity import require_intact
from .store import (COMPRESSORS, NOT_COMPUTED, STORE_FORMAT, WRITE_CONFIG, json_safe,
                    quiet_consolidate, writable)
from .store_layout import SUMMARIES, SWEEP_LAYOUT as LAYOUT

__all__ = ["LAYOUT", "SUMMARIES", "create_sweep_store", "open_sweep", "write_batch",
           "point_status", "finalize", "is_sweep_store", "load_points", "numerics_keys",
           "numerics_block_count"]

_TRAJ = {"t": ("s", "time of the frame; t = 0 at the end of the preparation"),
         "centroid_z": ("um", "axial centroid of the enclosed volume"),
         "rho": ("um", "radius rho(u) of the generating curve"),
         "z": ("um", "axial coordinate z(u) of the generating curve")}


def _fill(dtype) -> Any:
    if dtype is str:
        return ""
    k = np.dtype(dtype).kind
    return NOT_COMPUTED if k == "i" else (False if k == "b" else np.nan)


def _attrs(units: str, long_name: str, coords: Sequence[str]) -> dict:
    a: dict[str, Any] = {"long_name": long_name}
    if units:
        a["units"] = units
    if coords:
        a["coordinates"] = " ".join(coords)
    return a


def _create(g: zarr.Group, name: str, **kw) -> zarr.Array:
    return g.create_array(name, compressors=COMPRESSORS, config=WRITE_CONFIG, **kw)


def is_sweep_store(path) -> bool:
    p = os.path.join(os.fspath(path), "zarr.json")
    if not os.path.isfile(p):
        return False
    with open(p, encoding="utf-8") as f:
        attrs = json.load(f).get("attributes", {})
    return attrs.get("store_format") == STORE_FORMAT and attrs.get("layout") == LAYOUT


def create_sweep_store(path, *, coords: Mapping[str, tuple[np.ndarray, str, str]],
                       batch_size: int, n_cycles: int, n_times: int, n_nodes: int,
                       u_nodes: np.ndarray, trajectories: str, attrs: Mapping) -> zarr.Group:
    """A new sweep store at ``path`` (which must not exist). ``coords``: name → (values,
    units, long_name), each of shape (n_points,)."""
    p = os.fspath(path)
    if os.path.exists(p):
        raise FileExistsError(f"{p!r} exists")
    n = len(coords["point"][0])
    g = zarr.open_group(p, mode="w-", zarr_format=3)
    root = dict(json_safe(dict(attrs)))
    root.update(store_format=STORE_FORMAT, layout=LAYOUT, complete=False,
                status_not_computed=NOT_COMPUTED, units_system="um, s, nN",
                batch_size=int(batch_size), n_points=int(n), trajectories=trajectories)
    g.attrs.update(root)
    names = list(coords)
    pc = (min(batch_size, max(n, 1)),)
    for name, (values, units, long_name) in coords.items():
        values = np.asarray(values)
        dtype = str if values.dtype.kind in "UO" else values.dtype
        arr = _create(g, name, shape=(n,), dtype=dtype, chunks=pc, fill_value=_fill(dtype),
                             dimension_names=["point"], attributes=_attrs(units, long_name, []))
        arr[...] = values.astype(object) if dtype is str else values
    pcoords = names
    for name, (dtype, units, long_name) in SUMMARIES.items():
        _create(g, name, shape=(n,), dtype=dtype, chunks=pc, fill_value=_fill(dtype),
                       dimension_names=["point"], attributes=_attrs(units, long_name, pcoords))
    cyc = _create(g, "cycle", shape=(n_cycles,), dtype=np.int64,
                         chunks=(max(n_cycles, 1),), fill_value=-1, dimension_names=["cycle"],
                         attributes=_attrs("1", "cycle index k: t in [kT, (k+1)T]", []))
    if n_cycles:
        cyc[...] = np.arange(n_cycles)
    _create(g, "speed_cycle", shape=(n, n_cycles), dtype=np.float64,
                   chunks=(pc[0], max(n_cycles, 1)), fill_value=np.nan,
                   dimension_names=["point", "cycle"],
                   attributes=_attrs("um/s", "mean axial centroid speed over cycle k",
                                     pcoords + ["cycle"]))
    if trajectories in ("centroid", "frames"):
        for name in ("t", "centroid_z"):
            _create(g, name, shape=(n, n_times), dtype=np.float64,
                           chunks=(pc[0], n_times), fill_value=np.nan,
                           dimension_names=["point", "time"],
                           attributes=_attrs(*_TRAJ[name], pcoords + ([] if name == "t"
                                                                      else ["t"])))
    if trajectories == "frames":
        u = _create(g, "u", shape=(n_nodes,), dtype=np.float64, chunks=(n_nodes,),
                           fill_value=np.nan, dimension_names=["node"],
                           attributes=_attrs("1", "spline parameter u of the node grid", []))
        u[...] = u_nodes
        for name in ("rho", "z"):
            _create(g, name, shape=(n, n_times, n_nodes), dtype=np.float64,
                           chunks=(pc[0], n_times, n_nodes), fill_value=np.nan,
                           dimension_names=["point", "time", "node"],
                           attributes=_attrs(*_TRAJ[name], pcoords + ["t", "u"]))
    _create(g, "status", shape=(n,), dtype=np.int8, chunks=pc, fill_value=NOT_COMPUTED,
                   dimension_names=["point"],
                   attributes=dict(_attrs("", "worst solver status code over the point's "
                                              "steps (root attr status_codes; -1: not "
                                              "computed); written last", pcoords),
                                   not_computed=NOT_COMPUTED))
    return g


def open_sweep(path, mode: str = "r") -> zarr.Group:
    p = os.fspath(path)
    if not is_sweep_store(p):
        raise ValueError(f"{p!r} is not a sweep store ({STORE_FORMAT}, layout {LAYOUT!r})")
    return zarr.open_group(p, mode=mode, zarr_format=3)


def write_batch(path, lo: int, hi: int, values: Mapping[str, np.ndarray],
                status: np.ndarray) -> None:
    """Points lo..hi−1 (one chunk): every array in ``values``, then ``status`` last."""
    g = zarr.open_group(os.fspath(path), mode="r+", zarr_format=3)
    for name, v in values.items():
        if name not in g:
            continue            # trajectories the store does not keep
        arr = writable(g[name])
        v = np.asarray(v)
        if arr.dtype.kind in "OT" or str(arr.dtype).startswith("<U") or v.dtype.kind == "U":
            v = v.astype(object)
        # a block with fewer frames or cycles fills the start of the time / cycle axis
        arr[(slice(lo, hi),) + tuple(slice(0, k) for k in v.shape[1:])] = v
    writable(g["status"])[lo:hi] = np.asarray(status, dtype=np.int8)


def point_status(g: zarr.Group, batch_size: int) -> np.ndarray:
    """Status per point; a chunk that cannot be read (a write cut by a kill) counts as not
    computed."""
    arr = g["status"]
    n = arr.shape[0]
    out = np.full(n, NOT_COMPUTED, dtype=np.int8)
    for lo in range(0, n, batch_size):
        hi = min(lo + batch_size, n)
        try:
            out[lo:hi] = arr[lo:hi]
        except Exception:           # noqa: BLE001 - a truncated chunk file: recompute it
            pass
    return out


def finalize(path) -> None:
    """Mark the store complete, after a verification of every chunk
    (:func:`warp_metaboly.integrity.require_intact`: raises, leaving it incomplete, when a
    chunk is missing or bad)."""
    require_intact(path, expect_complete=True)
    g = zarr.open_group(os.fspath(path), mode="r+", zarr_format=3)
    g.attrs["complete"] = True
    quiet_consolidate(os.fspath(path))


def load_points(store) -> dict:
    """The per-point (1-D) arrays of a sweep store, ``speed_cycle`` (point, cycle) and the root
    ``attrs``, as NumPy."""
    g = open_sweep(store)
    out = {k: np.asarray(a[...]) for k, a in g.arrays()
           if a.ndim == 1 and a.shape[0] == g.attrs["n_points"]}
    out["speed_cycle"] = np.asarray(g["speed_cycle"][...])
    out["attrs"] = dict(g.attrs)
    return out


def _grid_numerics(attrs: dict):
    """A sweep store's [grid.numerics] as written: a table of arrays, an array of tables
    (levels) or None."""
    grid = (attrs.get("spec") or {}).get("grid") or {}
    return grid.get("numerics") if isinstance(grid, dict) else None


def numerics_keys(attrs: dict) -> list[str]:
    """The numerics keys a sweep store's spec varies ([grid.numerics]), in spec order."""
    num = _grid_numerics(attrs)
    if isinstance(num, list):      # [[grid.numerics]]: the keys its levels set
        return list(dict.fromkeys(k for lvl in num if isinstance(lvl, dict) for k in lvl))
    return list(num) if isinstance(num, dict) else []


def numerics_block_count(attrs: dict) -> int:
    """How many numerics blocks a sweep store's spec runs (1 without [grid.numerics])."""
    num = _grid_numerics(attrs)
    if isinstance(num, list):
        return len(num)
    return int(np.prod([len(v) for v in num.values()])) if isinstance(num, dict) else 1
