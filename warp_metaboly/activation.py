"""[D7] The activation pattern v⁰(σ, t): the force-free sliding velocity of the motors.

The SI infers v⁰ from unconfined shape dynamics but does not print it. The family here is
defined through the shear it would produce unloaded, γ̄(σ, t), with v⁰ = w·∂γ̄/∂t capped at
v_max ([D7] of docs/model.md):

    γ̄(σ, t) = B(σ, t) + β(t)·e(σ),   B = A·sin(πσ)·Σ_k exp(−x_k²/(2ℓ²)),
    x_k = ((1 − σ) − c·t − phase·Λ) mod Λ + kΛ,   c = Λ/T,

a bulge of peak shear A and width ℓ (fractions of the strip length) born at the anterior pole
(σ = 1, u = 1) and travelling to the posterior one in one period T (``direction = −1``
mirrors it). β(t)·e(σ) is a shear offset, shaped by the pole envelope e = sin(πσ)^p of the
resting shear (p = ``Cell.rest_shear_envelope``; p = 0: uniform), that keeps the pattern
volume-neutral at every instant: Σ_q W_q √(1 + γ̄_q²) = Σ_q W_q √(1 + (γ₀e_q)²), W_q = πρ₀²z₀′ω_q on the unsheared
reference Γ — the volume of the shape a shear field γ produces on Γ is, to leading order,
Σ W √(1+γ²) (radius ×√(1+γ²), axial length ×1/√(1+γ²)). Without it a bulge on a cell of
fixed volume could only grow against the volume penalty through the locked motors elsewhere,
and stalls (measured: shear ≲ 0.4, radius +3 %). ``compensate = False`` drops β.

This module is the NumPy definition, used by the reference implementation and for analysis;
``kernels/terms.py`` and ``kernels/assemble.py`` (k_beta, k_v0) evaluate the same formulas on
the device.
"""
from __future__ import annotations

import numpy as np

from .errors import ConfigError
from .params import Activation
# re-exported: activation.load_pattern / write_pattern / pattern_digests are public paths
from .pattern import load_pattern, pattern_digests, write_pattern  # noqa: F401

IMAGES = (-2, -1, 0, 1)


