"""[D8] The capillary wall r(z): profiles from functions and files, ζ of a profile, and r(z)
of the cells of a store.

A wall is uniform (``Cell.confinement``), linearly tapered (``confinement`` + ``taper``) or
a general axisymmetric profile (``Cell.wall_profile``, a :class:`~warp_metaboly.params.WallProfile`
of samples (z_i, r_i) in µm, lab frame, z = 0 at the cell's starting centre; PCHIP between
samples, constant beyond them). This module builds profiles
(:func:`wall_profile_from_function`, :func:`taper_as_profile`, :func:`load_wall_profile`,
:func:`write_wall_profile`), gives the hydraulic resistance ζ of SI Note 2 for a profile
(:func:`zeta_of_profile`) and the wall radius function of any cell, from a ``Cell`` or from
a store's recorded config (:func:`wall_radius_function`, :func:`store_wall_radius`).
"""
from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping

import numpy as np

from .errors import ConfigError
from .params import Cell
from .theory import hydraulic_resistance
from .wall_profile import (MAX_PROFILE_SAMPLES, WallProfile, load_wall_profile,
                           wall_profile_from_dict)

__all__ = [
    "WallProfile",
    "load_wall_profile",
    "store_wall_profile",
    "store_wall_radius",
    "taper_as_profile",
    "wall_profile_from_function",
    "wall_radius_function",
    "write_wall_profile",
    "zeta_of_profile",
]


def wall_profile_from_function(f: Callable, z0: float, z1: float, n: int = 65,
                               source: str | None = None) -> WallProfile:
    """A profile sampled from a Python function r = f(z) (µm → µm) at ``n`` evenly spaced
    z in [z0, z1] (lab frame, z = 0 the cell's starting centre); f may take an array or a
    scalar. Validated (a bad f — non-finite, r ≤ 0, too steep — raises ConfigError)."""
    for name, v in (("z0", z0), ("z1", z1)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(name, v, "must be a finite number (µm)")
    if not z1 > z0:
        raise ConfigError("z1", z1, f"must be > z0 = {z0:g} µm")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) \
            or not 2 <= n <= MAX_PROFILE_SAMPLES:
        raise ConfigError("n", n, f"must be an integer in [2, {MAX_PROFILE_SAMPLES}]")
    z = np.linspace(float(z0), float(z1), int(n))
    try:
        r = np.asarray(f(z), dtype=np.float64)
        if r.shape != z.shape:
            raise ValueError
    except (TypeError, ValueError):
        r = np.array([float(f(float(x))) for x in z])
    name = source or f"{getattr(f, '__name__', 'function')} on [{z0:g}, {z1:g}] um, n = {n}"
    return WallProfile(tuple(z.tolist()), tuple(r.tolist()), name).validate("wall_profile")


def taper_as_profile(confinement: float, taper: float, b: float = 4.5, z0: float = -200.0,
                     z1: float = 200.0, n: int = 2) -> WallProfile:
    """The linear wall r(z) = confinement·b + taper·z as a profile on [z0, z1] (what
    ``Cell(confinement=..., taper=...)`` simulates, inside [z0, z1]; constant beyond)."""
    r0 = confinement * b
    return wall_profile_from_function(lambda z: r0 + taper * np.asarray(z), z0, z1, n,
                                      source=f"taper {taper:g} from r(0) = {r0:g} um")


def write_wall_profile(path, profile: WallProfile) -> str:
    """Save ``profile`` as ``.npz`` (arrays z, r in µm) for ``[cell.wall_profile] file =``;
    returns the path."""
    path = os.fspath(path)
    np.savez(path, z=np.asarray(profile.z, float), r=np.asarray(profile.r, float))
    return path if path.endswith(".npz") else path + ".npz"


