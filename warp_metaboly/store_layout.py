"""What a store holds, by name: its format tag, the variables of a run store with their
dimensions, units and descriptions, and the per-point summaries of a sweep store.

``store`` and ``sweep_store`` write these; ``integrity`` checks them; this module needs no zarr.
"""
from __future__ import annotations

from typing import Any

import numpy as np

STORE_FORMAT = "warp_metaboly.store/1"
NOT_COMPUTED = -1

_C, _CT, _CTN = ("cell",), ("cell", "time"), ("cell", "time", "node")

#: name → (dims, units, long description) of every variable a store may hold. Units "" mean
#: no ``units`` attribute (strings, codes).
VARIABLES: dict[str, tuple[tuple[str, ...], str, str]] = {
    # cell coordinates
    "confinement": (_C, "1", "confinement d_cap/d_cell (capillary over reference cell "
                             "diameter 2b) at z = 0; NaN: no wall"),
    "capillary_radius": (_C, "um", "capillary (wall) radius r at z = 0; NaN: no wall"),
    "mu_bar": (_C, "s/um", "wall friction per contact pressure mu_bar"),
    "zeta": (_C, "nN*s/um^5", "hydraulic resistance zeta of the plug"),
    "activation": (_C, "", "activation pattern kind (params.Activation.kind)"),
    "name": (_C, "", "cell label from the run config"),
    "period": (_C, "s", "activation period T"),
    "n_el": (_C, "1", "knot spans per field the cell ran with (numerics.n_el, or the level "
                      "numerics.speed_rtol chose, warp_metaboly.accuracy)"),
    "steps_per_cycle": (_C, "1", "time steps per activation period the cell ran with "
                                 "(dt = T / steps_per_cycle)"),
    "n_gauss": (_C, "1", "Gauss points per knot span the cell ran with"),
    # node coordinate
    "u": (("node",), "1", "spline parameter u of the stored node grid (0: posterior pole, "
                          "1: anterior pole)"),
    # time coordinate
    "t": (_CT, "s", "time of the frame; t = 0 at the end of the preparation [D9]"),
    # per frame
    "centroid_z": (_CT, "um", "axial centroid of the enclosed volume"),
    "volume": (_CT, "um^3", "enclosed volume V"),
    "area": (_CT, "um^2", "surface area"),
    "max_radius": (_CT, "um", "max of rho over the node grid"),
    "contact_length": (_CT, "um", "axial length in wall contact"),
    "flow_rate": (_CT, "um^3/s", "flow rate Q of the hydraulic plug over the last step [D5]"),
    "friction_force": (_CT, "nN", "axial wall friction drag on the cell [D5]"),
    "hydraulic_force": (_CT, "nN", "axial hydraulic drag zeta*A_eff*Q on the cell [D5]"),
    "energy": (_CT, "nN*um", "elastic + contact + volume energy E"),
    "iterations": (_CT, "1", "max solver iterations of a step since the previous frame (-1: not computed)"),
    "status": (_CT, "", "worst solver status code of the steps since the previous frame (-1: not computed)"),
    # per frame and node
    "rho": (_CTN, "um", "radius rho(u) of the generating curve"),
    "z": (_CTN, "um", "axial coordinate z(u) of the generating curve"),
    "psi": (_CTN, "rad", "twist angle psi(u)"),
    "gamma": (_CTN, "1", "pellicle shear gamma(u)"),
    # per (cell, time, dof): the solver state, so that a killed run resumes exactly
    "state": (("cell", "time", "dof"), "", "control points (rho [um], z [um], psi [rad], gamma) "
              "interleaved as 4*I + field: the solver state at the frame"),
    "state_prev": (("cell", "time", "dof"), "", "the solver state one step before the frame "
                   "(time_scheme bdf2 only: its next step needs both)"),
    # per cell summaries
    "rest_volume": (_C, "um^3", "target volume set by the rest-shape preparation [D10]"),
    "squeeze_radius": (_C, "um", "wall radius at the start of the squeeze [D9] (NaN: no wall)"),
    "final_status": (_C, "", "status code of the last step attempted (-1: not computed)"),
    "steps_done": (_C, "1", "time steps completed after preparation (-1: not computed)"),
    "wall_time": (_C, "s", "wall-clock time spent on the cell's batch"),
    # per cell error bars (error_estimate)
    "speed_coarse": (_C, "um/s", "mean axial centroid speed over the last whole cycle from "
                                 "the embedded coarser solve (3/4 n_el, 2 dt; NaN: "
                                 "numerics.error_estimate = none)"),
    "speed_error_estimate": (_C, "um/s", "estimated discretization error of the last "
                                         "whole cycle's mean speed v, |v - speed_coarse| / "
                                         "(r^p - 1) (root attr error_estimate)"),
    "settled": (_C, "", "the displacement per cycle of the last two whole cycles agrees "
                        "within root attr error_estimate.settle_rtol (relative) or "
                        "settle_atol (um)"),
}

