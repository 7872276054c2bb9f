"""Phase diagrams of a sweep store: body lengths per cycle over confinement × ξ and
confinement × activation amplitude (``warp-metaboly plot STORE --kind phase``).

Both panels colour each point by ``body_lengths_per_cycle`` (diverging map centred at 0:
red forwards, blue backwards). Left: x = d_cap/d_cell, y = the point's measured ξ
(``sweep_store.SUMMARIES["xi"]``, log axis) — ξ is an outcome, not a grid axis, so the
points are drawn as squares where they fall. Right: x = d_cap/d_cell, y = the activation
shear amplitude; cells of the (confinement, amplitude) grid show the median over the other
swept parameters, with the number of points aggregated in the title. A sweep of one amplitude
has no second axis to map, so the right panel is then the speed against confinement: per
confinement the median over the other swept parameters (line) and their range (band,
:func:`confinement_profile`). Points without a valid
gait (failed, unconverged, or no full cycle) are red crosses; free cells (no wall) are
counted in the title, not drawn; the SI's Movie S13 confinements 0.875, 1.0, 1.375, 1.8 are
ringed in black where the sweep has them. Points whose speed is still changing between the
last two cycles (:func:`still_changing`: not yet on the limit cycle, so the colour is a
transient's speed) are outlined by orange diamonds, and a confinement or grid cell that holds
one is marked the same way on the right. Points whose speed-error estimate
(``speed_error_estimate``, :mod:`warp_metaboly.error_estimate`) exceeds the target
(:func:`store_target`: the store's ``numerics.speed_rtol``, else
:data:`~warp_metaboly.error_estimate.SPEED_RTOL`) of their speed are framed by purple
crosses (:func:`over_target`; estimates below :data:`ERROR_FLOOR` body lengths per cycle are
not marked), and the confinements or tiles on the right that hold one by purple squares; a
store written without the estimate marks none.
"""
from __future__ import annotations

import os

import numpy as np
from matplotlib.collections import PatchCollection
from matplotlib.colors import TwoSlopeNorm
from matplotlib.patches import Rectangle
from matplotlib.figure import Figure

from .benchio import store_device_label
from .error_estimate import SPEED_RTOL
from .sweep_store import load_points, numerics_keys

__all__ = ["MOVIE_S13_CONFINEMENTS", "SETTLE_RTOL", "SETTLE_FLOOR", "confinement_profile",
           "changing_points", "grid_runs", "phase_diagram", "still_changing", "over_target"]

MOVIE_S13_CONFINEMENTS = (0.875, 1.0, 1.375, 1.8)

#: A point's speed is "still changing" where its displacement per cycle differs between the
#: last two cycles by more than SETTLE_RTOL of the last one's ...
SETTLE_RTOL = 0.05
#: ... or, for a cell that barely moves, of SETTLE_FLOOR body lengths per cycle (a change
#: of 0.0025 body lengths, 0.15 µm per cycle for the 60 µm cell): below that a change is the
#: drift of a cell out of contact through the gauge drag (D6), not a gait that has yet to
#: settle. Measured in the phase spec on CPU beyond the wall's reach (d ≥ 1.875): 0.0008
#: body lengths per cycle changing by 0.001 between cycles 2 and 3 at n_el 20; 0.0013,
#: changing by 0.0012–0.0015, at n_el 32–48. Where the bulge first touches (d = 1.85, n_el
#: 32) cycles 3 and 4 differ by 0.0066: flagged.
SETTLE_FLOOR = 0.05
_CHANGING = dict(marker="D", mfc="none", mec="darkorange", ms=8, mew=1.4, ls="none",
                 label=f"speed still changing (> {SETTLE_RTOL:.0%} between the last 2 cycles)")

#: Estimates below ERROR_FLOOR body lengths per cycle are not marked whatever the speed: a cell
#: that does not crawl (below d ≈ 0.85, beyond the wall's reach) has a relative error of no
#: meaning, and its absolute one is below what the figure can show (0.005 body lengths is
#: 0.3 µm per cycle for the 60 µm cell).
ERROR_FLOOR = 0.005
_OVER = dict(marker="s", mfc="none", mec="purple", ms=12, mew=1.2, ls="none")
# on the ξ map most points of a coarse sweep can be over the target: a small cross keeps
# each point's colour visible
_OVER_POINT = dict(marker="x", color="purple", ms=3.5, mew=0.7, ls="none")


