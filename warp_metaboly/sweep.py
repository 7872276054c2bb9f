"""Parameter sweeps: a spec → points → batches → a resumable sweep store, here or on Dask.

A **sweep spec** is a run config (:mod:`warp_metaboly.config`: ``[numerics]``,
``[defaults]``, ``[[cell]]`` entries, a ``[grid]``, ``replicates``) plus an optional
``[sweep]`` table, and the grid may hold a ``[grid.numerics]`` table over Numerics keys
(resolution, Δt, cycles, precision, solver, tolerances): the config's cells are then run once
per numerics combination, that axis slowest (points b·n_cells … (b+1)·n_cells − 1 are block
b), each key a point coordinate, and a batch never straddles two blocks (the batch size is
cut to a divisor of the block size). ``[[grid.numerics]]`` (an array of tables) lists the
blocks one by one instead of their product: the levels of a refinement that moves several
keys at once (``n_el = 64, steps_per_cycle = 200``, then ``128, 400``; a key a level leaves
out takes the spec's [numerics] value)::

    [sweep]
    batch_size = "auto"          # points per batch (= per store chunk); "auto": see below
    trajectories = "none"        # "none" | "centroid" (t, centroid_z) | "frames" (+ rho, z)
    gait_tol = 1e-2              # shape tolerance of cycles_to_limit (gait module)

Every point is one cell; the points are the config's cells in its expansion order.
**Batches** are contiguous runs of ``batch_size`` points (the last one shorter), and each is
exactly one chunk of the store's ``point`` axis, so a task writes only its own chunks.
``"auto"`` takes, on CUDA, as many points as half the device's free memory holds (measured
bytes of one cell's arrays × 4 for the solver's workspace), at most 4096, and on the CPU 16
(a CPU batch gains little beyond that and small batches lose less to a kill); either way no
more than needed to give every worker a batch. A cell's result does not depend on its batch
(``batch.py``), so the batch size changes timings, not numbers.

Resume: the store keeps per point a ``status`` written last (``sweep_store``). A resumed
sweep first verifies every chunk (:func:`warp_metaboly.integrity.verify_store`), then
recomputes the batches that hold a point not done or a missing or bad chunk, and nothing
else (damaged coordinates are written again from the spec); a store made from another spec
(its digest, over the expanded configuration and the sweep options) or by another package
version, or one whose metadata is lost, is refused with a message and left untouched. The
store is marked complete only once every chunk verifies. ``overwrite`` replaces only a store
this package wrote or an empty directory; ``resume`` with ``overwrite`` is refused. One
driver at a time holds the store's lock (``store.store_lock``).

Execution: in this process (``workers=None``), on a Dask ``LocalCluster`` of ``workers``
single-threaded processes, or on an existing scheduler (``scheduler="tcp://…"``). With
``device="cuda"`` and several GPUs each worker takes its own GPU (``dask_cuda`` when
installed, else worker k takes ``cuda:k mod n_gpus``).
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import sys
import time
import itertools
import tomllib
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np
import warp as wp

from . import __version__, error_estimate, gait, geometry, sweep_store
from .activation import pattern_digests
from .batch import make_batch, run_steps
from .config import (MAX_REPORTED, NUMERICS_KEYS, ConfigErrors, RunConfig, config_from_dict,
                     convert_field, dump_toml, field_units, load_document)
from .errors import SweepSpecError
from .integrity import SWEEP_BATCH_ARRAYS, StoreIntegrityError, damage_message, verify_store
from .note4 import contact_xi
from .params import ConfigError, Numerics, numerics_from_dict, to_dict
from .simulate import prep_protocol, simulate
from .solver import STATUS_NAMES
from .store import (check_replaceable, json_safe, refuse_resume_overwrite, remove_store,
                    store_lock, writable)
from .sweep_store import create_sweep_store, finalize, open_sweep, point_status
from .warpinit import init_warp, resolve_device

__all__ = ["SweepSpec", "load_sweep", "sweep_from_dict", "point_coords", "plan_batches",
           "auto_batch_size", "run_sweep", "run_batch", "SweepResult", "SweepSpecError",
           "TRAJECTORIES", "ALWAYS_COORDS"]

TRAJECTORIES = ("none", "centroid", "frames")
SWEEP_KEYS = ("batch_size", "trajectories", "gait_tol")
MAX_AUTO_BATCH_GPU = 4096
AUTO_BATCH_CPU = 16
#: coordinates every sweep store has, varied or not (the phase diagrams' axes)
ALWAYS_COORDS = ("confinement", "mu_bar", "zeta", "activation_shear", "activation_period")


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep: the run config of its points and the sweep options."""
    config: RunConfig
    batch_size: int | None = None        # None: "auto"
    trajectories: str = "none"
    gait_tol: float = 1e-2
    document: dict = dataclasses.field(default_factory=dict)   # the spec as written
    #: [grid.numerics]: the swept numerics keys and, per block, its Numerics (slowest axis:
    #: block b holds points b·n_cells … (b+1)·n_cells − 1, the config's cells each time)
    numerics_axes: tuple = ()
    blocks: tuple = ()

    @property
    def n_cells(self) -> int:
        return self.config.n_cells

    @property
    def n_points(self) -> int:
        return self.config.n_cells * max(1, len(self.blocks))

    def numerics_of(self, point: int):
        """The Numerics of a point (its block's)."""
        if not self.blocks:
            return self.config.numerics
        return self.blocks[point // self.config.n_cells]

    @property
    def all_numerics(self) -> list:
        return list(self.blocks) if self.blocks else [self.config.numerics]

    @property
    def text(self) -> str:
        """TOML of the spec as written (what a task re-reads)."""
        return dump_toml(self.document)

    def digest(self) -> str:
        """sha256 over the expanded configuration and the options that change numbers."""
        raw = dict(self.config.raw)
        if isinstance(raw.get("numerics"), Mapping):
            raw["numerics"] = _without_neutral(raw["numerics"])
        payload = {"config": raw, "trajectories": self.trajectories,
                   "gait_tol": self.gait_tol}
        if self.blocks:
            payload["numerics_blocks"] = [_without_neutral(to_dict(b)) for b in self.blocks]
        tables = pattern_digests(self.config.cells)
        if tables:
            payload["pattern_sha256"] = tables
        blob = json.dumps(json_safe(payload), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()


#: numerics keys left out of the digest at these values: they compute what a spec without the
#: key computed, so a store written before the key existed is still the spec's
_NEUTRAL_NUMERICS = {"speed_rtol": 0.0, "time_scheme": "euler", "motor_panels": 0}


def _without_neutral(numerics: Mapping) -> dict:
    return {k: v for k, v in numerics.items()
            if not (k in _NEUTRAL_NUMERICS and v == _NEUTRAL_NUMERICS[k])}


def sweep_from_dict(doc: Mapping[str, Any]) -> SweepSpec:
    """A :class:`SweepSpec` from a parsed TOML document; every problem raises
    :class:`~warp_metaboly.params.ConfigError` naming the field, before any compute (all of
    them at once: ``config.ConfigErrors``, the [sweep] options' with the config's)."""
    if not isinstance(doc, Mapping):
        raise ConfigError("(spec)", doc, "must be a table")
    errors: list[ConfigError] = []
    doc = dict(doc)
    opts = doc.pop("sweep", {})
    if not isinstance(opts, Mapping):
        errors.append(ConfigError("sweep", opts, "must be a table"))
        opts = {}
    for k in opts:
        if k not in SWEEP_KEYS:
            errors.append(ConfigError(f"sweep.{k}", opts[k], f"unknown key; allowed keys: "
                                      f"{', '.join(SWEEP_KEYS)}"))
    bs = opts.get("batch_size", "auto")
    if bs == "auto":
        bs = None
    elif isinstance(bs, bool) or not isinstance(bs, int) or not 1 <= bs <= 1_000_000:
        errors.append(ConfigError("sweep.batch_size", bs, "must be \"auto\" or an integer "
                                  "in [1, 1000000]"))
        bs = None
    traj = opts.get("trajectories", "none")
    if traj not in TRAJECTORIES:
        errors.append(ConfigError("sweep.trajectories", traj,
                                  f"must be one of {TRAJECTORIES}"))
        traj = "none"
    tol = opts.get("gait_tol", 1e-2)
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not 0 < tol < 1:
        errors.append(ConfigError("sweep.gait_tol", tol, "must be a number in (0, 1)"))
        tol = 1e-2
    document = dict(doc)
    axes, blocks = (), ()
    grid = doc.get("grid")
    cfg = None

    def collect(e: ConfigError) -> None:
        errors.extend(e.errors if isinstance(e, ConfigErrors) else [e])
    if isinstance(grid, Mapping) and "numerics" in grid:
        grid = dict(grid)
        try:
            axes, blocks = _numerics_grid(grid.pop("numerics"), doc.get("numerics", {}))
        except ConfigError as e:
            collect(e)
        doc = dict(doc)
        if grid:
            doc["grid"] = grid
        else:
            doc.pop("grid")
    try:
        cfg = config_from_dict(doc)
    except ConfigError as e:
        collect(e)
    if traj == "frames" and len({b.n_nodes for b in blocks}) > 1:
        errors.append(ConfigError("grid.numerics.n_nodes", [b.n_nodes for b in blocks],
                                  "cannot vary with sweep.trajectories = \"frames\" (one "
                                  "node axis)"))
    if errors:
        raise errors[0] if len(errors) == 1 else ConfigErrors(errors[:MAX_REPORTED])
    if opts:
        document["sweep"] = dict(opts)
    return SweepSpec(cfg, bs, traj, float(tol), document, axes, blocks)


def _numerics_grid(tbl, base_tbl) -> tuple[tuple, tuple]:
    """[grid.numerics] → (axes ((key, values), …), blocks (Numerics, …)), each block the
    spec's [numerics] with its values. A table of arrays is a product (first key slowest);
    an array of tables (``[[grid.numerics]]``) lists the blocks one by one, the *levels* of a
    refinement that changes several keys together (n_el and steps_per_cycle halving h and Δt
    at once); its axes are the keys the levels set, with their distinct values."""
    base = {k: convert_field("Numerics", k, v, f"numerics.{k}") for k, v in dict(base_tbl).items()} \
        if isinstance(base_tbl, Mapping) else {}
    if isinstance(tbl, list):
        return _numerics_levels(tbl, base)
    if not isinstance(tbl, Mapping) or not tbl:
        raise ConfigError("grid.numerics", tbl, "must be a table of arrays of values or an "
                          "array of tables ([[grid.numerics]], one per level)")
    axes = []
    for key, values in tbl.items():
        path = f"grid.numerics.{key}"
        _check_numerics_key(path, key, values)
        if not isinstance(values, list) or not values:
            raise ConfigError(path, values, "must be a non-empty array of values")
        conv = [convert_field("Numerics", key, v, f"{path}[{j}]") for j, v in enumerate(values)]
        if len(set(map(repr, conv))) != len(conv):
            raise ConfigError(path, values, "grid values must be distinct")
        axes.append((key, tuple(conv)))
    combos = [dict(zip([k for k, _ in axes], combo))
              for combo in itertools.product(*[v for _, v in axes])]
    return tuple(axes), _numerics_blocks(combos, base, "grid.numerics")


def _check_numerics_key(path: str, key, values) -> None:
    if key not in NUMERICS_KEYS:
        raise ConfigError(path, values, f"unknown key; allowed keys: {', '.join(NUMERICS_KEYS)}")


def _numerics_levels(levels: list, base: dict) -> tuple[tuple, tuple]:
    """``[[grid.numerics]]``: one block per table, in the order written."""
    if not levels or not all(isinstance(t, Mapping) and t for t in levels):
        raise ConfigError("grid.numerics", levels, "an array of tables ([[grid.numerics]]) "
                          "needs at least one level, each a non-empty table of numerics keys")
    combos = []
    for j, lvl in enumerate(levels):
        combo = {}
        for key, v in lvl.items():
            path = f"grid.numerics[{j}].{key}"
            _check_numerics_key(path, key, v)
            combo[key] = convert_field("Numerics", key, v, path)
        combos.append(combo)
    keys = list(dict.fromkeys(k for c in combos for k in c))
    default = Numerics()
    for k in keys:   # a key some level leaves out takes the spec's [numerics] value there
        for c in combos:
            c.setdefault(k, base.get(k, getattr(default, k)))
    if len({tuple(map(repr, (c[k] for k in keys))) for c in combos}) != len(combos):
        raise ConfigError("grid.numerics", levels, "levels must be distinct")
    axes = tuple((k, tuple(dict.fromkeys(c[k] for c in combos))) for k in keys)
    return axes, _numerics_blocks(combos, base, "grid.numerics")


def _numerics_blocks(combos: list[dict], base: dict, path: str) -> tuple:
    blocks = []
    for combo in combos:
        merged = dict(base)
        merged.update(combo)
        label = ", ".join(f"{k}={v}" for k, v in combo.items())
        try:
            blocks.append(numerics_from_dict(merged, "numerics"))
        except ConfigError as e:
            raise ConfigError(e.field, e.value, f"{e.allowed} (in the {path} block "
                              f"{label})") from None
    return tuple(blocks)


def load_sweep(source) -> SweepSpec:
    """A sweep spec from a TOML path or TOML text (as :func:`config.load_config`; a
    ``PathLike`` is always a path)."""
    return sweep_from_dict(load_document(source))


@functools.lru_cache(maxsize=8)
def _spec_from_text(text: str) -> SweepSpec:
    return sweep_from_dict(tomllib.loads(text))


# ---------------------------------------------------------------------------------------
# points

def _flat(cell) -> dict:
    d = to_dict(cell)
    act = d.pop("activation")
    d.update({f"activation_{k}": v for k, v in act.items()})
    # [D8] a wall profile: its label (source, else a digest of the samples; "" without),
    # and the confinement at z = 0 (r(0)/b), not the "none" of a missing wall
    d.pop("wall_profile", None)
    p = cell.wall_profile
    if p is None:
        d["wall_profile"] = ""
    else:
        digest = hashlib.sha256(repr((p.z, p.r)).encode()).hexdigest()[:8]
        d["wall_profile"] = f"{p.source or 'profile'} [{digest}]"
        d["confinement"] = cell.wall_confinement
    return d


def _units_of(key: str) -> str:
    if key.startswith("activation_"):
        return field_units("Activation", key[11:])
    return field_units("Cell", key)


def point_coords(spec: SweepSpec) -> dict[str, tuple[np.ndarray, str, str]]:
    """name → (values (n_points,), units, long_name): ``point``, ``name``, every swept cell
    parameter (flattened: ``activation_<key>``), :data:`ALWAYS_COORDS`, ``replicate`` when
    the spec has replicates. "none" (no wall) is +inf."""
    cfg = spec.config
    flat = [_flat(c) for c in cfg.cells]
    n = len(flat)
    keys = [k for k in flat[0] if any(f[k] != flat[0][k] for f in flat)]
    for k in ALWAYS_COORDS:
        if k not in keys:
            keys.append(k)
    out: dict[str, tuple[np.ndarray, str, str]] = {
        "point": (np.arange(n, dtype=np.int64), "1", "index of the point in the spec's "
                                                      "expansion order"),
        "name": (np.array(cfg.names, dtype=str), "", "label of the point"),
    }
    for k in keys:
        vals = [f[k] for f in flat]
        if all(isinstance(v, bool) for v in vals):
            arr = np.array(vals, dtype=np.bool_)
        elif all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
            arr = np.array(vals, dtype=np.int64)
        elif all(isinstance(v, str) and v not in ("none", "inf") for v in vals) \
                or k == "wall_profile":
            arr = np.array(vals, dtype=str)
        else:
            # no wall is +inf here (d_cap/d_cell → ∞), not the run store's NaN: NaN labels
            # are dropped when xarray unstacks the point index into a grid
            arr = np.array([math.inf if v in ("none", "inf") else float(v) for v in vals])
        desc = f"cell parameter {k.replace('activation_', 'activation.')}"
        if k == "confinement":
            desc += " d_cap/d_cell (inf: no wall)"
        out[k] = (arr, _units_of(k), desc)
    reps = [int(nm.rsplit(" #", 1)[1]) if " #" in nm and nm.rsplit(" #", 1)[1].isdigit()
            else 0 for nm in cfg.names]
    if any(reps):
        out["replicate"] = (np.array(reps, dtype=np.int64), "1", "replicate index")
    if not spec.blocks:
        return out
    # [grid.numerics]: the config's cells once per numerics block, the block slowest
    nb = len(spec.blocks)
    tiled = {k: (np.tile(v, nb), u, d) for k, (v, u, d) in out.items()}
    tiled["point"] = (np.arange(n * nb, dtype=np.int64),) + out["point"][1:]
    labels = [", ".join(f"{k}={numerics_label(getattr(b, k))}" for k, _ in spec.numerics_axes)
              for b in spec.blocks]
    tiled["name"] = (np.array([f"{lab}, {nm}" if nm else lab for lab in labels
                               for nm in cfg.names], dtype=str),) + out["name"][1:]
    for key, _ in spec.numerics_axes:
        vals = [getattr(b, key) for b in spec.blocks for _ in range(n)]
        arr = np.array(vals, dtype=str) if isinstance(vals[0], str) else np.array(vals)
        tiled[key] = (arr, field_units("Numerics", key), f"numerics parameter {key}")
    return tiled


def numerics_label(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def plan_batches(n_points: int, batch_size: int) -> list[tuple[int, int]]:
    """[(lo, hi)] of the contiguous batches (= store chunks)."""
    return [(lo, min(lo + batch_size, n_points)) for lo in range(0, n_points, batch_size)]


def _bytes_per_cell(spec: SweepSpec) -> int:
    num = max(spec.all_numerics, key=lambda m: m.n_el * m.n_gauss)
    b = make_batch([spec.config.cells[0]], num, device="cpu")
    return int(sum(a.capacity for a in b.arrays.values())) * 4


def block_batch_size(spec: SweepSpec, requested: int) -> int:
    """With [grid.numerics] a batch must not straddle two numerics blocks: the largest
    divisor of the block size (the config's cell count) that is ≤ ``requested``."""
    if not spec.blocks:
        return requested
    n = spec.n_cells
    return max(d for d in range(1, min(requested, n) + 1) if n % d == 0)


def batch_size_for(spec: SweepSpec, device: str, workers: int | None = None,
                   requested: int | None = None) -> int:
    """The batch size of a new store: ``requested`` (``--batch-size``), else the spec's, else
    :func:`auto_batch_size`; cut to a divisor of a numerics block (:func:`block_batch_size`)."""
    return block_batch_size(spec, requested or spec.batch_size
                            or auto_batch_size(spec, device, workers or 1))


def auto_batch_size(spec: SweepSpec, device: str, n_workers: int = 1) -> int:
    """The ``"auto"`` batch size of the module doc for ``device``."""
    n = spec.n_points
    per_worker = max(1, math.ceil(n / max(1, n_workers)))
    if device.startswith("cuda"):
        free = wp.get_device(device).free_memory
        cap = max(1, min(MAX_AUTO_BATCH_GPU, int(0.5 * free // _bytes_per_cell(spec))))
    else:
        cap = AUTO_BATCH_CPU
    return int(max(1, min(cap, per_worker)))


# ---------------------------------------------------------------------------------------
# one batch (a Dask task, or a call in this process)

def summarize(frames, cells, gait_tol: float) -> dict[str, np.ndarray]:
    """(values, status): the per-point summaries (:data:`sweep_store.SUMMARIES`) and
    ``speed_cycle`` of a batch's frames, through the gait module (cells without a valid
    gait get NaN), and the worst status per point."""
    C = len(cells)
    radius = np.array([c.capillary_radius if c.has_wall else math.nan for c in cells])
    d = {"t": frames.t, "rho": frames.fields["rho"], "z": frames.fields["z"],
         "centroid_z": frames.obs["centroid_z"], "contact_length": frames.obs["contact_length"],
         "flow_rate": frames.obs["flow_rate"], "volume": frames.obs["volume"],
         "area": frames.obs["area"], "status": frames.status,
         "period": np.array([c.activation.period for c in cells]), "capillary_radius": radius,
         "confinement": np.array([c.wall_confinement if c.has_wall else math.nan
                                  for c in cells]),
         "taper": np.array([c.taper for c in cells]),
         "wall_profile": [c.wall_profile for c in cells], "attrs": {}}
    m = gait.measure(d, tol=gait_tol)
    valid = m["gait_valid"]
    F = m["frames_per_cycle"]
    NT = frames.t.shape[1]
    xi = np.full(C, math.nan)
    for c in range(C):
        nc = (NT - 1) // int(F[c])
        if valid[c] and nc >= 1:
            a = (nc - 1) * int(F[c])
            xi[c] = contact_xi(d["rho"][c], d["z"][c], radius[c], cells[c],
                               range(a, a + int(F[c])))
    out = {"speed": m["speed_last"], "body_lengths_per_cycle": m["body_lengths_per_cycle"],
           "body_length": m["body_length"], "cycles_to_limit": m["cycles_to_limit"],
           "contact_length": m["contact_length_mean"], "contact_fraction": m["contact_fraction"],
           "wall_sliding_velocity": m["wall_sliding_velocity"], "flow_rate": m["flow_rate_mean"],
           "xi": xi, "volume_variation": m["volume_variation"],
           "area_variation": m["area_variation"], "speed_cycle": m["speed"]}
    for k, v in out.items():
        if k != "body_length":
            v = np.array(v, dtype=np.float64)
            v[~valid, ...] = np.nan
            out[k] = v
    out["direction"] = np.nan_to_num(m["direction"]).astype(np.int8)
    out["gait_valid"] = valid.astype(np.bool_)
    err = frames.error or {}
    for k in ("speed_coarse", "speed_error_estimate"):
        v = np.array(err.get(k, np.full(C, math.nan)), dtype=np.float64)
        v[~valid] = np.nan
        out[k] = v
    out["settled"] = np.asarray(err.get("settled", np.zeros(C, bool)), dtype=np.bool_) & valid
    per_cell = frames.numerics or [None] * C
    for key in ("n_el", "steps_per_cycle", "n_gauss"):
        out[f"{key}_used"] = np.array([-1 if m is None else getattr(m, key) for m in per_cell],
                                      dtype=np.int32)
    it = np.asarray(frames.iterations)
    out["iterations_max"] = it.max(axis=1).astype(np.int32)
    out["iterations_mean"] = it.mean(axis=1).astype(np.float64)
    return out, m["worst_status"].astype(np.int8)


def _task_device(device: str) -> str:
    """Worker k of a LocalCluster takes GPU k mod n (dask_cuda workers see one GPU)."""
    if device != "cuda":
        return device
    n = wp.get_cuda_device_count()
    # dask-cuda gives each worker its own CUDA_VISIBLE_DEVICES with its GPU first
    if n <= 1 or os.environ.get("WM_DASK_CUDA") == "1":
        return "cuda:0"
    try:
        from distributed import get_worker     # optional dependency (warp_metaboly[dask])
        name = get_worker().name
        k = int(name) if str(name).isdigit() else abs(hash(name))
    except (ImportError, ValueError):
        k = 0
    return f"cuda:{k % n}"


def run_batch(store: str, spec_text: str, lo: int, hi: int, device: str,
              session: int, batch: int = 0, on_step=None) -> dict:
    """Simulate points lo..hi−1 of the spec and write them (status last). Returns
    ``{"lo", "hi", "failed", "wall_time", "device"}``. Runs in any process."""
    init_warp()
    spec = _spec_from_text(spec_text)
    cfg = spec.config
    dev = _task_device(device)
    nc = cfg.n_cells
    a, b = lo % nc, (hi - 1) % nc + 1          # a batch lies inside one numerics block
    cells = cfg.cells[a:b]
    t0 = time.perf_counter()
    step_cb = None if on_step is None else (lambda done, total: on_step(lo, hi, done, total))
    fr = simulate(cells, spec.numerics_of(lo), names=cfg.names[a:b], device=dev,
                  on_progress=step_cb)
    wall = time.perf_counter() - t0
    values, status = summarize(fr, cells, spec.gait_tol)
    n = hi - lo
    values.update(wall_time=np.full(n, wall / n), batch=np.full(n, batch),
                  session=np.full(n, session), device=np.array([dev] * n, dtype=str),
                  t=fr.t, centroid_z=fr.obs["centroid_z"], rho=fr.fields["rho"],
                  z=fr.fields["z"])
    sweep_store.write_batch(store, lo, hi, values, status)   # looked up here: tests replace it
    return {"lo": lo, "hi": hi, "failed": int(np.sum(~values["gait_valid"])),
            "wall_time": wall, "device": dev}


# ---------------------------------------------------------------------------------------
# the driver

@dataclass
class SweepResult:
    store: str
    n_points: int
    computed: int            # points computed by this call
    skipped: int             # points already done (resume)
    failed: int              # points of this call without a valid gait
    wall_time: float
    batch_size: int
    device: str


def default_device(device: str | None, local: bool = True) -> str:
    """"cuda" (every GPU, shared out by :func:`_task_device`) when present, else "cpu"; a
    named device is checked against this machine (ValueError) when the batches run here
    (``local``): with ``--scheduler`` they run on the cluster's workers, which may have GPUs
    that the submitting machine (a login node) lacks."""
    if device in (None, "auto"):
        return "cuda" if resolve_device(None) != "cpu" else "cpu"
    return resolve_device(device) if local else device


def _store_attrs(spec: SweepSpec, device: str, batch_size: int) -> dict:
    return {"kind": "sweep", "spec": spec.document, "spec_toml": spec.text,
            "spec_digest": spec.digest(), "description": spec.config.raw.get("description", ""),
            "numerics": to_dict(spec.config.numerics), "package_version": __version__,
            "numerics_blocks": [to_dict(b) for b in spec.blocks],
            "warp_version": wp.config.version, "device": device,
            "precision": ",".join(sorted({m.precision for m in spec.all_numerics})),
            "preparation": prep_protocol(spec.config.numerics),
            "error_estimate": error_estimate.protocol(spec.config.numerics),
            "status_codes": {str(k): v for k, v in STATUS_NAMES.items()},
            "swept": [k for k in point_coords(spec) if k not in ("point", "name")],
            "sessions": []}


def check_resumable(g, spec: SweepSpec, store: str) -> None:
    a = g.attrs
    if a.get("spec_digest") != spec.digest():
        raise SweepSpecError(f"store {store!r} was made from a different spec (digest "
                             f"{str(a.get('spec_digest'))[:12]}…, this spec "
                             f"{spec.digest()[:12]}…); refusing to resume it (nothing was "
                             f"changed). Use another --out, or --overwrite to replace it.")
    if a.get("package_version") != __version__:
        raise SweepSpecError(f"store {store!r} was written by warp_metaboly "
                             f"{a.get('package_version')}, this is {__version__}; refusing to "
                             f"mix results of two versions (nothing was changed)")


def run_sweep(spec: SweepSpec, store: str, *, resume: bool = False, overwrite: bool = False,
              workers: int | None = None, scheduler: str | None = None,
              device: str | None = None, batch_size: int | None = None,
              progress: Callable[[int, int, int, float], None] | None = None,
              on_batch: Callable[[dict], None] | None = None,
              on_step: Callable[[int, int, int, int], None] | None = None) -> SweepResult:
    """Run (or, with ``resume``, complete) a sweep into ``store``; see the module doc.

    ``progress(done, total, failed, elapsed)`` after every batch; ``on_batch(info)`` with
    :func:`run_batch`'s return; ``on_step(lo, hi, step, steps)`` inside each batch (in this
    process only: a Dask worker reports per batch). ``batch_size`` overrides the spec's (new stores only)."""
    store = os.fspath(store)
    device = default_device(device or spec.config.device, local=scheduler is None)
    n = spec.n_points
    refuse_resume_overwrite(resume, overwrite)
    exists = os.path.lexists(store)
    if exists and not (resume or overwrite):
        raise FileExistsError(f"{store!r} exists (use resume to complete it, overwrite to "
                              f"replace it)")
    if exists and overwrite:
        check_replaceable(store)          # refused before the lock file or any compute
    bad_batches: set[int] = set()
    with store_lock(store):
        if exists and resume:
            g = open_sweep(store, "r+")
            check_resumable(g, spec, store)
            bs = int(g.attrs["batch_size"])
            bad_batches = _repair_for_resume(g, spec, store)
        else:
            if exists:
                remove_store(store)
            bs = batch_size_for(spec, device, workers, batch_size)
            # with [grid.numerics] the time and cycle axes hold the longest block (NaN after
            # a shorter block's end)
            times = [run_steps(m.resolved()) // m.output_every + 1 for m in spec.all_numerics]
            cycles = [(t - 1) // max(m.steps_per_cycle // m.output_every, 1)
                      for t, m in zip(times, spec.all_numerics)]
            num = spec.all_numerics[0]
            g = create_sweep_store(
                store, coords=point_coords(spec), batch_size=bs,
                n_cycles=max(max(cycles), 0), n_times=max(times),
                n_nodes=num.n_nodes, u_nodes=geometry.node_grid(num.n_nodes),
                trajectories=spec.trajectories, attrs=_store_attrs(spec, device, bs))
        status = point_status(g, bs)
        todo = [(lo, hi) for lo, hi in plan_batches(n, bs)
                if np.any(status[lo:hi] < 0) or lo // bs in bad_batches]
        skipped = n - sum(hi - lo for lo, hi in todo)
        sessions = list(g.attrs.get("sessions", []))
        session = len(sessions)
        sessions.append({"session": session, "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
                         "device": device, "workers": workers or 0,
                         "scheduler": scheduler or "", "batches": len(todo)})
        g.attrs["sessions"] = sessions
        g.attrs["complete"] = False
        t0 = time.perf_counter()
        done, failed = skipped, 0
        if progress:
            progress(done, n, failed, 0.0)
        text = spec.text
        for info in _execute(todo, bs, store, text, device, session, workers, scheduler,
                             on_step):
            done += info["hi"] - info["lo"]
            failed += info["failed"]
            if on_batch:
                on_batch(info)
            if progress:
                progress(done, n, failed, time.perf_counter() - t0)
        finalize(store)
    return SweepResult(store, n, n - skipped, skipped, failed, time.perf_counter() - t0, bs,
                       device)


def _repair_for_resume(g, spec: SweepSpec, store: str) -> set[int]:
    """Verify a store to resume: damaged coordinates are written again from the spec, and
    the batches (point-axis chunk indices) with a missing or bad chunk are returned, to be
    recomputed; lost metadata is refused (integrity.StoreIntegrityError)."""
    rep = verify_store(store)
    if rep.metadata:
        raise StoreIntegrityError(damage_message(rep).split("\n")[0] + "\nA resume cannot "
                                  "rebuild lost metadata; nothing was changed. Run it again "
                                  "with --overwrite (or another --out) to recompute the store.")
    if rep.ok:
        return set()
    coords = point_coords(spec)
    per_batch = rep.bad_arrays & SWEEP_BATCH_ARRAYS
    other = sorted(rep.bad_arrays - per_batch - set(coords) - {"cycle", "u"})
    if other:
        raise StoreIntegrityError(damage_message(rep).split("\n")[0] + f"\nA resume "
                                  f"cannot recompute {', '.join(other)}; nothing was changed.")
    for name in sorted(rep.bad_arrays - per_batch):
        if name in coords:
            vals = coords[name][0]
            writable(g[name])[...] = vals.astype(object) if vals.dtype.kind in "UO" else vals
        elif name == "cycle":
            writable(g["cycle"])[...] = np.arange(g["cycle"].shape[0])
        else:
            writable(g["u"])[...] = geometry.node_grid(g["u"].shape[0])
    n = len(rep.problems)
    print(f"warp-metaboly: store {store}: {n} chunk{'s' if n != 1 else ''} missing or bad "
          f"({', '.join(str(p) for p in rep.problems[:3])}{', ...' if n > 3 else ''}); "
          f"recomputing {len(rep.bad_batches)} batch(es) with them", file=sys.stderr,
          flush=True)
    return set(rep.bad_batches)


def _execute(todo, bs, store, text, device, session, workers, scheduler, on_step=None):
    """Yield run_batch's results as batches finish."""
    if not todo:
        return
    if workers is None and scheduler is None:
        for lo, hi in todo:
            yield run_batch(store, text, lo, hi, device, session, lo // bs, on_step)
        return
    try:
        from distributed import Client, as_completed   # optional (warp_metaboly[dask])
    except ImportError:
        raise RuntimeError("--workers/--scheduler need Dask: pip install "
                           "'warp_metaboly[dask]' (dask[distributed])") from None
    cluster = None
    if scheduler is not None:
        client = Client(scheduler)
        note = threads_note(client.nthreads())
        if note:
            print(note, file=sys.stderr, flush=True)
    else:
        cluster = _local_cluster(workers, device)
        client = Client(cluster)
    try:
        futures = [client.submit(run_batch, store, text, lo, hi, device, session, lo // bs,
                                 key=f"wm-batch-{session}-{lo}", pure=False)
                   for lo, hi in todo]
        for fut in as_completed(futures):
            yield fut.result()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def threads_note(nthreads: dict) -> str | None:
    """A note when a scheduler's workers have several threads (``dask worker``'s default is
    one per core): a worker's batches then take turns on its device
    (:func:`warp_metaboly.warpinit.device_lock`, since Warp's graph capture is per device),
    so only processes add speed. ``nthreads``: ``Client.nthreads()``, worker → threads."""
    many = sorted(n for n in nthreads.values() if n > 1)
    if not many:
        return None
    return (f"note: {len(many)} of the scheduler's {len(nthreads)} workers have several "
            f"threads (up to {many[-1]}); a worker runs one batch at a time per device (Warp's "
            f"graph capture is per device), so its other threads only wait: start workers "
            f"with --nthreads 1 (and more of them) to use more cores")


def _local_cluster(workers: int, device: str):
    from distributed import LocalCluster       # optional (warp_metaboly[dask])
    if device == "cuda":
        try:
            from dask_cuda import LocalCUDACluster     # optional: Dask's GPU workers
            os.environ["WM_DASK_CUDA"] = "1"        # inherited by the workers it spawns
            return LocalCUDACluster(n_workers=workers, threads_per_worker=1,
                                    dashboard_address=None)
        except ImportError:
            pass
    return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                        dashboard_address=None, silence_logs=50)
