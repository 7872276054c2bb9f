"""Simulated gaits against the SI's idealized power phase (Note 4, Eqs. 29–43).

For every confined cell of a run store, over its last full cycle (gait module conventions),
the quantities Note 4 takes as given are measured on the stored frames and Eq. (41) is
evaluated with them; the comparison with the simulated speed is a finding, not a test:

``c`` [µm/s]
    axial velocity of the bulge in the frame of the cell's leading edge (Note 4: "the bulge
    moves backwards at velocity c in the frame of the cell"): the least-squares slope of
    z_b − z_tip against t over the frames where the bulge is in contact (z_b the axial
    position of the max of ρ, z_tip = max z), each run of consecutive contact frames fitted
    on its own (a new bulge jumps forward) and the slopes averaged weighted by duration.
``theta_star`` [rad]
    from Eq. (29), cos θ* = r₀/r: r the wall radius, r₀ the median ρ, over the contact frames,
    of the nodes of the middle half of the body (0.25 ≤ u ≤ 0.75) that are out of contact
    (ρ < 0.9 r) — the thin section beside the bulge.
``xi`` [1]
    Eq. (33) with the simulated contact, as ``sweep_store.SUMMARIES["xi"]``: 2µ̄∫V'(ρ)dz /
    (ζ r³), averaged over the cycle.
``v_s``, ``v_f`` [µm/s]
    wall-sliding velocity of the nodes in contact (``gait.wall_sliding``) and the mean flow
    velocity Q/(πr²) over the cycle.
``v_sim`` and ``v_note4`` [µm/s]
    the simulated speed of the last cycle and Eq. (41), v = −(1 + cosθ*/(1+ξ))(1 − cosθ*)c.
``v_s_note4``, ``v_f_note4``
    Eqs. (39) and (40) with the same inputs.
Cells without a wall, without contact in the last cycle, or without a valid gait get NaN.
"""
from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from .config import cell_config
from .gait_measure import load_run, measure, wall_sliding
from .reference import contact_potential
from .theory import power_phase

__all__ = ["measure_note4", "note4_table", "contact_xi"]

CONTACT = 0.995


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    out, start = [], None
    for j, m in enumerate(mask):
        if m and start is None:
            start = j
        if not m and start is not None:
            out.append((start, j))
            start = None
    if start is not None:
        out.append((start, len(mask)))
    return [(a, b) for a, b in out if b - a >= 3]


def contact_xi(rho, z, radius, cell, r_frames) -> float:
    """Eq. (33) with µ_wall ℓ_c = µ̄ ∫ V'(ρ) dz on the node grid, mean over frames."""
    if not math.isfinite(radius) or cell.zeta <= 0:
        return math.nan
    vals = []
    for j in r_frames:
        _, V1, _ = contact_potential(rho[j], radius, cell.k_contact, cell.delta)
        dz = np.abs(np.diff(z[j]))
        vals.append(float(np.sum(0.5 * (V1[1:] + V1[:-1]) * dz)))
    m = float(np.mean(vals))
    if m <= 0.0:
        return math.nan         # never in contact over the cycle: no friction to compare
    return 2.0 * cell.mu_bar * m / (cell.zeta * radius ** 3)


def measure_note4(store, cell_params: Mapping | None = None) -> dict[str, np.ndarray]:
    """The quantities of the module doc for every cell of a run store (path or the dict of
    ``store.read_store``)."""
    d = load_run(store)
    g = measure(d)
    t, rho, z = (np.asarray(d[k], dtype=float) for k in ("t", "rho", "z"))
    C = t.shape[0]
    radius = np.asarray(d["capillary_radius"], dtype=float)
    u = np.asarray(d["u"], dtype=float)
    keys = ("c", "theta_star", "xi", "v_s", "v_f", "v_sim", "v_note4", "v_s_note4",
            "v_f_note4", "contact_frames")
    out = {k: np.full(C, math.nan) for k in keys}
    mid = (u >= 0.25) & (u <= 0.75)
    for c in range(C):
        r = radius[c]
        F = int(g["frames_per_cycle"][c])
        nc = (t.shape[1] - 1) // F
        if not (np.isfinite(r) and g["gait_valid"][c] and nc >= 1):
            continue
        a, b = (nc - 1) * F, nc * F + 1
        tt, R, Z = t[c, a:b], rho[c, a:b], z[c, a:b]
        ib = np.argmax(R, axis=1)
        zb = Z[np.arange(len(tt)), ib]
        ztip = Z.max(axis=1)
        touch = R.max(axis=1) > CONTACT * r
        runs = _runs(touch)
        out["contact_frames"][c] = float(touch.sum())
        if not runs:
            continue
        slopes, wts = [], []
        for s, e in runs:
            slopes.append(np.polyfit(tt[s:e], zb[s:e] - ztip[s:e], 1)[0])
            wts.append(tt[e - 1] - tt[s])
        cc = float(np.average(slopes, weights=wts))
        thin = R[touch][:, mid]
        thin = thin[thin < 0.9 * r]
        if thin.size == 0:
            continue
        cos_t = float(np.median(thin)) / r
        th = math.acos(min(max(cos_t, 0.0), 1.0))
        cell = cell_config(d["attrs"], c)[0] if cell_params is None else cell_params[c]
        xi = contact_xi(rho[c], z[c], r, cell, range(a, a + F))
        vs, _ = wall_sliding(tt, R, Z, r)
        vf = float(np.mean(np.asarray(d["flow_rate"][c, a:a + F], dtype=float))) / (math.pi * r * r)
        out.update({})
        out["c"][c], out["theta_star"][c], out["xi"][c] = cc, th, xi
        out["v_s"][c], out["v_f"][c], out["v_sim"][c] = vs, vf, g["speed_last"][c]
        if 0 < th < math.pi / 2 and np.isfinite(xi):
            pp = power_phase(th, cc, xi)
            out["v_note4"][c], out["v_s_note4"][c], out["v_f_note4"][c] = pp.v, pp.v_s, pp.v_f
    return out


def note4_table(store) -> str:
    """A Markdown table of :func:`measure_note4` for the confined cells of a store."""
    d = load_run(store)
    m = measure_note4(d)
    names = d.get("name", [str(i) for i in range(len(m["c"]))])
    conf = np.asarray(d["confinement"], dtype=float)
    lines = ["| cell | d | θ* [°] | c [µm/s] | ξ | v_s sim / Eq. 39 | v_f sim / Eq. 40 | "
             "v sim / Eq. 41 [µm/s] |", "|---|---|---|---|---|---|---|---|"]
    for i, n in enumerate(names):
        if not np.isfinite(conf[i]):
            continue
        f = lambda x, p=3: "–" if not np.isfinite(x) else f"{x:.{p}g}"  # noqa: E731
        lines.append(f"| {n} | {conf[i]:g} | {f(math.degrees(m['theta_star'][i]))} | "
                     f"{f(m['c'][i])} | {f(m['xi'][i])} | {f(m['v_s'][i])} / "
                     f"{f(m['v_s_note4'][i])} | {f(m['v_f'][i])} / {f(m['v_f_note4'][i])} | "
                     f"{f(m['v_sim'][i])} / {f(m['v_note4'][i])} |")
    return "\n".join(lines)
