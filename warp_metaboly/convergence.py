"""Resolution studies of a sweep store: the speed against confinement per numerics block
(``warp-metaboly plot STORE --kind convergence``).

A sweep with a ``[grid.numerics]`` table (``n_el``, ``steps_per_cycle``, ``precision``, …)
runs its cells once per numerics block. This module groups the points by block and, per
confinement, takes the median body lengths per cycle over the other swept parameters
(:func:`phase.confinement_profile`). The blocks keep the spec's order, which lists the
numerics axes' values as written, so the **last block is the reference** (write the finest
resolution last); every other block's difference from it is reported relative to the
reference's magnitude, floored at :data:`phase.SETTLE_FLOOR` body lengths per cycle so that
cells out of contact (speeds ~1e-3) do not make noise look like error.
``sweeps/edge_resolution.toml`` is the study that set the phase spec's n_el.
"""
from __future__ import annotations

import os

import numpy as np
from matplotlib.figure import Figure

from .benchio import store_device_label
from .phase import SETTLE_FLOOR, confinement_profile, grid_runs, point_masks
# numerics_keys is re-exported: convergence.numerics_keys is a public path
from .sweep_store import load_points, numerics_block_count, numerics_keys

__all__ = ["convergence_table", "convergence_figure", "format_table", "numerics_keys"]


def convergence_table(store) -> dict:
    """Per numerics block (``labels``, spec order; the last is the reference): the median
    body lengths per cycle at each confinement ``x`` (``median``, blocks × x), the relative
    difference from the reference (``rel``; NaN for the reference itself and where either is
    missing), the number of points without a valid gait (``failed``) and of points still
    changing between the last two cycles (``changing``) and the devices that computed them
    (``device``, for a title). Raises ValueError for a store whose spec has no
    [grid.numerics]."""
    d = load_points(store)
    keys = numerics_keys(d["attrs"])
    if not keys:
        raise ValueError("the store's spec has no [grid.numerics] table: there is one "
                         "numerics, nothing to compare (see sweeps/edge_resolution.toml)")
    valid, done, walled, changing = point_masks(d)
    conf = d["confinement"].astype(float)
    bl = d["body_lengths_per_cycle"].astype(float)
    # the points run block by block, the numerics the slowest axis (sweep.SweepSpec.blocks)
    n_blocks = numerics_block_count(d["attrs"])
    block = np.arange(conf.size) // (conf.size // n_blocks)
    firsts = [int(np.argmax(block == b)) for b in range(n_blocks)]
    xs = np.unique(conf[walled])
    med = np.full((n_blocks, xs.size), np.nan)
    failed = np.zeros(n_blocks, dtype=int)
    n_changing = np.zeros(n_blocks, dtype=int)
    for b in range(n_blocks):
        sel = block == b
        prof = confinement_profile(np.where(sel & walled, conf, np.inf), bl, valid)
        idx = np.searchsorted(xs, prof["x"])
        med[b, idx] = prof["median"]
        failed[b] = int(np.sum(sel & done & ~valid))
        n_changing[b] = int(np.sum(sel & changing))
    ref = med[-1]
    rel = np.abs(med - ref) / np.maximum(np.abs(ref), SETTLE_FLOOR)
    rel[-1] = np.nan
    labels = [", ".join(f"{k} {_fmt(_scalar(d[k][i]))}" for k in keys) for i in firsts]
    device = store_device_label(d["attrs"], d["device"][done] if "device" in d else None)
    return {"keys": keys, "labels": labels, "x": xs, "median": med, "rel": rel,
            "failed": failed, "changing": n_changing, "device": device}


def _scalar(v):
    return v.item() if hasattr(v, "item") else v        # string coordinates come as str


def _fmt(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def format_table(tab: dict) -> str:
    """The table as text: one row per confinement, one column per block (body lengths per
    cycle; the relative difference from the reference in parentheses)."""
    def cell(b, j):
        m, r = tab["median"][b, j], tab["rel"][b, j]
        if not np.isfinite(m):
            return "—"
        return f"{m:.3f}" + (f" ({100 * r:.1f} %)" if np.isfinite(r) else "")
    body = [[cell(b, j) for b in range(len(tab["labels"]))] for j in range(tab["x"].size)]
    w = max([12] + [len(lab) for lab in tab["labels"]] + [len(c) for row in body for c in row])
    rows = [f"{'d_cap/d_cell':>12} " + " ".join(f"{lab:>{w}}" for lab in tab["labels"])]
    rows += [f"{x:>12g} " + " ".join(f"{c:>{w}}" for c in row)
             for x, row in zip(tab["x"], body)]
    notes = [f"{lab}: {f} without a valid gait, {c} still changing"
             for lab, f, c in zip(tab["labels"], tab["failed"], tab["changing"]) if f or c]
    rows.append(f"body lengths per cycle, median over the other swept parameters; in "
                f"parentheses |Δ| against the last block ({tab['labels'][-1]})")
    return "\n".join(rows + notes)


def convergence_figure(store, path) -> str:
    """Speed against confinement per block (top) and the relative difference from the
    reference block (bottom, log) as a PNG at ``path``; returns the path."""
    tab = convergence_table(store)
    fig = Figure(figsize=(7, 6.4))
    ax1 = fig.add_subplot(2, 1, 1)
    ax2 = fig.add_subplot(2, 1, 2, sharex=ax1)
    n = len(tab["labels"])
    colors = [f"C{b % 10}" for b in range(n)]
    runs = grid_runs(tab["x"])      # lines only between neighbours on the confinement grid
    for b, lab in enumerate(tab["labels"]):
        ref = b == n - 1
        label = lab + (" (reference)" if ref else "")
        for run in runs:
            ax1.plot(tab["x"][run], tab["median"][b][run], "o-" if not ref else "s-",
                     color=colors[b], lw=2.2 if ref else 1.2, ms=4, label=label)
            label = None
        if not ref:
            r = np.where(tab["rel"][b] > 0, tab["rel"][b], np.nan)   # log axis: 0 not drawn
            label = lab
            for run in runs:
                ax2.semilogy(tab["x"][run], r[run], "o-", color=colors[b], ms=4, lw=1.2,
                             label=label)
                label = None
    ax1.set_ylabel("body lengths / cycle (median)")
    ax1.set_title(f"{os.path.basename(os.path.normpath(store))}: speed per numerics block\n"
                  f"computed on {tab['device']}", fontsize=9)
    ax2.set_xlabel("confinement d_cap / d_cell")
    ax2.set_ylabel("|Δ| / max(|ref|, floor)")
    ax2.axhline(0.01, color="0.5", ls=":", lw=1)
    # x in axes units: a reference missing at the first confinement leaves it off ax2's range
    ax2.text(0.01, 0.011, "1 %", fontsize=7, color="0.4", transform=ax2.get_yaxis_transform())
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, framealpha=0.7)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=130)
    return os.fspath(path)
