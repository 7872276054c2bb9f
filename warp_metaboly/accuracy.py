"""Accuracy chosen by the user: ``numerics.speed_rtol`` picks each cell's resolution.

The speed's discretization error depends most on the confinement: at d = 1.0 the default
resolution (n_el 20, Δt = T/100, 4 Gauss points) is within about 1 %, where the bulge only
just reaches the wall (d ≈ 1.65–1.85) it is 50–100 % off and 2 % needs n_el 256, T/800 and
16 Gauss points. With ``speed_rtol`` > 0 a run does not use one resolution for every cell:
each cell gets the coarsest level of a measured ladder whose speed error at its confinement
is at most :data:`MARGIN` · ``speed_rtol``, and cells of equal resolution are stepped
together (``simulate.Simulations``), frame by frame, into one store.

**The tables**, one per ``numerics.time_scheme`` (:data:`TABLE_FILES`; a run uses its own
scheme's): ``data/resolution_table.json`` for backward Euler, written by
``benchmarks/resolution_table.py`` from the stores of ``sweeps/resolution_table.toml``,
``resolution_table_tail.toml`` and ``edge_convergence.toml``, and
``data/resolution_table_bdf2.json`` for BDF2 from their ``_bdf2`` twins (the same grid and
protocol under ``time_scheme = "bdf2"``). For each measured confinement d_i and each level k of the ladder,
the relative error of the settled speed (the last of 7 cycles),
``|v_k − v_ref| / max(|v_ref|, floor)`` with v_ref the finest level measured there and floor
= :data:`phase.ERROR_FLOOR` body lengths per cycle (a cell that does not crawl has no
relative error to speak of); the finest level's own entry is its change from the level
before (the Richardson estimate for a first-order error, r = 2; for BDF2's second order it
overstates the error by up to 3×, a conservative choice). Measured at µ̄ 1e-5, ζ 5e-5
and the default activation: the table is a priori; each cell's embedded error estimate
(``speed_error_estimate``, :mod:`error_estimate`) is the a-posteriori check of the cell as
it ran.

**The choice** for a cell at confinement d (tapered walls: at z = 0; unconfined, and d
beyond the table: its widest row; d below it: its narrowest): the error of level k at d is
the larger of the two bracketing rows' (conservative between measurements), each row made
non-increasing along the ladder from its fine end (a level's error is the largest of its own
and every finer measured level's, so a coarse level whose speed matches the reference by
chance, as BDF2's n_el 64 at d = 1.8, is not taken for a converged one; levels finer than the
finest measured inherit its error, unmeasured coarser ones are not chosen). The first level with error ≤ :data:`MARGIN` ·
``speed_rtol`` is chosen (the cell's friction is not the table's); where none is, the finest
measured there, and :func:`notes` names the cells where even that one's error is above
``speed_rtol``. The level's n_el and n_gauss are floors over the run's own; Δt is the run's
divided by the smallest power of 2 that reaches the level's (``output_every`` multiplied by
it, so every cell has the same frame times), and the level's xtol (the ladder's finest
levels meet R's rounding floor first, ``sweeps/edge_convergence.toml``) a floor on the run's.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import math
from dataclasses import dataclass
from importlib import resources as importlib_resources
from typing import Sequence

import numpy as np

from .params import Cell, Numerics

__all__ = ["Level", "Table", "table", "level_errors", "choose", "groups", "notes",
           "protocol", "counts", "describe", "TABLE_FILES"]

#: one measured table per time scheme: BDF2's errors at the edge are not backward Euler's
TABLE_FILES = {"euler": "resolution_table.json", "bdf2": "resolution_table_bdf2.json"}
#: a level is chosen where its tabulated error is at most MARGIN·speed_rtol: the error of one
#: level at one confinement moves with the friction the table was not measured at (measured,
#: ``benchmarks/accuracy_check.py``: at µ̄ 1e-6 and 1e-4 up to 1.31× the table's 1.00 % at
#: d = 1.0, n_el 20; with the level chosen at the full target 2 of 8 cells missed 1 %)
MARGIN = 0.5


@dataclass(frozen=True)
class Level:
    """One rung of the ladder: a resolution the table measured."""
    n_el: int
    steps_per_cycle: int
    n_gauss: int
    xtol: float | None = None      # a floor on numerics.xtol at this level (None: none)

    @property
    def label(self) -> str:
        return f"n_el {self.n_el}, T/{self.steps_per_cycle}, {self.n_gauss} Gauss points"


@dataclass(frozen=True)
class Table:
    """The measured errors (:func:`table`): ``error[i, k]`` at ``confinement[i]``, level k
    (NaN: not measured)."""
    levels: tuple[Level, ...]
    confinement: np.ndarray
    error: np.ndarray
    protocol: dict

    def row(self, i: int) -> np.ndarray:
        """Row i made non-increasing along the ladder (module doc): each measured level's
        error is the largest of its own and every finer measured level's."""
        e = self.error[i].astype(float)
        have = np.flatnonzero(np.isfinite(e))
        out = np.full_like(e, math.inf)
        if not have.size:
            return out
        m = int(have[-1])
        out[m:] = e[m]
        worst = e[m]
        for k in range(m - 1, -1, -1):
            if np.isfinite(e[k]):
                worst = max(worst, e[k])
                out[k] = worst
        return out


