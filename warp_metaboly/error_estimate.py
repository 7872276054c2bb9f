"""An error bar per cell: the speed's discretization error from an embedded coarser solve,
and whether the limit cycle has settled.

**Speed.** v is the mean axial centroid speed over the last whole activation cycle (the
sweep summary ``speed``, ``gait.cycle_speeds``), in µm/s.

**Error estimate.** The same cells are solved a second time, coarser
(:func:`coarse_numerics`): n_el_c = round(3/4·n_el) (at least 4) elements and twice the time
step (where that keeps the preparation a whole number of steps), with the same physics: the
same rest-shape protocol [D10] (its Δt is fixed at T/100 whatever the run's), squeeze and
ramp [D9] over the same physical time. With v_h the run's speed, v_c the coarse one and
r = n_el/n_el_c (the Δt ratio where n_el 4 or 5 cannot coarsen; no twin, and a NaN
estimate, where neither can),

    ε = |v_h − v_c| / (r^p − 1),        p = :data:`RICHARDSON_ORDER` = 1

— Richardson's estimate of the error of v_h for an error that is first order in the
coarsening. p = 1 is the slower of the model's two orders (Δt first order; h second to
third at d = 1.0, benchmarks/results/work_precision_cpu.json), so ε bounds a smooth error
whatever its mix of h and Δt (for an error C·h^q + D·Δt with q ≥ 1, ε ≥ the error).

Measured (``warp-metaboly bench error-estimate``, benchmarks/results/error_estimate_cpu.json:
36 cells, d = 0.6 … 2.5 × µ̄ = 1e-6, 1e-5, 1e-4, n_el 20, T/100, 3 cycles; the true error
|v_h − v_ref| against n_el 40, T/200): this twin with p = 1 is within a factor 3 of the true
error or above it at 36 of 36 points (median ratio 2.1; 29 conservative; 10–70× above it at
d = 1.2–1.5, where n_el 15 is still far from its limit), for 0.6 of the run's time (7.3 s
against 12.1 s for the 36 cells on the CPU). The cheaper n_el/2 twin (about a quarter of
the cost) falls below a third of the true error at d = 1.8 (its n_el 10 cell does not reach
the wall, which the run touches only marginally; 33 of 36) and overestimates 35–42× at
d = 1.375–1.5; a Δt-only twin sees 2 of 36 (the error is h's); p = 2 or 3 with the 3/4 twin undershoot
at the contact edge d = 1.65 (33 and 27 of 36).

**Settled.** The displacement per cycle D_k = v_k·T of the last two whole cycles agree:
|D_k − D_{k−1}| < :data:`SETTLE_RTOL`·|D_k| (or, for a cell that hardly moves, below
:data:`SETTLE_ATOL` µm). Fewer than two whole cycles: not settled.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

from .gait_measure import cycle_speeds, frames_per_cycle
from .params import Numerics

__all__ = ["RICHARDSON_ORDER", "COARSEN_H", "SETTLE_RTOL", "SETTLE_ATOL", "SPEED_RTOL",
           "coarse_numerics", "coarse_ratio", "richardson_error", "settled", "cell_speeds",
           "last_cycle_speed", "summarize", "protocol"]

#: The order p in ε = |v_h − v_c|/(r^p − 1): the slower of the model's two (module doc)
RICHARDSON_ORDER = 1.0
#: the coarse twin's elements per the run's (module doc: the n_el/2 twin loses the contact
#: the run has at d = 1.8)
COARSEN_H = 0.75
#: relative change of the displacement per cycle between the last two cycles below which the
#: limit cycle counts as settled
SETTLE_RTOL = 5e-3
#: µm per cycle: changes below this count as settled whatever the displacement (a cell that
#: does not move — no wall — has a displacement per cycle of a few tens of nm that wanders)
SETTLE_ATOL = 1e-3
#: the speed error target: estimates above SPEED_RTOL·|v| are marked in the phase figures
SPEED_RTOL = 1e-2


def coarse_numerics(numerics: Numerics, cycles: float | None = None) -> Numerics | None:
    """The embedded coarser solve's numerics: n_el·:data:`COARSEN_H` rounded (at least 4),
    steps_per_cycle/2 where
    the preparation (squeeze + ramp cycles) and the run stay whole numbers of steps (else the
    run's Δt: an h-only estimate), a frame per whole cycle, the run's whole cycles (the speed
    is that of the last whole one; ``cycles``: those the run did, for ``cycles = "auto"``), 3
    stored nodes (the fields are not used). None for a run shorter than one whole cycle: it
    has no speed per cycle to estimate."""
    n_el = max(4, int(round(numerics.n_el * COARSEN_H)))
    whole = int(math.floor((numerics.run_cycles if cycles is None else cycles) + 1e-9))
    if whole < 1:
        return None
    spc = numerics.steps_per_cycle
    prep = numerics.squeeze_cycles + numerics.ramp_cycles
    spc_c = spc
    if spc % 2 == 0 and spc // 2 >= 4 and _whole(prep * spc // 2) \
            and _whole(numerics.squeeze_cycles * spc // 2):
        spc_c = spc // 2
    return dataclasses.replace(numerics, n_el=n_el, steps_per_cycle=spc_c, cycles=float(whole),
                               output_every=spc_c, n_nodes=3, error_estimate="none")


def protocol(numerics: Numerics) -> dict:
    """The estimator, as recorded in a store's attrs."""
    if numerics.error_estimate == "none":
        return {"method": "none"}
    c = coarse_numerics(numerics)
    return {"method": "embedded coarser solve, Richardson: |v_h - v_c| / (r^p - 1), "
                      "r = n_el / coarse n_el",
            "richardson_order": RICHARDSON_ORDER, "settle_rtol": SETTLE_RTOL,
            "settle_atol_um_per_cycle": SETTLE_ATOL, "speed_rtol": SPEED_RTOL,
            "coarse": None if c is None else {
                "n_el": c.n_el, "steps_per_cycle": c.steps_per_cycle,
                "cycles": "the run's whole cycles" if numerics.auto else c.cycles}}


def coarse_ratio(numerics: Numerics) -> float:
    """r of the twin: n_el / its n_el, or, where the elements cannot coarsen (n_el 4 or 5),
    steps_per_cycle / its steps; NaN where neither coarsens (no twin, no estimate)."""
    c = coarse_numerics(numerics)
    if c is None:
        return math.nan
    if c.n_el < numerics.n_el:
        return numerics.n_el / c.n_el
    if c.steps_per_cycle < numerics.steps_per_cycle:
        return numerics.steps_per_cycle / c.steps_per_cycle
    return math.nan


def _whole(x: float) -> bool:
    return abs(x - round(x)) <= 1e-9 * max(1.0, abs(x))


def richardson_error(v_fine, v_coarse, ratio: float,
                     order: float = RICHARDSON_ORDER) -> np.ndarray:
    """|v_fine − v_coarse| / (ratio^order − 1), elementwise (NaN where either is NaN)."""
    vf, vc = np.asarray(v_fine, dtype=float), np.asarray(v_coarse, dtype=float)
    return np.abs(vf - vc) / (float(ratio) ** float(order) - 1.0)


def settled(cycle_disp, rtol: float = SETTLE_RTOL, atol: float = SETTLE_ATOL) -> np.ndarray:
    """Per row of ``cycle_disp`` (cells, cycles) of displacements per cycle [µm]: whether the
    last two finite cycles agree, |D_k − D_{k−1}| < max(rtol·|D_k|, atol)."""
    D = np.atleast_2d(np.asarray(cycle_disp, dtype=float))
    out = np.zeros(D.shape[0], dtype=bool)
    for c, row in enumerate(D):
        row = row[np.isfinite(row)]
        if row.size >= 2:
            out[c] = abs(row[-1] - row[-2]) < max(rtol * abs(row[-1]), atol)
    return out


def cell_speeds(t: np.ndarray, centroid: np.ndarray, periods: Sequence[float]) -> list:
    """Per cell (rows of ``t``, ``centroid``: (cells, time)): its whole cycles' mean speeds
    (µm/s), empty where it has none."""
    out = []
    for c in range(np.asarray(t).shape[0]):
        tc, zc = np.asarray(t[c], dtype=float), np.asarray(centroid[c], dtype=float)
        ok = np.isfinite(tc)
        if ok.sum() < 2:
            out.append(np.zeros(0))
            continue
        F = frames_per_cycle(tc[ok], float(periods[c]))
        out.append(cycle_speeds(tc[ok], zc[ok], F))
    return out


def last_cycle_speed(speeds: list) -> np.ndarray:
    """The last whole cycle's speed of each cell of :func:`cell_speeds` (NaN: none)."""
    return np.array([s[-1] if len(s) else math.nan for s in speeds], dtype=float)


def summarize(t, centroid, t_coarse, centroid_coarse, periods, ratio: float) -> dict:
    """Per cell: ``period`` (s), ``speed`` (last whole cycle, µm/s), ``speed_coarse`` (the same cycle of the
    coarse solve), ``speed_error_estimate`` (µm/s, :func:`richardson_error`) and ``settled``
    (:func:`settled` on the run's displacements per cycle)."""
    periods = np.asarray(periods, dtype=float)
    fine = cell_speeds(t, centroid, periods)
    v = last_cycle_speed(fine)
    vc = last_cycle_speed(cell_speeds(t_coarse, centroid_coarse, periods))
    width = max([len(s) for s in fine] + [0])
    disp = np.full((len(fine), width), math.nan)
    for c, s in enumerate(fine):
        disp[c, :len(s)] = s * periods[c]
    return {"period": periods, "speed": v, "speed_coarse": vc,
            "speed_error_estimate": richardson_error(v, vc, ratio),
            "settled": settled(disp)}
