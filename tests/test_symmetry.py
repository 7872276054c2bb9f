"""The model's symmetries survive the discretization [D5, D6], at the default resolution.

Mirror: the functional is invariant under u → 1 − u, z → −z, ψ → −ψ, so a reversed pattern
must crawl at the reversed speed. The plug's flux is the symmetric ½(Q_anterior −
Q_posterior) (κ − ½), which makes the reversal exact up to the solver's tolerance; the
anterior flux alone carries the step's O(Δt) linearized volume flux and put the two 3.4 %
apart at d = 1.0.

High-hydraulic limit: with µ̄ = 0 only the plug resists translation and nothing resists
rotation, so the speed must not depend on ζ; the gauge drag on a mode that something else
holds is the tiny one (translation: the plug), and the free one only pins a mode nothing
holds (rotation), which biases nothing. The free drag on the translation acted as a wall
friction (1.5 % over ζ ×1…×100).
"""
import numpy as np
import pytest

from warp_metaboly.params import Activation, Cell, Numerics
from warp_metaboly.simulate import simulate


@pytest.mark.parametrize("scheme", ["euler", "bdf2"])
def test_reversal_and_the_frictionless_limit_at_the_defaults(scheme):
    cells = [Cell(confinement=d, activation=Activation(direction=s))
             for d in (1.0, 1.375) for s in (+1, -1)]
    zeta = Cell().zeta
    cells += [Cell(confinement=1.0, mu_bar=0.0, zeta=zeta * f) for f in (1.0, 10.0, 100.0)]
    num = Numerics(cycles=3, time_scheme=scheme)
    fr = simulate(cells, num, device="cpu")
    assert set(np.unique(fr.status)) <= {1, 5}
    cz = fr["centroid_z"]
    per = (cz.shape[1] - 1) // 3
    v = cz[:, -1] - cz[:, -1 - per]              # µm over the last cycle
    for i in (0, 2):                             # d = 1.0, 1.375
        assert abs(v[i]) > 10.0
        assert abs(v[i] + v[i + 1]) <= 1e-3 * abs(v[i]), (v[i], v[i + 1])
    free = v[4:]
    assert abs(free[0]) > 10.0
    assert (free.max() - free.min()) <= 1e-3 * abs(free).max(), free