@functools.lru_cache(maxsize=None)
def table(time_scheme: str = "euler") -> Table:
    """The packaged table of ``time_scheme`` (module doc)."""
    name = TABLE_FILES[time_scheme]
    text = importlib_resources.files("warp_metaboly").joinpath("data", name).read_text()
    doc = json.loads(text)
    if doc.get("protocol", {}).get("time_scheme", "euler") != time_scheme:
        raise ValueError(f"{name}: measured under time_scheme "
                         f"{doc['protocol'].get('time_scheme')!r}, not {time_scheme!r}")
    levels = tuple(Level(int(lv["n_el"]), int(lv["steps_per_cycle"]), int(lv["n_gauss"]),
                         None if lv.get("xtol") is None else float(lv["xtol"]))
                   for lv in doc["levels"])
    conf = np.asarray(doc["confinement"], dtype=float)
    err = np.array([[math.nan if v is None else float(v) for v in row] for row in doc["error"]])
    if err.shape != (conf.size, len(levels)) or np.any(np.diff(conf) <= 0):
        raise ValueError(f"{name}: error must be (confinements, levels) over increasing "
                         f"confinements")
    return Table(levels, conf, err, doc.get("protocol", {}))


def _rows(confinement: float | None, tab: Table) -> list[int]:
    """The table rows that bracket ``confinement`` (one where it is a row or outside)."""
    d = tab.confinement
    if confinement is None or not np.isfinite(confinement) or confinement >= d[-1]:
        return [d.size - 1]
    if confinement <= d[0]:
        return [0]
    i = int(np.searchsorted(d, confinement))
    return [i] if d[i] == confinement else [i - 1, i]


def level_errors(confinement: float | None, tab: Table | None = None) -> np.ndarray:
    """The table's error of each level at ``confinement`` (None or NaN: unconfined), the
    conservative interpolation of the module doc."""
    tab = tab or table()
    return np.max([tab.row(i) for i in _rows(confinement, tab)], axis=0)


def _finest_measured(confinement: float | None, tab: Table) -> int:
    return max(int(np.flatnonzero(np.isfinite(tab.error[i]))[-1])
               for i in _rows(confinement, tab))


def _confinement(cell: Cell) -> float | None:
    return cell.wall_confinement if cell.has_wall else None


def _level_index(cell: Cell, rtol: float, tab: Table) -> tuple[int, float]:
    d = _confinement(cell)
    e = level_errors(d, tab)
    ok = np.flatnonzero(e <= MARGIN * rtol)
    k = int(ok[0]) if ok.size else _finest_measured(d, tab)
    return k, float(e[k])


