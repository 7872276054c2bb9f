"""Gait figures of a store (matplotlib Agg through ``matplotlib.figure.Figure``; no pyplot).

Every function takes ``store`` — a store path or the dict ``store.read_store`` gives — and
the output ``path``, writes one file and returns its path as a string.

* :func:`kymograph` — ρ along the axis over time (lab frame), the wall contact outlined.
* :func:`activation_map` — the force-free motor velocity v⁰(σ, t) over one cycle.
* :func:`speed_vs_confinement` — ``speed_last`` of :func:`warp_metaboly.gait.measure` against
  d_cap/d_cell; failed cells marked, the unconfined cells in a panel of their own.
* :func:`speed_vs_local_confinement` — per-cycle speed against the local d_cap/d_cell
  2r(z̄)/d_cell where the cell is (a taper, a wall profile), with the wall r(z) above.
* :func:`animation` — GIF of ±ρ(z) in the capillary over the stored frames.
"""
from __future__ import annotations

import math
from typing import Mapping

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .activation import bulge, v0
from .benchio import declutter
from .config import cell_config  # re-exported: figures.cell_config is a public path
from .gait import CONTACT_FACTOR, OK_STATUS, measure
from .gait import speed_vs_local_confinement as gait_speed_vs_local_confinement
from .geometry import reference
from .plot import format_time
from .store import read_store
from .wall import store_wall_radius

__all__ = ["load", "kymograph", "activation_map", "speed_vs_confinement",
           "speed_vs_local_confinement", "animation", "cell_config", "rho_on_z_grid",
           "format_time"]

WALL_COLOR = "0.6"


def load(store) -> dict:
    """``read_store(store)`` for a path; a mapping is returned as is."""
    if isinstance(store, Mapping):
        return store
    return read_store(store)


def _label(d, cell: int) -> str:
    names = d.get("name")
    name = str(names[cell]) if names is not None else f"cell {cell}"
    conf = float(np.asarray(d["confinement"])[cell]) if "confinement" in d else math.nan
    cs = "unconfined" if not np.isfinite(conf) else f"d_cap/d_cell = {conf:g}"
    return f"{name} ({cs})"


def _check_cell(d, cell: int) -> int:
    C = np.asarray(d["t"]).shape[0]
    if not -C <= cell < C:
        raise IndexError(f"cell {cell} outside the store's {C} cells")
    return cell % C


def rho_on_z_grid(rho: np.ndarray, z: np.ndarray, zb: np.ndarray) -> np.ndarray:
    """ρ of one generating curve (nodes ``rho``, ``z``) at the axial positions ``zb``:
    linear along each segment between nodes, the largest where several segments cover a
    position (the outer surface), NaN outside the body."""
    rho, z = np.asarray(rho, float), np.asarray(z, float)
    z0, z1, r0, r1 = z[:-1, None], z[1:, None], rho[:-1, None], rho[1:, None]
    lo, hi = np.minimum(z0, z1), np.maximum(z0, z1)
    inside = (zb[None, :] >= lo) & (zb[None, :] <= hi)
    dz = z1 - z0
    w = np.where(np.abs(dz) > 0, (zb[None, :] - z0) / np.where(dz == 0, 1.0, dz), 0.0)
    val = np.where(inside, r0 + w * (r1 - r0), -np.inf)
    out = val.max(axis=0)
    return np.where(np.isfinite(out), out, np.nan)


def _save(fig: Figure, path, dpi: int = 130) -> str:
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=dpi)
    return str(path)


# ---------------------------------------------------------------------------------------


def _frames_of(d, c):
    """Cell ``c``'s finite frames: t, ρ and z on the node grid, centroid, wall radius."""
    t = np.asarray(d["t"][c], float)
    rho, z = np.asarray(d["rho"][c], float), np.asarray(d["z"][c], float)
    ok = np.isfinite(t) & np.all(np.isfinite(z), axis=1)
    zc = np.asarray(d["centroid_z"][c], float)[ok]
    r = float(np.asarray(d["capillary_radius"], float)[c])
    return t[ok], rho[ok], z[ok], zc, r

