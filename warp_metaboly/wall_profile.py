"""[D8] The type of a capillary wall given by samples, :class:`WallProfile`, read from a table
or a file; ``warp_metaboly.wall`` builds profiles from functions and computes with them.
"""
from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from .errors import ConfigError, check_number
from .interp import hermite_eval, pchip_slopes
from .units import to_kernel

MAX_PROFILE_SAMPLES = 4096    # samples (z_i, r_i) of a wall profile
MAX_PROFILE_Z = 1e7           # µm (10 m): |z_i| of a wall profile
MAX_PROFILE_R = 1e4           # µm (1 cm): r_i of a wall profile
MAX_WALL_SLOPE = 0.2          # |dr/dz| of a wall (taper or profile): the contact is radial [D8]


def _as_tuple(v):
    if isinstance(v, np.ndarray):
        return tuple(v.tolist())
    if isinstance(v, list):
        return tuple(v)
    return v


@dataclass(frozen=True)
class WallProfile:
    """[D8] An axisymmetric capillary wall of radius r(z), given by samples.

    ``z``: strictly increasing axial positions, µm, in the cell's lab frame (z = 0 is the
    centre of the cell as it starts, the same frame as the stored ``z`` and ``centroid_z``);
    ``r``: the wall radius at each z, µm; ``source``: where the samples came from (a file
    path, a function's name; informational only, the samples are the profile).

    Between samples r(z) is the monotone cubic Hermite (PCHIP) interpolant of
    :func:`pchip_slopes`: C¹, no overshoot, exact for a straight line. Beyond the ends r is
    constant (r_0 below z_0, r_{n−1} above z_{n−1}), with dr/dz = 0 there: a profile whose
    end slopes are not 0 has a kink (C⁰) at its ends, so let the samples cover the cell's
    whole excursion when that matters. Build one from samples, from a function
    (``wall.wall_profile_from_function``) or a file (``wall.load_wall_profile``); give it to a
    cell as ``Cell(wall_profile=...)`` (instead of ``confinement`` and ``taper``).

    Validation (:meth:`validate`): at least 2 and at most :data:`MAX_PROFILE_SAMPLES`
    samples, z and r of one length, every value a finite number, z strictly increasing with
    |z| ≤ :data:`MAX_PROFILE_Z`, 0 < r ≤ :data:`MAX_PROFILE_R`, |dr/dz| ≤
    :data:`MAX_WALL_SLOPE` (the contact gap is measured radially, as for ``taper``); the
    cell adds its own checks (``Cell.validate``).
    """
    z: tuple[float, ...]
    r: tuple[float, ...]
    source: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "z", _as_tuple(self.z))
        object.__setattr__(self, "r", _as_tuple(self.r))

    # -- the interpolant ----------------------------------------------------------------
    @functools.cached_property
    def _arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        z = np.asarray(self.z, dtype=np.float64)
        r = np.asarray(self.r, dtype=np.float64)
        return z, r, pchip_slopes(z, r)

    @property
    def n(self) -> int:
        return len(self.z)

    @property
    def slopes(self) -> np.ndarray:
        """dr/dz at the samples (the interpolant's node slopes)."""
        return self._arrays[2].copy()

    def radius(self, z) -> np.ndarray | float:
        """r(z), µm (an array for an array, a float for a scalar)."""
        zz, rr, m = self._arrays
        v = hermite_eval(zz, rr, m, z)[0]
        return float(v) if np.ndim(v) == 0 else v

    def slope(self, z) -> np.ndarray | float:
        """dr/dz at z (0 beyond the ends)."""
        zz, rr, m = self._arrays
        v = hermite_eval(zz, rr, m, z)[1]
        return float(v) if np.ndim(v) == 0 else v

    def offsets(self) -> np.ndarray:
        """r_i − r(0): the samples the kernels interpolate. The wall is the squeezed radius
        at z = 0 (``stepv[S_RWALL]``, r(0) after the squeeze [D9]) plus this offset, so the
        squeeze lowers the whole profile as it lowers a uniform or tapered wall."""
        return self._arrays[1] - self.radius(0.0)

    def offset(self, z) -> np.ndarray:
        """r(z) − r(0) as the kernels compute it (the interpolant of :meth:`offsets`)."""
        zz, _, m = self._arrays
        return hermite_eval(zz, self.offsets(), m, z)[0]

    def min_radius(self, z0: float, z1: float) -> tuple[float, float]:
        """(min r, where) over [z0, z1]: PCHIP is monotone on every interval, so the min is
        at a sample inside [z0, z1] or at an end."""
        zz = self._arrays[0]
        cand = np.concatenate([[z0, z1], zz[(zz > z0) & (zz < z1)]])
        rv = np.asarray(self.radius(cand))
        k = int(np.argmin(rv))
        return float(rv[k]), float(cand[k])

    def max_abs_slope(self) -> tuple[float, float]:
        """(max |dr/dz|, where), sampled 16 times per interval (and at the samples)."""
        zz, _, _ = self._arrays
        t = np.linspace(0.0, 1.0, 17)[:-1]
        x = np.concatenate([(zz[:-1, None] + t[None, :] * np.diff(zz)[:, None]).ravel(),
                            zz[-1:]])
        s = np.abs(np.asarray(self.slope(x)))
        s[-1] = abs(self._arrays[2][-1])
        k = int(np.argmax(s))
        return float(s[k]), float(x[k])

    # -- validation ---------------------------------------------------------------------
    def validate(self, prefix: str = "wall_profile") -> "WallProfile":
        for name in ("z", "r"):
            v = getattr(self, name)
            if not isinstance(v, tuple):
                raise ConfigError(f"{prefix}.{name}", v, "must be an array of numbers (µm)")
            if not 2 <= len(v) <= MAX_PROFILE_SAMPLES:
                raise ConfigError(f"{prefix}.{name}", f"{len(v)} samples",
                                  f"must have at least 2 and at most {MAX_PROFILE_SAMPLES} "
                                  f"samples")
        if len(self.z) != len(self.r):
            raise ConfigError(f"{prefix}.r", f"{len(self.r)} samples",
                              f"must have as many samples as z ({len(self.z)})")
        for i, v in enumerate(self.z):
            check_number(f"{prefix}.z[{i}]", v, -MAX_PROFILE_Z, MAX_PROFILE_Z)
            if i and not v > self.z[i - 1]:
                raise ConfigError(f"{prefix}.z[{i}]", v, f"must be > z[{i - 1}] = "
                                  f"{self.z[i - 1]:g} µm (z strictly increasing)")
        for i, v in enumerate(self.r):
            check_number(f"{prefix}.r[{i}]", v, 0.0, MAX_PROFILE_R, lo_open=True)
        if self.source is not None and not isinstance(self.source, str):
            raise ConfigError(f"{prefix}.source", self.source, "must be a string or none")
        s, where = self.max_abs_slope()
        if s > MAX_WALL_SLOPE:
            raise ConfigError(f"{prefix}.r", f"|dr/dz| = {s:.4g} at z = {where:.6g} µm",
                              f"|dr/dz| must be <= {MAX_WALL_SLOPE:g} everywhere (as taper): "
                              f"the contact gap is measured radially [D8]")
        return self


