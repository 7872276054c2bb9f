"""The one conversion layer into the kernels' µm–s–nN unit system.

Kernels, ``warp_metaboly.params`` and the store work in µm, s and nN only (docs/model.md,
"Units"). Everything a user writes in other units passes through this module on the way in
(:func:`parse_quantity`, :func:`to_kernel`) or on the way out (:func:`from_kernel`). Derived
kernel units: energy nN·µm (= 1e-15 J = 1 fJ), pressure nN/µm² (= 1 kPa), viscosity
nN·s/µm² (= 1 kPa·s), friction coefficient nN·s/µm³ (= 1e9 Pa·s/m), hydraulic resistance
and volume modulus per µm⁵ (= 1e21 per m⁵).

Unit strings are looked up in a fixed table (:data:`UNITS`), one row per spelling, each
tagged with the quantity it measures; no algebra is done on them. Accepted spellings are
normalized first: ``µ``/``μ`` → ``u``, ``·``/``×`` and blanks between factors → ``*``,
``**`` and superscript digits → ``^n`` (so ``"N·s/m⁵"``, ``"N s/m^5"`` and ``"N*s/m^5"`` are
the same row). Unit strings are case-sensitive (``mN`` ≠ ``MN``).

Checks (tests/test_units.py): 5e16 N·s/m⁵ = 5e-5 nN·s/µm⁵; 1e4 Pa·s/m = 1e-5 nN·s/µm³;
10 MPa × 40 nm = 400 nN/µm; water 1e-3 Pa·s = 1e-6 nN·s/µm².

Factors are exact rationals: a value is multiplied by the numerator and divided by the
denominator (both exact in binary floating point up to 1e22), so e.g. ``5e16 N*s/m^5``
gives exactly the float ``5e-05``. Only ``kT`` (k_B·300 K) is an inexact float factor.
"""
from __future__ import annotations

import re
from fractions import Fraction
from numbers import Real
from typing import Any, Mapping

import numpy as np

from .errors import ConfigError

__all__ = ["QUANTITIES", "UNITS", "KT_300K", "to_kernel", "from_kernel", "parse_quantity",
           "normalize_unit", "known_units", "unit_quantity"]

#: quantity name → its kernel unit (the unit every kernel-side number is in).
QUANTITIES: dict[str, str] = {
    "dimensionless": "1",
    "length": "um",
    "area": "um^2",
    "volume": "um^3",
    "time": "s",
    "velocity": "um/s",
    "flow_rate": "um^3/s",
    "force": "nN",
    "pressure": "nN/um^2",             # stress, contact pressure
    "modulus_per_length": "nN/um",     # Y, k_contact, tau_stall (force per length)
    "energy": "nN*um",                 # D
    "volume_modulus": "nN/um^5",       # K
    "friction_coefficient": "nN*s/um^3",   # mu_wall
    "drag_coefficient": "nN*s/um",     # gauge_drag
    "hydraulic_resistance": "nN*s/um^5",   # zeta
    "viscosity": "nN*s/um^2",
    "inverse_velocity": "s/um",        # mu_bar (friction per contact pressure)
}

#: k_B·T at 300 K in nN·µm (k_B = 1.380649e-23 J/K exactly, SI 2019).
KT_300K = 1.380649e-23 * 300.0 * 1e15

_F = Fraction


def _p10(k: int) -> Fraction:
    return _F(10) ** k


