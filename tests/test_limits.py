"""The SI's limits (Note 5), at coarse resolution on the CPU (n_el = 10, Δt = T/50, 2 cycles,
d_cap/d_cell = 1.0): with friction high against hydraulics the speed does not depend on µ̄;
with hydraulic resistance high, Q → 0 and the speed does not depend on ζ.

"High friction" is high against the hydraulic resistance (ξ ≫ 1: the SI's global balance
µ̄∫V'ż dS₀ + ζr²Q = 0 becomes the no-sliding constraint ∫V'ż dS₀ = 0), not against the
motors: µ̄ = 1e-4 → 1e-3 s/µm at ζ = 5e-9 (µ̄/ζ ≥ 2e4). Measured (this resolution, CPU, the D10
resting cell): 0.33120 → 0.33104 µm/s (0.05 %). Once µ̄ ≥ 1e-2 the wall friction competes
with the motors' own dissipation and slows the shape change itself: at the default
resolution (benchmarks/gpu_limits.py) d = 0.875 loses 3 % from µ̄ 1e-3 to 1e-2 and 24 % by
0.1, and at µ̄ = 100 the squeezed cell jams (−0.007 µm/s); µ̄ = 1 → 10 at ζ = 5e-5, the
earlier choice, moved d = 0.875 by 20 % (d = 1.0: 1.7 %, this test's point: 0.2 %).
ζ = 5e-3 → 5e-2: 0.71325 → 0.71343 µm/s (0.03 %), |Q| = 3.1e-4 and 3.1e-5 of πr²|v|.
"""
import numpy as np
import pytest

from warp_metaboly.gait import cycle_speeds
from warp_metaboly.params import Cell, Numerics
from warp_metaboly.simulate import simulate

PAIRS = {"friction lo": (1e-4, 5e-9), "friction hi": (1e-3, 5e-9),
         "hydraulic lo": (1e-5, 5e-3), "hydraulic hi": (1e-5, 5e-2)}


@pytest.fixture(scope="module")
def runs():
    num = Numerics(n_el=10, steps_per_cycle=50, cycles=2.0, output_every=5)
    cells = [Cell(confinement=1.0, mu_bar=m, zeta=z) for m, z in PAIRS.values()]
    fr = simulate(cells, num, device="cpu")
    out = {}
    for c, name in enumerate(PAIRS):
        assert fr.status[c].max() in (1, 5), name
        v = cycle_speeds(fr.t[c], fr["centroid_z"][c], 10)[-1]
        q = np.mean(np.abs(fr["flow_rate"][c][-10:]))
        out[name] = (v, q, cells[c].capillary_radius)
    return out


def test_high_friction_speed_does_not_depend_on_mu_bar(runs):
    (v1, _, _), (v2, _, _) = runs["friction lo"], runs["friction hi"]
    assert v1 > 0.1 and v2 > 0.1            # it crawls
    assert abs(v2 - v1) / abs(v1) <= 0.02


def test_high_hydraulic_resistance_stops_the_flow_and_zeta_drops_out(runs):
    (v1, q1, r), (v2, q2, _) = runs["hydraulic lo"], runs["hydraulic hi"]
    assert v1 > 0.1 and abs(v2 - v1) / abs(v1) <= 0.02
    for v, q in ((v1, q1), (v2, q2)):
        assert q <= 0.01 * np.pi * r * r * abs(v)


def test_a_taper_adds_a_drift_towards_the_wide_end():
    """Tapered tube r(z) = r0 + τz: the wall's axial reaction pushes the squeezed cell
    towards the wide end, against viscous friction (drift ∝ τ/µ̄); for a small τ the speed is
    the uniform tube's plus that drift, v(±τ) ≈ v(0) ± v_drift. Measured (n_el 20, T/100,
    d = 1.0, τ = ±2e-4): 24.1 and −3.3 µm/cycle against 10.44, whose mean 10.39 is the
    uniform speed to 0.5 %."""
    num = Numerics(n_el=10, steps_per_cycle=50, cycles=2.0, output_every=5)
    cells = [Cell(confinement=1.0, taper=t) for t in (-2e-4, 0.0, 2e-4)]
    fr = simulate(cells, num, device="cpu")
    v = [cycle_speeds(fr.t[c], fr["centroid_z"][c], 10)[-1] for c in range(3)]
    assert v[2] > v[1] > v[0]                       # the wide end is +z for τ > 0
    assert abs(v[0] + v[2] - 2 * v[1]) <= 0.05 * abs(v[1]), v
