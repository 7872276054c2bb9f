"""Closed-form theory of the Supplementary Information, Notes 1–4 (Noselli et al. 2019).

Four independent pieces, each a set of pure functions returning plain dataclasses:

- Note 4, the idealized power phase: Eqs. (34)–(38) solved in closed form (39)–(43), as a
  linear system, and in the limits (44)–(45); :func:`power_phase`,
  :func:`power_phase_numeric`, :func:`power_phase_limit`, :func:`plot_power_phase`.
- Note 2, capillary hydraulics and wall friction: ζ of Eq. (21) for a sampled or analytic
  profile, and µ_wall fitted through Eqs. (22)–(23); :func:`hydraulic_resistance`,
  :func:`hydraulic_resistance_fn`, :func:`taper_resistance`, :func:`fit_wall_friction`,
  :func:`plot_friction_fit`.
- Note 3, flagellar feasibility: Eqs. (24)–(25) and (28); :func:`flagellar_force`,
  :func:`confined_flagellar_velocity`.
- Note 1, strip sliding: Eqs. (14)–(15) from a digitized strip; :func:`strip_sliding`.

Units
-----
Every relation here is homogeneous in its dimensions, so it holds in any coherent unit
system; the ``units`` argument only picks the defaults (Note 3's constants, water viscosity,
strip width) and the labels. Two systems are offered (``UNIT_SYSTEMS``):

========================  ===============  =====================
quantity                  ``"SI"``          ``"um-s-nN"``
========================  ===============  =====================
length (r, ℓ_c, x, w)     m                 µm
velocity                  m/s               µm/s
force                     N                 nN
pressure (p_in)           Pa                nN/µm² (= 1e3 Pa)
viscosity η               Pa·s              nN·s/µm² (= 1e3 Pa·s)
friction µ_wall, p/v      Pa·s/m            nN·s/µm³ (= 1e9 Pa·s/m)
hydraulic resistance ζ    N·s/m⁵            nN·s/µm⁵ (= 1e21 N·s/m⁵)
========================  ===============  =====================

:func:`convert` moves a value between them. The functions here take ``units="SI"`` unless
told otherwise; ``warp-metaboly theory`` takes ``um-s-nN``, the simulator's units, unless
``--si``. Angles are in radians (the CLI takes degrees).
Bad input raises :class:`warp_metaboly.params.ConfigError` (a ``ValueError``) naming the
argument, the value and the allowed range.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from . import units as _units
from .params import ConfigError

__all__ = [
    "UNIT_SYSTEMS", "UnitSystem", "unit_system", "convert",
    "PowerPhase", "POWER_PHASE_UNKNOWNS", "power_phase", "power_phase_numeric", "power_phase_system",
    "power_phase_limit", "power_phase_curves", "friction_ratio", "plot_power_phase",
    "HydraulicResistance", "hydraulic_resistance", "hydraulic_resistance_fn",
    "taper_profile", "taper_resistance", "FrictionFit", "fit_wall_friction",
    "plot_friction_fit",
    "FlagellarForce", "ConfinedFlagellar", "eccentricity", "spheroid_drag_factor",
    "flagellar_force", "confined_flagellar_velocity", "NOTE3_CASES",
    "StripSliding", "strip_sliding", "plot_strip",
]


# ----------------------------------------------------------------------------------------
# Units
# ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class UnitSystem:
    """A coherent unit system: ``to_si[kind]`` is the size of its unit of ``kind`` in SI."""
    name: str
    to_si: Mapping[str, float]
    labels: Mapping[str, str]


_KINDS = ("length", "velocity", "force", "pressure", "viscosity", "friction", "resistance")
_SI_UNIT = dict(length="m", velocity="m/s", force="N", pressure="Pa", viscosity="Pa*s",
                friction="Pa*s/m", resistance="N*s/m^5")

UNIT_SYSTEMS: dict[str, UnitSystem] = {
    "SI": UnitSystem(
        "SI",
        dict.fromkeys(_KINDS, 1.0),
        dict(length="m", velocity="m/s", force="N", pressure="Pa", viscosity="Pa·s",
             friction="Pa·s/m", resistance="N·s/m⁵"),
    ),
    "um-s-nN": UnitSystem(
        "um-s-nN",
        # the kernels' system: factors from the one conversion table, warp_metaboly.units
        {k: _units.from_kernel(1.0, u) for k, u in _SI_UNIT.items()},
        dict(length="µm", velocity="µm/s", force="nN", pressure="nN/µm²",
             viscosity="nN·s/µm²", friction="nN·s/µm³", resistance="nN·s/µm⁵"),
    ),
}


def unit_system(units: str) -> UnitSystem:
    """The :class:`UnitSystem` named ``units`` ("SI" or "um-s-nN")."""
    try:
        return UNIT_SYSTEMS[units]
    except (KeyError, TypeError):
        raise ConfigError("units", units, f"must be one of {tuple(UNIT_SYSTEMS)}") from None


def convert(value, kind: str, from_units: str = "SI", to_units: str = "um-s-nN"):
    """``value`` of quantity ``kind`` (one of length, velocity, force, pressure, viscosity,
    friction, resistance) expressed in ``from_units``, re-expressed in ``to_units``."""
    if kind not in _KINDS:
        raise ConfigError("kind", kind, f"must be one of {_KINDS}")
    f = unit_system(from_units).to_si[kind] / unit_system(to_units).to_si[kind]
    return np.asarray(value, dtype=float) * f if np.ndim(value) else float(value) * f


# Physical constants quoted by the SI, in SI units; other systems get them through convert().
_ETA_WATER = 1e-3        # Pa·s (Note 3: "η = 1e-3 Pa·s", water / culture medium)
_NOTE3 = dict(eta=1e-3, a=25e-6, b=4.5e-6, v_free=68e-6, zeta=5e16)
_NOTE3_KIND = dict(eta="viscosity", a="length", b="length", v_free="velocity",
                   zeta="resistance")
_STRIP_WIDTH = 0.7e-6    # m, [D3] of docs/model.md: ~40 strips around a ~9 µm diameter

#: Note 3's two confinement scenarios in SI units: (r, ℓ_c, µ_wall, printed v_cell).
NOTE3_CASES: tuple[tuple[float, float, float, float], ...] = (
    (4.5e-6, 10e-6, 0.5e4, 0.15e-6),
    (4.0e-6, 30e-6, 2.5e5, 0.05e-6),
)


def _default(name: str, value, units: str) -> float:
    if value is not None:
        return value
    return convert(_NOTE3[name], _NOTE3_KIND[name], "SI", units)


# ----------------------------------------------------------------------------------------
# Validation helpers
# ----------------------------------------------------------------------------------------

def _number(name: str, value: Any, *, lo: float | None = None, lo_open: bool = False,
            hi: float | None = None, hi_open: bool = False, allow_inf: bool = False,
            unit: str = "") -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
        raise ConfigError(name, value, "must be a real number")
    v = float(value)
    u = f" {unit}" if unit else ""
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise ConfigError(name, value, "must be finite")
    parts = []
    if lo is not None:
        parts.append(f"{'>' if lo_open else '>='} {lo:g}")
    if hi is not None:
        parts.append(f"{'<' if hi_open else '<='} {hi:g}")
    bad = ((lo is not None and (v < lo or (lo_open and v == lo)))
           or (hi is not None and (v > hi or (hi_open and v == hi))))
    if bad:
        raise ConfigError(name, value, "must be " + " and ".join(parts) + u)
    return v


def _positive(name: str, value: Any, unit: str = "") -> float:
    return _number(name, value, lo=0.0, lo_open=True, unit=unit)


def _array(name: str, value: Any, min_len: int = 1) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(name, value, "must be a 1-D array of numbers") from None
    if a.ndim != 1:
        raise ConfigError(name, f"array of shape {a.shape}", "must be 1-D")
    if a.size < min_len:
        raise ConfigError(name, f"{a.size} values", f"needs at least {min_len} values")
    if not np.all(np.isfinite(a)):
        i = int(np.flatnonzero(~np.isfinite(a))[0])
        raise ConfigError(f"{name}[{i}]", float(a[i]), "must be finite")
    return a


def _same_length(na: str, a: np.ndarray, nb: str, b: np.ndarray) -> None:
    if a.size != b.size:
        raise ConfigError(f"len({nb})", b.size, f"must equal len({na}) = {a.size}")


def _theta(theta_star: Any) -> float:
    return _number("theta_star", theta_star, lo=0.0, lo_open=True, hi=math.pi / 2,
                   hi_open=True, unit="rad (0 < θ* < π/2)")


# ----------------------------------------------------------------------------------------
# Note 4: the idealized power phase
# ----------------------------------------------------------------------------------------

#: Order of the unknowns in :func:`power_phase_system`.
POWER_PHASE_UNKNOWNS = ("v", "v_s", "v_f", "v_b", "dl_dt")


@dataclass(frozen=True)
class PowerPhase:
    """The five velocities of the power phase (SI Note 4), in the units of ``c``.

    Sign convention of the SI: positive means left to right; a bulge travelling backwards
    has c < 0 and the cell then moves with v > 0.

    v: cell (tip O_tip) velocity in the lab frame; v_s: sliding velocity of the contact
    point O_contact; v_f: mean fluid velocity Q/(πr²) near the cell; v_b: velocity of the
    bulge's leading edge in the lab frame; dl_dt: velocity of O_tip relative to O_contact.
    ``r``/``r0`` are the bulge and end-section radii (Eq. 29) when given (length units).
    """
    theta_star: float
    c: float
    xi: float
    v: float
    v_s: float
    v_f: float
    v_b: float
    dl_dt: float
    r: float | None = None
    r0: float | None = None
    method: str = "closed-form"

    def normalized(self) -> dict[str, float]:
        """The five velocities divided by |c| (dimensionless)."""
        ac = abs(self.c)
        if ac == 0.0:
            raise ConfigError("c", self.c, "must be non-zero to normalize by |c|")
        return {k: getattr(self, k) / ac for k in POWER_PHASE_UNKNOWNS}

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in
                ("theta_star", "c", "xi", *POWER_PHASE_UNKNOWNS, "r", "r0", "method")}


def _xi(xi: Any) -> float:
    return _number("xi", xi, lo=0.0, allow_inf=True, unit="(dimensionless, ∞ allowed)")


def _xi_weights(xi: float) -> tuple[float, float]:
    """(ξ/(1+ξ), 1/(1+ξ)), exact at ξ = 0 and ξ = ∞ and without cancellation in between."""
    if math.isinf(xi):
        return 1.0, 0.0
    return xi / (1.0 + xi), 1.0 / (1.0 + xi)


def power_phase(theta_star: float, c: float, xi: float, *, r: float | None = None) -> PowerPhase:
    """Closed-form solution (39)–(43) of the power-phase relations (34)–(38).

    theta_star: strip angle θ* in the bulge, radians, 0 < θ* < π/2. c: velocity of the
    actuation pattern along the strips (any velocity unit; the SI's backward bulge has
    c < 0). xi: ξ = 2µ_wall ℓ_c/(α r), Eq. (33), ≥ 0, ``math.inf`` allowed (pure friction).
    r: bulge radius (length); optional since (39)–(43) depend on r and r₀ = r cosθ*
    (Eq. 29) only through their ratio. Returns velocities in the units of ``c``.
    """
    th = _theta(theta_star)
    c = _number("c", c, unit="(velocity)")
    xi = _xi(xi)
    if r is not None:
        r = _positive("r", r, unit="(length)")
    cs = math.cos(th)
    frac, inv = _xi_weights(xi)
    v_s = -inv * (1.0 - cs) * cs * c                       # (39)
    v_f = frac * (1.0 - cs) * cs * c                       # (40)
    v = -(1.0 + cs * inv) * (1.0 - cs) * c                 # (41)
    # (42) as (cosθ* + ξ)/(1 + ξ) = cosθ*/(1+ξ) + ξ/(1+ξ), finite at ξ = ∞.
    v_b = (cs * inv + frac) * cs * c
    dl_dt = -(1.0 - cs) * c                                # (43)
    return PowerPhase(th, c, xi, v, v_s, v_f, v_b, dl_dt,
                      r=r, r0=None if r is None else r * cs, method="closed-form")


def power_phase_system(theta_star: float, c: float, xi: float, *,
                       r: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The linear system A·u = b of Eqs. (34)–(38), unknowns u = (v, v_s, v_f, v_b, dl/dt).

    Rows are Eqs. (34), (35), (36), (37), (38) with their physical coefficients (r and
    r₀ = r cosθ*, Eq. 29, in length units), each row then divided by its largest
    coefficient: (34) has ξ beside 1, so unscaled it would cost ~log10(ξ) digits at
    ξ = 1e9. (34) is written as ξ/(1+ξ)·v_s + 1/(1+ξ)·v_f = 0 so that ξ = ∞ is admissible.
    """
    th = _theta(theta_star)
    c = _number("c", c, unit="(velocity)")
    xi = _xi(xi)
    r = _positive("r", r, unit="(length)")
    cs = math.cos(th)
    r0 = r * cs                                            # (29)
    frac, inv = _xi_weights(xi)
    two_pi, pi = 2.0 * math.pi, math.pi
    #              v           v_s   v_f      v_b                dl_dt
    A = np.array([
        [0.0,          frac,  inv,     0.0,               0.0],          # (34)
        [0.0,          -1.0,  0.0,     1.0,               0.0],          # (35)
        [1.0,          -1.0,  0.0,     0.0,               -1.0],         # (36)
        [0.0,          0.0,   0.0,     0.0,               two_pi * r0],  # (37)
        [-pi * r0**2,  0.0,   pi * r**2, -pi * (r**2 - r0**2), 0.0],     # (38)
    ])
    b = np.array([0.0, c * cs, 0.0, -two_pi * (r - r0) * c * cs, 0.0])
    scale = np.max(np.abs(A), axis=1)
    return A / scale[:, None], b / scale


