"""Typed parameters of a cell and of the numerics, with SI defaults and validation.

Units are the kernels' µm, s, nN throughout (see ``docs/model.md``); ``warp_metaboly.units``
converts other units on the way in. Every check raises :class:`ConfigError` naming the field,
the value and the allowed range, before any compute.
"""
from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field, fields
from typing import Any, Mapping

import numpy as np

from . import contact as contact_rule
from .errors import ConfigError, check_int, check_number
from .pattern import load_pattern
from .rest_shape import enveloped_axes, rest_volume_estimate
# WallProfile is re-exported: params.WallProfile is a public path
from .wall_profile import MAX_WALL_SLOPE, WallProfile, wall_profile_from_dict


MAX_PATTERN_SIZE = 4096     # rows (times) and columns (σ) of a user pattern, each


def _check_pattern(name: str, path: Any, shear: float) -> None:
    """A ``kind = "table"`` pattern: a readable .npy/.npz of shape (n_t ≥ 4, n_s ≥ 4), finite,
    with |shear·P| ≤ 10 (the range of Activation.shear)."""
    if not isinstance(path, str) or not path:
        raise ConfigError(name, path, "kind 'table' needs the path of a pattern file (.npy, "
                          "or .npz with an array 'pattern'; activation.write_pattern)")
    if not os.path.isfile(path):
        raise ConfigError(name, path, "must be an existing .npy/.npz file")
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


ACTIVATION_KINDS = ("euglena", "peranema", "distigma", "table", "none")

#: [D7] Widest travelling bulge, in wavelengths, that the 4-image sum represents smoothly.
MAX_WIDTH_PER_WAVELENGTH = 1.0 / 3.0

#: Longest plug, in resting cell lengths 2a, into which a capillary may squeeze the cell's
#: resting volume (``Cell.min_confinement``).
MAX_PLUG_LENGTH = 2.0

