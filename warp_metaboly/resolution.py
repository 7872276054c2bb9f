"""Where a resolution is known to be too coarse, said before a run starts.

The default ``n_el`` (20) was chosen by ``bench work-precision`` at d_cap/d_cell = 1.0, where
it gives ≤ 1 % speed error. It is not enough where the bulge only just reaches the wall: the
contact edge moves with the resolution. Measured on the CPU (``sweeps/edge_resolution.toml``,
2026-12-17; default activation, µ̄ 1e-5, ζ 5e-5, body lengths per cycle at n_el 20 / 32 / 48 /
64, the body length the cell's mean length over the last cycle):

=====  =====  =====  =====  =====
d      20     32     48     64
=====  =====  =====  =====  =====
1.55   0.483  0.516  0.515  0.514
1.6    0.256  0.523  0.521  0.520
1.65   0.146  0.527  0.439  0.522
1.7    0.057  0.138  0.176  0.229
1.85   0.0003 0.043  0.055  0.059
=====  =====  =====  =====  =====

and ``bench work-precision --confinement 1.6``: speed error 50 % at n_el 20, 2 % from 24.
So a wall with d in :data:`EDGE_CONFINEMENT` at n_el < :data:`EDGE_MIN_N_EL` gets a note;
beyond d ≈ 1.65 the speed converges to 2 % from n_el 64 at Δt = T/400 (BDF2) with the motor
on its own rule, ``motor_panels = 8`` (within 1.9 % of n_el 256 at T/800 on that rule,
``sweeps/edge_motor_bdf2.toml``; without it n_el 256 at T/800 with 16 Gauss points per span),
which the note says too. It is advice, not
a refusal: a coarse survey is a legitimate thing to run. ``numerics.speed_rtol`` chooses a
resolution per cell instead (:mod:`warp_metaboly.accuracy`); the notes then speak of the n_el
it chose, and say where even the finest level of its table misses the target.

The narrowest tubes need resolution too. Below d_cap/d_cell = :data:`SQUEEZE_CONFINEMENT` the
contact stiffness chosen per cell (``contact = "auto"``, ≥ 53 nN/µm) squeezes the cell hard
enough that coarse spans fold its poles through the axis: the ρ controls next to the poles turn
negative, where z′/(ρs) diverges and Newton stalls. Measured at d = 0.6, µ̄ = 1e-2, T/2000 (the
stress matrix's scene): n_el 12 and 16 fail (controls down to −0.11 µm), n_el 20 and 24
finish; at d = 0.65, n_el 12 the controls reach −3e-4 µm and the run just finishes. A wall
narrower than that at n_el < :data:`SQUEEZE_MIN_N_EL` gets a note as well.

"""
from __future__ import annotations

from typing import Sequence

from . import accuracy

#: d_cap/d_cell where the default activation's bulge is near the wall (the edge is at 1.55–1.6
#: at n_el 20, at 1.65–1.7 from n_el 32)
EDGE_CONFINEMENT = (1.45, 1.95)
#: the n_el from which d ≤ 1.6 is converged to 0.5 % (table above)
EDGE_MIN_N_EL = 32


def edge_points(confinements: Sequence[float | None], n_el: Sequence[int]) -> list[int]:
    """Indices of the points whose wall is near contact onset and whose n_el is too coarse."""
    lo, hi = EDGE_CONFINEMENT
    return [i for i, (d, n) in enumerate(zip(confinements, n_el))
            if d is not None and lo <= d <= hi and n < EDGE_MIN_N_EL]


def _which(confinements, n_el, idx: list[int]) -> str:
    """The note's opening: how many points, their confinements and n_el."""
    ds = sorted({round(float(confinements[i]), 4) for i in idx})
    ns = sorted({int(n_el[i]) for i in idx})
    shown = ", ".join(f"{d:g}" for d in ds[:6]) + (", …" if len(ds) > 6 else "")
    return f"note: {len(idx)} point(s) at d_cap/d_cell {shown} run at n_el {'/'.join(map(str, ns))}"