def kymograph(store, path, cell: int = 0, n_bins: int = 400) -> str:
    """Radius ρ(z, t) of cell ``cell`` in the lab frame: an image on a (time, z-bin) grid
    (z across, t up; NaN — outside the body — white), the centroid's path dashed, and
    where the cell presses on the capillary wall (ρ > 0.995 r) outlined in black; the wall
    radius r is marked on the colour bar."""
    d = load(store)
    c = _check_cell(d, cell)
    t, rho, z, zc, r = _frames_of(d, c)
    pad = 2.0
    edges = np.linspace(z.min() - pad, z.max() + pad, n_bins + 1)
    mids = 0.5 * (edges[1:] + edges[:-1])
    img = np.stack([rho_on_z_grid(rho[j], z[j], mids) for j in range(len(t))])
    if len(t) > 1:
        te = np.concatenate([[t[0] - 0.5 * (t[1] - t[0])], 0.5 * (t[1:] + t[:-1]),
                             [t[-1] + 0.5 * (t[-1] - t[-2])]])
    else:
        te = np.array([t[0] - 0.5, t[0] + 0.5])
    fig = Figure(figsize=(8, 5))
    ax = fig.add_subplot()
    vmax = np.nanmax(img)
    if np.isfinite(r):
        vmax = max(vmax, r)
    m = ax.pcolormesh(edges, te, img, cmap="viridis", vmin=0.0, vmax=vmax, shading="flat")
    ax.plot(zc, t, "--", color="magenta", lw=1.2, label="centroid")
    cb = fig.colorbar(m, ax=ax)
    cb.set_label("ρ [µm]")
    if np.isfinite(r):
        rz = store_wall_radius(d, c)(mids)                            # r(z) of the wall at the bins
        contact = np.where(np.isfinite(img), img, 0.0) > CONTACT_FACTOR * rz[None, :]
        if contact.any() and len(t) > 1:
            ax.contour(mids, t, contact.astype(float), levels=[0.5], colors="k",
                       linewidths=1.0)
        ax.plot([], [], "k-", lw=1.0, label=f"wall contact (ρ > {CONTACT_FACTOR} r(z))")
        cb.ax.axhline(r, color="r", lw=2)
        cb.ax.text(1.6, r, " r", color="r", va="center", transform=cb.ax.get_yaxis_transform())
        title = f"wall radius r = {r:.3g} µm (red on the colour bar)"
        if np.ptp(rz) > 1e-9 * r:
            title = (f"wall radius r(z) = {np.min(rz):.3g}–{np.max(rz):.3g} µm over the "
                     f"window, r(0) = {r:.3g} µm (red on the colour bar)")
    else:
        title = "no wall"
    ax.legend(loc="upper left", fontsize=7, framealpha=0.7)
    ax.set_xlabel("z [µm] (lab frame)")
    ax.set_ylabel("t [s]")
    ax.set_title(f"Kymograph of ρ: {_label(d, c)}\n{title}", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


# ---------------------------------------------------------------------------------------

def activation_map(store, path, cell: int = 0, n_times: int = 120) -> str:
    """The force-free sliding velocity v⁰(σ, t) [µm/s] of the motors of cell ``cell`` over
    one activation cycle t ∈ [0, T] (after the preparation ramp: ramp = 1), computed by
    :func:`warp_metaboly.activation.v0` at the quadrature points σ_q of the reference
    (σ: reference arc-length fraction, 0 posterior pole, 1 anterior pole) with the volume
    weights W_q of ``geometry.reference`` — what the solver uses. The cell's Cell and
    Numerics come from the store's config attrs."""
    d = load(store)
    c = _check_cell(d, cell)
    cellp, num = cell_config(d["attrs"], c)
    ref = reference(num.n_el, num.n_gauss, num.pole_grading, *cellp.reference_shape)
    sig, W = np.asarray(ref.sigma), np.asarray(ref.volume_weight)
    act = cellp.activation
    T = act.period
    ts = np.linspace(0.0, T, n_times + 1)
    V = np.stack([v0(sig, tt, act, strip_width=cellp.strip_width, v_max=cellp.v_max,
                     weights=W, rest_shear=cellp.rest_shear,
                     envelope_p=cellp.rest_shear_envelope) for tt in ts])
    B = np.stack([bulge(sig, tt, act)[0] for tt in ts])
    se = np.concatenate([[0.0], 0.5 * (sig[1:] + sig[:-1]), [1.0]])
    te = np.concatenate([[ts[0]], 0.5 * (ts[1:] + ts[:-1]), [ts[-1]]])
    fig = Figure(figsize=(8, 4.6))
    ax = fig.add_subplot()
    lim = float(np.nanmax(np.abs(V))) or cellp.v_max
    m = ax.pcolormesh(se, te, V, cmap="RdBu_r", vmin=-lim, vmax=lim, shading="flat")
    if act.kind != "none" and np.nanmax(B) > 0.5 * act.shear:
        ax.contour(sig, ts, B, levels=[0.5 * act.shear], colors="k", linewidths=0.6)
        ax.plot([], [], "k-", lw=0.6, label=f"bulge B(σ, t) = A/2 = {0.5 * act.shear:g}")
    cb = fig.colorbar(m, ax=ax)
    cb.set_label("v⁰ [µm/s]")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, T)
    ax.set_xlabel("σ  (reference arc length: 0 posterior pole → 1 anterior pole)")
    ax.set_ylabel("t [s]  (one cycle after preparation)")
    ax.legend(loc="upper right", fontsize=7, framealpha=0.8)
    ax.set_title(f"Force-free motor velocity v⁰(σ, t): {_label(d, c)}\n"
                 f"{act.kind}, shear {act.shear:g}, width {act.width:g}, T = {T:g} s, "
                 f"direction {act.direction:+d}, |v⁰| ≤ v_max = {cellp.v_max:g} µm/s",
                 fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


# ---------------------------------------------------------------------------------------

def speed_vs_confinement(store, path, gait: Mapping | None = None) -> str:
    """``speed_last`` [µm/s] (mean speed over the last full cycle) against d_cap/d_cell.

    Markers say what the solver reported, not how accurate the speed is (a resolution
    study tells that): filled circle — the solver converged at every step; open circle —
    some steps needed recovery (status 5) but none failed; red cross — a failed or
    unconverged step (status other than 1, 5: ``gait_valid`` False), drawn at its unmasked
    speed (or at 0, on the axis, if that is not finite). The points are not joined: the
    confinements of a run are a handful of values, and a line between them would invent the
    speed in between. Unconfined cells (no wall) are in the right-hand panel, on the same
    speed axis. Where the store has ``speed_error_estimate`` (:mod:`warp_metaboly.error_estimate`)
    each speed carries it as a grey error bar. ``gait``: a precomputed :func:`gait.measure`
    dict."""
    d = load(store)
    g = measure(d) if gait is None else gait
    conf = np.asarray(d["confinement"], float)
    v = np.asarray(g["speed_last"], float)
    status = np.asarray(d["status"])
    valid = np.asarray(g["gait_valid"], bool)
    recovered = valid & np.any(status == OK_STATUS[1], axis=1)
    names = d.get("name")
    fig = Figure(figsize=(7, 4.2))
    gs = fig.add_gridspec(1, 2, width_ratios=[5, 1], wspace=0.05)
    ax = fig.add_subplot(gs[0])
    axf = fig.add_subplot(gs[1], sharey=ax)
    free = ~np.isfinite(conf)
    ypl = np.where(np.isfinite(v), v, 0.0)
    kinds = [("solver converged at every step", valid & ~recovered,
              dict(marker="o", color="C0", ls="none")),
             ("solver recovered some steps", recovered,
              dict(marker="o", mfc="none", color="C0", ls="none")),
             ("solver failed / did not converge", ~valid,
              dict(marker="x", color="red", ms=9, mew=2, ls="none"))]
    order = np.argsort(np.where(free, np.inf, conf))
    cf = [i for i in order if not free[i]]
    if "speed_error_estimate" in d:
        err = np.asarray(d["speed_error_estimate"], float)
        bars = dict(fmt="none", ecolor="0.45", elinewidth=1.0, capsize=3, zorder=1)
        ax.errorbar(conf[cf], ypl[cf], yerr=err[cf], label="estimated discretization error",
                    **bars)
        fidx_ = np.nonzero(free)[0]
        axf.errorbar(np.arange(len(fidx_)), ypl[fidx_], yerr=err[fidx_], **bars)
    for label, mask, kw in kinds:
        sel = mask & ~free
        ax.plot(conf[sel], ypl[sel], label=label if sel.any() else None, **kw)
        self_free = np.nonzero(mask & free)[0]
        axf.plot(np.arange(len(self_free)), ypl[self_free], **kw)
    fidx = np.nonzero(free)[0]
    axf.set_xticks(range(len(fidx)))
    axf.set_xticklabels([str(names[i]) if names is not None else str(i) for i in fidx],
                        rotation=45, fontsize=7)
    axf.set_xlim(-0.8, max(len(fidx), 1) - 0.2)
    axf.set_title("unconfined", fontsize=8)
    axf.tick_params(labelleft=False)
    for a in (ax, axf):
        a.axhline(0.0, color="k", lw=0.5)
        a.grid(alpha=0.3)
    marks = []
    if names is not None:
        for i in cf:
            marks.append(ax.annotate(str(names[i]), (conf[i], ypl[i]),
                                     textcoords="offset points", xytext=(4, 4), fontsize=7))
    if cf:
        span = float(np.ptp(conf[cf])) or 1.0
        ax.set_xlim(np.min(conf[cf]) - 0.08 * span, np.max(conf[cf]) + 0.15 * span)
    ax.set_xlabel("confinement d_cap / d_cell")
    ax.set_ylabel("speed over the last cycle [µm/s]")
    ax.legend(fontsize=7, loc="best")
    ax.set_title("Crawling speed vs confinement (markers: the solver's status)", fontsize=9)
    fig.subplots_adjust(left=0.11, right=0.97, bottom=0.17, top=0.9)
    if marks:
        declutter(fig, marks, offsets=((4, 4), (4, -11), (-30, 4), (-30, -11), (4, 14)))
    return _save(fig, path)


# ---------------------------------------------------------------------------------------

def speed_vs_local_confinement(store, path, local: Mapping | None = None) -> str:
    """Speed of every cycle [µm/s] against the local confinement d_cap/d_cell = 2r(z̄)/d_cell
    at the cycle's mean centroid z̄ (``gait.speed_vs_local_confinement``), one line per
    cell with a wall (arrows: the order of the cycles; the first cycle, a transient from the
    rest shape, hollow), failed cells left out (named in the title); below, the walls r(z)
    over the cells' excursions with the centroid path marked. z̄ is one point of a cell some
    60 µm long: where the wall changes within a cell length, the confinement the cell feels
    is not the local value at z̄. ``local``: a precomputed ``gait.speed_vs_local_confinement``
    dict."""
    d = load(store)
    s = gait_speed_vs_local_confinement(d) if local is None else local
    names = d.get("name")
    C = s["speed"].shape[0]
    fig = Figure(figsize=(7, 6.4))
    ax, axw = fig.subplots(2, 1, gridspec_kw=dict(height_ratios=[3, 2]))
    failed = []
    transient = False
    for c in range(C):
        lab = str(names[c]) if names is not None else f"cell {c}"
        if not s["gait_valid"][c]:
            failed.append(lab)
            continue
        x, v = s["local_confinement"][c], s["speed"][c]
        ok = np.isfinite(x) & np.isfinite(v)
        if not ok.any():
            continue
        (ln,) = ax.plot(x[ok], v[ok], "o-", ms=4, lw=1.0, label=lab)
        xs, vs = x[ok], v[ok]
        if xs.size > 1:     # the first cycle starts from the rest shape: not yet the gait
            ax.plot(xs[:1], vs[:1], "o", ms=5, mfc="white", mec=ln.get_color(), zorder=3)
            transient = True
        for k in range(len(xs) - 1):
            ax.annotate("", (xs[k + 1], vs[k + 1]), (xs[k], vs[k]),
                        arrowprops=dict(arrowstyle="->", color=ln.get_color(), lw=0.8))
        zc = np.asarray(d["centroid_z"][c], float)
        zc = zc[np.isfinite(zc)]
        if zc.size:
            lo, hi = float(zc.min()) - 30.0, float(zc.max()) + 30.0
            zz = np.linspace(lo, hi, 241)
            axw.plot(zz, store_wall_radius(d, c)(zz), color=ln.get_color(), lw=1.2)
            zb = s["cycle_centroid"][c][ok]
            axw.plot(zb, store_wall_radius(d, c)(zb), "o", color=ln.get_color(), ms=4)
    ax.axhline(0.0, color="k", lw=0.5)
    ax.grid(alpha=0.3)
    ax.set_xlabel("local confinement d_cap / d_cell = 2 r(z̄) / d_cell")
    ax.set_ylabel("speed over the cycle [µm/s]")
    title = "Crawling speed vs local confinement (one point per cycle)"
    if failed:
        title += f"\nleft out (solver failure): {', '.join(failed)}"
    ax.set_title(title, fontsize=9)
    if transient:
        ax.plot([], [], "o", ms=5, mfc="white", mec="0.3",
                label="first cycle (a transient from the rest shape)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="best")
    axw.set_xlabel("z [µm] (lab frame)")
    axw.set_ylabel("wall r(z) [µm]")
    axw.set_title("walls; dots: mean centroid of each cycle", fontsize=8)
    axw.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def animation(store, path, cell: int = 0, fps: int = 8, dpi: int = 100) -> str:
    """GIF (``matplotlib.animation.PillowWriter``) of the generating curve ±ρ(z) of cell
    ``cell`` over all stored frames, in the lab frame, inside its capillary (grey walls at
    ±r), with the centroid marked and the time in the title."""
    from matplotlib.animation import PillowWriter   # loaded only for a GIF
    d = load(store)
    c = _check_cell(d, cell)
    t, rho, z, zc, r = _frames_of(d, c)
    lo, hi = z.min() - 3.0, z.max() + 3.0
    ymax = max(np.nanmax(rho), r if np.isfinite(r) else 0.0) + 1.5
    fig = Figure(figsize=(8, 8 * 2 * ymax / (hi - lo) + 0.9))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    if np.isfinite(r):
        zz = np.linspace(lo, hi, 241)
        rz = store_wall_radius(d, c)(zz)                              # the wall's r(z)
        ymax = max(ymax, float(np.max(rz)) + 1.5)
        ax.fill_between(zz, rz, ymax, color=WALL_COLOR)
        ax.fill_between(zz, -ymax, -rz, color=WALL_COLOR)
    (up,) = ax.plot([], [], "C0-", lw=1.5)
    (dn,) = ax.plot([], [], "C0-", lw=1.5)
    (cen,) = ax.plot([], [], "r|", ms=12, mew=2)
    (trace,) = ax.plot([], [], "r-", lw=0.6, alpha=0.6)
    ax.set_xlim(lo, hi)
    ax.set_ylim(-ymax, ymax)
    ax.set_aspect("equal")
    ax.set_xlabel("z [µm] (lab frame)")
    ax.set_ylabel("±ρ [µm]")
    title = ax.set_title("", fontsize=9)
    fig.tight_layout()
    writer = PillowWriter(fps=fps)
    with writer.saving(fig, str(path), dpi):
        for j in range(len(t)):
            up.set_data(z[j], rho[j])
            dn.set_data(z[j], -rho[j])
            cen.set_data([zc[j]], [0.0])
            trace.set_data(zc[: j + 1], np.zeros(j + 1))
            title.set_text(f"{_label(d, c)}   t = {format_time(t[j]):>6} s   "
                           f"centroid z = {zc[j] - zc[0]:+.2f} µm from start")
            writer.grab_frame()
    return str(path)