# quantity → [(unit spelling, factor to the kernel unit)]
_TABLE: dict[str, list[tuple[str, Fraction | float]]] = {
    "dimensionless": [("1", _F(1)), ("", _F(1)), ("rad", _F(1))],
    "length": [("m", _p10(6)), ("cm", _p10(4)), ("mm", _p10(3)), ("um", _F(1)),
               ("nm", _p10(-3))],
    "area": [("m^2", _p10(12)), ("mm^2", _p10(6)), ("um^2", _F(1)), ("nm^2", _p10(-6))],
    "volume": [("m^3", _p10(18)), ("mm^3", _p10(9)), ("um^3", _F(1)), ("nL", _p10(6)),
               ("pL", _p10(3)), ("fL", _F(1))],
    "time": [("s", _F(1)), ("ms", _p10(-3)), ("min", _F(60)), ("h", _F(3600))],
    "velocity": [("m/s", _p10(6)), ("mm/s", _p10(3)), ("um/s", _F(1)), ("nm/s", _p10(-3)),
                 ("um/min", _F(1, 60))],
    "flow_rate": [("m^3/s", _p10(18)), ("um^3/s", _F(1)), ("pL/s", _p10(3)), ("fL/s", _F(1))],
    "force": [("N", _p10(9)), ("mN", _p10(6)), ("uN", _p10(3)), ("nN", _F(1)),
              ("pN", _p10(-3))],
    "pressure": [("Pa", _p10(-3)), ("kPa", _F(1)), ("MPa", _p10(3)), ("GPa", _p10(6)),
                 ("N/m^2", _p10(-3)), ("nN/um^2", _F(1)), ("pN/um^2", _p10(-3))],
    "modulus_per_length": [("N/m", _p10(3)), ("mN/m", _F(1)), ("J/m^2", _p10(3)),
                           ("nN/um", _F(1)), ("pN/um", _p10(-3)), ("pN/nm", _F(1))],
    "energy": [("J", _p10(15)), ("N*m", _p10(15)), ("fJ", _F(1)), ("aJ", _p10(-3)),
               ("zJ", _p10(-6)), ("nN*um", _F(1)), ("pN*um", _p10(-3)),
               ("pN*nm", _p10(-6)), ("kT", KT_300K), ("kBT", KT_300K)],
    "volume_modulus": [("N/m^5", _p10(-21)), ("Pa/m^3", _p10(-21)), ("nN/um^5", _F(1))],
    "friction_coefficient": [("Pa*s/m", _p10(-9)), ("N*s/m^3", _p10(-9)),
                             ("nN*s/um^3", _F(1))],
    "drag_coefficient": [("N*s/m", _p10(3)), ("nN*s/um", _F(1)), ("pN*s/um", _p10(-3))],
    "hydraulic_resistance": [("N*s/m^5", _p10(-21)), ("Pa*s/m^3", _p10(-21)),
                             ("nN*s/um^5", _F(1))],
    "viscosity": [("Pa*s", _p10(-3)), ("mPa*s", _p10(-6)), ("cP", _p10(-6)),
                  ("N*s/m^2", _p10(-3)), ("nN*s/um^2", _F(1))],
    "inverse_velocity": [("s/m", _p10(-6)), ("s/mm", _p10(-3)), ("s/um", _F(1))],
}

#: normalized unit string → (quantity, factor to the kernel unit of that quantity).
UNITS: dict[str, tuple[str, Fraction | float]] = {}
for _q, _rows in _TABLE.items():
    assert QUANTITIES[_q] in {u for u, _ in _rows}, _q
    for _u, _f in _rows:
        assert _u not in UNITS, f"unit {_u!r} listed twice"
        UNITS[_u] = (_q, _f)
del _q, _rows, _u, _f

_SUPERSCRIPTS = str.maketrans({"⁰": "0", "¹": "1", "²": "2", "³": "3", "⁴": "4", "⁵": "5",
                               "⁶": "6", "⁷": "7", "⁸": "8", "⁹": "9", "⁻": "-"})


def normalize_unit(unit: str) -> str:
    """Canonical spelling of a unit string (see the module docstring); no lookup."""
    u = unit.strip().replace("µ", "u").replace("μ", "u").replace("·", "*").replace("×", "*")
    u = u.replace("**", "^")
    u = re.sub(r"([⁻⁰¹²³⁴⁵⁶⁷⁸⁹]+)", lambda m: "^" + m.group(1).translate(_SUPERSCRIPTS), u)
    u = re.sub(r"\s*([*/^])\s*", r"\1", u)
    u = re.sub(r"\s+", "*", u)
    return u


def known_units(quantity: str | None = None) -> list[str]:
    """The accepted (normalized) unit strings, all of them or those of one quantity."""
    if quantity is None:
        return list(UNITS)
    if quantity not in QUANTITIES:
        raise KeyError(f"unknown quantity {quantity!r}; known: {', '.join(QUANTITIES)}")
    return [u for u, _ in _TABLE[quantity]]