def store_target(attrs: dict) -> float:
    """The speed error target of a sweep store's figures: the ``numerics.speed_rtol`` its
    points were resolved for (the tightest over its numerics blocks), else
    :data:`SPEED_RTOL`."""
    blocks = list(attrs.get("numerics_blocks") or []) + [attrs.get("numerics") or {}]
    given = [float(b.get("speed_rtol") or 0.0) for b in blocks]
    given = [g for g in given if g > 0]
    return min(given) if given else SPEED_RTOL


def _over_label(rtol: float) -> str:
    return f"speed error estimate > {rtol:.0%} of the speed"


def over_target(d: dict, rtol: float = SPEED_RTOL, floor: float = ERROR_FLOOR) -> np.ndarray:
    """(point,) bool of a loaded sweep store: ``speed_error_estimate > rtol·|speed|`` and above
    ``floor`` body lengths per cycle (False where any is NaN, and everywhere in a store without
    the estimate)."""
    n = len(d["status"])
    if "speed_error_estimate" not in d:
        return np.zeros(n, dtype=bool)
    est = np.asarray(d["speed_error_estimate"], dtype=float)
    v = np.abs(np.asarray(d["speed"], dtype=float))
    scale = np.asarray(d["activation_period"], dtype=float) / np.asarray(d["body_length"],
                                                                         dtype=float)
    with np.errstate(invalid="ignore"):
        return (np.isfinite(est) & np.isfinite(v) & (est > rtol * v)
                & (est * scale > floor))


def still_changing(speed_cycle, period, body_length, rtol: float = SETTLE_RTOL,
                   floor: float = SETTLE_FLOOR) -> np.ndarray:
    """(point,) bool: True where the last two full cycles' displacements, in body lengths,
    differ by more than ``rtol · max(|last|, floor)``. ``speed_cycle`` (point, cycle) in µm/s
    (the sweep store's array), ``period`` in s, ``body_length`` in µm. Points with fewer than
    two finite cycle speeds are not judged (False): one cycle says nothing about the next."""
    s = np.atleast_2d(np.asarray(speed_cycle, dtype=float))
    if s.shape[1] < 2:
        return np.zeros(s.shape[0], dtype=bool)
    with np.errstate(invalid="ignore", divide="ignore"):   # NaN compares False: not judged
        scale = np.asarray(period, dtype=float) / np.asarray(body_length, dtype=float)
        last, prev = s[:, -1] * scale, s[:, -2] * scale
        return np.abs(last - prev) > rtol * np.maximum(np.abs(last), floor)


# the figure's data source (tests replace it)
_load = load_points


def _norm(v: np.ndarray) -> TwoSlopeNorm:
    fin = v[np.isfinite(v)]
    m = float(np.max(np.abs(fin))) if fin.size else 1.0
    m = m or 1.0
    return TwoSlopeNorm(vmin=-m, vcenter=0.0, vmax=m)


def grid_runs(x, gap: float = 1.5) -> list[np.ndarray]:
    """Indices of the sorted values ``x`` split into runs of grid neighbours: a run breaks
    where the step exceeds ``gap`` times the smallest step. A line is drawn only along a
    run; across a wider step nothing was computed, and a line there would invent a trend."""
    x = np.asarray(x, dtype=float)
    if x.size < 2:
        return [np.arange(x.size)]
    d = np.diff(x)
    step = d[d > 0].min() if np.any(d > 0) else 1.0
    cut = np.flatnonzero(d > gap * step) + 1
    return np.split(np.arange(x.size), cut)


def _ring_s13(ax, x, y, keep):
    hit = keep & np.isin(np.round(x, 6), np.round(MOVIE_S13_CONFINEMENTS, 6))
    if hit.any():
        ax.plot(x[hit], y[hit], "o", mfc="none", mec="k", ms=5, mew=0.8,
                label="Movie S13 confinement")
    return hit.any()


