"""The host-side work of ``make_batch`` is done once per distinct pattern and shape, with the
same results and the same errors as per cell.

Why it matters: the compensability check took ≈ 75 ms a cell on the host (64 activation
times, a bisection each). Done per cell, a 1e4-cell GPU batch spent ≈ 12 min of host time
before its first step, and the 2223-point phase sweep ≈ 165 s (measured on CPU:
64 cells 4.7–5.0 s → 0.03 s to build).
"""
import dataclasses

import numpy as np
import pytest

from warp_metaboly import activation, batch as batch_mod
from warp_metaboly.batch import make_batch, rest_state_controls
from warp_metaboly.params import Activation, Cell, ConfigError

from helpers import numerics


def _count_checks(monkeypatch):
    calls = []
    real = activation.check_compensable

    def counting(*a, **k):
        calls.append(k.get("prefix"))
        return real(*a, **k)
    monkeypatch.setattr(activation, "check_compensable", counting)
    return calls


def test_compensability_is_checked_once_per_distinct_pattern(monkeypatch):
    calls = _count_checks(monkeypatch)
    slow = Activation(period=20.0)
    cells = [Cell(confinement=d) for d in (0.875, 1.0, 1.375, 1.8)] * 5 + \
            [Cell(confinement=1.0, activation=slow)] * 3 + [Cell()]
    make_batch(cells, numerics(n_el=6), device="cpu")
    # confinement does not enter the check; two patterns (default, slow) on one shape
    assert calls == ["cell[0].activation", "cell[20].activation"]


def test_an_incompensable_cell_is_named_by_its_own_index(monkeypatch):
    bad = Activation(shear=8.0)
    cells = [Cell(confinement=1.0)] * 3 + [Cell(confinement=1.0, activation=bad)] * 2
    with pytest.raises(ConfigError) as e:
        make_batch(cells, numerics(n_el=6), device="cpu")
    assert e.value.field == "cell[3].activation.shear"
    # the same cell first in the batch: the same error, index 0
    with pytest.raises(ConfigError) as e:
        make_batch(cells[::-1], numerics(n_el=6), device="cpu")
    assert e.value.field == "cell[0].activation.shear"


def test_initial_state_equals_the_per_cell_rest_start():
    cells = [Cell(confinement=1.0), Cell(confinement=1.0, rest_shear=2.5),
             Cell(confinement=1.375), Cell(rest_shear=2.5, rest_shear_envelope=2.0),
             Cell(confinement=0.875, rest_shear=2.5)]
    b = make_batch(cells, numerics(n_el=6, precision="f64"), device="cpu")
    x = b.initial_state()
    for i, (c, r) in enumerate(zip(b.cells, b.refs)):
        want = rest_state_controls(b.quad, r, c).reshape(-1)
        assert np.array_equal(x[i], want), i
    # distinct rest shears give distinct starts (the cache does not merge them)
    assert not np.array_equal(x[0], x[1])
    assert np.array_equal(x[0], x[2])


def test_host_key_separates_references_by_identity():
    import warp_metaboly.geometry as g
    r1 = g.reference(6, 4, 0.0, *Cell().reference_shape)
    r2 = g.reference(8, 4, 0.0, *Cell().reference_shape)
    assert batch_mod._host_key(1.0, r1) == batch_mod._host_key(1.0, r1)
    assert batch_mod._host_key(1.0, r1) != batch_mod._host_key(1.0, r2)
    assert batch_mod._host_key(np.zeros(3)) is None       # unhashable: per cell


def test_equal_cells_are_validated_once_and_a_bad_one_is_still_named(monkeypatch):
    from warp_metaboly.params import Cell as C
    calls = []
    real = C.validate
    monkeypatch.setattr(C, "validate", lambda self, prefix="cell": (calls.append(prefix),
                                                                    real(self, prefix))[1])
    cells = [C(confinement=1.0)] * 4 + [C(confinement=1.375)] * 3
    make_batch(cells, numerics(n_el=6), device="cpu")
    assert calls == ["cell[0]", "cell[4]"]
    bad = dataclasses.replace(C(confinement=1.0), Y=-1.0)    # refused by validate, not built
    with pytest.raises(ConfigError) as e:
        make_batch(cells + [bad, bad], numerics(n_el=6), device="cpu")
    assert e.value.field.startswith("cell[7]")