def wall_profile_from_dict(data: Any, prefix: str = "wall_profile") -> WallProfile:
    """A :class:`WallProfile` from a TOML-like table (or a path string, = ``{file = path}``):
    ``z`` and ``r`` arrays (µm), or ``file``
    (a path read by ``wall.load_wall_profile``: .npz with arrays z and r, .npy of shape
    (n, 2), or a two-column .csv/.txt); ``unit`` (optional, default "um"): the length unit
    of z and r (e.g. "mm", "m"); ``source`` (optional, informational). Not yet validated."""
    if isinstance(data, WallProfile):
        return data
    if isinstance(data, str):                   # wall_profile = "wall.npz": a file
        data = {"file": data}
    if not isinstance(data, Mapping):
        raise ConfigError(prefix, data, "must be a table with arrays z and r (µm), or file")
    allowed = ("z", "r", "file", "unit", "source")
    for k in data:
        if k not in allowed:
            raise ConfigError(f"{prefix}.{k}", data[k],
                              f"unknown key; allowed keys: {', '.join(allowed)}")
    unit = data.get("unit", "um")
    if not isinstance(unit, str):
        raise ConfigError(f"{prefix}.unit", unit, "must be a length unit, e.g. \"um\"")
    factor = float(to_kernel(1.0, unit, "length", field=f"{prefix}.unit"))
    source = data.get("source")
    if isinstance(source, str) and source.strip().lower() == "none":
        source = None
    if "file" in data:
        if "z" in data or "r" in data:
            raise ConfigError(f"{prefix}.file", data["file"], "give file, or the arrays z "
                              "and r, not both")
        p = load_wall_profile(data["file"], unit=unit, field=f"{prefix}.file")
        return WallProfile(p.z, p.r, source if source is not None else p.source)
    for k in ("z", "r"):
        if k not in data:
            raise ConfigError(f"{prefix}.{k}", None, "missing: a wall profile needs arrays "
                              "z and r (µm), or a file")
        if not isinstance(data[k], (list, tuple, np.ndarray)):
            raise ConfigError(f"{prefix}.{k}", data[k], "must be an array of numbers")
    vals = {}
    for k in ("z", "r"):
        out = []
        for i, v in enumerate(data[k]):
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                raise ConfigError(f"{prefix}.{k}[{i}]", v, "must be a number")
            out.append(float(v) * factor)
        vals[k] = tuple(out)
    return WallProfile(vals["z"], vals["r"], source)