def confinement_profile(conf, value, valid, flag=None) -> dict[str, np.ndarray]:
    """Per distinct confinement (``x``, ascending): the median, minimum and maximum of
    ``value`` over the ``valid`` points there (NaN where none is valid), the number of points
    (``n``), whether any point there is not valid (``failed``) and, given a boolean ``flag``
    per point, whether any point there is flagged (``flagged``). Non-finite confinements
    (free cells) are left out."""
    conf, value, valid = (np.asarray(a) for a in (conf, value, valid))
    flag = np.zeros(conf.shape, dtype=bool) if flag is None else np.asarray(flag, dtype=bool)
    keep = np.isfinite(conf)
    xs = np.unique(conf[keep])
    out = {k: np.full(xs.size, np.nan) for k in ("median", "min", "max")}
    out["n"] = np.zeros(xs.size, dtype=int)
    out["failed"] = np.zeros(xs.size, dtype=bool)
    out["flagged"] = np.zeros(xs.size, dtype=bool)
    for j, x in enumerate(xs):
        sel = keep & (conf == x)
        good = sel & valid.astype(bool) & np.isfinite(value)
        out["n"][j] = int(sel.sum())
        out["failed"][j] = bool((sel & ~valid.astype(bool)).any())
        out["flagged"][j] = bool((sel & flag).any())
        if good.any():
            v = value[good]
            out["median"][j], out["min"][j], out["max"][j] = np.median(v), v.min(), v.max()
    out["x"] = xs
    return out


def point_masks(d: dict):
    """(valid, done, walled, changing) of a loaded store: a valid gait, computed, in a wall,
    and valid in a wall with a speed still changing."""
    conf, status = d["confinement"].astype(float), d["status"]
    valid = d["gait_valid"].astype(bool) & (status >= 0)
    done = status >= 0
    walled = np.isfinite(conf) & done
    changing = valid & walled & still_changing(d["speed_cycle"], d["activation_period"],
                                               d["body_length"])
    return valid, done, walled, changing


def changing_points(store) -> np.ndarray:
    """Indices of the points of a sweep store, in a wall with a valid gait, whose speed is
    still changing between the last two cycles (:func:`still_changing`)."""
    return np.flatnonzero(point_masks(_load(store))[3])


def _speed_against_confinement(ax, conf, bl, valid, walled, shear, changing, over, label):
    prof = confinement_profile(np.where(walled, conf, np.nan), bl, valid, changing)
    above = confinement_profile(np.where(walled, conf, np.nan), bl, valid, over)["flagged"]
    xs = prof["x"]
    band = dict(color="C3", alpha=0.2, lw=0, label="range over the other swept parameters")
    line = dict(color="C3", ms=4, lw=1.2, label="median")
    for run in grid_runs(xs):       # lines along runs of grid neighbours only
        if run.size > 1:
            ax.fill_between(xs[run], prof["min"][run], prof["max"][run], **band)
        else:
            ax.vlines(xs[run], prof["min"][run], prof["max"][run], color="C3", alpha=0.4,
                      lw=4, label=band["label"])
        ax.plot(xs[run], prof["median"][run], "-o", **line)
        band["label"] = line["label"] = None
    ax.axhline(0.0, color="0.5", lw=0.6)
    f = prof["failed"]
    if f.any():
        ax.plot(xs[f], np.nan_to_num(prof["median"][f]), "x", color="red", ms=9, mew=2,
                label="has failed / unconverged points")
    ch = prof["flagged"]
    if ch.any():
        ax.plot(xs[ch], np.nan_to_num(prof["median"][ch]), **_CHANGING)
    if above.any():
        ax.plot(xs[above], np.nan_to_num(prof["median"][above]), **_OVER, label=label)
    _ring_s13(ax, xs, prof["median"], np.isfinite(prof["median"]))
    ax.set_xlabel("confinement d_cap / d_cell")
    ax.set_ylabel("body lengths per cycle")
    amp = np.unique(shear[walled])
    ax.set_title(f"speed against confinement (A = {amp[0]:g}; up to {int(prof['n'].max())} "
                 "points per confinement)", fontsize=9)