def power_phase_numeric(theta_star: float, c: float, xi: float, *,
                        r: float = 1.0) -> PowerPhase:
    """Eqs. (34)–(38) solved as a 5×5 linear system (LU), independent of (39)–(43).

    Same arguments and units as :func:`power_phase`; ``r`` (length) sets r₀ = r cosθ*.
    """
    A, b = power_phase_system(theta_star, c, xi, r=r)
    u = np.linalg.solve(A, b)
    th = float(theta_star)
    return PowerPhase(th, float(c), float(xi), *map(float, u),
                      r=float(r), r0=float(r) * math.cos(th), method="linear-solve")


def power_phase_limit(theta_star: float, c: float, limit: str) -> PowerPhase:
    """The limits of Note 4, in the units of ``c``.

    ``limit="friction"``: ξ → ∞ (wall friction dominates, Eq. 44): v = −(1−cosθ*)c, v_s = 0,
    v_f = (1−cosθ*)cosθ* c. ``limit="hydraulic"``: ξ → 0 (hydraulic resistance dominates,
    Eq. 45): v = −(1−cos²θ*)c, v_s = −(1−cosθ*)cosθ* c, v_f = 0. The SI prints only v, v_s,
    v_f; v_b and dl/dt are the same limits of (42)–(43): v_b = cosθ* c (ξ→∞) or
    cos²θ* c (ξ→0), dl/dt = −(1−cosθ*)c in both.
    """
    th = _theta(theta_star)
    c = _number("c", c, unit="(velocity)")
    cs = math.cos(th)
    if limit == "friction":
        return PowerPhase(th, c, math.inf, v=-(1 - cs) * c, v_s=0.0, v_f=(1 - cs) * cs * c,
                          v_b=cs * c, dl_dt=-(1 - cs) * c, method="limit (44)")
    if limit == "hydraulic":
        return PowerPhase(th, c, 0.0, v=-(1 - cs * cs) * c, v_s=-(1 - cs) * cs * c, v_f=0.0,
                          v_b=cs * cs * c, dl_dt=-(1 - cs) * c, method="limit (45)")
    raise ConfigError("limit", limit, "must be 'friction' (ξ → ∞, Eq. 44) or 'hydraulic' "
                                      "(ξ → 0, Eq. 45)")


