"""[D8] The contact stiffness chosen per cell, so that the pellicle stays within 2 % of the wall.

The SI chooses the contact's δ and k so that the pellicle goes less than 2 % beyond the wall.
With p = 3 the potential is 𝒱 = (k/3)((ρ − r)/δ)³, so k and δ enter the model only as the
stiffness C = k/δ³ (nN/µm⁴): the pressure is 𝒱' = C(ρ − r)² and a penetration ρ − r carries
the pressure P = C(ρ − r)². The rule therefore chooses k for the cell's δ (``Cell.delta``,
given or default): k = C·δ³. A cell's ``contact = "auto"`` (the default) takes
:func:`auto_stiffness`; an explicit ``k_contact`` (``contact = "fixed"``) is used as given.

The pressure a squeezed cell needs is not fixed: it rises as the wall is made stiffer (the
cell gives way less), so the rule is read off a measured table of the worst penetration
(max ρ − r)/r against d_cap/d_cell and k (δ = 0.1 µm), :data:`TABLE_PENETRATION`, measured
by ``python benchmarks/contact_calibration.py penetration``
(``benchmarks/results/contact_penetration_cpu.json``; the default cell, CPU, float64;
the worse of two numerics: n_el 12, T/100, preparation 0.25 + 0.25
cycles, 0.5 cycles; and the default n_el 20, T/100, preparation 0.5 + 1, one cycle; n_el 40
penetrates less: 1.05 % against 1.26 % at d = 0.6, k = 300). At k = 1 nN/µm it is 11.2 % at
d = 0.6, 2.29 % at 0.8, 1.60 % at 0.875 and 1.42 % at 1.0; below d ≈ 0.8 it is set by the
squeeze (the first frame's), above by the crawling (P ≈ 4 nN/µm² at 0.85–1.375).

The rule, with p₁(d) the table's penetration at today's k₀ = 1 nN/µm (C₀ = 1000 nN/µm⁴):

    target p*(d) = p₁              where p₁ ≤ 2 %    (k₀ kept: the wide-tube numbers stand)
                 = 4 % − p₁        where 2 % < p₁ < 2.5 %   (continuous in d)
                 = 1.5 %           where p₁ ≥ 2.5 %
    C(d) such that the table's penetration is p*: log-log interpolation in k along the row,
    then ln C linear in d between rows; C₀ beyond the table's widest tube, the narrowest
    row's C below its narrowest (0.59, about the default cell's narrowest admissible tube).

d is the narrowest d_cap/d_cell the cell meets at the start (:func:`narrowest_confinement`:
the wall over the resting cell's extent −a ≤ z ≤ a, where the squeeze pushes it; a taper or
a profile narrower further on is reached by crawling, whose pressure is the ≈ 4 nN/µm² for
which C₀ already holds ≤ 2 %, and crawling stalls before d ≈ 0.8). The chosen k at δ = 0.1 µm:
    d_cap/d_cell  0.59  0.6   0.625  0.65  0.7   0.75  0.8   0.82  0.84  ≥ 0.85
    k (nN/µm)     320   198   89.0   52.9  26.8  8.43  2.11  1.57  1.16  1

and the penetration it gives (the check of the rule between and on the rows, the same two
numerics, stress / default): 1.28 / 1.51 % at 0.59, 1.37 / 1.52 % at 0.6, 1.34 / 1.54 % at
0.61, 1.51 / 1.46 % at 0.64, 1.51 / 1.57 % at 0.68, 1.56 / 1.31 % at 0.72, 1.40 / 1.51 % at
0.78, 1.61 / 1.71 % at 0.8, 1.70 / 1.56 % at 0.84, 1.60 / 1.51 % at 0.875, 1.05 / 1.03 % at
1.375: at most 1.71 %.
Newton converges with it at the SI's friction: most iterations in a step 5–9 across the
table (k to 1000), no step needed sub-steps. At 1000× the SI's friction (µ̄ = 1e-2 s/µm) in
the narrowest tube (d = 0.6, k = 198) the friction-locked squeezed cell is harder: in
``bench stress`` it recovers by sub-steps at T/20, T/100 and in float32 but fails
(max_iter, early in the ramp) at T/2000 and with pole grading 0.6, where k = 1 finished.
Graded, one step needs 55 Newton iterations (it finishes with ``max_iter`` 100; sub-steps
do not help); at T/2000 it fails with ``max_iter`` 400 too, for every k from 60 to 200, and
k = 30 recovers at 2.9 %: the squeezed cell cannot slide on the wall and its locked motors
creep to shears γ of −0.48…3.28 (1.0…2.4 at the SI's friction). At the failing step its poles
fold through the axis: the ρ controls next to both poles are negative (−0.021, −0.014 µm,
graded), where z′/(ρs) diverges and Newton stalls; refusing such trials fails every d = 0.6
scene of those numerics, so the step's minimizer lies past the axis. That is the stress
matrix's former n_el 12 (and 16): from n_el 20, the default, these scenes finish
(:mod:`warp_metaboly.resolution`). The table holds for the default cell; other moduli or rest shapes press
differently (10·D penetrates 1.78 % at d = 0.875 where the default does 1.60 %): the stored
``max_radius`` against the wall, or :func:`warp_metaboly.params.check_contact_calibration`,
tells a run's penetration.

The speed depends on the choice where the cell is squeezed (the last of 3 cycles, default
numerics, ``python benchmarks/contact_calibration.py speed``,
``benchmarks/results/contact_speed_cpu.json``; displacement per cycle, µm):
    d_cap/d_cell   k (nN/µm)   k × 0.5    k         k × 2
    0.6            198         0.00016    0.00016   0.00015   (no crawling)
    0.875          1           2.880      2.523     2.262     (+14.1 %, −10.3 %)
    1.0            1           13.204     12.971    12.797    (+1.8 %, −1.3 %)
    1.375          1           26.223     26.179    26.127    (+0.17 %, −0.20 %)
    1.8            1           0.8596     0.8552    0.8512    (+0.5 %, −0.5 %)

A softer wall lets the squeezed cell crawl farther: at 0.875 the speed moves by 10–14 % per
factor 2 in k, so k is a model parameter there, not only a penalty (the SI's calibration
fixes it by the penetration; so does this rule, which keeps k₀ there).
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["TABLE_D", "TABLE_K", "TABLE_PENETRATION", "K0", "DELTA0", "TARGET", "KEEP",
           "target_penetration", "stiffness_for", "narrowest_confinement", "auto_stiffness"]

#: d_cap/d_cell of the table's rows (the default cell's narrowest admissible tube is 0.5883)
TABLE_D = (0.59, 0.6, 0.625, 0.65, 0.7, 0.75, 0.8, 0.85, 0.875, 0.9, 1.0)
#: k (nN/µm, δ = DELTA0) of the table's columns
TABLE_K = (1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0)
#: worst penetration (max ρ − r)/r in %, rows TABLE_D, columns TABLE_K (module doc)
TABLE_PENETRATION = (
    (12.0, 8.34, 5.38, 3.71, 2.37, 1.55, 0.85),         # d = 0.59
    (11.2, 7.57, 4.86, 3.15, 2.0, 1.26, 0.773),         # d = 0.6
    (9.46, 6.3, 3.82, 2.34, 1.43, 0.919, 0.578),        # d = 0.625
    (7.7, 5.17, 3.18, 1.96, 1.11, 0.7, 0.436),          # d = 0.65
    (5.05, 3.38, 2.15, 1.44, 0.948, 0.632, 0.397),      # d = 0.7
    (3.2, 2.18, 1.41, 0.844, 0.443, 0.268, 0.172),      # d = 0.75
    (2.29, 1.49, 0.919, 0.582, 0.335, 0.208, 0.127),    # d = 0.8
    (1.73, 1.12, 0.679, 0.423, 0.25, 0.158, 0.104),     # d = 0.85
    (1.6, 1.0, 0.61, 0.376, 0.217, 0.144, 0.101),       # d = 0.875
    (1.51, 0.928, 0.556, 0.348, 0.23, 0.164, 0.123),    # d = 0.9
    (1.42, 0.924, 0.528, 0.333, 0.194, 0.136, 0.101),   # d = 1
)
K0 = 1.0            # nN/µm: today's k, kept where it penetrates ≤ KEEP
DELTA0 = 0.1        # µm: the δ of the table
TARGET = 1.5        # %: the penetration the rule aims at where k₀ goes beyond KEEP
KEEP = 2.0          # %: the SI's bound


def target_penetration(p1: float) -> float:
    """p*(p₁) in % (module doc): p₁ up to KEEP, then down to TARGET by 2.5 %."""
    if p1 <= KEEP:
        return p1
    return max(TARGET, 2.0 * KEEP - p1)


def _row_stiffness(row) -> float:
    """k (δ = DELTA0) at which one table row's penetration is its target."""
    pen = np.asarray(row, dtype=float)
    want = target_penetration(float(pen[0]))
    if want >= pen[0]:
        return K0
    lk, lp = np.log(TABLE_K), np.log(pen)
    # the penetration falls with k along every row: interpolate ln k against ln p
    # (np.interp wants increasing abscissae: reverse)
    if want <= pen[-1]:         # beyond the table's stiffest k: extend its last slope
        s = (lk[-1] - lk[-2]) / (lp[-1] - lp[-2])
        return float(np.exp(lk[-1] + s * (math.log(want) - lp[-1])))
    return float(np.exp(np.interp(math.log(want), lp[::-1], lk[::-1])))