def _amplitude_map(ax2, conf, bl, valid, walled, shear, xs, ys, norm, changing, over, label):
    """The (confinement, amplitude) heat map: each cell the median over the other swept
    parameters."""
    grid = np.full((len(ys), len(xs)), np.nan)
    counts = np.zeros_like(grid, dtype=int)
    failed = np.zeros_like(grid, dtype=bool)
    moving = np.zeros_like(grid, dtype=bool)
    above = np.zeros_like(grid, dtype=bool)
    for i, y in enumerate(ys):      # each row: the profile over the confinements it holds
        prof = confinement_profile(np.where(walled & (shear == y), conf, np.nan), bl, valid,
                                   changing)
        j = np.searchsorted(xs, prof["x"])
        grid[i, j], counts[i, j], failed[i, j] = prof["median"], prof["n"], prof["failed"]
        moving[i, j] = prof["flagged"]
        above[i, j] = confinement_profile(np.where(walled & (shear == y), conf, np.nan), bl,
                                          valid, over)["flagged"]
    if xs.size and ys.size:
        # one tile per computed (confinement, amplitude), as wide as the grid's smallest
        # step: no colour spreads over values where nothing was computed
        def size(v):
            d = np.diff(v)
            return 0.85 * (d.min() if d.size else 0.1 * max(abs(v[0]), 1.0))
        wx, wy = size(xs), size(ys)
        fi_, fj_ = np.nonzero(np.isfinite(grid))
        tiles = PatchCollection([Rectangle((xs[j] - wx / 2, ys[i] - wy / 2), wx, wy)
                                 for i, j in zip(fi_, fj_)], cmap="RdBu_r", norm=norm,
                                edgecolors="0.6", linewidths=0.3)
        tiles.set_array(grid[fi_, fj_])
        ax2.add_collection(tiles)
        ax2.set_xlim(xs[0] - wx, xs[-1] + wx)
        ax2.set_ylim(ys[0] - wy, ys[-1] + wy)
        fi, fj = np.nonzero(failed)
        if fi.size:
            ax2.plot(xs[fj], ys[fi], "x", color="red", ms=9, mew=2,
                     label="has failed / unconverged points")
        mi, mj = np.nonzero(moving)
        if mi.size:
            ax2.plot(xs[mj], ys[mi], **_CHANGING)
        oi, oj = np.nonzero(above)
        if oi.size:
            ax2.plot(xs[oj], ys[oi], **_OVER, label=label)
        X, Y = np.meshgrid(xs, ys)
        _ring_s13(ax2, X.ravel(), Y.ravel(), np.isfinite(grid.ravel()))
    agg = int(counts.max()) if counts.size else 0
    ax2.set_xlabel("confinement d_cap / d_cell")
    ax2.set_ylabel("activation shear amplitude A")
    ax2.set_title(f"confinement × amplitude (median of up to {agg} points per tile;\n"
                  "blank: nothing computed or no valid gait)", fontsize=9)


def phase_diagram(store, path) -> str:
    """The two-panel phase diagram of a sweep store as a PNG at ``path``; returns the path."""
    fig = _figure(store)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=130)
    return os.fspath(path)


