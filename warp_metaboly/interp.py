"""[D8] The monotone cubic Hermite (PCHIP) interpolant of a wall profile, on the host.

``kernels.terms.wall_profile_offset`` evaluates the same interpolant on the device.
"""
from __future__ import annotations

import numpy as np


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
