"""[D7] The activation pattern v⁰(σ, t): the force-free sliding velocity of the motors.

The SI infers v⁰ from unconfined shape dynamics but does not print it. This module defines
the travelling-bulge family (docs/model.md, D7) in NumPy; ``kernels/terms.py`` evaluates the
same formula on the device. σ ∈ [0, 1] is the reference arc length from the posterior pole
(u = 0); the bulge is born at the anterior pole (σ = 1) and travels to the posterior one
(``direction = +1``), so the cell crawls towards +z.
"""
from __future__ import annotations

import math

import numpy as np

from .params import Activation

SQRT_E = math.sqrt(math.e)


def smoothstep(x):
    """C¹ ramp 0 → 1 on [0, 1] (3x² − 2x³), clamped outside."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def v0(sigma: np.ndarray, t: float, act: Activation, ramp: float = 1.0) -> np.ndarray:
    """v⁰ in µm/s at reference arc-length fractions ``sigma`` and time ``t`` (s).

    ``ramp`` ∈ [0, 1] multiplies the pattern during preparation [D9].
    """
    sigma = np.asarray(sigma, dtype=float)
    if act.kind == "none" or ramp == 0.0:
        return np.zeros_like(sigma)
    y = 1.0 - sigma if act.direction > 0 else sigma   # distance from the pole of birth
    c = act.wavelength / act.period
    xm = np.mod(y - c * t - act.phase * act.wavelength, act.wavelength)
    out = np.zeros_like(sigma)
    for x in (xm, xm - act.wavelength):
        xs = x / act.width
        out += SQRT_E * xs * np.exp(-0.5 * xs * xs)
    return ramp * act.amplitude * np.sin(np.pi * sigma) * out


def free_shear(sigma: np.ndarray, t: float, act: Activation, strip_width: float) -> np.ndarray:
    """γ̄(σ, t): the shear the pattern would produce with no load (w·∂γ̄/∂t = v⁰)."""
    sigma = np.asarray(sigma, dtype=float)
    if act.kind == "none":
        return np.zeros_like(sigma)
    y = 1.0 - sigma if act.direction > 0 else sigma
    c = act.wavelength / act.period
    xm = np.mod(y - c * t - act.phase * act.wavelength, act.wavelength)
    out = np.zeros_like(sigma)
    for x in (xm, xm - act.wavelength):
        out += np.exp(-0.5 * (x / act.width) ** 2)
    return SQRT_E * act.amplitude * act.width / (c * strip_width) * np.sin(np.pi * sigma) * out
