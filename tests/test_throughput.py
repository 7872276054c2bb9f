"""bench throughput at CI size: the kernels and the NumPy reference step the same problems."""
import json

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
    assert json.loads((tmp_path / "throughput.json").read_text())["device"] == "cpu"
    assert (tmp_path / "throughput.png").stat().st_size > 5_000
    assert [c.confinement for c in scene_cells(5)] == [0.875, 1.0, 1.375, None, 0.875]
    f = rep["features"]
    assert f["batch"] == 2 and f["unconfined"] > 0 and f["confined d=1.0"] > 0
