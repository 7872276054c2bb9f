"""The work-precision benchmark, CI subset: every run compared with a finer reference."""
import json
import math

import numpy as np
import pytest

from warp_metaboly.workprecision import (knob_points, observed_order, reference_numerics,
                                         base_numerics, run_work_precision)


def test_plan_varies_one_knob_at_a_time():
    base = base_numerics("full")
    ref = reference_numerics(base)
    assert (ref.n_el, ref.steps_per_cycle) == (4 * base.n_el, 8 * base.steps_per_cycle)
    assert ref.precision == "f64" and ref.translation_rtol < base.translation_rtol
    pts = knob_points("full")
    knobs = {k for k, _, _ in pts}
    assert knobs == {"n_el", "steps_per_cycle", "tol newton", "tol lbfgs", "precision"}
    for k, v, num in pts:
        if k == "n_el":
            assert num.n_el == v and num.steps_per_cycle == base.steps_per_cycle
        if k == "steps_per_cycle":
            assert num.steps_per_cycle == v and num.n_el == base.n_el
            # a frame at every whole period, so that cycle speeds compare
            assert num.steps_per_cycle % num.output_every == 0


def test_observed_order_of_a_known_power_law():
    h = np.array([0.1, 0.05, 0.025])
    assert math.isclose(observed_order(h, 3.0 * h ** 2), 2.0, rel_tol=1e-12)
    assert math.isnan(observed_order(h[:1], h[:1]))


def test_ci_subset_writes_json_and_png(tmp_path):
    rep = run_work_precision("ci", str(tmp_path), "cpu", log=lambda *_: None)
    assert len(rep["runs"]) == len(knob_points("ci"))
    for r in rep["runs"]:
        assert math.isfinite(r["speed_error"]) and r["speed_error"] >= 0
        assert 0 <= r["shape_error"] < 1 and r["wall_time"] > 0
        assert len(r["speeds"]) == len(rep["reference_speeds"]) >= 1
    # the same numerics give the same numbers (the base appears under several knobs)
    base = [r for r in rep["runs"] if r["knob"] in ("n_el", "precision")]
    assert base[0]["speed_error"] == base[1]["speed_error"]
    saved = json.loads((tmp_path / "work_precision.json").read_text())
    assert saved["subset"] == "ci" and saved["complete"] is True
    # where the reference ran, beside the device of the timed runs (a GPU benchmark takes
    # its reference from the CPU)
    assert saved["reference_device"] == saved["device"] == "cpu"
    assert saved["reference_device_name"] == saved["device_name"]
    assert (tmp_path / "work_precision.png").stat().st_size > 10_000


def test_shape_error_is_over_the_gaits_body_length_not_the_first_frames():
    from warp_metaboly.workprecision import _errors
    # a synthetic reference: 2 cycles of 4 frames each; the first frame (the squeezed start)
    # 10 µm long, every later frame 40 µm, so the gait's L (last cycle's mean) is 40
    period, F = 1.0, 4
    t = np.arange(2 * F + 1) / F * period
    zc = 0.5 * t
    u = np.linspace(0, 1, 5)
    z = zc[:, None] + 40.0 * (u - 0.5)[None, :]
    z[0] = zc[0] + 10.0 * (u - 0.5)
    rho = np.ones_like(z)
    ref = {"t": t, "zc": zc, "z": z, "rho": rho}
    run = {k: v.copy() for k, v in ref.items()}
    run["rho"][-1, 2] += 0.4          # the final shape off by 0.4 µm at one node
    e = _errors(run, ref, period)
    assert math.isclose(e["shape_error"], 0.4 / 40.0, rel_tol=1e-12)
    assert e["speed_error"] == 0.0


def test_a_run_cut_short_keeps_the_points_it_finished(tmp_path):
    # a GPU call's stage is killed at its time limit: the points measured before stay on disk
    class Cut(Exception):
        pass

    def log(msg):
        if msg.lstrip().startswith("n_el"):
            raise Cut
    with pytest.raises(Cut):
        run_work_precision("ci", str(tmp_path), "cpu", log=log)
    saved = json.loads((tmp_path / "work_precision.json").read_text())
    assert saved["complete"] is False and [r["knob"] for r in saved["runs"]] == ["n_el"]
    assert saved["reference_speeds"] and "observed_order" not in saved
    assert not (tmp_path / "work_precision.png").exists()