def choose(cell: Cell, numerics: Numerics) -> Numerics:
    """The numerics of ``cell`` under ``numerics.speed_rtol`` (module doc); ``numerics``
    itself when it is 0."""
    if not numerics.speed_rtol:
        return numerics
    tab = table(numerics.time_scheme)
    level = tab.levels[_level_index(cell, numerics.speed_rtol, tab)[0]]
    m = 0
    while numerics.steps_per_cycle * 2 ** m < level.steps_per_cycle:
        m += 1
    xtol = numerics.xtol if level.xtol is None else max(numerics.xtol, level.xtol)
    return dataclasses.replace(
        numerics, n_el=max(numerics.n_el, level.n_el), n_gauss=max(numerics.n_gauss, level.n_gauss),
        steps_per_cycle=numerics.steps_per_cycle * 2 ** m,
        output_every=numerics.output_every * 2 ** m, xtol=xtol)


def groups(cells: Sequence[Cell], numerics: Numerics) -> list[tuple[Numerics, list[int]]]:
    """The cells by the numerics :func:`choose` gives them: [(numerics, cell indices)] in
    the order of their first cell; one group of every cell when ``speed_rtol`` is 0."""
    if not numerics.speed_rtol:
        return [(numerics, list(range(len(cells))))]
    out: dict[Numerics, list[int]] = {}
    for i, c in enumerate(cells):
        out.setdefault(choose(c, numerics), []).append(i)
    return list(out.items())


def counts(cells: Sequence[Cell], numerics: Numerics) -> list[tuple[Numerics, int]]:
    """(numerics, cells) per group of :func:`groups`: what a run's resource estimate is of."""
    return sorted(((m, len(idx)) for m, idx in groups(cells, numerics)),
                  key=lambda g: (g[0].n_el, g[0].steps_per_cycle, g[0].n_gauss))


def describe(cells: Sequence[Cell], numerics: Numerics) -> str | None:
    """One line: how many cells each level holds (None when ``speed_rtol`` is 0)."""
    if not numerics.speed_rtol:
        return None
    parts = [f"{n} at n_el {m.n_el}, T/{m.steps_per_cycle}, {m.n_gauss} Gauss points"
             for m, n in counts(cells, numerics)]
    return f"speed_rtol {numerics.speed_rtol:g}: " + "; ".join(parts) + " (warp_metaboly.accuracy)"


def notes(cells: Sequence[Cell], numerics: Numerics) -> str | None:
    """A note naming the cells whose confinement no level of the table brings within
    ``speed_rtol`` (they run at the finest), None when every cell's level meets it."""
    if not numerics.speed_rtol:
        return None
    tab = table(numerics.time_scheme)
    short = {}
    for c in cells:
        k, e = _level_index(c, numerics.speed_rtol, tab)
        if not e <= numerics.speed_rtol:
            d = _confinement(c)
            short[d] = e
    if not short:
        return None
    where = ", ".join(f"d {d:g} ({e:.1%})" if d is not None else f"unconfined ({e:.1%})"
                      for d, e in sorted(short.items(), key=lambda kv: (kv[0] is None, kv[0] or 0)))
    return (f"note: speed_rtol {numerics.speed_rtol:g}: no resolution of the measured table "
            f"reaches it at {where}; those cells run at the finest level measured there; "
            f"their speed_error_estimate is the check (warp_metaboly.accuracy)")


def protocol(numerics: Numerics) -> dict:
    """What a store records of the choice (its root attr ``accuracy``); the per-cell result
    is in the cell coordinates ``n_el``, ``steps_per_cycle``, ``n_gauss``."""
    tab = table(numerics.time_scheme)
    return {"speed_rtol": numerics.speed_rtol, "table": TABLE_FILES[numerics.time_scheme],
            "levels": [dataclasses.asdict(lv) for lv in tab.levels],
            "confinement": tab.confinement.tolist(), "table_protocol": tab.protocol,
            "margin": MARGIN,
            "rule": "per cell the coarsest level whose tabulated speed error at its "
                    "confinement (the larger of the two bracketing rows) is <= margin * "
                    "speed_rtol, "
                    "else the finest; n_el and n_gauss floors over numerics', dt the run's "
                    "over the smallest power of 2 reaching the level's"}