def _figure(store) -> Figure:
    d = _load(store)
    conf = d["confinement"].astype(float)
    bl = d["body_lengths_per_cycle"].astype(float)
    xi = d["xi"].astype(float)
    shear = d["activation_shear"].astype(float)
    valid, done, walled, changing = point_masks(d)
    n_free = int(np.sum(~np.isfinite(conf)))
    norm = _norm(bl[valid & walled])
    fig = Figure(figsize=(11, 4.6))
    ax1, ax2 = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)

    ok = valid & walled & np.isfinite(xi) & (xi > 0)
    sc = ax1.scatter(conf[ok], xi[ok], c=bl[ok], cmap="RdBu_r", norm=norm, marker="s", s=70,
                     edgecolors="0.3", linewidths=0.3)
    bad = walled & ~valid
    if bad.any():
        ybad = np.where(np.isfinite(xi[bad]) & (xi[bad] > 0), xi[bad],
                        np.nanmin(xi[ok]) if ok.any() else 1.0)
        ax1.plot(conf[bad], ybad, "x", color="red", ms=9, mew=2, label="failed / unconverged")
    mark = changing & ok
    if mark.any():
        ax1.plot(conf[mark], xi[mark], **_CHANGING)
    rtol = store_target(d["attrs"])
    label = _over_label(rtol)
    over = over_target(d, rtol) & valid & walled
    if (over & ok).any():
        ax1.plot(conf[over & ok], xi[over & ok], **_OVER_POINT, label=label)
    _ring_s13(ax1, conf, xi, ok)
    nox = valid & walled & ~(np.isfinite(xi) & (xi > 0))
    no_xi = int(np.sum(nox))
    if ok.any():
        ax1.set_yscale("log")
    if no_xi:       # on the bottom edge: ξ is undefined without contact
        ax1.scatter(conf[nox], np.full(no_xi, 0.0), c=bl[nox], cmap="RdBu_r", norm=norm,
                    marker="v", s=50, edgecolors="0.3", linewidths=0.3, clip_on=False,
                    transform=ax1.get_xaxis_transform(), label="no contact (ξ undefined)")
        if (over & nox).any():
            ax1.plot(conf[over & nox], np.zeros(int((over & nox).sum())), clip_on=False,
                     transform=ax1.get_xaxis_transform(),
                     **_OVER_POINT, label=None if (over & ok).any() else label)
    if walled.any():
        lo, hi = float(conf[walled].min()), float(conf[walled].max())
        pad = 0.06 * (hi - lo or 1.0)
        ax1.set_xlim(lo - pad, hi + pad)
    ax1.set_xlabel("confinement d_cap / d_cell")
    ax1.set_ylabel("ξ, measured (friction / hydraulic resistance)")
    ax1.set_title(f"confinement × ξ ({int(ok.sum())} points"
                  + (f", {no_xi} without ξ (no contact or ζ = 0)" if no_xi else "") + ")",
                  fontsize=9)

    xs, ys = np.unique(conf[walled]), np.unique(shear[walled])
    line_panel = ys.size == 1       # one amplitude: no second axis to map
    if line_panel:
        _speed_against_confinement(ax2, conf, bl, valid, walled, shear, changing, over, label)
    else:
        _amplitude_map(ax2, conf, bl, valid, walled, shear, xs, ys, norm, changing, over, label)
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        handles, labels = ax.get_legend_handles_labels()
        if handles:
            right = line_panel and ax is ax2      # the line panel is empty beyond the wall's reach
            ax.legend(fontsize=7, loc="center right" if right else "best", framealpha=0.7)
    if line_panel:      # the colours are the left panel's only: its colour bar beside it
        fig.subplots_adjust(left=0.08, right=0.97, bottom=0.12, top=0.84, wspace=0.42)
        p1 = ax1.get_position()
        cax = fig.add_axes([p1.x1 + 0.01, p1.y0, 0.012, p1.height])
    else:
        fig.subplots_adjust(left=0.08, right=0.89, bottom=0.12, top=0.84, wspace=0.25)
        cax = fig.add_axes([0.91, 0.12, 0.015, 0.72])
    cb = fig.colorbar(sc, cax=cax)
    cb.set_label("body lengths per cycle")
    desc = d["attrs"].get("description") or os.path.basename(os.path.normpath(str(store)))
    mixed = numerics_keys(d["attrs"])      # the medians then run over resolutions too
    devices = d["device"][done] if "device" in d else None
    fig.suptitle(f"{desc}: {int(done.sum())}/{len(conf)} points done on "
                 f"{store_device_label(d['attrs'], devices)}"
                 + (f", {n_free} unconfined not drawn" if n_free else "")
                 + (f", {int(changing.sum())} still changing" if changing.any() else "")
                 + (f", {int(over.sum())} over the {SPEED_RTOL:.0%} error target"
                    if over.any() else "")
                 + (f"; all {', '.join(mixed)} blocks together (see --kind convergence)"
                    if mixed else ""),
                 fontsize=10)
    return fig
