"""The motor's own rule [D12]: its weights 1/|v⁰|_ε and v⁰/|v⁰|_ε integrated in closed form.

The motor's potential [D4] weighs the sliding rate by 1/|v⁰|_ε = (v⁰² + v_ε²)^(-1/2), a peak
≈ v_ε/|∂v⁰/∂σ| wide (1e-4 of the body at the default v_ε) wherever the prescribed v⁰ changes
sign: no Gauss rule of a practical size resolves it, and the narrower v_ε the worse. This
rule integrates the peak exactly instead. Each span is cut into ``panels`` panels of width
h (in u); a panel has nodes at its ends and middle (s = 0, ½, 1). On each half of a panel v⁰
is taken linear between its nodes, so that

    ∫ f(s)/|v⁰|_ε ds  and  ∫ f(s) v⁰/|v⁰|_ε ds

are integrated exactly for a quadratic f through the three nodes (f: the density that
multiplies the weight, Δγ² or Δγ times dS₀/du). The results are per-node weights ω and κ
(Σ_panels h Σ_nodes f_i ω_i, likewise κ), which depend on v⁰ and v_ε alone: once a step.
Accuracy (a smooth v⁰ with two roots, against adaptive quadrature split at them; ``warp-metaboly
bench motor-rule``): 1.5e-4 with 64 panels over the body, 2e-6–9e-6 with 256, whatever v_ε
(1e-2 … 1e-6), where a Gauss rule with as many points is 2.7e-1 off at v_ε 1e-3. Away from a
root the error is second order in h, from v⁰'s linearization; in the half-panel that holds a
root the secant's slope stands for v⁰'s slope at the root in the weight's logarithmic peak, so
that half-panel errs at first order in h and the total stops falling monotonically near 1e-5
(512 panels: 8e-6 at v_ε 1e-4, 1024: 1e-6). Splitting that half at the root of the quadratic
through the panel's nodes does not cure it (measured: 512 panels 8.8e-6 at v_ε 1e-6); a
graded split towards the root would.

This module is the NumPy form (for ``reference.py`` and tests); ``kernels/terms.py``
(``motor_segment``, ``motor_panel_weights``) is the same arithmetic in Warp.
"""
from __future__ import annotations

import numpy as np

#: a half-panel whose v⁰ changes by at most this fraction of its smaller |v⁰|_ε is smooth:
#: 4-point Gauss–Legendre is exact there to ~1e-13 (the weight's poles at v⁰ = ±iv_ε lie
#: 10 half-panel lengths away), the closed form would cancel
SMOOTH = 0.1
_X, _W = np.polynomial.legendre.leggauss(4)
GL_T = tuple((_X + 1.0) / 2.0)
GL_W = tuple(_W / 2.0)


def segment(va, vb, eps):
    """(I0, I1, I2, K0, K1, K2): ∫₀¹ tⁿ/|w|_ε dt and ∫₀¹ tⁿ w/|w|_ε dt for w linear from va
    to vb (arrays broadcast), |w|_ε = sqrt(w² + ε²)."""
    va, vb, eps = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (va, vb, eps)))
    A, B = vb - va, va
    ra, rb = np.hypot(va, eps), np.hypot(vb, eps)
    smooth = np.abs(A) <= SMOOTH * np.minimum(ra, rb)
    out = np.zeros((6,) + va.shape)
    for t, w in zip(GL_T, GL_W):
        x = B + A * t
        r = np.hypot(x, eps)
        for n in range(3):
            out[n] += np.where(smooth, w * t ** n / r, 0.0)
            out[3 + n] += np.where(smooth, w * t ** n * x / r, 0.0)
    As = np.where(smooth, 1.0, A)

    def J(x):
        r = np.hypot(x, eps)
        j0 = np.arcsinh(x / eps)
        return j0, r, 0.5 * (x * r - eps * eps * j0), r ** 3 / 3.0 - eps * eps * r

    dJ = [b - a for a, b in zip(J(va), J(vb))]
    binom = ((1,), (1, 1), (1, 2, 1))
    for n in range(3):
        i_n = sum(binom[n][i] * (-B) ** (n - i) * dJ[i] for i in range(n + 1)) / As ** (n + 1)
        k_n = sum(binom[n][i] * (-B) ** (n - i) * dJ[i + 1] for i in range(n + 1)) / As ** (n + 1)
        out[n] = np.where(smooth, out[n], i_n)
        out[3 + n] = np.where(smooth, out[3 + n], k_n)
    return out


def panel_weights(va, vm, vb, eps):
    """(ω, κ), each (3, ...): the weights of a panel's nodes s = 0, ½, 1 for ∫₀¹ f/|v⁰|_ε ds
    and ∫₀¹ f v⁰/|v⁰|_ε ds with f quadratic through them, v⁰ linear on each half."""
    L, R = segment(va, vm, eps), segment(vm, vb, eps)
    res = []
    for o in (0, 3):
        # ∫₀¹ sⁿ φ ds from the halves: s = t/2 on the left, (1 + t)/2 on the right
        S0 = 0.5 * (L[o] + R[o])
        S1 = 0.25 * (L[o + 1] + R[o] + R[o + 1])
        S2 = 0.125 * (L[o + 2] + R[o] + 2.0 * R[o + 1] + R[o + 2])
        res.append(np.stack([S0 - 3.0 * S1 + 2.0 * S2, 4.0 * S1 - 4.0 * S2, 2.0 * S2 - S1]))
    return res[0], res[1]


def node_weights(v0: np.ndarray, eps, panels: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-node ω, κ of the motor's nodes, ``v0`` (..., n_el·(2·panels + 1)) span by span
    (each span's 2·panels + 1 nodes in order; ``eps`` broadcast against the leading axes).
    Multiplied by the panel's width (in the nodes' dS₀ᵐ) and summed, they integrate."""
    v0 = np.asarray(v0, dtype=float)
    lead = v0.shape[:-1]
    k = 2 * panels + 1
    v = v0.reshape(lead + (-1, k))
    e = np.asarray(eps, dtype=float).reshape(np.shape(eps) + (1,))
    om, ka = np.zeros_like(v), np.zeros_like(v)
    for p in range(panels):
        w_o, w_k = panel_weights(v[..., 2 * p], v[..., 2 * p + 1], v[..., 2 * p + 2], e)
        for i in range(3):
            om[..., 2 * p + i] += w_o[i]
            ka[..., 2 * p + i] += w_k[i]
    return om.reshape(v0.shape), ka.reshape(v0.shape)
