"""The measurements behind :func:`warp_metaboly.gait.analyze`, per cell and per cycle, from a
run store or its arrays; the gait module's doc defines each quantity and its unit.
"""
from __future__ import annotations

import math
import warnings
from typing import Mapping

import numpy as np

from .config import cell_config
from .store import cell_coords, read_store
from .wall import store_wall_radius

__all__ = ["OK_STATUS", "CONTACT_FACTOR", "SPEED_ZERO", "DEFAULT_TOL", "measure", "shape_errors",
           "cycle_lengths", "mean_body_length", "cycles_to_limit", "cycle_speeds",
           "wall_sliding", "frames_per_cycle", "speed_vs_local_confinement", "frames_dict",
           "SUMMARY_META", "CYCLE_META", "load_run"]

#: solver status codes that are not failures: converged, recovered
OK_STATUS = (1, 5)
#: a node is in contact when ρ > CONTACT_FACTOR · r
CONTACT_FACTOR = 0.995
#: |speed| below this (µm/s) has direction 0
SPEED_ZERO = 1e-3
#: default shape tolerance of cycles_to_limit, relative to the body length
DEFAULT_TOL = 1e-2

#: name → (units, long_name) of the per-cell scalars written to the store
SUMMARY_META: dict[str, tuple[str, str]] = {
    "frames_per_cycle": ("1", "stored frames per activation period"),
    "cycles_to_limit": ("1", "first cycle k whose shape at kT and (k+1)T agree within "
                             "gait_tol * body length (NaN: never)"),
    "speed_last": ("um/s", "mean axial centroid speed over the last full cycle"),
    "body_length": ("um", "body length: mean of max z - min z over the last cycle"),
    "body_lengths_per_cycle": ("1", "centroid displacement over the last cycle / body length"),
    "contact_length_mean": ("um", "mean wall contact length over the last cycle"),
    "wall_sliding_velocity": ("um/s", "mean lab-frame axial velocity of nodes in wall contact "
                                      "(rho > 0.995 r) over the last cycle (NaN: no contact)"),
    "contact_fraction": ("1", "fraction of node samples in wall contact over the last cycle"),
    "flow_rate_mean": ("um^3/s", "mean plug flow rate over the last cycle"),
    "direction": ("1", "sign of the net displacement over the last cycle (0: |speed| < 1e-3 um/s)"),
    "volume_variation": ("1", "(max - min) / mean of the volume over the last cycle"),
    "area_variation": ("1", "(max - min) / mean of the area over the last cycle"),
    "theta_star": ("rad", "strip angle in the bulge, cos(theta*) = r0/r (SI Eq. 29; note4 module)"),
    "bulge_speed": ("um/s", "axial velocity of the bulge relative to the leading edge while in "
                            "contact over the last cycle (SI Note 4's c; note4 module)"),
    "xi": ("1", "friction over hydraulic resistance of the simulated contact, SI Eq. 33 "
                "(note4 module; NaN: no wall, plug or contact)"),
    "gait_valid": ("", "no solver failure in any frame and at least one full cycle stored"),
    "worst_status": ("", "largest solver status code over the frames (-1: a frame not computed)"),
}
_NOTE4 = ("theta_star", "bulge_speed", "xi")     # from note4.measure_note4, in analyze only
#: name → (units, long_name) of the per-(cell, cycle) arrays written to the store
CYCLE_META: dict[str, tuple[str, str]] = {
    "speed": ("um/s", "mean axial centroid speed over cycle k: (z_c((k+1)T) - z_c(kT)) / T"),
    "shape_error": ("1", "max node difference of (rho, z - centroid_z) between t = kT and "
                         "(k+1)T, over the body length"),
    "cycle_centroid": ("um", "mean centroid_z over cycle k"),
    "cycle_length": ("um", "mean of max z - min z over cycle k (the body length of that cycle)"),
    "local_confinement": ("1", "local d_cap/d_cell of cycle k: r(mean centroid_z) / b, r(z) "
                               "the wall (NaN: no wall)"),
}


# ---------------------------------------------------------------------------------------
# array-level pieces

def frames_per_cycle(t: np.ndarray, period: float) -> int:
    """F = T / Δt_frame for one cell's frame times ``t`` (rounded; warns if not whole)."""
    t = np.asarray(t, dtype=float)
    dt = np.diff(t[np.isfinite(t)])
    if dt.size == 0 or not np.all(dt > 0):
        raise ValueError("need at least two increasing frame times")
    step = float(np.median(dt))
    f = period / step
    F = max(int(round(f)), 1)
    if abs(f - F) > 1e-6 * max(f, 1.0):
        warnings.warn(f"period {period:g} s is {f:.4f} frames of {step:g} s; using {F}",
                      stacklevel=2)
    return F


