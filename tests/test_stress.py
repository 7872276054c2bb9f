"""The stress matrix: its coverage (full) and a CI subset run end to end on the CPU."""
import json
import math

import numpy as np

from warp_metaboly.stress import run_stress, scenes, summarize_counts


def test_full_matrix_covers_the_hard_ranges():
    full = scenes("full")
    assert len(full) >= 200
    assert len({s.name for s in full}) == len(full)
    nums = {s.numerics_name for s in full}
    assert {"dt=T/20", "dt=T/2000", "graded", "f32"} <= nums
    kws = [s.cell_kw for s in full]
    conf = [k.get("confinement") for k in kws]
    assert None in conf and min(c for c in conf if c) <= 0.6 and max(c for c in conf if c) >= 2.5
    mus = {k.get("mu_bar") for k in kws if "mu_bar" in k}
    zetas = {k.get("zeta") for k in kws if "zeta" in k}
    assert 0.0 in mus and max(mus) >= 1e3 * 1e-5 and 0.0 in zetas and max(zetas) >= 1e3 * 5e-5
    assert {0.5, 50.0} <= {k.get("D") for k in kws} and 1000.0 in {k.get("K") for k in kws}
    assert any(k.get("v_max", 0.5) <= 0.5 / 3 + 1e-12 for k in kws)


def test_ci_subset_runs_and_reports_every_scene(tmp_path):
    rep = run_stress("ci", str(tmp_path), "cpu", log=lambda *_: None)
    s = rep["summary"]
    assert s["scenes"] == len(scenes("ci")) == 8
    assert s["finished"] + s["recovered"] + s["failed"] + s["refused"] == 8
    assert s["silent_nan"] == 0
    assert s["finished"] >= 4
    for r in rep["scenes"]:
        assert r["outcome"] in ("finished", "recovered", "failed", "refused")
        if r["outcome"] == "failed":
            assert r["reason"] in ("max_iter", "linesearch_failed", "nonfinite")
            assert r["fail_step"] >= 0
        else:
            assert r["reason"] == "" and r["fail_step"] == -1
            assert 0 <= r["volume_error"] < 0.05 and r["penetration"] < 0.1
            # a cycling cell's area changes over its frames (0 only if every kept value
            # were one frame's)
            assert r["area_variation"] > 0, r["scene"]
        if "confinement" not in r["cell"]:
            assert r["penetration"] == 0.0 and math.isnan(r["force_residual"])
    # confined with friction and plug, float64: the axial forces balance at every frame
    f64 = [r for r in rep["scenes"] if r["precision"] == "f64" and r["outcome"] == "finished"
           and r["cell"].get("confinement") == 0.875]
    assert f64 and all(r["force_residual"] < 1e-4 for r in f64)
    on_disk = json.loads((tmp_path / "stress.json").read_text())
    assert on_disk["summary"] == json.loads(json.dumps(s))
    assert (tmp_path / "stress.md").read_text().count("\n| ") >= 9


def test_counts_and_reasons():
    rows = [{"outcome": "finished", "reason": "", "silent_nan": False},
            {"outcome": "failed", "reason": "max_iter", "silent_nan": False},
            {"outcome": "failed", "reason": "max_iter", "silent_nan": True},
            {"outcome": "refused", "reason": "cell.K = -1", "silent_nan": False}]
    s = summarize_counts(rows)
    assert (s["finished"], s["failed"], s["refused"], s["silent_nan"]) == (1, 2, 1, 1)
    assert s["failure_reasons"] == {"max_iter": 2, "refused: cell.K = -1": 1}
    assert np.isclose(s["finished_or_recovered_fraction"], 1 / 3)


class _ReusedBufferSimulation:
    """A stand-in for simulate.Simulation whose observables, like the CPU's, are views of
    one buffer overwritten at every frame; the volume and area are worst at frame 1."""

    def __init__(self, cells, numerics, device):
        import types
        C = len(cells)
        self.rest_volume = np.full(C, 100.0)
        self.solver = types.SimpleNamespace(failed=np.zeros(C, bool),
                                            fail_reason=np.zeros(C, int),
                                            fail_step=np.full(C, -1))
        self._buf = np.zeros((C, 8))
        self._C = C

    def run(self, on_frame):
        from warp_metaboly.solver import CONVERGED
        C = self._C
        names = ("energy", "volume", "area", "centroid_z", "contact_length", "flow_rate",
                 "friction_force", "hydraulic_force")
        for j, (vol, area) in enumerate(((100.0, 50.0), (130.0, 80.0), (101.0, 51.0))):
            self._buf[:, 1] = vol
            self._buf[:, 2] = area
            obs = {n: self._buf[:, i] for i, n in enumerate(names)}
            obs["max_radius"] = self._buf[:, 0]
            on_frame(j, obs, {"rho": np.ones((C, 3))}, np.full(C, CONVERGED, np.int32),
                     np.ones(C, np.int32))


def test_worst_values_are_over_all_frames_not_the_last(monkeypatch):
    """The kept observables are copies: a buffer reused by the next frame must not turn the
    worst volume error and the area variation into the last frame's (0 variation)."""
    from warp_metaboly import stress
    from warp_metaboly.params import Cell, Numerics
    from warp_metaboly.stress import _run_group
    monkeypatch.setattr(stress, "Simulation", _ReusedBufferSimulation)
    (r,) = _run_group([Cell()], Numerics(), "cpu")
    last_volume_error = abs(101.0 - 100.0) / 100.0
    assert r["volume_error"] != last_volume_error
    assert r["volume_error"] == abs(130.0 - 100.0) / 100.0
    assert r["area_variation"] > 0
    assert np.isclose(r["area_variation"], (80.0 - 50.0) / np.mean([50.0, 80.0, 51.0]))
