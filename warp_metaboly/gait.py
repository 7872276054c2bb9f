"""Gait analysis of a store: periodicity, speed and wall mechanics per cell and per cycle.

:func:`analyze` reads a store (``warp_metaboly.store``) and computes, per cell, the
quantities below; with ``write=True`` it writes them back into the store (per-cell
summaries through :meth:`StoreWriter.write_cell_summary`, the per-cycle arrays with dims
(cell, cycle)). Units are the store's: µm, s, nN.

Cycles. The store's clock has t = 0 at the end of the preparation [D9], frames every
``output_every`` steps, ``steps_per_cycle`` steps per period T, so a cycle is
F = ``frames_per_cycle`` = T / Δt_frame frames (an integer for the stored runs; it is
rounded, with a warning if T is not a whole number of frames). Cycle k spans frames
kF … (k+1)F, i.e. t ∈ [kT, (k+1)T]; a store of n_frames frames has
n_cycles = (n_frames − 1) // F full cycles; "the last cycle" is k = n_cycles − 1.
Averages over a cycle use its F frames kF … (k+1)F − 1 (uniform samples of one period,
its end point counted once); max/min use kF … (k+1)F.

Quantities (the keys of the returned dict):

``period`` [s]
    activation period T of the cell (the store's ``period`` coordinate).
``frames_per_cycle`` [1]
    F, stored frames per period.
``cycles_to_limit`` [cycles]
    first cycle k whose shape at t = kT and at t = (k+1)T agree: the shape is
    (ρ(u), z(u) − centroid_z) on the stored node grid, and they agree when
    max over nodes of max(|Δρ|, |Δ(z − centroid_z)|) ≤ ``tol`` · L (L the body length, below;
    ``tol`` = 1e-2 by default). NaN if no cycle of the run agrees. 0 means the cell was
    already on its limit cycle in the first cycle after preparation.
``shape_error`` (cell, cycle) [1]
    that max difference / L for each cycle k (its first frame against its last).
``speed`` (cell, cycle) [µm/s]
    (centroid_z((k+1)T) − centroid_z(kT)) / T, the mean axial speed of cycle k (positive
    towards +z, the anterior pole's side at rest).
``speed_last`` [µm/s]
    ``speed`` of the last cycle.
``body_length`` [µm]
    L, the mean over the last cycle's F frames of max z − min z over the node grid (all
    frames where the run holds no whole cycle): the limit cycle's mean length, so that it
    does not depend on where in the activation cycle the run starts. (The length at t = 0
    would: it is the length at the pattern's phase at the end of the preparation, with the
    default pattern 47.5 µm at ``Activation.phase`` 0 and 64.0 µm at 0.5 for one and the
    same limit cycle, so body lengths per cycle would move by up to 35 % with the start
    phase; ``tests/test_gait.py``.)
``body_lengths_per_cycle`` [1]
    displacement of the centroid over the last cycle / L (= speed_last · T / L).
``contact_length_mean`` [µm]
    mean of the stored ``contact_length`` over the last cycle (0 without a wall).
``wall_sliding_velocity`` [µm/s]
    mean axial velocity, in the lab (wall) frame, of the surface in contact over the last
    cycle: for each pair of consecutive frames j, j+1 of the cycle and each node with
    ρ > 0.995·r at both frames (r the capillary radius), (z_{j+1} − z_j)/(t_{j+1} − t_j) at
    that node (nodes are material points, fixed u); the mean over all those samples. In a
    tapered tube or a general wall profile r is the wall's r(z) at the node
    (``wall.store_wall_radius``: r0 + τz, τ = ``Cell.taper``, or ``Cell.wall_profile``).
    ≈ 0 for a cell that crawls without slipping on the wall. NaN without contact (and
    for unconfined cells).
``contact_fraction`` [1]
    fraction of (node, frame-pair) samples of the last cycle in contact (as above).
``flow_rate_mean`` [µm³/s]
    mean of the stored plug ``flow_rate`` over the last cycle.
``direction`` [1]
    sign (+1/−1) of the net displacement over the last cycle; 0 if |speed_last| < 1e-3 µm/s.
``volume_variation``, ``area_variation`` [1]
    (max − min) / mean of ``volume`` and ``area`` over the last cycle.
``gait_valid`` (bool)
    False for a cell with a solver failure in any stored frame (a status code other than
    1 = converged and 5 = recovered, see ``solver.STATUS_NAMES``; −1 = not computed counts
    as a failure), or with fewer frames than one cycle. Such a cell gets NaN in every
    measured quantity (``period`` and ``frames_per_cycle`` stay, they are settings).
``worst_status`` [code]
    the largest status code in the cell's frames (or −1 if any frame is not computed).
``cycle_centroid`` (cell, cycle) [µm]
    mean centroid_z over cycle k's F frames: where the cell was during the cycle.
``cycle_length`` (cell, cycle) [µm]
    mean of max z − min z over cycle k's F frames (``body_length`` is the last cycle's).
``local_confinement`` (cell, cycle) [1]
    the wall's local d_cap/d_cell during cycle k, 2 r(z̄_k)/d_cell = r(z̄_k)/b with z̄_k
    its ``cycle_centroid`` and r(z) the cell's wall (uniform: the confinement; a taper or
    a profile: the radius where the cell is, :func:`speed_vs_local_confinement`). NaN
    without a wall.

Array-level helpers (no store needed): :func:`shape_errors`, :func:`cycles_to_limit`,
:func:`cycle_speeds`, :func:`wall_sliding`. Along a non-uniform wall:
:func:`speed_vs_local_confinement` (per-cycle speed against the local d_cap/d_cell).
"""
from __future__ import annotations