def friction_ratio(mu_wall: float, lc: float, zeta: float, r: float) -> float:
    """ξ = 2 µ_wall ℓ_c / (α r) with α = ζ r² (Eqs. 31, 33), dimensionless.

    Any coherent units, e.g. SI: µ_wall in Pa·s/m, ℓ_c and r in m, ζ in N·s/m⁵.
    ζ = 0 gives ξ = ∞.
    """
    mu = _number("mu_wall", mu_wall, lo=0.0, unit="(friction)")
    lc = _positive("lc", lc, unit="(length)")
    z = _number("zeta", zeta, lo=0.0, unit="(hydraulic resistance)")
    r = _positive("r", r, unit="(length)")
    if z == 0.0:
        return math.inf if mu > 0 else 0.0
    return 2.0 * mu * lc / (z * r**3)


def power_phase_curves(theta_stars: Sequence[float], xi: Sequence[float],
                       c: float = -1.0) -> dict[str, np.ndarray]:
    """Closed-form velocities on a grid: arrays of shape (len(theta_stars), len(xi)),
    in the units of ``c``, under keys of :data:`POWER_PHASE_UNKNOWNS` plus 'xi', 'theta_star'.
    """
    xs = _array("xi", xi)
    ths = _array("theta_stars", theta_stars)
    out = {k: np.empty((ths.size, xs.size)) for k in POWER_PHASE_UNKNOWNS}
    for i, th in enumerate(ths):
        for j, x in enumerate(xs):
            pp = power_phase(float(th), c, float(x))
            for k in POWER_PHASE_UNKNOWNS:
                out[k][i, j] = getattr(pp, k)
    out["xi"], out["theta_star"] = xs, ths
    return out


# ----------------------------------------------------------------------------------------
# Figures: matplotlib's object API on an Agg canvas, so nothing touches pyplot's global
# backend state (other modules of the package may have chosen one).
# ----------------------------------------------------------------------------------------

def _new_figure(ncols: int = 1, figsize=(6.0, 4.0)):
    # matplotlib and SciPy load in the functions that use them: `warp-metaboly --help`
    # imports this module (the theory command)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, ncols, squeeze=False)[0]
    return fig, list(axes)


def _is_path(target) -> bool:
    return isinstance(target, (str, os.PathLike))


def _save(fig, path) -> str:
    path = os.fspath(path)
    d = os.path.dirname(path)
    if d:
        os.makedirs(d, exist_ok=True)
    fig.savefig(path, dpi=120, format="png")
    return path


def plot_power_phase(target, theta_stars_deg: Sequence[float] = (20, 40, 60, 80),
                     xi: Sequence[float] | None = None, c: float = -1.0):
    """v/|c|, v_s/|c| and v_f/|c| against ξ (log axis) for several θ* (Movie S9 scenario).

    target: a PNG path (a three-panel figure is written; returns the path), a sequence of
    three matplotlib Axes (one quantity each), or one Axes (all three, told apart by line
    style); returns what it drew on. theta_stars_deg: θ* in degrees. xi: grid of ξ
    (default 1e-3…1e3). c: pattern velocity (only its sign matters after normalizing).
    Black dotted segments mark the limits (44) at large ξ and (45) at small ξ.
    """
    xs = np.logspace(-3, 3, 241) if xi is None else _array("xi", xi)
    if np.any(xs <= 0):
        raise ConfigError("xi", float(xs.min()), "must be > 0 on a log axis")
    c = _number("c", c)
    if c == 0.0:
        raise ConfigError("c", c, "must be non-zero (the figure shows velocities / |c|)")
    ths = np.radians(_array("theta_stars_deg", theta_stars_deg))
    for t in ths:
        _theta(float(t))
    curves = power_phase_curves(ths, xs, c)
    keys = ("v", "v_s", "v_f")
    names = {"v": "cell $v/|c|$", "v_s": "sliding $v_s/|c|$", "v_f": "fluid $v_f/|c|$"}
    if _is_path(target):
        fig, axes = _new_figure(3, figsize=(12.0, 3.8))
    elif isinstance(target, (list, tuple)):
        fig, axes = None, list(target)
        if len(axes) != 3:
            raise ConfigError("target", f"{len(axes)} axes", "needs 1 or 3 Axes, or a path")
    else:
        fig, axes = None, [target]
    colors = [f"C{i}" for i in range(len(ths))]
    styles = {"v": "-", "v_s": "--", "v_f": ":"}
    for k_i, k in enumerate(keys):
        ax = axes[k_i] if len(axes) == 3 else axes[0]
        for i, th in enumerate(ths):
            lab = (f"θ* = {np.degrees(th):g}°" if len(axes) == 3 or k_i == 0 else None)
            ax.semilogx(xs, curves[k][i] / abs(c), color=colors[i],
                        ls=styles[k] if len(axes) == 1 else "-", label=lab)
            lim_hi = getattr(power_phase_limit(th, c, "friction"), k) / abs(c)
            lim_lo = getattr(power_phase_limit(th, c, "hydraulic"), k) / abs(c)
            if len(axes) == 3:
                ax.plot([xs[-1] / 30, xs[-1]], [lim_hi] * 2, "k:", lw=1.4, zorder=3)
                ax.plot([xs[0], xs[0] * 30], [lim_lo] * 2, "k:", lw=1.4, zorder=3)
        ax.set_xlabel(r"$\xi = 2\mu_{wall}\ell_c/(\zeta r^3)$")
        if len(axes) == 3:
            ax.set_title(names[k])
            ax.axhline(0.0, color="0.8", lw=0.8)
    axes[0].set_ylabel("velocity / |c|" + ("" if c < 0 else "  (c > 0)"))
    axes[0].legend(fontsize=8)
    if len(axes) == 1:
        axes[0].set_title("power phase: — $v$, -- $v_s$, ··· $v_f$")
    if fig is not None:
        fig.suptitle(f"SI Note 4, idealized power phase (c {'<' if c < 0 else '>'} 0)")
        return _save(fig, target)
    return target


