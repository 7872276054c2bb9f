"""bench throughput at CI size: the kernels and the NumPy reference step the same problems."""
import json

import pytest
import warp as wp

from warp_metaboly.throughput import run_throughput, scene_cells


def test_small_throughput_run_matches_the_reference(tmp_path):
    rep = run_throughput(sizes=(1, 2), precisions=("f64",), device="cpu", steps=2, warm=2,
                         out_dir=str(tmp_path), ref_cells=2, log=lambda *_: None)
    assert [r["batch"] for r in rep["rows"]] == [1, 2]
    assert all(r["cell_steps_per_s"] > 0 for r in rep["rows"])
    ref = rep["reference"]
    assert ref["cells"] == 1 and ref["cell_steps_per_s"] > 0
    # same start states, same steps, same stopping tests: the same states to solver accuracy
    assert ref["max_state_difference"] < 1e-8
    saved = json.loads((tmp_path / "throughput.json").read_text())
    assert saved["device"] == "cpu" and saved["complete"] is True and "features" in saved
    # the card beside the alias: "cuda:0" alone does not say which GPU gave a figure
    assert saved["device_name"] == wp.get_device("cpu").name
    assert (tmp_path / "throughput.png").stat().st_size > 5_000
    assert [c.confinement for c in scene_cells(5)] == [0.875, 1.0, 1.375, None, 0.875]
    f = rep["features"]
    assert f["batch"] == 2 and f["unconfined"] > 0 and f["confined d=1.0"] > 0


def test_the_reference_is_timed_on_one_blas_thread_and_the_report_says_so(tmp_path,
                                                                          monkeypatch):
    # left to every BLAS thread of a busy machine the reference's rate, and every ratio
    # against it, swings by an order of magnitude; the report must say how it was timed
    import numpy  # noqa: F401  (loads NumPy's BLAS, so threadpoolctl sees its pool)
    from threadpoolctl import threadpool_info

    import warp_metaboly.throughput as T
    seen = []
    steps = T._reference_steps

    def spy(*args):
        seen.extend(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas")
        return steps(*args)
    monkeypatch.setattr(T, "_reference_steps", spy)
    before = {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}
    rep = T.run_throughput(sizes=(1,), precisions=("f64",), device="cpu", steps=1, warm=1,
                           out_dir=str(tmp_path), ref_cells=1, log=lambda *_: None)
    assert seen and set(seen) == {1}
    saved = json.loads((tmp_path / "throughput.json").read_text())
    assert saved["reference_blas_threads"] == 1 == rep["reference_blas_threads"]
    assert saved["reference"]["blas_threads"] == 1
    assert saved["reference"]["blas"] and {p["num_threads"] for p in saved["reference"]["blas"]} == {1}
    # the limit is the timing's alone: the process gets its BLAS threads back after it
    assert {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"} == before


def test_scale_run_times_each_stage_and_counts_statuses(tmp_path):
    from warp_metaboly.throughput import run_scale
    rep = run_scale(n_cells=2, cycles=0.2, precisions=("f64",), device="cpu",
                    out_dir=str(tmp_path), log=lambda *_: None)
    (row,) = rep["rows"]
    assert row["cells"] == 2 and row["run_steps"] == 20 and row["prep_steps"] == 150
    assert 0 < row["rest_shape_s"] and 0 < row["squeeze_ramp_s"] and 0 < row["cycles_s"]
    assert row["wall_time"] >= row["rest_shape_s"] + row["squeeze_ramp_s"] + row["cycles_s"]
    assert sum(row["worst_status"].values()) == 2
    assert set(row["worst_status"]) <= {"converged", "recovered"}
    saved = json.loads((tmp_path / "scale.json").read_text())
    assert saved["rows"][0]["cells"] == 2 and saved["complete"] is True
    assert row["solver"] == "newton" and row["speed_difference"] == 0.0
    assert row["speed_median"] > 0          # the cells crawl forward over the cycles


def test_scale_rows_per_solver_compare_their_speeds_with_the_first(tmp_path):
    from warp_metaboly.throughput import LBFGS_MAX_ITER, run_scale, scale_numerics
    assert scale_numerics("f64", 1.0, "lbfgs").max_iter == LBFGS_MAX_ITER
    rep = run_scale(n_cells=2, cycles=0.2, precisions=("f64",), device="cpu",
                    out_dir=str(tmp_path), log=lambda *_: None, solvers=("newton", "lbfgs"))
    newton, lbfgs = rep["rows"]
    assert (newton["solver"], lbfgs["solver"]) == ("newton", "lbfgs")
    # both converge each step to the same translation tolerance: the same crawl to well
    # within the default resolution's 1 % speed error, but not bit for bit
    assert 0 < lbfgs["speed_difference"] < 1e-3
    assert abs(lbfgs["speed_median"] / newton["speed_median"] - 1) < 1e-3


def test_a_throughput_run_cut_short_keeps_the_rows_it_finished(tmp_path):
    # a GPU call's stage is killed at its time limit: the rows measured before stay on disk
    class Cut(Exception):
        pass

    def log(msg):
        if msg.startswith("throughput: f64 batch      2"):
            raise Cut
    with pytest.raises(Cut):
        run_throughput(sizes=(1, 2, 4), precisions=("f64",), device="cpu", steps=1, warm=1,
                       out_dir=str(tmp_path), ref_cells=1, log=log)
    rep = json.loads((tmp_path / "throughput.json").read_text())
    assert rep["complete"] is False and [r["batch"] for r in rep["rows"]] == [1, 2]
    assert rep["reference"]["cells"] == 1 and rep["device"] == "cpu"
    assert not (tmp_path / "throughput.png").exists()


def test_the_feature_comparison_is_capped_at_its_batch_limit(tmp_path, monkeypatch):
    import warp_metaboly.throughput as T
    monkeypatch.setattr(T, "FEATURE_BATCH_MAX", 1)
    rep = T.run_throughput(sizes=(1, 2), precisions=("f64",), device="cpu", steps=1, warm=1,
                           ref_cells=0, log=lambda *_: None)
    assert rep["features"]["batch"] == 1 and [r["batch"] for r in rep["rows"]] == [1, 2]


def test_figure_titles_name_the_card_beside_the_alias():
    from warp_metaboly.benchio import device_label
    assert device_label({"device": "cuda:0", "device_name": "NVIDIA H200"}) == "cuda:0 (NVIDIA H200)"
    # reports written before device_name was recorded keep their alias alone
    assert device_label({"device": "cuda:0"}) == "cuda:0"
    assert device_label({"device": "cpu", "device_name": "cpu"}) == "cpu"