_LN_K = np.log([_row_stiffness(r) for r in TABLE_PENETRATION])


def stiffness_for(confinement: float | None, delta: float = DELTA0) -> float:
    """The rule's k (nN/µm) for a narrowest d_cap/d_cell (None: no wall) and a δ (µm)."""
    if not delta > 0.0 or not math.isfinite(delta):
        raise ValueError(f"delta = {delta!r}: must be a number > 0")
    scale = (delta / DELTA0) ** 3        # the same C = k/δ³ at another δ
    if confinement is None or confinement >= TABLE_D[-1]:
        return K0 * scale
    return float(np.exp(np.interp(confinement, TABLE_D, _LN_K))) * scale


def narrowest_confinement(cell) -> float | None:
    """The narrowest wall radius over the resting cell's extent −a ≤ z ≤ a, over b (None
    without a wall)."""
    if cell.wall_profile is not None:
        r, _ = cell.wall_profile.min_radius(-cell.a, cell.a)
        return r / cell.b
    if cell.confinement is None:
        return None
    return (cell.confinement * cell.b - abs(cell.taper) * cell.a) / cell.b


def auto_stiffness(cell) -> float:
    """k_contact (nN/µm) of ``contact = "auto"`` for ``cell`` (a ``params.Cell``): the rule
    at its narrowest confinement and its δ."""
    return stiffness_for(narrowest_confinement(cell), cell.delta)