def smoothstep(x):
    """C¹ ramp 0 → 1 on [0, 1] (3x² − 2x³), clamped outside."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


# ---------------------------------------------------------------------------------------
# user patterns: kind "table"

def catmull_rom(p0, p1, p2, p3, f):
    """Value and d/df of the Catmull-Rom cubic through p1 (f = 0) and p2 (f = 1)."""
    a = -p0 + p2
    b = 2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3
    c = -p0 + 3.0 * p1 - 3.0 * p2 + p3
    return 0.5 * (2.0 * p1 + a * f + b * f * f + c * f * f * f), 0.5 * (a + 2.0 * b * f + 3.0 * c * f * f)


def table_in_sigma(P: np.ndarray, sigma) -> np.ndarray:
    """P at arc-length fractions ``sigma`` for every time row: (n_t, len(sigma)), Catmull-Rom
    in σ with linearly extrapolated end points."""
    n_s = P.shape[1]
    Pe = np.concatenate([2 * P[:, :1] - P[:, 1:2], P, 2 * P[:, -1:] - P[:, -2:-1]], axis=1)
    u = np.clip(np.asarray(sigma, dtype=float), 0.0, 1.0) * (n_s - 1)
    j = np.minimum(np.floor(u).astype(int), n_s - 2)
    f = u - j
    v, _ = catmull_rom(Pe[:, j], Pe[:, j + 1], Pe[:, j + 2], Pe[:, j + 3], f)
    return v


def table_in_time(Pq: np.ndarray, t, period: float, phase: float):
    """Periodic Catmull-Rom in t of the rows of Pq (n_t, m): value and ∂/∂t (1/s), (m,)."""
    n_t = Pq.shape[0]
    u = ((t / period + phase) % 1.0) * n_t
    i = int(np.floor(u)) % n_t
    f = u - np.floor(u)
    rows = [Pq[(i + k) % n_t] for k in (-1, 0, 1, 2)]
    v, dv = catmull_rom(*rows, f)
    return v, dv * n_t / period


def train_spacing(act: Activation) -> float:
    """Distance between bulges of the train, in strip lengths: Λ (euglena), Λ/2 (distigma:
    two bulges in flight, each still crossing the cell in one period T)."""
    return 0.5 * act.wavelength if act.kind == "distigma" else act.wavelength


def bulge(sigma, t, act: Activation):
    """B(σ, t) and ∂B/∂t (1/s) at reference arc-length fractions ``sigma``.

    kind "euglena": the travelling bulge of the module doc. kind "peranema": a standing bulge
    at mid-body, B = A·sin(πσ)·exp(−(σ − ½)²/(2ℓ²))·(1 − cos 2π(t/T + phase))/2, which swells
    and subsides in place — a reciprocal shape sequence (SI Note 6). kind "distigma": the
    travelling train with bulges Λ/2 apart, so two are in flight and one is born every T/2,
    each crossing the cell in T like Euglena's — a non-reciprocal pattern of more pronounced
    metaboly (SI Note 6: Distigma crawls at 0.41 body lengths per cycle; the SI gives no
    pattern, this variant is ours). kind "table": a user pattern P(σ, t) sampled on a grid
    (``load_pattern``; ``write_pattern`` samples a Python function), B = A·P with A =
    ``shear``, Catmull-Rom in σ and periodic Catmull-Rom in t (C¹, so v⁰ is continuous),
    ``phase`` shifting it in time and ``direction = −1`` mirroring it (σ → 1 − σ); width and
    wavelength are not used."""
    sigma = np.asarray(sigma, dtype=float)
    if act.kind == "table":
        s = sigma if act.direction > 0 else 1.0 - sigma
        v, dv = table_in_time(table_in_sigma(load_pattern(act.table), s.ravel()), t,
                              act.period, act.phase)
        return act.shear * v.reshape(sigma.shape), act.shear * dv.reshape(sigma.shape)
    env = act.shear * np.sin(np.pi * sigma)
    if act.kind == "peranema":
        G = np.exp(-0.5 * ((sigma - 0.5) / act.width) ** 2)
        w = 2.0 * np.pi * (t / act.period + act.phase)
        return env * G * 0.5 * (1.0 - np.cos(w)), env * G * np.pi / act.period * np.sin(w)
    y = 1.0 - sigma if act.direction > 0 else sigma
    c = act.wavelength / act.period
    lam = train_spacing(act)
    xm = np.mod(y - c * t - act.phase * act.wavelength, lam)
    B = np.zeros_like(sigma)
    Bt = np.zeros_like(sigma)
    for k in IMAGES:
        xs = (xm + k * lam) / act.width
        G = np.exp(-0.5 * xs * xs)
        B += G
        Bt += xs * G * (c / act.width)
    return env * B, env * Bt


def envelope(sigma, p: float):
    """[D7, D10] The pole envelope e(σ) = sin(πσ)^p (p = 0: e ≡ 1, uniform)."""
    sigma = np.asarray(sigma, dtype=float)
    if p == 0.0:
        return np.ones_like(sigma)
    return np.maximum(np.sin(np.pi * sigma), 0.0) ** p


def rest_shear_profile(sigma, rest_shear: float, p: float = 0.0):
    """[D10] γ_rest(σ) = γ₀·e(σ), the resting shear."""
    return rest_shear * envelope(sigma, p)


def offset(B, Bt, weights, rest_shear: float, beta0: float | None = None, env=None):
    """β and β̇ keeping Σ W √(1 + (B + βe)²) = Σ W √(1 + (γ₀e)²) (Newton on β).

    ``env`` is e at the points (default 1: the uniform offset);
    β̇ = −Σ W h B_t / Σ W h e, h = g/√(1+g²), g = B + βe.
    """
    env = np.ones_like(B) if env is None else env
    target = np.sum(weights * np.sqrt(1.0 + (rest_shear * env) ** 2))
    beta = 0.5 * rest_shear if beta0 is None else beta0
    for _ in range(60):
        g = B + beta * env
        h = g / np.sqrt(1.0 + g * g)
        F = np.sum(weights * np.sqrt(1.0 + g * g)) - target
        dF = np.sum(weights * h * env)
        step = F / dF
        beta -= step
        if abs(step) <= 1e-14 * (1.0 + abs(beta)):
            break
    g = B + beta * env
    h = g / np.sqrt(1.0 + g * g)
    beta_dot = -np.sum(weights * h * Bt) / np.sum(weights * h * env)
    return beta, beta_dot


def check_compensable(act: Activation, sigma, weights, rest_shear: float, n_times: int = 64,
                      prefix: str = "activation", envelope_p: float = 0.0) -> None:
    """Raise ConfigError if no offset β·e(σ) can make the pattern volume-neutral.

    Σ W √(1 + (B + βe)²) is minimal over β at Σ W h e = 0; compensation needs that minimum
    below the resting volume Σ W √(1 + (γ₀e)²) at every time (γ₀ = 0 never allows it).
    """
    if act.kind == "none" or not act.compensate:
        return
    env = envelope(sigma, envelope_p)
    target = np.sum(weights * np.sqrt(1.0 + (rest_shear * env) ** 2))
    # all n_times at once (one row each): per time in a Python loop this took ≈ 65 ms a pattern
    B = np.stack([bulge(sigma, t, act)[0]
                  for t in np.linspace(0.0, act.period, n_times, endpoint=False)])

    def slope(beta):
        g = B + beta[:, None] * env
        return np.sum(weights * env * g / np.sqrt(1 + g * g), axis=1)

    lo, hi = -B.max(axis=1) - 1.0, np.ones(n_times)   # Σ W h e is increasing in β: bisect its root
    while np.any(m := slope(lo) > 0):
        lo = np.where(m, 2.0 * lo, lo)
    while np.any(m := slope(hi) < 0):
        hi = np.where(m, 2.0 * hi, hi)
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        up = slope(mid) > 0
        hi = np.where(up, mid, hi)
        lo = np.where(up, lo, mid)
    g = B + (0.5 * (lo + hi))[:, None] * env
    if np.any(np.sum(weights * np.sqrt(1 + g * g), axis=1) >= target * (1.0 - 1e-9)):
        raise ConfigError(f"{prefix}.shear", act.shear,
                          f"too large for rest_shear = {rest_shear:g}: no offset beta*e keeps "
                          "the pattern volume-neutral (raise rest_shear, lower shear, or set "
                          "compensate = false)")


def free_shear(sigma, t, act: Activation, weights=None, rest_shear: float = 0.0,
               envelope_p: float = 0.0):
    """γ̄(σ, t); ``weights`` (W at ``sigma``) are needed when the pattern compensates."""
    B, Bt = bulge(sigma, t, act)
    if act.kind == "none":
        return np.zeros_like(B)
    if act.compensate:
        env = envelope(sigma, envelope_p)
        beta, _ = offset(B, Bt, weights, rest_shear, env=env)
        return B + beta * env
    return B


def v0(sigma, t, act: Activation, *, strip_width: float, v_max: float, weights=None,
       rest_shear: float = 0.0, ramp: float = 1.0, envelope_p: float = 0.0):
    """v⁰ = ramp·clip(w·(B_t + β̇e), ±v_max) in µm/s; ``ramp`` ∈ [0, 1] during preparation [D9]."""
    sigma = np.asarray(sigma, dtype=float)
    if act.kind == "none" or ramp == 0.0:
        return np.zeros_like(sigma)
    B, Bt = bulge(sigma, t, act)
    rate = Bt
    if act.compensate:
        env = envelope(sigma, envelope_p)
        _, beta_dot = offset(B, Bt, weights, rest_shear, env=env)
        rate = Bt + beta_dot * env
    return ramp * np.clip(strip_width * rate, -v_max, v_max)
