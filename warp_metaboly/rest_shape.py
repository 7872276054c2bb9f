"""[D7, D10] The resting cell's shape before any discretization: its meridian, the semi-axes of
the reference Γ under an enveloped rest shear, and its leading-order volume (quadratures on a
fine grid), so that a cell can be checked before any compute.
"""
from __future__ import annotations

import functools
import math

import numpy as np


def meridian_radius(c: np.ndarray, b: float, n: float = 2.0) -> np.ndarray:
    """[D10] ρ = b·(1 − |z/a|ⁿ)^½ at z/a = c: the superellipse meridian of exponent n (n = 2:
    the prolate spheroid, b·sin πu at c = −cos πu; n > 2: blunter, fuller ends)."""
    return b * np.sqrt(np.maximum(1.0 - np.abs(c) ** n, 0.0))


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
    aG, bG = enveloped_axes(a, b, rest_shear, envelope_p, n)
    u = np.linspace(0.0, 1.0, 4001)
    su = np.sin(np.pi * u)
    rho_G, a0 = meridian(u, aG, bG, n)
    s = np.concatenate([[0.0], np.cumsum(0.5 * (a0[1:] + a0[:-1]) * np.diff(u))])
    e = np.maximum(np.sin(np.pi * s / s[-1]), 0.0) ** envelope_p
    f = np.pi * rho_G ** 2 * (np.pi * aG * su) * np.sqrt(1.0 + (rest_shear * e) ** 2)
    return float(np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(u)))


def meridian(u, aG: float, bG: float, n: float):
    """ρ_Γ(u) and a₀ = |x_Γ′|(u) of Γ's meridian z = −a_Γ cos πu: for n = 2 the prolate
    b_Γ sin πu with its exact derivative (closed forms), else :func:`meridian_radius`
    with ρ′ by finite differences."""
    if n == 2.0:
        return (bG * np.sin(np.pi * u),
                np.pi * np.hypot(bG * np.cos(np.pi * u), aG * np.sin(np.pi * u)))
    rho = meridian_radius(np.cos(np.pi * u), bG, n)
    return rho, np.hypot(np.gradient(rho, u, edge_order=2), np.pi * aG * np.sin(np.pi * u))


@functools.lru_cache(maxsize=256)
def enveloped_axes(a: float, b: float, g0: float, p: float,
                    n: float = 2.0) -> tuple[float, float]:
    """[D10] Semi-axes of Γ whose sheared image under γ₀·sin(πσ)^p is 2a long, 2b wide."""
    u = np.linspace(0.0, 1.0, 4001)
    bG = b / math.sqrt(1.0 + g0 * g0)
    aG = a * math.sqrt(1.0 + g0 * g0)
    for _ in range(100):
        rho0, a0 = meridian(u, aG, bG, n)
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
