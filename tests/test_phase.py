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


def _points(d, keep):
    """The loaded store ``d`` (phase._load) restricted to the points ``keep``."""
    return {k: (v[keep] if isinstance(v, np.ndarray) else v) for k, v in d.items()}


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
    assert not p["flagged"].any()
    flag = np.array([False, False, True, False, False, True, False])     # the free cell's flag left out
    np.testing.assert_array_equal(phase.confinement_profile(conf, val, valid, flag)["flagged"],
                                  [False, True, False])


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
            return _points(d, d["activation_shear"] == d["activation_shear"].max())
        monkeypatch.setattr(phase, "_load", one_amplitude)
    png = phase.phase_diagram(two_amplitudes, tmp_path / "p.png")
    assert called == [panel]
    assert (tmp_path / "p.png").stat().st_size > 10_000 and png.endswith("p.png")


def test_still_changing_judges_the_last_two_cycles_against_a_floor():
    T, L = 10.0, 50.0                     # s, µm: 1 µm/s is 0.2 body lengths per cycle
    sc = np.array([[1.00, 1.00],          # settled
                   [1.00, 1.10],          # 10 % change: still changing
                   [1.00, 1.04],          # 4 %: within 5 %
                   [0.001, 0.003],        # 0.0004 body lengths per cycle, change ×3: below the floor
                   [0.02, 0.08],          # 0.016 body lengths, change 0.012 > 5 % of the floor 0.05
                   [0.02, 0.025],         # change 0.001 body lengths < 5 % of the floor
                   [np.nan, 1.0]])        # a cycle missing: not judged
    got = phase.still_changing(sc, T, L)
    np.testing.assert_array_equal(got, [False, True, False, False, True, False, False])
    assert not phase.still_changing(sc[:, :1], T, L).any()        # one cycle: nothing to judge
    np.testing.assert_array_equal(phase.still_changing(sc, T, L, rtol=0.03),
                                  [False, True, True, False, True, False, False])


@pytest.mark.parametrize("amplitudes", [2, 1])      # right panel: heat map, speed line
def test_points_still_changing_are_marked(two_amplitudes, monkeypatch, amplitudes):
    load = phase._load

    def changing_first_point(store):       # the tiny sweep runs one cycle: add one before it
        d = load(store)
        if amplitudes == 1:
            d = _points(d, d["activation_shear"] == d["activation_shear"].min())
        last = d["speed_cycle"][:, -1]
        prev = last.copy()
        prev[0] = 2.0 * last[0] if abs(last[0]) > 0 else 1.0
        d["speed_cycle"] = np.stack([prev, last], axis=1)
        return d

    def labels(fig):
        return [t.get_text() for ax in fig.axes if ax.get_legend()
                for t in ax.get_legend().get_texts()]

    fig = phase._figure(two_amplitudes)
    assert not any("still changing" in x for x in labels(fig))
    assert "still changing" not in fig._suptitle.get_text()
    monkeypatch.setattr(phase, "_load", changing_first_point)
    fig = phase._figure(two_amplitudes)
    assert sum("still changing" in x for x in labels(fig)) == 2       # both panels
    assert "1 still changing" in fig._suptitle.get_text()