# ----------------------------------------------------------------------------------------
# Note 2: capillary hydraulics and wall friction
# ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class HydraulicResistance:
    """ζ of Eq. (21) in the resistance unit of ``units`` (N·s/m⁵ in SI).

    zeta_approx: 8η∫₀ᴸ r⁻⁴dx over the whole capillary (right side of Eq. 21).
    zeta_exact: the left side, the contact region [x_cell − ℓ_c/2, x_cell + ℓ_c/2] left out
    (None when no contact region was given). ``zeta`` is the exact one when available.
    length: L (length units); r_cell: radius at x_cell (length units) when given.
    """
    zeta_approx: float
    zeta_exact: float | None
    length: float
    eta: float
    x_cell: float | None = None
    lc: float | None = None
    r_cell: float | None = None
    units: str = "SI"

    @property
    def zeta(self) -> float:
        return self.zeta_approx if self.zeta_exact is None else self.zeta_exact

    @property
    def contact_fraction(self) -> float:
        """Share of the full-length integral that lies in the contact region (0 if none)."""
        return 0.0 if self.zeta_exact is None else 1.0 - self.zeta_exact / self.zeta_approx


def _segment_r4(h, ra, rb):
    # Exact ∫ r⁻⁴ over a segment of length h where r is linear from ra to rb; written as
    # h(ra²+ra·rb+rb²)/(3ra³rb³) rather than (ra⁻³−rb⁻³)/(3·slope), which cancels when ra≈rb.
    return h * (ra * ra + ra * rb + rb * rb) / (3.0 * ra**3 * rb**3)


def _cumulative_r4(x: np.ndarray, r: np.ndarray, xq: float) -> float:
    """∫_{x[0]}^{xq} r⁻⁴ dx for the piecewise-linear profile through (x, r)."""
    seg = _segment_r4(np.diff(x), r[:-1], r[1:])
    i = int(np.clip(np.searchsorted(x, xq, side="right") - 1, 0, x.size - 2))
    rq = float(np.interp(xq, x, r))
    return float(seg[:i].sum() + _segment_r4(xq - x[i], r[i], rq))


def _contact(x_cell, lc, x0, x1, unit):
    if (x_cell is None) != (lc is None):
        raise ConfigError("x_cell" if x_cell is None else "lc", None,
                          "x_cell and lc must be given together (or neither)")
    if x_cell is None:
        return None, None
    lc = _positive("lc", lc, unit=unit)
    x_cell = _number("x_cell", x_cell, lo=x0 + lc / 2, hi=x1 - lc / 2,
                     unit=f"{unit} (the contact region x_cell ± lc/2 must lie in the capillary)")
    return x_cell, lc


def hydraulic_resistance(x, r, *, eta: float | None = None, x_cell: float | None = None,
                         lc: float | None = None, units: str = "SI") -> HydraulicResistance:
    """ζ = 8η∫r⁻⁴dx (Eq. 21) for a capillary profile given as samples (x_i, r_i).

    x: positions along the axis, strictly increasing (length units; the capillary runs
    from x[0] to x[-1], L = x[-1] − x[0]); r: inner radius at x (length, > 0), e.g. from a
    micrograph (Supp. Fig. 2b) or :func:`taper_profile`. Between samples r is taken linear
    and r⁻⁴ integrated exactly, so a conical taper needs only its two end samples.
    eta: viscosity (default water, 1e-3 Pa·s). x_cell, lc: cell position and contact length
    (length units); given, ``zeta_exact`` leaves the contact out (Eq. 21, left side).
    """
    us = unit_system(units)
    L_u = us.labels["length"]
    x = _array("x", x, min_len=2)
    r = _array("r", r, min_len=2)
    _same_length("x", x, "r", r)
    if np.any(np.diff(x) <= 0):
        i = int(np.flatnonzero(np.diff(x) <= 0)[0])
        raise ConfigError(f"x[{i + 1}]", float(x[i + 1]),
                          f"must be > x[{i}] = {x[i]:g} {L_u} (x strictly increasing)")
    if np.any(r <= 0):
        i = int(np.flatnonzero(r <= 0)[0])
        raise ConfigError(f"r[{i}]", float(r[i]), f"must be > 0 {L_u} (capillary radius)")
    eta = _positive("eta", convert(_ETA_WATER, "viscosity", "SI", units) if eta is None
                    else eta, unit=us.labels["viscosity"])
    x_cell, lc = _contact(x_cell, lc, float(x[0]), float(x[-1]), L_u)
    total = float(_segment_r4(np.diff(x), r[:-1], r[1:]).sum())
    exact = r_cell = None
    if x_cell is not None:
        inside = (_cumulative_r4(x, r, x_cell + lc / 2) - _cumulative_r4(x, r, x_cell - lc / 2))
        exact = 8.0 * eta * (total - inside)
        r_cell = float(np.interp(x_cell, x, r))
    return HydraulicResistance(8.0 * eta * total, exact, float(x[-1] - x[0]), eta,
                               x_cell, lc, r_cell, units)