import os

import numpy as np

from .gait_measure import (CONTACT_FACTOR, CYCLE_META, DEFAULT_TOL, OK_STATUS, SPEED_ZERO,
                           SUMMARY_META, cycle_lengths, cycle_speeds, cycles_to_limit,
                           frames_dict, frames_per_cycle, load_run, mean_body_length, measure,
                           shape_errors, speed_vs_local_confinement, wall_sliding)
from .note4 import measure_note4
from .store import StoreWriter, open_store, read_store

__all__ = ["OK_STATUS", "CONTACT_FACTOR", "SPEED_ZERO", "DEFAULT_TOL", "analyze", "measure",
           "shape_errors", "cycle_lengths", "mean_body_length", "cycles_to_limit",
           "cycle_speeds", "wall_sliding", "frames_per_cycle", "speed_vs_local_confinement",
           "frames_dict", "SUMMARY_META", "CYCLE_META", "load_run"]


def analyze(store_path, write: bool = True, tol: float = DEFAULT_TOL) -> dict[str, np.ndarray]:
    """Gait quantities per cell (see the module doc for each definition and unit).

    Returns a dict of arrays (cell,) — ``period``, ``frames_per_cycle``, ``cycles_to_limit``,
    ``speed_last``, ``body_length``, ``body_lengths_per_cycle``, ``contact_length_mean``,
    ``wall_sliding_velocity``, ``contact_fraction``, ``flow_rate_mean``, ``direction``,
    ``volume_variation``, ``area_variation``, ``theta_star``, ``bulge_speed``, ``xi`` (SI
    Note 4's θ*, c and ξ measured as in :mod:`warp_metaboly.note4`), ``gait_valid`` (bool),
    ``worst_status``, ``gait_tol`` — and (cell, cycle): ``speed``, ``shape_error``. Cells with
    ``gait_valid`` False have NaN in every measured quantity.

    With ``write`` the per-cell arrays (all but ``period``, already a coordinate) are
    written into the store as per-cell summaries with units and long_name, and
    ``speed`` / ``shape_error`` as arrays of dims (cell, cycle) (with a ``cycle``
    coordinate, the cycle index k); the store's ``complete`` flag is kept as it was.
    """
    path = os.fspath(store_path)
    d = read_store(path)
    out = measure(d, tol=tol)
    n4 = measure_note4(d)
    out.update(theta_star=n4["theta_star"], bulge_speed=n4["c"], xi=n4["xi"])
    bad = ~out["gait_valid"]
    for k, v in out.items():
        if k in ("period", "frames_per_cycle", "gait_valid", "worst_status", "gait_tol",
                 "body_length"):
            continue
        v[bad, ...] = np.nan
    if write:
        complete = bool(open_store(path).attrs.get("complete", False))
        w = StoreWriter.reopen(path)
        try:
            for name, (units, long_name) in SUMMARY_META.items():
                w.write_cell_summary(name, out[name], units=units, long_name=long_name)
            w.write_cell_summary("gait_tol", out["gait_tol"], units="1",
                                 long_name="relative shape tolerance of cycles_to_limit")
            w.write_cycle_arrays({name: (out[name], units, long_name)
                                  for name, (units, long_name) in CYCLE_META.items()})
        finally:
            w.close(complete=complete)
    return out