def _lookup(unit: Any, quantity: str | None, field: str) -> Fraction | float:
    if not isinstance(unit, str):
        raise ConfigError(field, unit, "a unit must be a string")
    if quantity is not None and quantity not in QUANTITIES:
        raise KeyError(f"unknown quantity {quantity!r}; known: {', '.join(QUANTITIES)}")
    key = normalize_unit(unit)
    if key not in UNITS:
        listed = known_units(quantity) if quantity else known_units()
        what = f"known {quantity} units" if quantity else "known units"
        raise ConfigError(field, unit, f"unknown unit {unit!r}; {what}: "
                          + ", ".join(repr(u) for u in listed))
    q, factor = UNITS[key]
    if quantity is not None and q != quantity:
        raise ConfigError(field, unit, f"unit {unit!r} measures {q}, expected a {quantity} "
                          f"unit: " + ", ".join(repr(u) for u in known_units(quantity)))
    return factor


def _scale(value, factor: Fraction | float, inverse: bool):
    if isinstance(factor, Fraction):
        num, den = (factor.denominator, factor.numerator) if inverse else \
                   (factor.numerator, factor.denominator)
        if den == 1:
            return value * float(num)
        if num == 1:
            return value / float(den)
        return value * float(num) / float(den)
    return value / factor if inverse else value * factor


def _check_value(value, field: str):
    if isinstance(value, (bool, np.bool_)):
        raise ConfigError(field, value, "must be a number")
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "iuf":
            raise ConfigError(field, value, "must be a numeric array")
        return value.astype(float)
    if not isinstance(value, Real):
        raise ConfigError(field, value, "must be a number")
    return float(value)


def unit_quantity(unit: str) -> str:
    """The quantity a unit string measures (ConfigError if unknown)."""
    _lookup(unit, None, "unit")
    return UNITS[normalize_unit(unit)][0]


def to_kernel(value, unit: str, quantity: str | None = None, *, field: str = "value"):
    """``value`` given in ``unit`` → kernel units (µm, s, nN). Scalars give a float, arrays
    an array. With ``quantity`` the unit must measure it (e.g. ``"hydraulic_resistance"``).
    Unknown or mismatched units raise :class:`ConfigError` listing the known ones."""
    factor = _lookup(unit, quantity, field)
    return _scale(_check_value(value, field), factor, inverse=False)


def from_kernel(value, unit: str, quantity: str | None = None, *, field: str = "value"):
    """Inverse of :func:`to_kernel`: a kernel-unit ``value`` expressed in ``unit``."""
    factor = _lookup(unit, quantity, field)
    return _scale(_check_value(value, field), factor, inverse=True)


_NUMBER_UNIT = re.compile(
    r"^\s*([-+]?(?:(?:\d[\d_]*\.?[\d_]*|\.\d[\d_]*)(?:[eE][-+]?\d+)?|inf|nan))(.*)$")


def parse_quantity(x: Any, quantity: str | None = None, *, field: str = "value") -> float:
    """A configuration value → float in kernel units.

    Accepts a number (taken as already in kernel units), a table ``{value = 5e16,
    unit = "N*s/m^5"}`` (exactly these two keys) or a string ``"5e16 N*s/m^5"`` (a number,
    then the unit). With ``quantity`` the unit must measure that quantity. Errors raise
    :class:`ConfigError` naming ``field``. NaN/inf pass through (range checks are the
    caller's, see ``params``)."""
    if isinstance(x, (bool, np.bool_)):
        raise ConfigError(field, x, "must be a number, {value=..., unit=\"...\"} or "
                          "\"<number> <unit>\"")
    if isinstance(x, Real):
        return float(x)
    if isinstance(x, Mapping):
        keys = set(x)
        if keys != {"value", "unit"}:
            raise ConfigError(field, dict(x), "a quantity table needs exactly the keys "
                              "'value' and 'unit'")
        v = x["value"]
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, Real):
            raise ConfigError(f"{field}.value", v, "must be a number")
        return float(to_kernel(float(v), x["unit"], quantity, field=f"{field}.unit"))
    if isinstance(x, str):
        m = _NUMBER_UNIT.match(x)
        if not m or not m.group(2).strip():
            raise ConfigError(field, x, "a string quantity must be \"<number> <unit>\", "
                              "e.g. \"5e16 N*s/m^5\"; write a bare number for kernel units")
        num, unit = m.group(1).replace("_", ""), m.group(2)
        try:
            v = float(num)
        except ValueError:
            raise ConfigError(field, x, "cannot read the number in this quantity") from None
        try:
            return float(to_kernel(v, unit.strip(), quantity, field=field))
        except ConfigError as e:
            raise ConfigError(field, x, e.allowed) from None
    raise ConfigError(field, x, "must be a number, {value=..., unit=\"...\"} or "
                      "\"<number> <unit>\"")

