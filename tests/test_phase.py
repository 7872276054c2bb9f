"""The phase figure's right panel: a heat map over (confinement, amplitude) when the sweep has
several amplitudes, the speed against confinement when it has one."""
import numpy as np
import pytest

from warp_metaboly import phase
from warp_metaboly.sweep import load_sweep, run_sweep

from helpers import TINY_SWEEP_NUMERICS

TINY = """
description = "tiny sweep over two amplitudes"
""" + TINY_SWEEP_NUMERICS + """[sweep]
batch_size = 2
trajectories = "none"
[grid]
confinement = [1.0]
[grid.activation]
shear = [3.0, 4.0]
"""


def test_confinement_profile_median_range_and_failures():
    conf = np.array([1.0, 1.0, 1.0, 0.9, 0.9, np.nan, 1.2])
    val = np.array([0.1, 0.3, 9.0, 0.2, np.nan, 5.0, 0.4])
    valid = np.array([True, True, False, True, True, True, False])
    p = phase.confinement_profile(conf, val, valid)
    np.testing.assert_array_equal(p["x"], [0.9, 1.0, 1.2])           # free cell left out
    np.testing.assert_allclose(p["median"][:2], [0.2, 0.2])            # invalid 9.0 ignored
    np.testing.assert_allclose(p["min"][:2], [0.2, 0.1])
    np.testing.assert_allclose(p["max"][:2], [0.2, 0.3])
    assert np.isnan(p["median"][2])                                    # nothing valid at 1.2
    np.testing.assert_array_equal(p["n"], [2, 3, 1])
    np.testing.assert_array_equal(p["failed"], [False, True, True])


@pytest.fixture(scope="module")
def two_amplitudes(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("amp") / "amp.zarr")
    run_sweep(load_sweep(TINY), out, device="cpu")
    return out


@pytest.mark.parametrize("panel", ["_amplitude_map", "_speed_against_confinement"])
def test_right_panel_follows_the_number_of_amplitudes(two_amplitudes, tmp_path, monkeypatch,
                                                      panel):
    called = []
    for name in ("_amplitude_map", "_speed_against_confinement"):
        orig = getattr(phase, name)
        monkeypatch.setattr(phase, name,
                            lambda *a, _o=orig, _n=name, **k: (called.append(_n), _o(*a, **k)))
    if panel == "_speed_against_confinement":     # the same store seen with one amplitude
        load = phase._load

        def one_amplitude(store):
            d = load(store)
            keep = d["activation_shear"] == d["activation_shear"].max()
            return {k: (v[keep] if isinstance(v, np.ndarray) else v) for k, v in d.items()}
        monkeypatch.setattr(phase, "_load", one_amplitude)
    png = phase.phase_diagram(two_amplitudes, tmp_path / "p.png")
    assert called == [panel]
    assert (tmp_path / "p.png").stat().st_size > 10_000 and png.endswith("p.png")
