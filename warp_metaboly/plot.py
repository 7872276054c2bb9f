"""Figures (matplotlib, Agg; no display needed)."""
from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from .store import read_store
from .wall import store_wall_radius


def format_time(t: float, digits: int = 2) -> str:
    """``t`` with ``digits`` decimals and no negative zero: a time a rounding error below 0
    (the first frame of a run) reads "0.00", not "-0.00"."""
    s = f"{t:.{digits}f}"
    return s[1:] if s.startswith("-") and float(s) == 0.0 else s


def _load(source):
    """Frames, or a store path → dict of arrays; the dict ``read_store`` gives as is."""
    if isinstance(source, (str, bytes)) or hasattr(source, "__fspath__"):
        return read_store(source)
    if isinstance(source, dict):
        return source
    d = {k: source[k] for k in ("t", "rho", "z", "centroid_z")}
    d["capillary_radius"] = source.attrs.get("capillary_radius")
    d["name"] = source.attrs.get("names")
    d["period"] = source.attrs.get("period")
    return d


def plot_shapes(source, path, n_shapes: int = 8, cycle: int = -1) -> str:
    """Generating curves ±ρ(z) over one activation cycle, one panel per cell, inside their
    capillaries (walls in grey). ``source``: a store path or the dict ``read_store`` gives."""
    d = _load(source)
    rho, z, t = np.asarray(d["rho"]), np.asarray(d["z"]), np.asarray(d["t"])
    C, T = rho.shape[:2]
    radius = np.asarray(d.get("capillary_radius"), dtype=float) if d.get("capillary_radius") is not None else np.full(C, np.nan)
    names = d.get("name")
    period = np.asarray(d.get("period"), dtype=float) if d.get("period") is not None else None
    fig = Figure(figsize=(9, 1.6 * C + 1.0), layout="constrained")
    axes = fig.subplots(C, 1, squeeze=False)[:, 0]
    for c, ax in enumerate(axes):
        tc = t[c]
        ok = np.isfinite(tc)
        if not ok.any():
            continue
        tmax = np.nanmax(tc)
        T_c = period[c] if period is not None else (tmax - np.nanmin(tc))
        start = max(np.nanmin(tc), tmax - T_c) if cycle == -1 else cycle * T_c
        sel = np.where(ok & (tc >= start - 1e-9) & (tc <= start + T_c + 1e-9))[0]
        if len(sel) > n_shapes:
            sel = sel[np.linspace(0, len(sel) - 1, n_shapes).round().astype(int)]
        colors = [(0.1 + 0.8 * i / max(len(sel) - 1, 1), 0.2, 0.9 - 0.8 * i / max(len(sel) - 1, 1))
                  for i in range(len(sel))]
        for col, j in zip(colors, sel):
            ax.plot(z[c, j], rho[c, j], color=col, lw=1.0)
            ax.plot(z[c, j], -rho[c, j], color=col, lw=1.0, label=f"t = {format_time(tc[j], 1)} s")
        r = radius[c] if c < len(radius) else np.nan
        lo, hi = np.nanmin(z[c, sel]) - 3, np.nanmax(z[c, sel]) + 3
        if np.isfinite(r):
            zz = np.linspace(lo, hi, 241)
            rz = store_wall_radius(d, c)(zz)                          # the wall's r(z)
            ax.fill_between(zz, rz, rz + 1.0, color="0.7")
            ax.fill_between(zz, -rz - 1.0, -rz, color="0.7")
        ax.set_xlim(lo, hi)
        ax.set_aspect("equal")
        label = names[c] if names is not None else f"cell {c}"
        ax.set_ylabel(f"{label}\nρ [µm]", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[-1].set_xlabel("z [µm]")
    handles, labels = axes[0].get_legend_handles_labels()
    if handles:     # above the panels, inside the canvas whatever the number of cells
        fig.legend(handles, labels, fontsize=6, ncol=min(len(handles), 8),
                   loc="outside upper left", frameon=False)
    fig.savefig(path, dpi=130)
    return str(path)