def cycle_lengths(z: np.ndarray, F: int) -> np.ndarray:
    """Per whole cycle k of ``z`` (time, node): the mean of max z − min z over its F frames
    kF … (k+1)F − 1 (the end point once); empty where ``z`` holds no whole cycle."""
    z = np.asarray(z, dtype=float)
    n_cycles = (z.shape[0] - 1) // F
    return np.ptp(z[:n_cycles * F], axis=1).reshape(n_cycles, F).mean(axis=1)


def mean_body_length(z: np.ndarray, F: int) -> float:
    """The last whole cycle's :func:`cycle_lengths`; the mean of max z − min z over every
    frame where ``z`` (time, node) holds no whole cycle of F frames."""
    lengths = cycle_lengths(z, F)
    return float(lengths[-1]) if lengths.size else float(np.mean(np.ptp(np.asarray(z), axis=1)))


def shape_errors(rho: np.ndarray, z: np.ndarray, centroid: np.ndarray, F: int,
                 body_length: float | None = None) -> np.ndarray:
    """Per cycle k = 0 … n_cycles−1: max over nodes of max(|Δρ|, |Δ(z − centroid)|) between
    frames kF and (k+1)F, divided by ``body_length`` (default: :func:`mean_body_length`).

    ``rho``, ``z``: (time, node); ``centroid``: (time,) (any translation reference, e.g. the
    volume centroid, or z.mean(axis=1)).
    """
    rho, z = np.asarray(rho, dtype=float), np.asarray(z, dtype=float)
    zc = np.asarray(centroid, dtype=float)
    if rho.shape != z.shape or rho.ndim != 2 or zc.shape != rho.shape[:1]:
        raise ValueError(f"rho {rho.shape}, z {z.shape} must be (time, node) and centroid "
                         f"{zc.shape} (time,)")
    L = mean_body_length(z, F) if body_length is None else float(body_length)
    n_cycles = (rho.shape[0] - 1) // F
    rel = z - zc[:, None]
    err = np.empty(n_cycles)
    for k in range(n_cycles):
        a, b = k * F, (k + 1) * F
        d = np.maximum(np.abs(rho[b] - rho[a]), np.abs(rel[b] - rel[a]))
        err[k] = np.max(d) / L
    return err


def cycles_to_limit(rho: np.ndarray, z: np.ndarray, centroid: np.ndarray, F: int,
                    tol: float = DEFAULT_TOL, body_length: float | None = None) -> float:
    """The first cycle k with :func:`shape_errors` ≤ ``tol`` (float; NaN if none)."""
    err = shape_errors(rho, z, centroid, F, body_length)
    hit = np.nonzero(err <= tol)[0]
    return float(hit[0]) if hit.size else math.nan


def cycle_speeds(t: np.ndarray, centroid: np.ndarray, F: int) -> np.ndarray:
    """(centroid((k+1)F) − centroid(kF)) / (t((k+1)F) − t(kF)) for each full cycle k."""
    t, zc = np.asarray(t, dtype=float), np.asarray(centroid, dtype=float)
    n_cycles = (t.shape[0] - 1) // F
    a = np.arange(n_cycles) * F
    return (zc[a + F] - zc[a]) / (t[a + F] - t[a])


def wall_sliding(t: np.ndarray, rho: np.ndarray, z: np.ndarray, radius: float,
                 factor: float = CONTACT_FACTOR) -> tuple[float, float]:
    """(mean lab-frame axial velocity of the nodes in contact, fraction in contact) over the
    frames given: nodes with ρ > factor·radius at frames j and j+1 give
    (z_{j+1} − z_j)/(t_{j+1} − t_j). NaN velocity without contact (or radius NaN/inf)."""
    t, rho, z = (np.asarray(a, dtype=float) for a in (t, rho, z))
    radius = np.asarray(radius, dtype=float)       # a scalar, or r(z) at every node (taper)
    if not np.all(np.isfinite(radius)) or t.shape[0] < 2:
        return math.nan, 0.0
    touch = rho > factor * radius
    both = touch[1:] & touch[:-1]
    v = np.diff(z, axis=0) / np.diff(t)[:, None]
    n = int(both.sum())
    frac = n / both.size
    return (float(v[both].mean()) if n else math.nan), frac


