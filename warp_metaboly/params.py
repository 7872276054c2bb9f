"""Typed parameters of a cell and of the numerics, with SI defaults and validation.

Units are the kernels' µm, s, nN throughout (see ``docs/model.md``); ``warp_metaboly.units``
converts other units on the way in. Every check raises :class:`ConfigError` naming the field,
the value and the allowed range, before any compute.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field, fields
from typing import Any, Mapping

import numpy as np


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type, or out of range."""

    def __init__(self, field_name: str, value: Any, allowed: str):
        self.field = field_name
        self.value = value
        self.allowed = allowed
        super().__init__(f"{field_name} = {value!r}: {allowed}")


def _check_number(name: str, value: Any, lo: float | None = None, hi: float | None = None,
                  lo_open: bool = False, hi_open: bool = False, allow_inf: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(name, value, "must be a number")
    v = float(value)
    lo_s = "" if lo is None else (f"> {lo:g}" if lo_open else f">= {lo:g}")
    hi_s = "" if hi is None else (f"< {hi:g}" if hi_open else f"<= {hi:g}")
    rng = " and ".join(s for s in (lo_s, hi_s) if s)
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise ConfigError(name, value, "must be finite" + (f" and {rng}" if rng else ""))
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise ConfigError(name, value, f"must be {rng}")
    if hi is not None and (v > hi or (hi_open and v == hi)):
        raise ConfigError(name, value, f"must be {rng}")
    return v


def _check_int(name: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(name, value, f"must be an integer in [{lo}, {hi}]")
    if not lo <= value <= hi:
        raise ConfigError(name, value, f"must be an integer in [{lo}, {hi}]")
    return value


MAX_PATTERN_SIZE = 4096     # rows (times) and columns (σ) of a user pattern, each


def _check_pattern(name: str, path: Any, shear: float) -> None:
    """A ``kind = "table"`` pattern: a readable .npy/.npz of shape (n_t ≥ 4, n_s ≥ 4), finite,
    with |shear·P| ≤ 10 (the range of Activation.shear)."""
    import os
    if not isinstance(path, str) or not path:
        raise ConfigError(name, path, "kind 'table' needs the path of a pattern file (.npy, "
                          "or .npz with an array 'pattern'; activation.write_pattern)")
    if not os.path.isfile(path):
        raise ConfigError(name, path, "must be an existing .npy/.npz file")
    from .activation import load_pattern
    try:
        P = load_pattern(path)
    except (OSError, ValueError, KeyError) as e:
        # numpy answers anything that is not an array file with its allow_pickle hint,
        # which is no advice for a pattern: say what the file must be instead
        why = ("not a NumPy .npy/.npz array of numbers" if "pickle" in str(e) else str(e))
        raise ConfigError(name, path, f"cannot be read as a pattern ({why}; write one with "
                          f"activation.write_pattern)") from None
    if P.ndim != 2 or not 4 <= P.shape[0] <= MAX_PATTERN_SIZE \
            or not 4 <= P.shape[1] <= MAX_PATTERN_SIZE:
        raise ConfigError(name, path, f"pattern shape {P.shape}: must be (n_t, n_s) with 4 <= "
                          f"n_t, n_s <= {MAX_PATTERN_SIZE} (rows: times of one period, "
                          f"columns: sigma from 0 to 1)")
    if not np.all(np.isfinite(P)):
        raise ConfigError(name, path, "pattern values must be finite")
    if shear * float(np.max(np.abs(P))) > 10.0:
        raise ConfigError(name, path, f"shear * max|P| = {shear * np.max(np.abs(P)):.3g}: "
                          "must be <= 10 (the range of activation.shear)")


MAX_PROFILE_SAMPLES = 4096    # samples (z_i, r_i) of a wall profile
MAX_PROFILE_Z = 1e7           # µm (10 m): |z_i| of a wall profile
MAX_PROFILE_R = 1e4           # µm (1 cm): r_i of a wall profile
MAX_WALL_SLOPE = 0.2          # |dr/dz| of a wall (taper or profile): the contact is radial [D8]


def pchip_slopes(z: np.ndarray, r: np.ndarray) -> np.ndarray:
    """[D8] Node slopes m_i of the monotone piecewise-cubic Hermite interpolant (Fritsch–
    Carlson, in the form of ``scipy.interpolate.PchipInterpolator``): the weighted harmonic
    mean of the neighbouring secants where they have one sign, 0 at a local extremum; the
    one-sided three-point formula at the ends (limited to keep monotonicity). Why this
    interpolant: it is C¹ (the contact force, which involves dr/dz, stays continuous), it
    never overshoots the samples (a wall measured from a micrograph does not get bumps
    narrower than any sample) and it reproduces a linear profile exactly (a taper given as
    samples is the taper). Two samples: the straight line."""
    z = np.asarray(z, dtype=np.float64)
    r = np.asarray(r, dtype=np.float64)
    h = np.diff(z)
    d = np.diff(r) / h
    n = z.size
    m = np.zeros(n)
    if n == 2:
        m[:] = d[0]
        return m
    w1 = 2.0 * h[1:] + h[:-1]
    w2 = h[1:] + 2.0 * h[:-1]
    same = np.sign(d[1:]) * np.sign(d[:-1]) > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        hm = (w1 + w2) / (w1 / d[:-1] + w2 / d[1:])
    m[1:-1] = np.where(same, hm, 0.0)

    def edge(h0, h1, d0, d1):
        e = ((2.0 * h0 + h1) * d0 - h0 * d1) / (h0 + h1)
        if np.sign(e) != np.sign(d0):
            return 0.0
        if np.sign(d0) != np.sign(d1) and abs(e) > 3.0 * abs(d0):
            return 3.0 * d0
        return e

    m[0] = edge(h[0], h[1], d[0], d[1])
    m[-1] = edge(h[-1], h[-2], d[-1], d[-2])
    return m


def hermite_eval(z: np.ndarray, r: np.ndarray, m: np.ndarray, x) -> tuple[np.ndarray, np.ndarray]:
    """[D8] (value, d/dx) at ``x`` of the cubic Hermite interpolant of (z_i, r_i) with node
    slopes m_i, constant beyond the ends (value r_0 or r_{n−1}, slope 0). The NumPy twin of
    ``kernels.terms.wall_profile_offset``: same interval search (z_i ≤ x < z_{i+1}), same
    formula."""
    x = np.asarray(x, dtype=np.float64)
    n = z.size
    i = np.clip(np.searchsorted(z, x, side="right") - 1, 0, n - 2)
    h = z[i + 1] - z[i]
    t = (x - z[i]) / h
    t2, t3 = t * t, t * t * t
    val = ((2.0 * t3 - 3.0 * t2 + 1.0) * r[i] + (t3 - 2.0 * t2 + t) * h * m[i]
           + (-2.0 * t3 + 3.0 * t2) * r[i + 1] + (t3 - t2) * h * m[i + 1])
    der = ((6.0 * t2 - 6.0 * t) / h * (r[i] - r[i + 1]) + (3.0 * t2 - 4.0 * t + 1.0) * m[i]
           + (3.0 * t2 - 2.0 * t) * m[i + 1])
    below, above = x < z[0], x >= z[-1]
    val = np.where(below, r[0], np.where(above, r[-1], val))
    der = np.where(below | above, 0.0, der)
    return val, der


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
            _check_number(f"{prefix}.z[{i}]", v, -MAX_PROFILE_Z, MAX_PROFILE_Z)
            if i and not v > self.z[i - 1]:
                raise ConfigError(f"{prefix}.z[{i}]", v, f"must be > z[{i - 1}] = "
                                  f"{self.z[i - 1]:g} µm (z strictly increasing)")
        for i, v in enumerate(self.r):
            _check_number(f"{prefix}.r[{i}]", v, 0.0, MAX_PROFILE_R, lo_open=True)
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
    from .units import to_kernel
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
        from .wall import load_wall_profile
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


ACTIVATION_KINDS = ("euglena", "peranema", "distigma", "table", "none")

#: [D7] Widest travelling bulge, in wavelengths, that the 4-image sum represents smoothly.
MAX_WIDTH_PER_WAVELENGTH = 1.0 / 3.0

#: Longest plug, in resting cell lengths 2a, into which a capillary may squeeze the cell's
#: resting volume (``Cell.min_confinement``).
MAX_PLUG_LENGTH = 2.0


@dataclass(frozen=True)
class Activation:
    """The volume-compensated travelling bulge of docs/model.md [D7] (``warp_metaboly.activation``).

    Defined by the shear it would produce unloaded, γ̄ = B + β(t): ``shear`` A is the bulge's
    peak shear, ``width`` ℓ its width and ``wavelength`` Λ the spatial period of the bulge
    train, both in strip lengths (Λ > 1 leaves a pause between bulges); ``period`` T in s;
    ``direction`` +1: the bulge travels from the anterior (u = 1) to the posterior pole;
    ``phase``: fraction of a period; ``compensate``: add the offset β(t)·e(σ) that keeps
    the pattern volume-neutral. v⁰ = w·∂γ̄/∂t, capped at the cell's v_max.

    Validation, beyond the ranges of :meth:`validate`:

    - *Periodic.* ``period`` must be finite and in [1e-3, 1e5] s (T ≤ 0, nan, inf refused):
      v⁰ is T-periodic only for a finite positive T.
    - *Smooth.* For ``kind = "euglena"``, ``width ≤ wavelength / 3``
      (:data:`MAX_WIDTH_PER_WAVELENGTH`). The bulge train Σ_k exp(−x_k²/(2ℓ²)) is summed
      over the four images of ``activation.IMAGES``; the two images it leaves out differ at
      the wrap of x mod Λ, so the rate ∂B/∂t (and v⁰) jumps there once a period. Measured
      at σ = ½ (jump / peak rate): 4.4e-7 at ℓ = Λ/3, 1.7e-4 at 0.4Λ, 4.8 % at 0.5Λ,
      200 % (sign flip) at ℓ = Λ. (``"peranema"`` uses no images: any width in range.)
    - *No motor bound on the pattern.* A pattern that asks for more than v_max is not an
      error in this model: [D7] defines v⁰ = ramp·clip(w·γ̄_t, ±v_max), so motors faster
      than allowed saturate by design, and the default pattern already asks for
      max w·|B_t + β̇e| ≈ 0.55 µm/s > v_max = 0.5 µm/s (n_el 16). Even the weaker bound of
      the total sliding per period (the bulge's shear rises by A and falls back,
      2·A·w ≤ v_max·T) is not a validity condition: the T = 9 s pattern of
      ``tests/test_solver.py`` asks for 4.9 µm against 4.5 µm and is simulated
      (saturated). What is guaranteed, and tested (``tests/test_properties.py``), is
      |v⁰| ≤ ramp·v_max at every point and time, and that v⁰ is T-periodic.
    """
    kind: str = "euglena"
    shear: float = 4.0
    period: float = 16.7
    width: float = 0.15
    wavelength: float = 1.0
    direction: int = 1
    phase: float = 0.0
    compensate: bool = True
    table: str | None = None    # kind "table": path of the pattern P(σ, t) (activation.load_pattern)

    def validate(self, prefix: str = "activation") -> "Activation":
        if self.kind not in ACTIVATION_KINDS:
            raise ConfigError(f"{prefix}.kind", self.kind, f"must be one of {ACTIVATION_KINDS}")
        _check_number(f"{prefix}.shear", self.shear, 0.0, 10.0)
        _check_number(f"{prefix}.period", self.period, 1e-3, 1e5)
        _check_number(f"{prefix}.width", self.width, 0.01, 1.0)
        _check_number(f"{prefix}.wavelength", self.wavelength, 1.0, 10.0)
        spacing = {"euglena": 1.0, "distigma": 0.5}.get(self.kind)   # bulge spacing / Λ
        if spacing is not None and \
                self.width > MAX_WIDTH_PER_WAVELENGTH * spacing * self.wavelength:
            what = "wavelength/3" if spacing == 1.0 else "wavelength/6 (bulges Λ/2 apart)"
            raise ConfigError(f"{prefix}.width", self.width,
                              f"must be >= 0.01 and <= {what} = "
                              f"{MAX_WIDTH_PER_WAVELENGTH * spacing * self.wavelength:.4g} "
                              f"for kind '{self.kind}' (wavelength = {self.wavelength:g}): a "
                              f"wider bulge train is not smooth with the 4 images of "
                              f"activation.IMAGES (its rate jumps once a period)")
        if self.direction not in (1, -1) or isinstance(self.direction, bool):
            raise ConfigError(f"{prefix}.direction", self.direction, "must be +1 or -1")
        _check_number(f"{prefix}.phase", self.phase, 0.0, 1.0)
        if not isinstance(self.compensate, bool):
            raise ConfigError(f"{prefix}.compensate", self.compensate, "must be true or false")
        if self.kind == "table":
            _check_pattern(f"{prefix}.table", self.table, self.shear)
        elif self.table is not None:
            raise ConfigError(f"{prefix}.table", self.table, "is only used with kind = "
                              "'table'; leave it out (none) for kind " + repr(self.kind))
        return self


@dataclass(frozen=True)
class Cell:
    """One cell's physics: moduli, wall, friction, plug, motors, reference shape.

    ``confinement`` is d_cap/d_cell (capillary diameter over the reference cell diameter 2b);
    ``None`` means no wall. Units: µm, s, nN (docs/model.md, "Units").

    Validation (:meth:`validate`), beyond the ranges written there:

    - *The cell must fit.* A capillary of radius r = confinement·b holds the cell's resting
      volume V_rest (:attr:`rest_volume`) only as a plug of length L = V_rest/(π r²). The
      wall is refused where L > :data:`MAX_PLUG_LENGTH` (2) resting lengths 2a, i.e. below
      :attr:`min_confinement` = sqrt(V_rest / (2π·MAX_PLUG_LENGTH·a·b²)). With the uniform
      resting shear (p = 0) V_rest = (4/3)π a b² and the bound is sqrt(1/3) = 0.577 for any
      a, b; a pole envelope (p > 0) makes V_rest smaller (thin tips) and the bound lower
      (p = 0.5: 0.49). Why 2: the target metric C̄ has det C̄ = 1 for every γ, so the pellicle
      keeps its area A₀ and a plug needs the area 2V/r; already below d ≈ 0.85 the cell must
      stretch (computed, elastic), at the bound by ≈ 47 % (L = 4a), far outside the
      small-strain calibration of Y. The range [0.3, 10] is checked first.
    - *A taper needs a wall*: ``taper`` ≠ 0 with ``confinement = None`` is refused (there
      is no wall to taper); with a wall, the tube must stay open over ±4a around z = 0.
    - *A general wall* ``wall_profile`` (:class:`WallProfile`, r(z) from samples) replaces
      ``confinement`` and ``taper``: with a profile both must be left out (``confinement =
      None``, ``taper = 0``; the profile's r(0)/b is the cell's d_cap/d_cell at z = 0,
      :attr:`wall_confinement`). Its r(0) must pass the checks of a uniform wall (the fit,
      δ < r(0)/2), and r(z) > 2δ over ±4a around z = 0 (the tube stays open, as for a
      taper).
    - ``delta`` < r/2; ``motor_v_eps`` ≤ ``v_max``; ``b`` ≤ ``a``; every float finite.
    """
    Y: float = 400.0            # nN/µm, stretching modulus
    D: float = 5.0              # nN·µm, bending modulus [D1: H = κ1 + κ2]
    K: float = 10.0             # nN/µm⁵, volume penalty (volume within 0.1–1 % at d_cap/d_cell = 0.875)
    k_contact: float = 1.0      # nN/µm, contact stiffness k
    delta: float = 0.1          # µm, contact thickness δ
    mu_bar: float = 1e-5        # s/µm, friction per contact pressure
    zeta: float = 5e-5          # nN·s/µm⁵, hydraulic resistance (5e16 N·s/m⁵)
    tau_stall: float = 1.0      # nN/µm
    v_max: float = 0.5          # µm/s, motor bound
    strip_width: float = 0.7    # µm [D3]
    motor_v_eps: float | None = None  # µm/s [D4], None → 1e-3·v_max
    gauge_drag: float = 1e-9    # nN·s/µm [D6], while touching the wall
    gauge_drag_free: float = 1e-3  # nN·s/µm [D6], while not touching it
    a: float = 30.0             # µm, semi-major axis of the resting cell (60 µm long) [D10]
    b: float = 4.5              # µm, semi-minor axis of the resting cell; d_cell = 2b
    rest_shear: float = 2.0     # γ₀ of the resting cell [D10]
    rest_shear_envelope: float = 0.0  # p of the pole envelope e = sin(πσ)^p of γ₀ and β [D7, D10]
    shape_exponent: float = 2.25  # n of the resting meridian ρ = b(1 − |z/a|ⁿ)^½; 2: prolate [D10]
    confinement: float | None = None
    taper: float = 0.0          # dr/dz of the wall: r(z) = confinement·b + taper·z [D8]
    activation: Activation = field(default_factory=Activation)
    wall_profile: WallProfile | None = None   # r(z) from samples, instead of confinement/taper [D8]

    @property
    def has_wall(self) -> bool:
        """A capillary wall: ``confinement`` (uniform or tapered) or ``wall_profile``."""
        return self.confinement is not None or self.wall_profile is not None

    @property
    def capillary_radius(self) -> float:
        """Wall radius r at z = 0 in µm (inf without a wall)."""
        if self.wall_profile is not None:
            return self.wall_profile.radius(0.0)
        return math.inf if self.confinement is None else self.confinement * self.b

    @property
    def wall_confinement(self) -> float | None:
        """d_cap/d_cell at z = 0: ``confinement``, or r(0)/b of the profile (None: no wall)."""
        if self.wall_profile is not None:
            return self.capillary_radius / self.b
        return self.confinement

    def wall_radius(self, z):
        """[D8] The wall radius r(z) in µm at axial positions z (µm, lab frame): inf without a
        wall, confinement·b + taper·z, or the profile's interpolant."""
        z = np.asarray(z, dtype=np.float64)
        if self.wall_profile is not None:
            return np.asarray(self.wall_profile.radius(z), dtype=np.float64)
        return np.full_like(z, math.inf) if self.confinement is None else \
            self.confinement * self.b + self.taper * z

    @property
    def reference_axes(self) -> tuple[float, float]:
        """[D10] Semi-axes of the unsheared reference prolate Γ (meridian strips).

        The resting cell is Γ with the shear γ_rest = γ₀·e(σ), e = sin(πσ)^p. Uniform
        (p = 0): it makes Γ √(1+γ₀²) fatter and shorter, so Γ is the prolate
        (a·√(1+γ₀²), b/√(1+γ₀²)). With an envelope (p > 0): b_Γ = b/√(1+γ₀²) (e = 1 at the
        equator) and a_Γ such that the compatible sheared meridian, ρ = ρ_Γ√(1+γ²),
        z′ = √(max(0, a_Γ′²/(1+γ²) − ρ′²)) (a_Γ′ = |x_Γ′|), is 2a long.
        """
        f = math.sqrt(1.0 + self.rest_shear ** 2)
        if self.rest_shear_envelope == 0.0 or self.rest_shear == 0.0:
            return self.a * f, self.b / f
        return _enveloped_axes(self.a, self.b, self.rest_shear, self.rest_shear_envelope,
                               self.shape_exponent)

    @property
    def reference_shape(self) -> tuple[float, float, float]:
        """[D10] (a_Γ, b_Γ, n): Γ's semi-axes (:attr:`reference_axes`) and the meridian
        exponent n (``shape_exponent``), the arguments of ``geometry.reference``."""
        return (*self.reference_axes, float(self.shape_exponent))

    @property
    def rest_volume(self) -> float:
        """[D10] Leading-order volume of the resting cell, µm³ (:func:`rest_volume_estimate`)."""
        return rest_volume_estimate(self.a, self.b, self.rest_shear, self.rest_shear_envelope,
                                    self.shape_exponent)

    @property
    def min_confinement(self) -> float:
        """Narrowest d_cap/d_cell whose plug V_rest/(π r²) is ≤ MAX_PLUG_LENGTH · 2a long."""
        return math.sqrt(self.rest_volume
                         / (2.0 * math.pi * MAX_PLUG_LENGTH * self.a * self.b ** 2))

    @property
    def v_eps(self) -> float:
        return 1e-3 * self.v_max if self.motor_v_eps is None else self.motor_v_eps

    def validate(self, prefix: str = "cell") -> "Cell":
        _check_number(f"{prefix}.Y", self.Y, 0.0, None, lo_open=True)
        _check_number(f"{prefix}.D", self.D, 0.0, None, lo_open=True)
        _check_number(f"{prefix}.K", self.K, 0.0, None, lo_open=True)
        _check_number(f"{prefix}.k_contact", self.k_contact, 0.0, None, lo_open=True)
        _check_number(f"{prefix}.delta", self.delta, 0.0, None, lo_open=True)
        _check_number(f"{prefix}.mu_bar", self.mu_bar, 0.0, None)
        _check_number(f"{prefix}.zeta", self.zeta, 0.0, None)
        _check_number(f"{prefix}.tau_stall", self.tau_stall, 0.0, None, lo_open=True)
        _check_number(f"{prefix}.v_max", self.v_max, 0.0, None, lo_open=True)
        _check_number(f"{prefix}.strip_width", self.strip_width, 0.0, None, lo_open=True)
        if self.motor_v_eps is not None:
            _check_number(f"{prefix}.motor_v_eps", self.motor_v_eps, 0.0, self.v_max, lo_open=True)
        _check_number(f"{prefix}.gauge_drag", self.gauge_drag, 0.0, None, lo_open=True)
        _check_number(f"{prefix}.gauge_drag_free", self.gauge_drag_free, 0.0, None, lo_open=True)
        _check_number(f"{prefix}.a", self.a, 0.0, None, lo_open=True)
        _check_number(f"{prefix}.b", self.b, 0.0, self.a, lo_open=True)
        _check_number(f"{prefix}.rest_shear", self.rest_shear, 0.0, 3.0)
        _check_number(f"{prefix}.rest_shear_envelope", self.rest_shear_envelope, 0.0, 8.0)
        _check_number(f"{prefix}.shape_exponent", self.shape_exponent, 1.5, 4.0)
        _check_number(f"{prefix}.taper", self.taper, -MAX_WALL_SLOPE, MAX_WALL_SLOPE)
        if self.wall_profile is not None:
            self._validate_profile(prefix)
        if self.confinement is not None:
            _check_number(f"{prefix}.confinement", self.confinement, 0.3, 10.0)
            c_min = self.min_confinement
            if self.confinement < c_min:
                plug = self.rest_volume / (math.pi * self.capillary_radius ** 2)
                raise ConfigError(f"{prefix}.confinement", self.confinement,
                                  f"must be >= {c_min:.4g} and <= 10: the cell's resting volume "
                                  f"{self.rest_volume:.4g} µm³ would fill a plug {plug:.4g} µm "
                                  f"long in this capillary (radius {self.capillary_radius:.4g} µm), "
                                  f"more than {MAX_PLUG_LENGTH:g} cell lengths 2a = "
                                  f"{MAX_PLUG_LENGTH * 2 * self.a:.4g} µm")
        if self.has_wall and self.delta >= 0.5 * self.capillary_radius:
            raise ConfigError(f"{prefix}.delta", self.delta,
                              f"must be > 0 and < half the capillary radius "
                              f"({0.5 * self.capillary_radius:g} µm)")
        if self.wall_profile is not None:
            self._check_profile_open(prefix)
        if self.taper != 0.0:
            if self.confinement is None:
                raise ConfigError(f"{prefix}.taper", self.taper,
                                  "must be 0 without a wall (confinement = none): a taper "
                                  "shapes the capillary wall")
            reach = 4.0 * self.a          # the wall must stay open over ±4a around z = 0
            if self.capillary_radius - abs(self.taper) * reach <= 2.0 * self.delta:
                lim = (self.capillary_radius - 2 * self.delta) / reach
                raise ConfigError(f"{prefix}.taper", self.taper,
                                  f"closes the capillary within ±{reach:g} µm of z = 0: "
                                  f"must be > {-lim:.3g} and < {lim:.3g}")
        self.activation.validate(f"{prefix}.activation")
        return self

    def _validate_profile(self, prefix: str) -> None:
        """The checks of a ``wall_profile`` cell (see the class doc)."""
        name = f"{prefix}.wall_profile"
        p = self.wall_profile
        if not isinstance(p, WallProfile):
            raise ConfigError(name, p, "must be a WallProfile (or a table with arrays z and "
                              "r in µm, or a file)")
        p.validate(name)
        r0 = p.radius(0.0)
        if self.confinement is not None:
            raise ConfigError(f"{prefix}.confinement", self.confinement,
                              f"must be none with a wall_profile: the profile sets the wall "
                              f"(d_cap/d_cell at z = 0 is r(0)/b = {r0 / self.b:.4g})")
        if self.taper != 0.0:
            raise ConfigError(f"{prefix}.taper", self.taper,
                              "must be 0 with a wall_profile: give a linear taper as "
                              "confinement + taper, or as a profile, not both")
        lo = max(0.3, self.min_confinement) * self.b
        if not lo <= r0 <= 10.0 * self.b:
            why = ("the cell's resting volume would fill a plug longer than "
                   f"{MAX_PLUG_LENGTH:g} cell lengths 2a there") if r0 < lo else "too wide"
            raise ConfigError(f"{name}.r", f"r(0) = {r0:.6g} µm",
                              f"r at z = 0 must be >= {lo:.4g} µm and <= {10.0 * self.b:.4g} "
                              f"µm (d_cap/d_cell = r(0)/b in [{lo / self.b:.4g}, 10], as "
                              f"confinement): {why}")

    def _check_profile_open(self, prefix: str) -> None:
        """The profile stays open (r > 2δ) over ±4a around z = 0, as a taper must."""
        reach = 4.0 * self.a
        rmin, where = self.wall_profile.min_radius(-reach, reach)
        if rmin <= 2.0 * self.delta:
            raise ConfigError(f"{prefix}.wall_profile.r", f"r({where:.6g}) = {rmin:.6g} µm",
                              f"closes the capillary within ±{reach:g} µm of z = 0: r(z) "
                              f"must stay > 2·delta = {2.0 * self.delta:g} µm there")


@functools.lru_cache(maxsize=256)
def rest_volume_estimate(a: float, b: float, rest_shear: float, envelope_p: float,
                         n: float = 2.0) -> float:
    """[D7, D10] Leading-order volume of the resting cell (Γ with the shear γ₀·e(σ)), µm³.

    V = ∫ π ρ_Γ² z_Γ′ √(1 + (γ₀ e(σ))²) du on the reference prolate Γ (a shear γ makes the
    radius √(1+γ²) times larger and the axial length √(1+γ²) times shorter; the same
    leading order as the compensation of D7). Uniform (p = 0 or γ₀ = 0): exactly
    (4/3)π a b², the SI's prolate. Enveloped: a fine-grid quadrature (p = 0.5, a = 25,
    b = 4.5, γ₀ = 2: 1531 µm³; the relaxed rest state measures 1517 µm³, docs/model.md D10).
    Needs no discretization, so it can be checked before any compute. A meridian exponent
    n ≠ 2 (ρ = b(1 − |z/a|ⁿ)^½): uniform, exactly 2π a b² n/(n+1)."""
    if envelope_p == 0.0 or rest_shear == 0.0:
        if n == 2.0:
            return 4.0 / 3.0 * math.pi * a * b * b
        return 2.0 * math.pi * a * b * b * n / (n + 1.0)
    import numpy as np
    aG, bG = _enveloped_axes(a, b, rest_shear, envelope_p, n)
    u = np.linspace(0.0, 1.0, 4001)
    su = np.sin(np.pi * u)
    rho_G, a0 = _meridian(u, aG, bG, n)
    s = np.concatenate([[0.0], np.cumsum(0.5 * (a0[1:] + a0[:-1]) * np.diff(u))])
    e = np.maximum(np.sin(np.pi * s / s[-1]), 0.0) ** envelope_p
    f = np.pi * rho_G ** 2 * (np.pi * aG * su) * np.sqrt(1.0 + (rest_shear * e) ** 2)
    return float(np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(u)))


def _meridian(u, aG: float, bG: float, n: float):
    """ρ_Γ(u) and a₀ = |x_Γ′|(u) of Γ's meridian z = −a_Γ cos πu: for n = 2 the prolate
    b_Γ sin πu with its exact derivative (closed forms), else ``geometry.meridian_radius``
    with ρ′ by finite differences."""
    import numpy as np
    if n == 2.0:
        return (bG * np.sin(np.pi * u),
                np.pi * np.hypot(bG * np.cos(np.pi * u), aG * np.sin(np.pi * u)))
    from .geometry import meridian_radius
    rho = meridian_radius(np.cos(np.pi * u), bG, n)
    return rho, np.hypot(np.gradient(rho, u, edge_order=2), np.pi * aG * np.sin(np.pi * u))


@functools.lru_cache(maxsize=256)
def _enveloped_axes(a: float, b: float, g0: float, p: float,
                    n: float = 2.0) -> tuple[float, float]:
    """[D10] Semi-axes of Γ whose sheared image under γ₀·sin(πσ)^p is 2a long, 2b wide."""
    import numpy as np
    u = np.linspace(0.0, 1.0, 4001)
    bG = b / math.sqrt(1.0 + g0 * g0)
    aG = a * math.sqrt(1.0 + g0 * g0)
    for _ in range(100):
        rho0, a0 = _meridian(u, aG, bG, n)
        s = np.concatenate([[0.0], np.cumsum(0.5 * (a0[1:] + a0[:-1]) * np.diff(u))])
        gam = g0 * np.maximum(np.sin(np.pi * s / s[-1]), 0.0) ** p
        rho = rho0 * np.sqrt(1.0 + gam * gam)
        drho = np.gradient(rho, u)
        dz = np.sqrt(np.maximum(a0 * a0 / (1.0 + gam * gam) - drho * drho, 0.0))
        length = float(np.sum(0.5 * (dz[1:] + dz[:-1]) * np.diff(u)))
        new = aG * 2.0 * a / length
        if abs(new - aG) <= 1e-12 * aG:
            break
        aG = new
    return float(aG), float(bG)


SOLVERS = ("newton", "lbfgs")
#: the L-BFGS variant's iteration cap where a benchmark runs it beside Newton (bench scale,
#: bench work-precision): its iterations are cheap (no Hessian) and many more than Newton's
LBFGS_MAX_ITER = 300
PRECISIONS = ("f64", "f32")


def _divisors(n: int, limit: int = 24) -> str:
    ds = [d for d in range(1, math.isqrt(n) + 1) if n % d == 0]
    ds = sorted(set(ds + [n // d for d in ds]))
    return ", ".join(map(str, ds[:limit])) + (", ..." if len(ds) > limit else "")


@dataclass(frozen=True)
class Numerics:
    """Resolution, time stepping and solver settings shared by a batch.

    Validation (:meth:`validate`), beyond the ranges written there — the stored frames must
    sample the run as documented (``simulate``: a frame every ``output_every`` steps from
    t = 0 to the end; ``gait``: F = steps_per_cycle/output_every frames per period):

    - ``cycles`` · ``steps_per_cycle`` is a whole number of steps (to 1e-9 relative): the run
      is ``round(cycles·steps_per_cycle)`` steps, so another value would not simulate
      ``cycles`` periods.
    - ``output_every`` divides ``steps_per_cycle`` (a frame at every t = kT, whole periods
      for the gait analysis) and the run's step count (the last frame is the end of the run;
      steps after it would be computed and never stored).
    - Solver options: ``lbfgs_history`` and ``solver`` do not conflict (the history is used
      only by ``"lbfgs"``); the solver floors ``xtol`` at 10·eps·max(a) of the precision,
      so an ``xtol`` below f32 resolution with ``precision = "f32"`` is not an error.
    """
    n_el: int = 20              # knot spans per field (bench work-precision: ≤ 1 % speed error)
    n_gauss: int = 4            # Gauss points per span
    pole_grading: float = 0.0   # 0: uniform knots; → 1: spans concentrated at the poles [D2]
    steps_per_cycle: int = 100  # Δt = T / steps_per_cycle, per cell
    cycles: float = 2.0         # simulated cycles after preparation
    output_every: int = 5       # steps between stored frames
    squeeze_cycles: float = 0.5  # [D9] wall brought down, activation off
    ramp_cycles: float = 1.0     # [D9] activation ramped in
    n_nodes: int = 65           # u-grid of the stored fields
    solver: str = "newton"
    precision: str = "f64"
    max_iter: int = 50          # per step
    xtol: float = 1e-10         # µm: bound on the last correction of any control point
    translation_rtol: float = 1e-6  # bound on the error of the step's rigid translation and rotation, relative [D6]
    lbfgs_history: int = 8      # pairs kept per cell by the L-BFGS variant
    substeps: int = 3           # levels of sub-stepping (2, 4, 8 sub-steps) for a failed step

    def validate(self, prefix: str = "numerics") -> "Numerics":
        _check_int(f"{prefix}.n_el", self.n_el, 4, 512)
        _check_int(f"{prefix}.n_gauss", self.n_gauss, 2, 8)
        _check_number(f"{prefix}.pole_grading", self.pole_grading, 0.0, 1.0)
        _check_int(f"{prefix}.steps_per_cycle", self.steps_per_cycle, 4, 1_000_000)
        _check_number(f"{prefix}.cycles", self.cycles, 0.0, 1e4, lo_open=True)
        _check_int(f"{prefix}.output_every", self.output_every, 1, 1_000_000)
        _check_number(f"{prefix}.squeeze_cycles", self.squeeze_cycles, 0.0, 100.0)
        _check_number(f"{prefix}.ramp_cycles", self.ramp_cycles, 0.0, 100.0)
        _check_int(f"{prefix}.n_nodes", self.n_nodes, 3, 100_000)
        if self.solver not in SOLVERS:
            raise ConfigError(f"{prefix}.solver", self.solver, f"must be one of {SOLVERS}")
        if self.precision not in PRECISIONS:
            raise ConfigError(f"{prefix}.precision", self.precision, f"must be one of {PRECISIONS}")
        _check_int(f"{prefix}.max_iter", self.max_iter, 1, 100_000)
        _check_number(f"{prefix}.xtol", self.xtol, 0.0, 1.0, lo_open=True)
        _check_number(f"{prefix}.translation_rtol", self.translation_rtol, 0.0, 1.0, lo_open=True)
        _check_int(f"{prefix}.lbfgs_history", self.lbfgs_history, 1, 64)
        _check_int(f"{prefix}.substeps", self.substeps, 0, 8)
        spc = self.steps_per_cycle
        steps = self.cycles * spc
        n_run = round(steps)
        if n_run < 1 or abs(steps - n_run) > 1e-9 * max(1.0, steps):
            raise ConfigError(f"{prefix}.cycles", self.cycles,
                              f"must be a multiple of 1/steps_per_cycle = {1.0 / spc:.6g} "
                              f"(> 0 and <= 10000): cycles·steps_per_cycle = {steps:.6g} "
                              f"is not a whole number of steps")
        if spc % self.output_every or n_run % self.output_every:
            raise ConfigError(f"{prefix}.output_every", self.output_every,
                              f"must divide steps_per_cycle = {spc} and the run's "
                              f"cycles·steps_per_cycle = {n_run} steps (a frame at every "
                              f"whole period and at the end of the run); allowed: "
                              f"{_divisors(math.gcd(spc, n_run))}")
        return self

    @property
    def n_ctrl(self) -> int:
        return self.n_el + 3


def check_contact_calibration(cell: Cell, pressure: float = 1.0) -> dict:
    """[D8] Penetration and µ_wall implied by k, δ, µ̄ at a contact pressure (nN/µm²).

    Returns penetration (ρ − r)/r and µ_wall in nN·s/µm³ and in Pa·s/m.
    """
    d = cell.delta * math.sqrt(pressure * cell.delta / cell.k_contact)
    mu_wall = cell.mu_bar * pressure
    return {"penetration": d / cell.capillary_radius if cell.has_wall else 0.0,
            "mu_wall": mu_wall, "mu_wall_Pa_s_per_m": mu_wall * 1e9}


def _from_mapping(cls, data: Mapping[str, Any], prefix: str):
    if not isinstance(data, Mapping):
        raise ConfigError(prefix, data, "must be a table")
    names = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"{prefix}.{unknown[0]}", data[unknown[0]],
                          f"unknown key; allowed keys: {', '.join(sorted(names))}")
    kwargs = {}
    for key, value in data.items():
        if key == "activation" and cls is Cell:
            value = _from_mapping(Activation, value, f"{prefix}.activation")
        if key == "wall_profile" and cls is Cell and value is not None:
            if isinstance(value, str) and value.strip().lower() == "none":
                value = None
            else:
                value = wall_profile_from_dict(value, f"{prefix}.wall_profile")
        kwargs[key] = value
    return cls(**kwargs)


def cell_from_dict(data: Mapping[str, Any], base: Cell | None = None, prefix: str = "cell") -> Cell:
    """A validated :class:`Cell` from a TOML-like table, on top of ``base`` defaults."""
    base = base or Cell()
    if not isinstance(data, Mapping):
        raise ConfigError(prefix, data, "must be a table")
    merged = dataclasses.asdict(base)
    act = dict(merged.pop("activation"))
    for key, value in data.items():
        if key == "activation":
            if not isinstance(value, Mapping):
                raise ConfigError(f"{prefix}.activation", value, "must be a table")
            act.update(value)
        else:
            merged[key] = value
    merged["activation"] = act
    return _from_mapping(Cell, merged, prefix).validate(prefix)


def numerics_from_dict(data: Mapping[str, Any], prefix: str = "numerics") -> Numerics:
    return _from_mapping(Numerics, data, prefix).validate(prefix)


def to_dict(obj) -> dict:
    """Plain-dict form of a dataclass, TOML/JSON friendly (None and inf as strings)."""
    def clean(v):
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if v is None:
            return "none"
        if isinstance(v, float) and math.isinf(v):
            return "inf"
        return v
    return clean(dataclasses.asdict(obj))