def load_wall_profile(path, unit: str = "um", field: str = "wall_profile.file") -> WallProfile:
    """Samples (z, r) from a file: ``.npz`` with arrays ``z`` and ``r`` (what
    :func:`write_wall_profile` writes), ``.npy`` of shape (n, 2) (columns z, r), or a text
    file (``.csv``, ``.txt``: two columns z, r separated by commas or spaces, one header
    line allowed, ``#`` comments). ``unit``: the length unit of the numbers (default µm).
    Not validated here (``WallProfile.validate``)."""
    if not isinstance(path, (str, os.PathLike)) or not os.fspath(path):
        raise ConfigError(field, path, "must be the path of a .npz, .npy or .csv profile")
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ConfigError(field, path, "must be an existing .npz, .npy or .csv/.txt file "
                          "with columns z, r")
    factor = float(to_kernel(1.0, unit, "length", field=field.rsplit(".", 1)[0] + ".unit"))
    try:
        if path.endswith(".npz"):
            with np.load(path, allow_pickle=False) as data:
                z, r = np.asarray(data["z"], float), np.asarray(data["r"], float)
        elif path.endswith(".npy"):
            a = np.load(path, allow_pickle=False)
            if a.ndim != 2 or a.shape[1] != 2:
                raise ValueError(f"array of shape {a.shape}; expected (n, 2), columns z, r")
            z, r = a[:, 0].astype(float), a[:, 1].astype(float)
        else:
            with open(path, encoding="utf-8") as fh:
                lines = [ln.split("#", 1)[0].strip() for ln in fh]
            rows = [ln.replace(",", " ").split() for ln in lines if ln]
            try:
                float(rows[0][0])
            except (ValueError, IndexError):
                rows = rows[1:]                         # one header line
            if not rows or any(len(row) != 2 for row in rows):
                raise ValueError("every data line must have two columns z, r")
            a = np.array([[float(v) for v in row] for row in rows])
            z, r = a[:, 0], a[:, 1]
    except (OSError, ValueError, KeyError) as e:
        raise ConfigError(field, path, f"cannot be read as a wall profile ({e})") from None
    if z.ndim != 1 or z.shape != r.shape:
        raise ConfigError(field, path, f"z {z.shape} and r {r.shape} must be 1-D of one length")
    if z.size > MAX_PROFILE_SAMPLES:
        raise ConfigError(field, path, f"{z.size} samples: must have at most "
                          f"{MAX_PROFILE_SAMPLES}")
    return WallProfile(tuple((z * factor).tolist()), tuple((r * factor).tolist()), path)