def zeta_of_profile(profile: WallProfile, *, z0: float | None = None, z1: float | None = None,
                    eta: float | None = None, x_cell: float | None = None,
                    lc: float | None = None, refine: int = 256) -> float:
    """Hydraulic resistance ζ = 8η∫r⁻⁴dz of SI Note 2 (Eq. 21) for the wall the cell sees,
    in the simulator's units nN·s/µm⁵ (what ``Cell.zeta`` takes; 5e16 N·s/m⁵ = 5e-5).

    The integral runs over the capillary [z0, z1] (µm; default: the profile's samples,
    z_0 … z_{n−1}; beyond them the constant end radii, as the kernels extend the wall) of
    the same interpolant the kernels use (PCHIP), sampled ``refine`` times per interval and
    integrated by ``theory.hydraulic_resistance`` (r linear between those samples, r⁻⁴
    exact; a straight taper is exact, a curved profile converges as refine⁻²: measured
    2.2e-5 at 64 and 1.4e-6 at 256, the default, for r = 6 ± 1 µm varying over ~40 µm,
    tests/test_wall_profile.py). ``eta``: viscosity in nN·s/µm² (default water,
    1e-6). ``x_cell``, ``lc``: the cell's position and contact length (µm); given, ζ leaves
    the contact region out (Eq. 21's left side), else it is the full-length approximation
    (right side).

    Relation to the SI: Note 2 measures ζ on the micrograph of the whole pulled capillary
    (mm long, Supp. Fig. 2b) and finds 5e16 N·s/m⁵; W_fluid = (ζ/2π)Q² of Note 5 uses one ζ
    per cell. The simulator likewise keeps ζ fixed during a run (``Cell.zeta``), while the
    wall r(z) it crawls along is local: pass a profile that covers the whole capillary (or
    z0, z1 of its ends) to get the SI's ζ; a profile of a short window gives the resistance
    of that window only. ζ changes as the cell moves (Eq. 21's left side) by the share of
    the contact region, ``theory.HydraulicResistance.contact_fraction``, negligible for a
    capillary much longer than the cell.
    """
    profile.validate("profile")
    zs = np.asarray(profile.z, float)
    a = float(zs[0] if z0 is None else z0)
    b = float(zs[-1] if z1 is None else z1)
    if not (math.isfinite(a) and math.isfinite(b) and b > a):
        raise ConfigError("z1", b, f"must be finite and > z0 = {a:g} µm")
    if isinstance(refine, bool) or not isinstance(refine, (int, np.integer)) \
            or not 1 <= refine <= 4096:
        raise ConfigError("refine", refine, "must be an integer in [1, 4096]")
    knots = np.concatenate([[a], zs[(zs > a) & (zs < b)], [b]])
    t = np.linspace(0.0, 1.0, int(refine) + 1)[:-1]
    x = np.concatenate([(knots[:-1, None] + t[None, :] * np.diff(knots)[:, None]).ravel(),
                        [b]])
    r = np.asarray(profile.radius(x), float)
    kw = {} if eta is None else {"eta": eta}
    h = hydraulic_resistance(x, r, x_cell=x_cell, lc=lc, units="um-s-nN", **kw)
    return float(h.zeta)


# ---------------------------------------------------------------------------------------
# r(z) of a cell, of a store's cell

def wall_radius_function(cell: Cell) -> Callable[[np.ndarray], np.ndarray]:
    """r(z) (µm → µm, vectorized) of a cell's wall: ``cell.wall_radius``."""
    return cell.wall_radius


def _raw_cell(d: Mapping, c: int) -> Mapping:
    try:
        raw = d["attrs"]["config"]["cell"][c]
    except (KeyError, IndexError, TypeError):
        return {}
    return raw if isinstance(raw, Mapping) else {}


def store_wall_profile(d: Mapping, c: int) -> WallProfile | None:
    """The wall profile of cell ``c`` of a store (its recorded config), or None."""
    profiles = d.get("wall_profile")
    if profiles is not None:
        return profiles[c]
    raw = _raw_cell(d, c).get("wall_profile")
    if not isinstance(raw, Mapping):
        return None
    return wall_profile_from_dict(raw)


def store_wall_radius(d: Mapping, c: int) -> Callable[[np.ndarray], np.ndarray]:
    """r(z) (vectorized, µm) of cell ``c`` of a store (the dict ``store.read_store`` gives,
    or a dict with a ``capillary_radius`` array and optionally ``taper`` and
    ``wall_profile`` (a WallProfile or None per cell) lists, as the sweep passes): the
    profile where the cell has one, else capillary_radius + taper·z (taper from the array,
    else from the recorded config, else 0). NaN everywhere without a wall."""
    radius = np.asarray(d.get("capillary_radius", []), float).ravel()
    r0 = float(radius[c]) if c < radius.size else math.nan
    p = store_wall_profile(d, c)
    if p is not None:
        return lambda z: np.asarray(p.radius(np.asarray(z, float)), float)
    if not math.isfinite(r0):
        return lambda z: np.full(np.shape(z), np.nan)
    if "taper" in d:
        tau = float(np.asarray(d["taper"], float)[c])
    else:
        try:
            tau = float(_raw_cell(d, c).get("taper", 0.0))
        except (TypeError, ValueError):
            tau = 0.0
    return lambda z: r0 + tau * np.asarray(z, float)
