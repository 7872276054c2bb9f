"""Verification of a store, chunk by chunk: what is missing, truncated or corrupt, and where.

:func:`verify_store` reads every chunk file of a run or sweep store (``store``,
``sweep_store``) and checks it against its ``crc32c`` checksum (the last 4 bytes of the file,
over the zstd frame before them). A chunk is

* **missing** when its file is absent although the store's own records say it was written:
  every chunk of a complete store; in an unfinished run store, the chunks of the frames up to
  the last one whose ``status`` is recorded (status is written last, so a frame with a
  recorded status had all its arrays written) and the preparation's ``rest_volume`` and
  ``squeeze_radius`` once a frame is; in an unfinished sweep store, the chunks of the batches
  whose ``status`` is recorded; in both, the coordinates (written at creation). Every other
  absent chunk is **not written yet** (counted, not a problem): every chunk written is a
  file, fill values included (``store.WRITE_CONFIG``), so absence is not a fill value.
* **truncated** when the file ends before its zstd frame does (or holds under 4 bytes);
* **corrupt** when the checksum disagrees otherwise (a changed byte).

The report names each problem by array and chunk index and says what a resume has to redo:
for a run store the last frame whose chunks, and those of every frame before it, are intact
(:attr:`IntegrityReport.resume_frame`; later frames are recomputed from its solver state),
for a sweep store the batches (chunks of the point axis) with a problem
(:attr:`IntegrityReport.bad_batches`). Arrays written without a checksum (stores of older
versions) are listed in ``unchecked``: their chunks are checked for truncation only, and
an absent one is not judged (those versions wrote no chunk that held only the fill value).
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field

import google_crc32c
import numpy as np
import zarr

from .exitcodes import ExitCode, UserFacingError
from .store_layout import (CELL_COORDS, FRAME_VARIABLES, NOT_COMPUTED, OPTIONAL_SUMMARIES,
                           REQUIRED_CELL_COORDS, STORE_FORMAT, SUMMARIES)

__all__ = ["ChunkProblem", "IntegrityReport", "verify_store", "require_intact", "damaged_chunks",
           "StoreIntegrityError", "RUN_PREP_ARRAYS", "RUN_END_ARRAYS", "SWEEP_BATCH_ARRAYS"]

#: run-store summaries written after the preparation, before frame 0
RUN_PREP_ARRAYS = ("rest_volume", "squeeze_radius")
#: run-store summaries written once the last frame is (a resume writes them again)
RUN_END_ARRAYS = ("final_status", "steps_done", "wall_time")
_RUN_FIXED = CELL_COORDS + ("u",)
#: sweep-store arrays written batch by batch (the others, coordinates, at creation)
SWEEP_BATCH_ARRAYS = frozenset(SUMMARIES) | {"speed_cycle", "t", "centroid_z", "rho", "z",
                                             "status"}
_ZSTD_MAGIC = 0xFD2FB528


class StoreIntegrityError(UserFacingError):
    """A store has missing or bad chunks that this operation cannot recompute."""

    code = ExitCode.STORE


@dataclass(frozen=True)
class ChunkProblem:
    array: str
    chunk: tuple[int, ...]
    kind: str               # "missing" | "truncated" | "corrupt"
    written: bool = True    # the store's records say it was written (False: a chunk of a
    #                         frame or batch not committed yet, rewritten by a resume anyway)

    def __str__(self) -> str:
        note = "" if self.written else " (of a frame or batch not committed yet)"
        return f"{self.array} chunk ({', '.join(map(str, self.chunk))}): {self.kind}{note}"


@dataclass
class IntegrityReport:
    """What :func:`verify_store` found; ``ok`` when nothing is missing or bad."""
    path: str
    layout: str = ""                   # "run" | "sweep" ("": not readable as a store)
    complete: bool = False             # the store's own ``complete`` attribute
    chunks: int = 0                    # chunk files read and checked
    pending: int = 0                   # chunks not written yet (an unfinished store)
    problems: list[ChunkProblem] = field(default_factory=list)
    metadata: list[str] = field(default_factory=list)   # unreadable or absent zarr.json
    unchecked: list[str] = field(default_factory=list)  # arrays without a checksum
    unchecked_absent: int = 0          # their absent chunks (not judged: see the module doc)
    units: int = 0                     # frames (run) or batches (sweep) of the store
    recorded: int = 0                  # of them, with their status recorded
    resume_frame: int = -1             # run: frames 0..resume_frame are intact and recorded
    bad_batches: list[int] = field(default_factory=list)   # sweep: point-axis chunk indices

    @property
    def ok(self) -> bool:
        return not self.problems and not self.metadata

    @property
    def bad_arrays(self) -> set[str]:
        return {p.array for p in self.problems}

    def lines(self, limit: int = 40) -> list[str]:
        """A human summary: one header line, then one line per problem (at most ``limit``)."""
        if not self.layout:
            return [f"{self.path}: not readable as a warp_metaboly store"] + [
                f"  {m}" for m in self.metadata]
        unit = "frames" if self.layout == "run" else "batches"
        state = "complete" if self.complete else (
            f"incomplete, {self.recorded} of {self.units} {unit} recorded")
        head = (f"{self.path}: {self.layout or 'unreadable'} store, {state}; "
                f"{self.chunks} chunks checked")
        if self.pending:
            head += f", {self.pending} not written yet"
        out = [head]
        out += [f"  {m}" for m in self.metadata]
        out += [f"  {p}" for p in self.problems[:limit]]
        if len(self.problems) > limit:
            out.append(f"  ... and {len(self.problems) - limit} more")
        if self.unchecked:
            out.append(f"  without a checksum (a store of an earlier version: only the length "
                       f"of their chunks checked; {self.unchecked_absent} absent, taken for "
                       f"fill values): {', '.join(self.unchecked)}")
        if self.ok:
            out.append("  intact")
        else:
            n = len(self.problems)
            out.append(f"  damaged: {n} chunk{'s' if n != 1 else ''} missing or bad"
                       + (f", {len(self.metadata)} metadata problem(s)" if self.metadata
                          else ""))
        return out


def _load_json(path: str):
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (OSError, ValueError, UnicodeDecodeError):
        return None


def _zstd_frame_end(data: bytes) -> int | None:
    """The end offset of the zstd frame at the start of ``data`` from its block headers (past
    ``len(data)`` if the data ends inside it); None when the header is not a zstd frame."""
    n = len(data)
    if n < 4 or int.from_bytes(data[:4], "little") != _ZSTD_MAGIC:
        return None if n >= 4 else n + 1
    if n < 5:
        return n + 1
    fhd = data[4]
    fcs_flag, single, checksum, did_flag = fhd >> 6, (fhd >> 5) & 1, (fhd >> 2) & 1, fhd & 3
    pos = 5 + (0 if single else 1) + (0, 1, 2, 4)[did_flag]
    pos += (1 if single else 0, 2, 4, 8)[fcs_flag]
    while True:
        if pos + 3 > n:
            return n + 1
        h = int.from_bytes(data[pos:pos + 3], "little")
        last, btype, size = h & 1, (h >> 1) & 3, h >> 3
        if btype == 3:
            return None
        pos += 3 + (1 if btype == 1 else size)
        if last:
            return pos + (4 if checksum else 0)
        if pos > n:
            return pos


def _check_file(fname: str, crc: bool, zstd: bool) -> str | None:
    """None when the chunk file is intact, else "missing", "truncated" or "corrupt"."""
    try:
        with open(fname, "rb") as f:
            data = f.read()
    except FileNotFoundError:
        return "missing"
    except OSError:
        return "corrupt"
    body = data[:-4] if crc else data
    if crc:
        if len(data) < 4:
            return "truncated"
        if google_crc32c.value(body) == int.from_bytes(data[-4:], "little"):
            return None
    if zstd:
        end = _zstd_frame_end(body if crc else data)
        if end is not None and end > len(body):
            return "truncated"
        if not crc:
            return None
    return "corrupt" if crc else None


@dataclass
class _Array:
    name: str
    shape: tuple[int, ...]
    grid: tuple[int, ...]
    dims: tuple[str, ...]
    crc: bool
    zstd: bool
    prefix: str
    sep: str

    def chunk_file(self, root: str, idx: tuple[int, ...]) -> str:
        key = self.sep.join(str(i) for i in idx)
        if self.prefix:
            key = self.prefix + (self.sep + key if idx else "")
        elif not idx:
            key = "0"
        return os.path.join(root, self.name, *key.split("/"))

    def indices(self):
        return np.ndindex(*self.grid) if all(self.grid) else iter(())


def _array_meta(root: str, name: str) -> _Array | str | None:
    meta = _load_json(os.path.join(root, name, "zarr.json"))
    if meta is None:
        return f"array {name}: zarr.json missing or unreadable"
    if meta.get("node_type") != "array":
        return None
    try:
        shape = tuple(int(s) for s in meta["shape"])
        cs = tuple(int(c) for c in meta["chunk_grid"]["configuration"]["chunk_shape"])
        enc = meta.get("chunk_key_encoding", {"name": "default"})
        sep = enc.get("configuration", {}).get("separator",
                                               "/" if enc.get("name") == "default" else ".")
        codecs = [c.get("name") if isinstance(c, dict) else c for c in meta.get("codecs", [])]
    except (KeyError, TypeError, ValueError, AttributeError):
        return f"array {name}: zarr.json is not valid array metadata"
    grid = tuple(math.ceil(s / c) if c else 0 for s, c in zip(shape, cs))
    return _Array(name, shape, grid, tuple(meta.get("dimension_names") or ()),
                  bool(codecs) and codecs[-1] == "crc32c", "zstd" in codecs,
                  "c" if enc.get("name") == "default" else "", sep)


def _status_values(root: str, arr: _Array, good: list[tuple[int, ...]]) -> dict:
    """chunk index → the decoded status values of the chunks that verified intact."""
    z = zarr.open_array(os.path.join(root, arr.name), mode="r", zarr_format=3)
    out = {}
    if len(good) == math.prod(arr.grid):
        full = np.asarray(z[...])
    else:
        full = None
    for idx in good:
        if arr.dims and arr.dims[0] == "cell":          # run: (cell, time), chunk (0, ti)
            ti = idx[1]
            out[idx] = full[:, ti] if full is not None else np.asarray(z[:, ti])
        else:                                           # sweep: (point,), chunk b
            cs = math.ceil(arr.shape[0] / arr.grid[0])
            lo, hi = idx[0] * cs, min((idx[0] + 1) * cs, arr.shape[0])
            out[idx] = full[lo:hi] if full is not None else np.asarray(z[lo:hi])
    return out


def verify_store(path, *, expect_complete: bool = False) -> IntegrityReport:
    """Check every chunk of the run or sweep store at ``path`` (see the module doc).
    ``expect_complete``: judge it as if it were marked complete (every chunk must be there),
    as a writer does before marking it so."""
    root = os.fspath(path)
    rep = IntegrityReport(root)
    if not os.path.isdir(root):
        rep.metadata.append(f"{root}: no such directory")
        return rep
    meta = _load_json(os.path.join(root, "zarr.json"))
    if not isinstance(meta, dict):
        what = "missing" if not os.path.exists(os.path.join(root, "zarr.json")) else "unreadable"
        rep.metadata.append(f"{os.path.join(root, 'zarr.json')}: {what} (not a store, or "
                            f"its root metadata is lost)")
        return rep
    attrs = meta.get("attributes") if isinstance(meta.get("attributes"), dict) else {}
    if attrs.get("store_format") != STORE_FORMAT:
        rep.metadata.append(f"{root}: not a {STORE_FORMAT} store (store_format = "
                            f"{attrs.get('store_format')!r})")
        return rep
    rep.layout = "sweep" if attrs.get("layout") == "sweep" else "run"
    rep.complete = attrs.get("complete") is True
    complete = rep.complete or expect_complete

    names = {e for e in os.listdir(root) if os.path.isdir(os.path.join(root, e))}
    cons = meta.get("consolidated_metadata")
    if isinstance(cons, dict) and isinstance(cons.get("metadata"), dict):
        names |= {k for k in cons["metadata"] if "/" not in k}
    if rep.layout == "run":
        required = (set(REQUIRED_CELL_COORDS) | {"u"}
                    | (set(FRAME_VARIABLES) - {"state", "state_prev"}))
    else:
        required = ({"point", "name", "status", "speed_cycle", "cycle"}
                    | (set(SUMMARIES) - set(OPTIONAL_SUMMARIES)))
        traj = attrs.get("trajectories")
        if traj in ("centroid", "frames"):
            required |= {"t", "centroid_z"}
        if traj == "frames":
            required |= {"rho", "z", "u"}
    arrays: dict[str, _Array] = {}
    for name in sorted(names | required):
        a = _array_meta(root, name)
        if isinstance(a, str):
            if name in required or name in names:
                rep.metadata.append(a if os.path.isdir(os.path.join(root, name))
                                    else f"array {name}: missing")
        elif a is not None:
            arrays[name] = a
    if "status" not in arrays:
        return rep

    # the progress records: status chunks first
    st = arrays["status"]
    if not st.crc:
        rep.unchecked.append("status")
    bad_status: dict[tuple, str] = {}
    good = []
    for idx in st.indices():
        kind = _check_file(st.chunk_file(root, idx), st.crc, st.zstd)
        rep.chunks += kind != "missing"
        if kind is None:
            good.append(idx)
        else:
            bad_status[idx] = kind
    values = _status_values(root, st, good) if good else {}
    recorded = {idx for idx, v in values.items() if v.size and np.all(v != NOT_COMPUTED)}
    unit_axis = 1 if rep.layout == "run" else 0
    rep.units = st.grid[unit_axis] if st.grid else 0
    rec_units = sorted(idx[unit_axis] for idx in recorded)
    rep.recorded = len(rec_units)
    last_rec = rec_units[-1] if rec_units else -1
    rec_set = set(rec_units)

    def written(name: str, a: _Array, idx: tuple) -> bool:
        if complete:
            return True
        if rep.layout == "run":
            if "time" in a.dims[1:2]:
                return idx[1] <= last_rec
            if name in _RUN_FIXED:
                return True
            if name in RUN_PREP_ARRAYS:
                return last_rec >= 0
            return False
        if a.dims[:1] == ("point",) and name in SWEEP_BATCH_ARRAYS:
            return idx[0] in rec_set
        return True

    for idx, kind in bad_status.items():
        w = written("status", st, idx)
        if kind != "missing" or w:
            rep.problems.append(ChunkProblem("status", tuple(int(i) for i in idx), kind, w))
        else:
            rep.pending += 1
    if rep.layout == "run":
        # a status recorded that says "not computed" below a recorded frame: a lost frame
        for idx in good:
            if idx not in recorded and idx[1] < last_rec:
                rep.problems.append(ChunkProblem("status", tuple(int(i) for i in idx),
                                                 "missing", True))
    for name, a in arrays.items():
        if name == "status":
            continue
        if not a.crc:
            rep.unchecked.append(name)
        for idx in a.indices():
            kind = _check_file(a.chunk_file(root, idx), a.crc, a.zstd)
            w = written(name, a, idx)
            if kind == "missing" and not a.crc:
                rep.unchecked_absent += 1       # an earlier version's fill value, maybe
                continue
            if kind == "missing" and not w:
                rep.pending += 1
                continue
            rep.chunks += kind != "missing"
            if kind is not None:
                rep.problems.append(ChunkProblem(name, tuple(int(i) for i in idx), kind, w))
    rep.problems.sort(key=lambda p: (p.array, p.chunk))

    if rep.layout == "run":
        bad_frames = {p.chunk[1] for p in rep.problems
                      if p.array in arrays and "time" in arrays[p.array].dims[1:2]}
        prefix = 0
        while prefix < rep.units and (0, prefix) in recorded and prefix not in bad_frames:
            prefix += 1
        rep.resume_frame = prefix - 1
        if any(p.array in RUN_PREP_ARRAYS for p in rep.problems):
            rep.resume_frame = -1
    else:
        rep.bad_batches = sorted({p.chunk[0] for p in rep.problems
                                  if p.array in SWEEP_BATCH_ARRAYS})
    return rep


def damaged_chunks(path) -> list[ChunkProblem]:
    """The chunk files present in the store that are truncated or corrupt (absent ones are
    not judged: a quick check before reading a store, not :func:`verify_store`)."""
    root = os.fspath(path)
    out = []
    for name in sorted(os.listdir(root)):
        a = _array_meta(root, name) if os.path.isdir(os.path.join(root, name)) else None
        if not isinstance(a, _Array):
            continue
        for idx in a.indices():
            kind = _check_file(a.chunk_file(root, idx), a.crc, a.zstd)
            if kind not in (None, "missing"):
                out.append(ChunkProblem(name, tuple(int(i) for i in idx), kind))
    return out


def require_intact(path, *, expect_complete: bool = False) -> IntegrityReport:
    """:func:`verify_store`, raising :class:`StoreIntegrityError` with its summary unless
    the store is intact."""
    rep = verify_store(path, expect_complete=expect_complete)
    if not rep.ok:
        raise StoreIntegrityError(damage_message(rep))
    return rep


def damage_message(rep: IntegrityReport, limit: int = 5) -> str:
    """Two lines: what is damaged (the first few chunks) and what to do."""
    items = rep.metadata + [str(p) for p in rep.problems]
    more = f", and {len(items) - limit} more" if len(items) > limit else ""
    return (f"store {rep.path!r} is damaged: {'; '.join(items[:limit])}{more}.\n"
            f"It was not marked complete. 'warp-metaboly check {rep.path}' lists every "
            f"problem; --resume recomputes what it can, --overwrite replaces the store.")