def hydraulic_resistance_fn(radius: Callable[[float], float], L: float, *, x0: float = 0.0,
                            eta: float | None = None, x_cell: float | None = None,
                            lc: float | None = None, units: str = "SI",
                            rtol: float = 1e-11) -> HydraulicResistance:
    """ζ of Eq. (21) for a profile r(x) given as a function on [x0, x0 + L] (length units).

    The integral is adaptive Gauss–Kronrod (scipy.integrate.quad) to relative ``rtol``,
    split at the contact edges. Raises if r(x) ≤ 0 at any point it is evaluated.
    Other arguments as in :func:`hydraulic_resistance`.
    """
    from scipy.integrate import quad      # not at the top: `--help` imports this module

    us = unit_system(units)
    L_u = us.labels["length"]
    if not callable(radius):
        raise ConfigError("radius", radius, "must be a callable r(x) returning a length")
    L = _positive("L", L, unit=L_u)
    x0 = _number("x0", x0, unit=L_u)
    eta = _positive("eta", convert(_ETA_WATER, "viscosity", "SI", units) if eta is None
                    else eta, unit=us.labels["viscosity"])
    x_cell, lc = _contact(x_cell, lc, x0, x0 + L, L_u)

    def r_checked(xv: float) -> float:
        rv = float(radius(xv))
        if not rv > 0 or not math.isfinite(rv):
            raise ConfigError(f"radius({xv:g})", rv, f"must be a finite length > 0 {L_u}")
        return rv

    # Screen the profile on a grid first, so a bad profile fails before quad's warnings.
    for xv in np.linspace(x0, x0 + L, 257):
        r_checked(float(xv))

    def integral(a: float, b: float) -> float:
        if b <= a:
            return 0.0
        val, _ = quad(lambda t: r_checked(t) ** -4, a, b, epsabs=0.0, epsrel=rtol, limit=500)
        return val

    if x_cell is None:
        total = integral(x0, x0 + L)
        return HydraulicResistance(8 * eta * total, None, L, eta, None, None, None, units)
    a, b = x_cell - lc / 2, x_cell + lc / 2
    before, inside, after = integral(x0, a), integral(a, b), integral(b, x0 + L)
    return HydraulicResistance(8 * eta * (before + inside + after), 8 * eta * (before + after),
                               L, eta, x_cell, lc, r_checked(x_cell), units)