# ---------------------------------------------------------------------------------------
# store level

def load_run(store) -> dict:
    """A run store as :func:`warp_metaboly.store.read_store` gives it (a dict passes through)."""
    if isinstance(store, Mapping):
        return store
    return read_store(store)


def _half_widths(d: Mapping, C: int) -> np.ndarray:
    """b (µm) per cell, d_cell = 2b: capillary_radius / confinement where both are stored,
    else the recorded config's ``b`` (default 4.5)."""
    out = np.full(C, np.nan)
    if "confinement" in d and "capillary_radius" in d:
        with np.errstate(invalid="ignore", divide="ignore"):
            out = (np.asarray(d["capillary_radius"], float)
                   / np.asarray(d["confinement"], float))
    cells = d.get("attrs", {}).get("config", {}).get("cell", [])
    for c in range(C):
        if not np.isfinite(out[c]):
            try:
                out[c] = float(cells[c].get("b", 4.5))
            except (IndexError, TypeError, ValueError, AttributeError):
                out[c] = 4.5
    return out


def _worst_status(status: np.ndarray) -> np.ndarray:
    st = np.asarray(status).astype(np.int64)
    worst = st.max(axis=1)
    return np.where((st < 0).any(axis=1), -1, worst)


def measure(store, tol: float = DEFAULT_TOL) -> dict[str, np.ndarray]:
    """The quantities of the module doc for every cell, *without* masking failed cells
    (``gait_valid`` says which are valid); :func:`analyze` masks them with NaN. ``store``:
    a path or the dict :func:`warp_metaboly.store.read_store` gives."""
    d = load_run(store)
    t, rho, z = (np.asarray(d[k], dtype=float) for k in ("t", "rho", "z"))
    zc = np.asarray(d["centroid_z"], dtype=float)
    C, NT = t.shape
    period = np.asarray(d["period"], dtype=float) if "period" in d else np.full(C, np.nan)
    walls = [store_wall_radius(d, c) for c in range(C)]
    half = _half_widths(d, C)
    status = np.asarray(d["status"])
    worst = _worst_status(status)
    ok_status = np.all(np.isin(status, OK_STATUS), axis=1)

    F = np.zeros(C, dtype=np.int64)
    for c in range(C):
        if not np.isfinite(period[c]):        # no period coordinate: from the config attrs
            period[c] = float(d["attrs"]["config"]["cell"][c].get("activation", {})
                              .get("period", 16.7))
        try:
            F[c] = frames_per_cycle(t[c], period[c])
        except ValueError as e:   # one cell's record, not the batch's: that cell is invalid
            warnings.warn(f"cell {c}: {e}; its gait is not measured", stacklevel=2)
            F[c] = NT             # no whole cycle: gait_valid False below
    n_cyc = int(max(((NT - 1) // F).max(), 0))

    names_scalar = [k for k in SUMMARY_META if k not in ("frames_per_cycle", "gait_valid",
                                                         "worst_status", *_NOTE4)]
    out: dict[str, np.ndarray] = {k: np.full(C, np.nan) for k in names_scalar}
    out["speed"] = np.full((C, n_cyc), np.nan)
    out["shape_error"] = np.full((C, n_cyc), np.nan)
    out["cycle_centroid"] = np.full((C, n_cyc), np.nan)
    out["cycle_length"] = np.full((C, n_cyc), np.nan)
    out["local_confinement"] = np.full((C, n_cyc), np.nan)
    valid = ok_status & np.all(np.isfinite(t), axis=1)
    for c in range(C):
        Fc = int(F[c])
        nc = (NT - 1) // Fc
        lengths = cycle_lengths(z[c], Fc)
        L = float(lengths[-1]) if nc >= 1 else mean_body_length(z[c], Fc)
        out["body_length"][c] = L
        if nc < 1 or not np.all(np.isfinite(t[c])):
            valid[c] = False
            continue
        out["speed"][c, :nc] = cycle_speeds(t[c], zc[c], Fc)
        out["shape_error"][c, :nc] = shape_errors(rho[c], z[c], zc[c], Fc, L)
        zbar = zc[c, :nc * Fc].reshape(nc, Fc).mean(axis=1)
        out["cycle_centroid"][c, :nc] = zbar
        out["cycle_length"][c, :nc] = lengths
        out["local_confinement"][c, :nc] = walls[c](zbar) / half[c]
        hit = np.nonzero(out["shape_error"][c, :nc] <= tol)[0]
        out["cycles_to_limit"][c] = float(hit[0]) if hit.size else math.nan
        a = (nc - 1) * Fc
        b = a + Fc
        win = slice(a, b)            # F frames: one period, end point once
        full = slice(a, b + 1)       # both ends, for max - min
        v = out["speed"][c, nc - 1]
        out["speed_last"][c] = v
        out["body_lengths_per_cycle"][c] = (zc[c, b] - zc[c, a]) / L
        out["direction"][c] = 0.0 if abs(v) < SPEED_ZERO else float(np.sign(v))
        out["contact_length_mean"][c] = float(np.mean(d["contact_length"][c, win]))
        out["flow_rate_mean"][c] = float(np.mean(d["flow_rate"][c, win]))
        r_nodes = walls[c](z[c, full])                   # the wall's r(z) at the nodes
        vw, frac = wall_sliding(t[c, full], rho[c, full], z[c, full], r_nodes)
        out["wall_sliding_velocity"][c] = vw
        out["contact_fraction"][c] = frac
        for q in ("volume", "area"):
            x = np.asarray(d[q][c, full], dtype=float)
            out[f"{q}_variation"][c] = float((x.max() - x.min()) / x.mean())
    out["period"] = period
    out["frames_per_cycle"] = F
    out["gait_valid"] = valid
    out["worst_status"] = worst
    out["gait_tol"] = np.full(C, float(tol))
    return out


def frames_dict(frames, cells=None) -> dict:
    """The store-like dict :func:`measure` reads, from the in-memory ``simulate.Frames`` of a
    run (``cells``: its cells; default: rebuilt from ``frames.attrs['config']``)."""
    if cells is None:
        n = frames.t.shape[0]
        cells = [cell_config(frames.attrs, c)[0] for c in range(n)]
    d = {"t": frames.t, "rho": frames.fields["rho"], "z": frames.fields["z"],
         "status": frames.status, "u": frames.u, "attrs": frames.attrs,
         "wall_profile": [c.wall_profile for c in cells],
         "taper": np.array([c.taper for c in cells], dtype=float)}
    d.update({k: frames.obs[k] for k in frames.obs})
    d.update(cell_coords(cells, [f"cell {i}" for i in range(len(cells))]))
    return d


def speed_vs_local_confinement(source, cells=None, tol: float = DEFAULT_TOL) -> dict[str, np.ndarray]:
    """Crawling speed against the *local* confinement, cycle by cycle, for cells moving
    along a non-uniform wall (a taper, ``Cell.wall_profile``; a uniform tube gives one
    confinement).

    ``source``: a store path, the dict ``store.read_store`` gives, or the ``Frames`` of
    ``simulate`` (then ``cells``, or the config in its attrs). Returns arrays (cell, cycle):
    ``speed`` [µm/s] (:func:`cycle_speeds`), ``cycle_centroid`` [µm] (mean centroid z over
    the cycle), ``local_confinement`` [1] (2 r(z̄)/d_cell = r(z̄)/b at that centroid, r(z)
    the cell's wall, NaN without a wall), ``local_radius`` [µm] (r(z̄)),
    ``cycle_length`` [µm] (the cell's mean length over the cycle), ``body_lengths_per_cycle``
    [1] (speed·T / cycle_length); and per cell ``gait_valid`` (bool) and
    ``period`` [s]. Cells with a solver failure (``gait_valid`` False) get NaN. The speed of
    a cycle is the mean over one period, so it is attributed to the confinement at the
    cycle's mean position; the confinement changes over a cycle by speed·T·dr/dz/b.
    """
    if hasattr(source, "fields") and hasattr(source, "obs"):
        source = frames_dict(source, cells)
    m = measure(source, tol=tol)
    half = _half_widths(load_run(source), len(m["period"]))
    out = {"speed": m["speed"].copy(), "cycle_centroid": m["cycle_centroid"].copy(),
           "local_confinement": m["local_confinement"].copy(),
           "cycle_length": m["cycle_length"].copy()}
    out["local_radius"] = out["local_confinement"] * half[:, None]
    # each cycle over its own mean length: along a taper the cell's length follows the local
    # confinement (a squeezed cell is longer), so one length for every cycle would not do
    out["body_lengths_per_cycle"] = out["speed"] * m["period"][:, None] / out["cycle_length"]
    bad = ~m["gait_valid"]
    for v in out.values():
        v[bad] = np.nan
    out["gait_valid"] = m["gait_valid"]
    out["period"] = m["period"]
    return out