CELL_COORDS = ("confinement", "capillary_radius", "mu_bar", "zeta", "activation", "name",
               "period", "n_el", "steps_per_cycle", "n_gauss")
#: cell coordinates stored as integers
INT_CELL_COORDS = ("n_el", "steps_per_cycle", "n_gauss")
REQUIRED_CELL_COORDS = CELL_COORDS[:6]
FRAME_VARIABLES = tuple(k for k, v in VARIABLES.items() if v[0] in (_CT, _CTN)) + ("state",
                                                                                  "state_prev")
#: the per-cell error bars of a run store, written with the end-of-run summaries
ERROR_SUMMARIES = ("speed_coarse", "speed_error_estimate", "settled")
SUMMARY_VARIABLES = ("final_status", "steps_done", "wall_time", "rest_volume",
                     "squeeze_radius") + ERROR_SUMMARIES

#: the ``layout`` attribute of a sweep store (a run store has "run")
SWEEP_LAYOUT = "sweep"

#: name → (dtype, units, long_name) of the per-point summaries (status excluded: written last)
SUMMARIES: dict[str, tuple[Any, str, str]] = {
    "speed": (np.float64, "um/s", "mean axial centroid speed over the last full cycle"),
    "body_lengths_per_cycle": (np.float64, "1", "centroid displacement over the last cycle / "
                                                "body length"),
    "body_length": (np.float64, "um", "body length: mean of max z - min z over the last cycle"),
    "cycles_to_limit": (np.float64, "1", "first cycle k whose shape at kT and (k+1)T agree "
                                         "within gait_tol * body length (NaN: never)"),
    "contact_length": (np.float64, "um", "mean wall contact length over the last cycle"),
    "contact_fraction": (np.float64, "1", "fraction of node samples in wall contact over the "
                                          "last cycle"),
    "wall_sliding_velocity": (np.float64, "um/s", "mean lab-frame axial velocity of the nodes "
                                                  "in wall contact over the last cycle"),
    "flow_rate": (np.float64, "um^3/s", "mean plug flow rate over the last cycle"),
    "xi": (np.float64, "1", "friction over hydraulic resistance of the simulated contact, "
                            "xi = 2 mu_bar int V'(rho) dz / (zeta r^3) averaged over the last "
                            "cycle (SI Eq. 33 with mu_wall l_c = mu_bar int V' dz); NaN: no "
                            "wall, no plug or no contact"),
    "direction": (np.int8, "1", "sign of the net displacement over the last cycle (0: |speed| "
                                "< 1e-3 um/s)"),
    "volume_variation": (np.float64, "1", "(max - min) / mean of the volume over the last "
                                          "cycle"),
    "area_variation": (np.float64, "1", "(max - min) / mean of the area over the last cycle"),
    "gait_valid": (np.bool_, "", "no solver failure and at least one full cycle"),
    "speed_coarse": (np.float64, "um/s", "speed from the embedded coarser solve (3/4 n_el, "
                                         "2 dt; NaN: numerics.error_estimate = none)"),
    "speed_error_estimate": (np.float64, "um/s", "estimated discretization error of speed, "
                                                 "|speed - speed_coarse| / (r^p - 1) "
                                                 "(root attr error_estimate)"),
    "settled": (np.bool_, "", "the displacement per cycle of the last two whole cycles "
                              "agrees within root attr error_estimate.settle_rtol"),
    "n_el_used": (np.int32, "1", "knot spans per field the point ran with (its numerics' "
                                 "n_el, or the level numerics.speed_rtol chose)"),
    "steps_per_cycle_used": (np.int32, "1", "time steps per period the point ran with"),
    "n_gauss_used": (np.int32, "1", "Gauss points per knot span the point ran with"),
    "iterations_max": (np.int32, "1", "max solver iterations of a step"),
    "iterations_mean": (np.float64, "1", "mean over stored frames of the max iterations of "
                                         "a step since the previous frame"),
    "wall_time": (np.float64, "s", "wall-clock time of the point's batch / points in it"),
    "batch": (np.int64, "1", "index of the batch (chunk) that computed the point"),
    "session": (np.int64, "1", "index of the sweep invocation that computed the point "
                               "(root attr 'sessions')"),
    "device": (str, "", "device that computed the point"),
}
#: per-point summaries that stores of earlier versions lack: they open and verify without them
OPTIONAL_SUMMARIES = ("speed_coarse", "speed_error_estimate", "settled", "n_el_used",
                      "steps_per_cycle_used", "n_gauss_used")