#: Cell.contact: "auto" (k_contact chosen, warp_metaboly.contact) or "fixed" (as given)
CONTACT_MODES = ("auto", "fixed")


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
        check_number(f"{prefix}.shear", self.shear, 0.0, 10.0)
        check_number(f"{prefix}.period", self.period, 1e-3, 1e5)
        check_number(f"{prefix}.width", self.width, 0.01, 1.0)
        check_number(f"{prefix}.wavelength", self.wavelength, 1.0, 10.0)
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
        check_number(f"{prefix}.phase", self.phase, 0.0, 1.0)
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
    - *The contact* [D8]: ``contact = "auto"`` (the default, when ``k_contact`` is not given)
      sets ``k_contact`` to :func:`warp_metaboly.contact.auto_stiffness` — the stiffness
      that keeps the penetration within 2 % at the cell's narrowest confinement, for its
      ``delta`` — when the cell is made (``dataclasses.replace`` of an auto cell chooses
      again: give ``contact = "fixed"`` with a new ``k_contact``); ``contact = "fixed"`` (or a
      ``k_contact`` given without ``contact``) uses ``k_contact`` as given (without one:
      ``contact.K0`` = 1 nN/µm). ``contact`` is ``"auto"`` or ``"fixed"``.
    """
    Y: float = 400.0            # nN/µm, stretching modulus
    D: float = 5.0              # nN·µm, bending modulus [D1: H = κ1 + κ2]
    K: float = 10.0             # nN/µm⁵, volume penalty (volume within 0.1–1 % at d_cap/d_cell = 0.875)
    k_contact: float | None = None  # nN/µm, contact stiffness k; none: chosen (contact "auto")
    delta: float = 0.1          # µm, contact thickness δ
    contact: str | None = None  # "auto" (contact.auto_stiffness) | "fixed"; none: "fixed" iff k_contact given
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

    def __post_init__(self):
        # the contact is resolved here, so that every reader of k_contact (the kernels'
        # parameters, the NumPy reference, the store's record) sees the number used
        mode = self.contact
        if mode is None:
            mode = "auto" if self.k_contact is None else "fixed"
            object.__setattr__(self, "contact", mode)
        if mode == "auto":
            try:
                k = contact_rule.auto_stiffness(self)
            except Exception:   # noqa: BLE001 — any bad geometry or δ: validate() names the field
                k = None
            object.__setattr__(self, "k_contact",
                               k if k is not None and math.isfinite(k) else None)
        elif mode == "fixed" and self.k_contact is None:
            object.__setattr__(self, "k_contact", contact_rule.K0)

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
        return enveloped_axes(self.a, self.b, self.rest_shear, self.rest_shear_envelope,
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
        check_number(f"{prefix}.Y", self.Y, 0.0, None, lo_open=True)
        check_number(f"{prefix}.D", self.D, 0.0, None, lo_open=True)
        check_number(f"{prefix}.K", self.K, 0.0, None, lo_open=True)
        if self.contact not in CONTACT_MODES:
            raise ConfigError(f"{prefix}.contact", self.contact,
                              f"must be one of {CONTACT_MODES} (\"auto\": k_contact chosen for "
                              f"a penetration within 2 %; \"fixed\": k_contact as given)")
        if self.contact == "fixed" or self.k_contact is not None:
            check_number(f"{prefix}.k_contact", self.k_contact, 0.0, None, lo_open=True)
        check_number(f"{prefix}.delta", self.delta, 0.0, None, lo_open=True)
        check_number(f"{prefix}.mu_bar", self.mu_bar, 0.0, None)
        check_number(f"{prefix}.zeta", self.zeta, 0.0, None)
        check_number(f"{prefix}.tau_stall", self.tau_stall, 0.0, None, lo_open=True)
        check_number(f"{prefix}.v_max", self.v_max, 0.0, None, lo_open=True)
        check_number(f"{prefix}.strip_width", self.strip_width, 0.0, None, lo_open=True)
        if self.motor_v_eps is not None:
            check_number(f"{prefix}.motor_v_eps", self.motor_v_eps, 0.0, self.v_max, lo_open=True)
        check_number(f"{prefix}.gauge_drag", self.gauge_drag, 0.0, None, lo_open=True)
        check_number(f"{prefix}.gauge_drag_free", self.gauge_drag_free, 0.0, None, lo_open=True)
        check_number(f"{prefix}.a", self.a, 0.0, None, lo_open=True)
        check_number(f"{prefix}.b", self.b, 0.0, self.a, lo_open=True)
        check_number(f"{prefix}.rest_shear", self.rest_shear, 0.0, 3.0)
        check_number(f"{prefix}.rest_shear_envelope", self.rest_shear_envelope, 0.0, 8.0)
        check_number(f"{prefix}.shape_exponent", self.shape_exponent, 1.5, 4.0)
        check_number(f"{prefix}.taper", self.taper, -MAX_WALL_SLOPE, MAX_WALL_SLOPE)
        if self.wall_profile is not None:
            self._validate_profile(prefix)
        if self.confinement is not None:
            check_number(f"{prefix}.confinement", self.confinement, 0.3, 10.0)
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
        if self.k_contact is None:      # auto, and the checks above found nothing wrong
            raise ConfigError(f"{prefix}.k_contact", self.k_contact,
                              "could not be chosen (contact = \"auto\"): give a number > 0 "
                              "with contact = \"fixed\"")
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


SOLVERS = ("newton", "lbfgs")
#: the L-BFGS variant's iteration cap where a benchmark runs it beside Newton (bench scale,
#: bench work-precision): its iterations are cheap (no Hessian) and many more than Newton's
LBFGS_MAX_ITER = 300
PRECISIONS = ("f64", "f32")
#: Numerics.error_estimate: "embedded" (a coarser twin solve, warp_metaboly.error_estimate) or "none"
ERROR_ESTIMATES = ("embedded", "none")
TIME_SCHEMES = ("euler", "bdf2")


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

    - ``cycles`` is a number or ``"auto"`` (then ``max_cycles``, an integer in [2, 10000],
      is the most it runs; :mod:`warp_metaboly.error_estimate` says when it stops).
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
    n_el: int = 20              # knot spans per field (bench work-precision: 1.03 % speed error)
    n_gauss: int = 4            # Gauss points per span
    pole_grading: float = 0.0   # 0: uniform knots; → 1: spans concentrated at the poles [D2]
    steps_per_cycle: int = 100  # Δt = T / steps_per_cycle, per cell
    cycles: float | str = 2.0   # simulated cycles after preparation, or "auto": until settled (error_estimate), at most max_cycles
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
    max_cycles: int = 12        # the cap of cycles = "auto"
    error_estimate: str = "embedded"  # "embedded": a coarser twin solve gives each speed an error bar (error_estimate.py); "none"
    speed_rtol: float = 0.0     # > 0: each cell's n_el, Δt and n_gauss from the measured table for this speed error (accuracy.py); 0: as given
    time_scheme: str = "euler"  # "euler": backward Euler (first order in Δt); "bdf2": second order [D11]
    motor_panels: int = 0       # > 0: the motor term on its own rule, this many panels per span, its weight 1/|v⁰|_ε (a peak where v⁰ changes sign) integrated in closed form [D12]; 0: on the n_gauss points

    def validate(self, prefix: str = "numerics") -> "Numerics":
        check_int(f"{prefix}.n_el", self.n_el, 4, 2048)
        check_int(f"{prefix}.n_gauss", self.n_gauss, 2, 32)
        mg = self.motor_panels
        if isinstance(mg, bool) or not isinstance(mg, int) or not (0 <= mg <= 64):
            raise ConfigError(f"{prefix}.motor_panels", mg, "must be 0 (the motor on the "
                              "n_gauss points) or an integer in [1, 64]")
        check_number(f"{prefix}.pole_grading", self.pole_grading, 0.0, 1.0)
        check_int(f"{prefix}.steps_per_cycle", self.steps_per_cycle, 4, 1_000_000)
        check_int(f"{prefix}.max_cycles", self.max_cycles, 2, 10_000)
        if isinstance(self.cycles, str):
            if self.cycles != "auto":
                raise ConfigError(f"{prefix}.cycles", self.cycles, 'must be a number > 0 and '
                                  '<= 10000, or "auto" (until the displacement per cycle '
                                  'settles, at most max_cycles)')
        else:
            check_number(f"{prefix}.cycles", self.cycles, 0.0, 1e4, lo_open=True)
        check_int(f"{prefix}.output_every", self.output_every, 1, 1_000_000)
        check_number(f"{prefix}.squeeze_cycles", self.squeeze_cycles, 0.0, 100.0)
        check_number(f"{prefix}.ramp_cycles", self.ramp_cycles, 0.0, 100.0)
        check_int(f"{prefix}.n_nodes", self.n_nodes, 3, 100_000)
        if self.solver not in SOLVERS:
            raise ConfigError(f"{prefix}.solver", self.solver, f"must be one of {SOLVERS}")
        if self.precision not in PRECISIONS:
            raise ConfigError(f"{prefix}.precision", self.precision, f"must be one of {PRECISIONS}")
        check_int(f"{prefix}.max_iter", self.max_iter, 1, 100_000)
        check_number(f"{prefix}.xtol", self.xtol, 0.0, 1.0, lo_open=True)
        check_number(f"{prefix}.translation_rtol", self.translation_rtol, 0.0, 1.0, lo_open=True)
        check_int(f"{prefix}.lbfgs_history", self.lbfgs_history, 1, 64)
        check_int(f"{prefix}.substeps", self.substeps, 0, 8)
        rtol = check_number(f"{prefix}.speed_rtol", self.speed_rtol, 0.0, 0.5)
        if 0.0 < rtol < 1e-4:
            raise ConfigError(f"{prefix}.speed_rtol", self.speed_rtol,
                              "must be 0 (n_el, steps_per_cycle and n_gauss as given) or a "
                              "relative speed error >= 0.0001 and <= 0.5")
        if self.time_scheme not in TIME_SCHEMES:
            raise ConfigError(f"{prefix}.time_scheme", self.time_scheme,
                              f"must be one of {TIME_SCHEMES}")
        if self.error_estimate not in ERROR_ESTIMATES:
            raise ConfigError(f"{prefix}.error_estimate", self.error_estimate,
                              f"must be one of {ERROR_ESTIMATES}")
        spc = self.steps_per_cycle
        steps = self.run_cycles * spc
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

    @property
    def auto(self) -> bool:
        """``cycles = "auto"``: the run stops once every cell's limit cycle has settled."""
        return self.cycles == "auto"

    @property
    def two_step(self) -> bool:
        """The step reads Xⁿ⁻¹ as well as Xⁿ (BDF2 [D11]): a run keeps the state a step
        before each frame, stores it and resumes from both."""
        return self.time_scheme == "bdf2"

    @property
    def run_cycles(self) -> float:
        """The cycles to allocate and at most simulate: ``max_cycles`` when ``auto``."""
        return float(self.max_cycles) if self.auto else float(self.cycles)

    def resolved(self) -> "Numerics":
        """These numerics with ``cycles`` a number (``run_cycles``): what the batch, the
        resource estimates and the store's sizes are made for."""
        return dataclasses.replace(self, cycles=self.run_cycles) if self.auto else self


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
    k_given = data.get("k_contact") if isinstance(data, Mapping) else None
    if "contact" not in data:
        # a k_contact of the table fixes the contact; else the base's mode, chosen anew
        # for this cell's wall when it is "auto"
        merged["contact"] = "fixed" if k_given is not None else base.contact
    if merged["contact"] == "auto":
        merged["k_contact"] = None
    cell = _from_mapping(Cell, merged, prefix)
    if cell.contact == "auto" and k_given is not None and cell.k_contact is not None \
            and isinstance(k_given, (int, float)) \
            and not math.isclose(float(k_given), cell.k_contact, rel_tol=1e-9):
        # a store's record (contact "auto" with the k it chose) reads back; another k is
        # a contradiction, not silently dropped
        raise ConfigError(f"{prefix}.k_contact", k_given,
                          f"is chosen with contact = \"auto\" (here {cell.k_contact:.6g} "
                          f"nN/µm): leave k_contact out, or give contact = \"fixed\" to use "
                          f"this value")
    return cell.validate(prefix)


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