def taper_profile(r0: float, r1: float, L: float, n: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Samples (x, r) of a conical capillary, r linear from r0 at x = 0 to r1 at x = L
    (length units, r0, r1 > 0). ``n`` ≥ 2 samples; 2 is already exact for
    :func:`hydraulic_resistance`."""
    r0 = _positive("r0", r0)
    r1 = _positive("r1", r1)
    L = _positive("L", L)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
        raise ConfigError("n", n, "must be an integer >= 2")
    x = np.linspace(0.0, L, int(n))
    return x, r0 + (r1 - r0) * x / L


def taper_resistance(r0: float, r1: float, L: float, *, eta: float | None = None,
                     units: str = "SI") -> float:
    """Closed form of the right side of Eq. (21) for a cone: 8ηL(r0²+r0r1+r1²)/(3r0³r1³).

    r0, r1: end radii, L: length (length units); eta as in :func:`hydraulic_resistance`.
    Returns ζ in the resistance unit (N·s/m⁵ in SI).
    """
    us = unit_system(units)
    r0 = _positive("r0", r0, unit=us.labels["length"])
    r1 = _positive("r1", r1, unit=us.labels["length"])
    L = _positive("L", L, unit=us.labels["length"])
    eta = _positive("eta", convert(_ETA_WATER, "viscosity", "SI", units) if eta is None
                    else eta, unit=us.labels["viscosity"])
    return 8.0 * eta * _segment_r4(L, r0, r1)


@dataclass(frozen=True)
class FrictionFit:
    """µ_wall fitted from (p_in, v_cell) at one confinement, Eqs. (22)–(23).

    slope: p_in/v_cell = 2ℓ_cµ_wall/r + r²ζ (friction units, Pa·s/m in SI) and its standard
    error slope_se; mu_wall, mu_wall_se: Eq. (23) and its standard error (friction units).
    intercept: fitted p_in at v_cell = 0 (pressure units), 0 when fitted through the origin
    as Eq. (22) says; intercept_se likewise. r, lc (length), zeta (resistance), the data
    (pressure, velocity units), regress ("v_on_p" or "p_on_v") and the residual dof.
    """
    mu_wall: float
    mu_wall_se: float
    slope: float
    slope_se: float
    intercept: float
    intercept_se: float
    r: float
    lc: float
    zeta: float
    p_in: tuple[float, ...]
    v_cell: tuple[float, ...]
    regress: str
    dof: int
    errors: str = "absolute"
    units: str = "SI"

    @property
    def hydraulic_slope(self) -> float:
        """r²ζ, the part of the slope due to the water column (friction units)."""
        return self.r**2 * self.zeta

    @property
    def friction_slope(self) -> float:
        """2ℓ_cµ_wall/r, the part of the slope due to the wall (friction units)."""
        return 2.0 * self.lc * self.mu_wall / self.r


def fit_wall_friction(p_in, v_cell, *, r: float, lc: float, zeta: float | None = None,
                      zeta_se: float = 0.0, regress: str = "v_on_p",
                      fit_intercept: bool = False, errors: str = "absolute",
                      units: str = "SI") -> FrictionFit:
    """Fit µ_wall from inlet pressures and cell velocities at one confinement (Note 2).

    p_in: inlet pressures (Pa in SI); v_cell: cell velocities (m/s in SI), same length.
    r: capillary radius at the cell, lc: contact length ℓ_c (length units). zeta: ζ
    (default the SI's 5e16 N·s/m⁵); zeta_se: its standard error, propagated into
    mu_wall_se (ζ's own error dominates when r²ζ ≫ 2ℓ_cµ/r, as at mild confinement).

    Eq. (22) says p_in = k·v_cell with k = 2ℓ_cµ_wall/r + r²ζ; k is fitted by least squares
    and µ_wall = (r/2ℓ_c)(k − r²ζ) (Eq. 23). ``regress="v_on_p"`` (default) regresses v on
    p (v = p/k), which is right when the applied pressure is the controlled, accurate
    variable and the velocity is the noisy measurement; "p_on_v" regresses p on v.
    The model has no intercept; ``fit_intercept=True`` adds one (a non-zero value flags a
    pressure offset or a static threshold). ``errors="absolute"`` assumes the response's
    noise has the same size at every point (ordinary least squares); ``"relative"`` that it
    is proportional to the response (weights 1/x², x the regressor; without intercept this
    is the mean of the ratios v/p). The wrong choice biases the standard error, not the
    slope. Standard errors are the least-squares ones (residual variance over
    n − #parameters), mapped to k and p₀ by the delta method.
    """
    us = unit_system(units)
    p = _array("p_in", p_in, min_len=2)
    v = _array("v_cell", v_cell, min_len=2)
    _same_length("p_in", p, "v_cell", v)
    r = _positive("r", r, unit=us.labels["length"])
    lc = _positive("lc", lc, unit=us.labels["length"])
    zeta = _number("zeta", _default("zeta", zeta, units), lo=0.0,
                   unit=us.labels["resistance"])
    zeta_se = _number("zeta_se", zeta_se, lo=0.0, unit=us.labels["resistance"])
    if regress not in ("v_on_p", "p_on_v"):
        raise ConfigError("regress", regress, "must be 'v_on_p' or 'p_on_v'")
    npar = 2 if fit_intercept else 1
    if p.size < npar + 1:
        raise ConfigError("len(p_in)", p.size,
                          f"must be >= {npar + 1} to estimate a standard error")
    xv, yv = (p, v) if regress == "v_on_p" else (v, p)
    if np.all(xv == 0):
        raise ConfigError("p_in" if regress == "v_on_p" else "v_cell", "all zero",
                          "needs at least one non-zero value to fit a slope")
    if errors not in ("absolute", "relative"):
        raise ConfigError("errors", errors, "must be 'absolute' or 'relative'")
    X = np.column_stack([xv, np.ones_like(xv)]) if fit_intercept else xv[:, None]
    if errors == "relative":
        if np.any(xv == 0):
            raise ConfigError("p_in" if regress == "v_on_p" else "v_cell", "a zero value",
                              "must be non-zero for errors='relative'")
        X, yv = X / xv[:, None], yv / xv
    beta, *_ = np.linalg.lstsq(X, yv, rcond=None)
    resid = yv - X @ beta
    dof = p.size - npar
    s2 = float(resid @ resid) / dof
    cov = s2 * np.linalg.inv(X.T @ X)
    m = float(beta[0])
    q = float(beta[1]) if fit_intercept else 0.0
    if m == 0.0:
        raise ConfigError("v_cell", "fitted slope 0", "data show no dependence on p_in")
    # Map the regression's (m, q) to Eq. (22)'s (k, p0): k = dp/dv, p0 = p at v = 0.
    if regress == "p_on_v":
        k, p0 = m, q
        J = np.eye(npar)
    else:
        k, p0 = 1.0 / m, -q / m
        J = np.array([[-1.0 / m**2, 0.0], [q / m**2, -1.0 / m]])[:npar, :npar]
    cov_k = J @ cov @ J.T
    k_se = math.sqrt(cov_k[0, 0])
    p0_se = math.sqrt(cov_k[1, 1]) if fit_intercept else 0.0
    mu = r / (2.0 * lc) * (k - r * r * zeta)               # (23)
    mu_se = r / (2.0 * lc) * math.hypot(k_se, r * r * zeta_se)
    return FrictionFit(mu, mu_se, k, k_se, p0, p0_se, r, lc, zeta,
                       tuple(map(float, p)), tuple(map(float, v)), regress, dof, errors, units)


def plot_friction_fit(target, fits: FrictionFit | Sequence[FrictionFit],
                      labels: Sequence[str] | None = None):
    """Cell velocity against inlet pressure with the fitted lines (like Supp. Fig. 2c).

    target: PNG path (returns it) or a matplotlib Axes (returns it). fits: one or more
    :class:`FrictionFit` (one per confinement). Pressures are shown in Pa and velocities in
    µm/s whatever the fits' units; dashed lines are the hydraulic part alone (µ_wall = 0).
    """
    fits = [fits] if isinstance(fits, FrictionFit) else list(fits)
    if not fits:
        raise ConfigError("fits", fits, "needs at least one FrictionFit")
    if labels is not None and len(labels) != len(fits):
        raise ConfigError("len(labels)", len(labels), f"must equal len(fits) = {len(fits)}")
    if _is_path(target):
        fig, (ax,) = _new_figure(1, figsize=(5.5, 4.2))
    else:
        fig, ax = None, target
    for i, f in enumerate(fits):
        p = convert(np.asarray(f.p_in), "pressure", f.units, "SI")
        v = convert(np.asarray(f.v_cell), "velocity", f.units, "um-s-nN")
        k = convert(f.slope, "friction", f.units, "SI")
        p0 = convert(f.intercept, "pressure", f.units, "SI")
        kh = convert(f.hydraulic_slope, "friction", f.units, "SI")
        mu = convert(f.mu_wall, "friction", f.units, "SI")
        mu_se = convert(f.mu_wall_se, "friction", f.units, "SI")
        r_um = convert(f.r, "length", f.units, "um-s-nN")
        lc_um = convert(f.lc, "length", f.units, "um-s-nN")
        lab = labels[i] if labels is not None else f"r = {r_um:.3g} µm, ℓc = {lc_um:.3g} µm"
        col = f"C{i}"
        ax.plot(p, v, "o", color=col, ms=4, alpha=0.8)
        pp = np.linspace(0.0, 1.05 * max(p.max(), 0.0), 50)
        ax.plot(pp, np.clip(pp - p0, 0, None) / k * 1e6, "-", color=col,
                label=f"{lab}: µ_wall = {mu:.3g} ± {mu_se:.2g} Pa·s/m")
        ax.plot(pp, pp / kh * 1e6, "--", color=col, lw=0.8, alpha=0.6)
    ax.set_xlabel("inlet pressure $p_{in}$ (Pa)")
    ax.set_ylabel(r"cell velocity $v_{cell}$ (µm/s)")
    ax.set_title("SI Note 2: $p_{in} = (2\\ell_c\\mu_{wall}/r + r^2\\zeta)\\,v_{cell}$"
                 "\n(dashed: $\\mu_{wall}=0$)", fontsize=9)
    ax.legend(fontsize=7)
    ax.set_xlim(left=0)
    ax.set_ylim(bottom=0)
    if fig is not None:
        return _save(fig, target)
    return ax


# ----------------------------------------------------------------------------------------
# Note 3: flagellar feasibility
# ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class FlagellarForce:
    """F_p = 6πηa·v_free·χ(e) (Eq. 24) in force units (N in SI, nN in um-s-nN).

    e: eccentricity (b/a ratio form), chi: χ(e) of Eq. (25), drag: 6πηaχ (force per
    velocity, N·s/m in SI), and the inputs (viscosity, length, velocity units).
    """
    F_p: float
    chi: float
    e: float
    drag: float
    eta: float
    a: float
    b: float
    v_free: float
    units: str = "SI"


@dataclass(frozen=True)
class ConfinedFlagellar:
    """Velocity of a flagellum-driven cell in a capillary, Eq. (28).

    v_cell = F_p / (π(ζr⁴ + 2rℓ_cµ_wall)) (velocity units); fluid_coefficient πζr⁴ and
    wall_coefficient 2πrℓ_cµ_wall (force per velocity) are the two resistances of Eqs.
    (26)–(27); the inputs in their units.
    """
    v_cell: float
    F_p: float
    fluid_coefficient: float
    wall_coefficient: float
    r: float
    lc: float
    mu_wall: float
    zeta: float
    units: str = "SI"

    @property
    def F_fluid(self) -> float:
        """Eq. (26) at v_cell (force units, negative: resists)."""
        return -self.fluid_coefficient * self.v_cell

    @property
    def F_wall(self) -> float:
        """Eq. (27) at v_cell (force units, negative: resists)."""
        return -self.wall_coefficient * self.v_cell

    @property
    def wall_share(self) -> float:
        """Fraction of the total resistance due to wall friction (dimensionless)."""
        return self.wall_coefficient / (self.fluid_coefficient + self.wall_coefficient)


def eccentricity(a: float, b: float) -> float:
    """e = [1 − (b/a)²]^½ of a prolate spheroid, semi-axes a ≥ b > 0 (any length unit)."""
    a = _positive("a", a, unit="(length)")
    b = _number("b", b, lo=0.0, lo_open=True, hi=a, unit=f"(length; prolate needs b <= a = {a:g})")
    return math.sqrt(1.0 - (b / a) ** 2)


def spheroid_drag_factor(e: float) -> float:
    """χ(e) = 8e³ / (3[(1+e²)ln((1+e)/(1−e)) − 2e]), Eq. (25); dimensionless, 0 ≤ e < 1.

    χ → 1 as e → 0 (sphere: Stokes drag 6πηa) and χ → 0 as e → 1 (needle). Near e = 0 the
    bracket cancels to O(e³), so for e < 0.1 its series is used instead: with
    ln((1+e)/(1−e)) = 2Σ_{k≥1} e^{2k−1}/(2k−1) the bracket is 2Σ_{k≥1} c_k e^{2k+1},
    c_k = 4k/(4k²−1), hence χ = 4 / (3Σ_k c_k e^{2k−2}) = 1/(1 + 0.4e² + …).
    """
    e = _number("e", e, lo=0.0, hi=1.0, hi_open=True, unit="(eccentricity, 0 <= e < 1)")
    if e < 0.1:
        ssum = sum(4 * k / (4 * k * k - 1) * e ** (2 * k - 2) for k in range(1, 16))
        return 4.0 / (3.0 * ssum)
    return 8 * e**3 / (3 * ((1 + e * e) * math.log((1 + e) / (1 - e)) - 2 * e))


def flagellar_force(*, eta: float | None = None, a: float | None = None,
                    b: float | None = None, v_free: float | None = None,
                    units: str = "SI") -> FlagellarForce:
    """Flagellar propulsive force from free swimming, Eqs. (24)–(25).

    eta: viscosity (default 1e-3 Pa·s), a, b: spheroid semi-axes (default 25 µm, 4.5 µm),
    v_free: free-swimming speed (default 68 µm/s), all in the units of ``units``; the
    defaults are Note 3's. Returns F_p in force units: ≈ 1.088e-11 N = 10.88 pN with the
    defaults, as printed (10.9 pN).
    """
    us = unit_system(units)
    eta = _positive("eta", _default("eta", eta, units), unit=us.labels["viscosity"])
    a = _positive("a", _default("a", a, units), unit=us.labels["length"])
    b = _positive("b", _default("b", b, units), unit=us.labels["length"])
    v_free = _number("v_free", _default("v_free", v_free, units), lo=0.0,
                     unit=us.labels["velocity"])
    e = eccentricity(a, b)
    chi = spheroid_drag_factor(e)
    drag = 6 * math.pi * eta * a * chi
    return FlagellarForce(drag * v_free, chi, e, drag, eta, a, b, v_free, units)


def confined_flagellar_velocity(r: float, lc: float, mu_wall: float, *,
                                F_p: float | None = None, zeta: float | None = None,
                                units: str = "SI") -> ConfinedFlagellar:
    """Velocity a flagellum could give a cell plugging a capillary, Eq. (28).

    r: capillary (= cell) radius, lc: contact length (length units); mu_wall: wall friction
    (Pa·s/m in SI); F_p: propulsive force (force units; default :func:`flagellar_force`
    with Note 3's inputs); zeta: ζ (default 5e16 N·s/m⁵). Returns v_cell in velocity units.

    With Note 3's cases this gives 0.165 µm/s (r = 4.5 µm, ℓ_c = 10 µm, µ = 0.5e4 Pa·s/m;
    the SI prints "~0.15 µm/s", which its inputs do not give: 0.165 rounds to 0.17, the
    ~10 % gap being within the SI's order-of-magnitude "~") and 0.0476 µm/s (r = 4 µm,
    ℓ_c = 30 µm, µ = 2.5e5 Pa·s/m; printed "~0.05 µm/s", consistent).
    """
    us = unit_system(units)
    r = _positive("r", r, unit=us.labels["length"])
    lc = _number("lc", lc, lo=0.0, unit=us.labels["length"])
    mu = _number("mu_wall", mu_wall, lo=0.0, unit=us.labels["friction"])
    zeta = _number("zeta", _default("zeta", zeta, units), lo=0.0, unit=us.labels["resistance"])
    F = flagellar_force(units=units).F_p if F_p is None else \
        _number("F_p", F_p, lo=0.0, unit=us.labels["force"])
    fluid = math.pi * zeta * r**4                          # (26)
    wall = 2 * math.pi * r * lc * mu                       # (27)
    if fluid + wall == 0.0:
        raise ConfigError("zeta, mu_wall", (zeta, mu), "at least one resistance must be > 0")
    return ConfinedFlagellar(F / (fluid + wall), F, fluid, wall, r, lc, mu, zeta, units)


# ----------------------------------------------------------------------------------------
# Note 1: strip sliding from a digitized strip
# ----------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class StripSliding:
    """Shear γ(s) = ∫₀ˢκ (Eq. 14, γ(0) = 0) and sliding w·γ(s) (Eq. 15) along a strip.

    s: arc length from the anterior end (length units), kappa: signed curvature κ(s)
    (1/length; > 0 when the strip turns counter-clockwise in a y-up frame), gamma: γ(s)
    (dimensionless), sliding: w·γ(s) (length), x, y: the fitted curve at s (length),
    length: total arc length, width: w, rms_residual: RMS distance of the input points
    from the fitted curve at their parameters (length; ~0 when interpolating).
    """
    s: np.ndarray
    kappa: np.ndarray
    gamma: np.ndarray
    sliding: np.ndarray
    x: np.ndarray
    y: np.ndarray
    length: float
    width: float
    rms_residual: float
    smoothing: float
    degree: int
    units: str = "SI"


_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)


def _arc_length(spl, u: np.ndarray) -> np.ndarray:
    """Cumulative arc length of the parametric spline at the increasing parameters ``u``."""
    a, b = u[:-1], u[1:]
    mid, half = 0.5 * (a + b), 0.5 * (b - a)
    ug = (mid[:, None] + half[:, None] * _GL_X[None, :]).ravel()
    d = np.asarray(spl(ug, 1)).reshape(-1, 2)
    speed = np.hypot(d[:, 0], d[:, 1]).reshape(-1, _GL_X.size)
    return np.concatenate([[0.0], np.cumsum((speed * _GL_W).sum(axis=1) * half)])


def strip_sliding(x, y, *, width: float | None = None, smoothing: float = 0.0,
                  degree: int = 5, n_out: int = 501, scale: float = 1.0,
                  y_down: bool = False, reparam_iters: int = 2,
                  units: str = "SI") -> StripSliding:
    """Fit a spline to a digitized pellicle strip; return κ(s), γ(s) and w·γ(s) (Eqs. 14–15).

    x, y: polyline coordinates, anterior end first (where strips converge and γ = 0); in
    length units times ``scale`` (e.g. pixels with ``scale`` = pixel size in m).
    ``y_down=True`` for image coordinates (y grows downwards), which flips the sign of κ.
    width: strip width w (length units; default 0.7 µm, [D3] of docs/model.md).
    smoothing: 0 interpolates the points; > 0 is FITPACK's bound on the sum of squared
    residual distances (length², after ``scale``): about 2nσ² for n points with noise σ in
    each coordinate (smaller leaves noise in κ, larger flattens the strip). degree: spline
    degree (5 by default so that κ, a second derivative, is C² rather than piecewise linear).
    n_out: number of output samples, equally spaced in the spline parameter (≈ arc length).

    Method. The spline is parametrized by chord length, then re-parametrized
    ``reparam_iters`` times by its own arc length at the data points: for unevenly spaced
    points a chord-length parameter is not a smooth function of arc length, and that ripple
    shows up in κ; two passes remove it (1e-10 instead of 1e-7 in γ on test curves).
    γ(s) is then the turning angle of the spline's tangent from s = 0, which is the exact
    integral of the spline's own κ (no quadrature error); arc length is 8-point
    Gauss–Legendre per output interval.
    """
    from scipy.interpolate import make_interp_spline, make_splprep   # as quad above

    us = unit_system(units)
    L_u = us.labels["length"]
    xa = _array("x", x, min_len=2)
    ya = _array("y", y, min_len=2)
    _same_length("x", xa, "y", ya)
    scale = _positive("scale", scale, unit=f"{L_u} per input unit")
    width = _positive("width", convert(_STRIP_WIDTH, "length", "SI", units) if width is None
                      else width, unit=L_u)
    smoothing = _number("smoothing", smoothing, lo=0.0, unit=f"{L_u}²")
    if degree not in (3, 4, 5):
        raise ConfigError("degree", degree, "must be 3, 4 or 5 (κ needs 2 derivatives)")
    for nm, val, lo in (("n_out", n_out, 2), ("reparam_iters", reparam_iters, 0)):
        if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
            raise ConfigError(nm, val, f"must be an integer >= {lo}")
    P = np.column_stack([xa, ya]) * scale
    if y_down:
        P[:, 1] = -P[:, 1]
    # Digitizers repeat a point when a click is doubled; a zero chord would be a zero knot gap.
    keep = np.concatenate([[True], np.hypot(*np.diff(P, axis=0).T) > 0])
    P = P[keep]
    if P.shape[0] < degree + 1:
        raise ConfigError("len(x)", P.shape[0],
                          f"needs at least degree + 1 = {degree + 1} distinct points")
    u = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(P, axis=0).T))])

    def fit(u):
        if smoothing == 0.0:
            return make_interp_spline(u, P, k=degree)
        spl, _ = make_splprep(P.T, u=u, s=smoothing, k=degree)

        class _T:           # make_splprep's BSpline returns (2, n); transpose to (n, 2)
            def __call__(self, t, nu=0):
                return np.asarray(spl(t, nu)).T
        return _T()

    for it in range(reparam_iters + 1):
        spl = fit(u)
        if it < reparam_iters:
            u_new = _arc_length(spl, u)
            if not np.all(np.diff(u_new) > 0):
                break
            u = u_new
    uu = np.linspace(u[0], u[-1], int(n_out))
    s = _arc_length(spl, uu)
    d1 = np.asarray(spl(uu, 1)).reshape(-1, 2)
    d2 = np.asarray(spl(uu, 2)).reshape(-1, 2)
    xy = np.asarray(spl(uu)).reshape(-1, 2)
    speed = np.hypot(d1[:, 0], d1[:, 1])
    if np.any(speed == 0):
        raise ConfigError("x, y", "polyline", "fitted curve has a cusp (zero tangent); "
                          "reduce smoothing or clean the polyline")
    kappa = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / speed**3
    angle = np.unwrap(np.arctan2(d1[:, 1], d1[:, 0]))
    gamma = angle - angle[0]                               # (14) with γ(0) = 0
    fitted = np.asarray(spl(u)).reshape(-1, 2)
    rms = float(np.sqrt(np.mean(np.sum((fitted - P) ** 2, axis=1))))
    return StripSliding(s, kappa, gamma, width * gamma, xy[:, 0], xy[:, 1], float(s[-1]),
                        width, rms, smoothing, degree, units)


def plot_strip(target, result: StripSliding, points=None):
    """The fitted strip (and optional input ``points`` (n, 2), same units) beside κ(s),
    γ(s) and w·γ(s), lengths drawn in µm whatever ``result.units``. target: PNG path
    (returns it) or a pair of Axes (returns them)."""
    if _is_path(target):
        fig, axes = _new_figure(2, figsize=(10.0, 4.0))
    else:
        fig, axes = None, list(target)
    # lengths drawn in µm whatever the result's units: metres would need a 1e-5 offset
    um = convert(1.0, "length", result.units, "um-s-nN")
    ax0, ax1 = axes
    if points is not None:
        pts = np.asarray(points, dtype=float) * um
        ax0.plot(pts[:, 0], pts[:, 1], ".", ms=2, color="0.5", label="input")
    ax0.plot(result.x * um, result.y * um, "-", color="C0", label="spline")
    ax0.plot(result.x[:1] * um, result.y[:1] * um, "o", color="C3", label="anterior (s = 0)")
    ax0.set_aspect("equal")
    ax0.set_xlabel("x (µm)")
    ax0.set_ylabel("y (µm)")
    ax0.legend(fontsize=8)
    ax1.plot(result.s * um, result.gamma, color="C0", label="γ(s) = ∫κ ds")
    ax1.plot(result.s * um, result.kappa * result.length, color="C1", lw=0.8,
             label="κ(s)·L")
    ax1.set_xlabel("s (µm)")
    ax1.set_ylabel("γ(s), κ(s)·L (dimensionless)")
    ax1.legend(fontsize=8, loc="upper left")
    ax2 = ax1.twinx()
    ax2.plot(result.s * um, result.sliding * um, "--", color="C2")
    ax2.set_ylabel("sliding w·γ (µm), dashed")
    for ax in (ax0, ax1, ax2):
        ax.ticklabel_format(useOffset=False)
    if fig is not None:
        fig.suptitle("SI Note 1: strip curvature, shear and sliding")
        return _save(fig, target)
    return axes
