"""benchmarks/gait_design.py: the minimax design runs on the gradients and keeps its
constraints — the design lowers the unconfined area change below the default's while the
bulge stays at or above its target (a coarse problem: n_el 8, T/20, one cycle)."""
import dataclasses
import json

import numpy as np
import pytest

from helpers import load_benchmark


@pytest.fixture(scope="module")
def gd():
    mod = load_benchmark("gait_design")
    mod.DESIGN = dataclasses.replace(mod.DESIGN, n_el=8, steps_per_cycle=20, cycles=1.0,
                                     output_every=20, squeeze_cycles=0.25, ramp_cycles=0.25)
    return mod


def test_design_lowers_the_area_change_and_keeps_the_bulge(gd, tmp_path):
    out = tmp_path / "design.json"
    probe = gd.Problem(gd.DESIGN, gd.FREE).at(np.ones(3))
    target = probe["radius"] - 0.05
    gd.run_design(str(out), [target], gd.FREE)
    doc = json.loads(out.read_text())
    d = doc["designs"][0]
    assert doc["default"]["area"] == pytest.approx(probe["area"], rel=1e-12)
    assert d["radius"] >= target - 1e-4
    assert d["area"] < doc["default"]["area"]
    w, lam = d["theta"][1], d["theta"][2]
    assert w <= gd.MAX_WIDTH_PER_WAVELENGTH * lam + 1e-9