def edge_note(confinements: Sequence[float | None], n_el: Sequence[int]) -> str | None:
    """A one-paragraph note for the points :func:`edge_points` finds, or None."""
    idx = edge_points(confinements, n_el)
    if not idx:
        return None
    return (f"{_which(confinements, n_el, idx)}; near contact onset (d {EDGE_CONFINEMENT[0]:g}–"
            f"{EDGE_CONFINEMENT[1]:g}) the speed is resolution-limited below n_el "
            f"{EDGE_MIN_N_EL} (default activation at d = 1.6: 0.26 body lengths/cycle at "
            f"n_el 20 against 0.52 converged; beyond d ≈ 1.65 within 2 % from n_el 64 at "
            f"T/400 with time_scheme \"bdf2\" and the motor on its own rule, motor_panels = 8 "
            f"(its weight peaks where the activation changes sign; without: n_el 256 at T/800 "
            f"with n_gauss 16; sweeps/edge_motor_bdf2.toml). Set [numerics] n_el = {EDGE_MIN_N_EL} or "
            f"more for these points, or speed_rtol = 0.02 with time_scheme = \"bdf2\" to have "
            f"each point's resolution chosen (warp_metaboly.resolution).")


#: below this d_cap/d_cell coarse spans fold the squeezed cell's poles (module doc)
SQUEEZE_CONFINEMENT = 0.65
#: the n_el from which d = 0.6 finishes (module doc)
SQUEEZE_MIN_N_EL = 20


def squeeze_points(confinements: Sequence[float | None], n_el: Sequence[int]) -> list[int]:
    """Indices of the points whose wall squeezes the cell and whose n_el is too coarse."""
    return [i for i, (d, n) in enumerate(zip(confinements, n_el))
            if d is not None and d < SQUEEZE_CONFINEMENT and n < SQUEEZE_MIN_N_EL]


def squeeze_note(confinements: Sequence[float | None], n_el: Sequence[int]) -> str | None:
    """A note for the points :func:`squeeze_points` finds, or None."""
    idx = squeeze_points(confinements, n_el)
    if not idx:
        return None
    return (f"{_which(confinements, n_el, idx)}; below d {SQUEEZE_CONFINEMENT:g} the squeezed cell's "
            f"poles can fold through the axis on coarse spans, and steps fail (d = 0.6 at "
            f"1000x the SI's friction: n_el 12 and 16 fail, 20 and 24 finish). Set "
            f"[numerics] n_el = {SQUEEZE_MIN_N_EL} or more for these points "
            f"(warp_metaboly.resolution).")


def notes(confinements: Sequence[float | None], n_el: Sequence[int]) -> str | None:
    """:func:`edge_note` and :func:`squeeze_note`, one per line, or None."""
    found = [n for n in (edge_note(confinements, n_el), squeeze_note(confinements, n_el)) if n]
    return "\n".join(found) or None


def _points_note(points, blocks) -> str | None:
    """:func:`notes` over ``points`` ((cell, numerics) pairs, each at the n_el
    ``numerics.speed_rtol`` gives it) and :func:`accuracy.notes` of each of ``blocks``
    ((cells, numerics) pairs), one per line, repeats dropped."""
    found = [notes([c.wall_confinement for c, _ in points],
                   [accuracy.choose(c, m).n_el for c, m in points])]
    found += [accuracy.notes(cells, m) for cells, m in blocks]
    return "\n".join(dict.fromkeys(n for n in found if n)) or None


def cells_note(cells, numerics) -> str | None:
    """The notes of a batch of cells sharing one ``numerics``."""
    return _points_note([(c, numerics) for c in cells], [(cells, numerics)])


def spec_note(spec) -> str | None:
    """The notes of every point of a sweep spec (per-block numerics included)."""
    cells = spec.config.cells
    n = spec.n_cells
    return _points_note([(cells[p % n], spec.numerics_of(p)) for p in range(spec.n_points)],
                        [(cells, m) for m in spec.all_numerics])
