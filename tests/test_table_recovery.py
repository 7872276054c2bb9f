"""benchmarks/table_recovery.py: a ``table`` activation pattern is recovered from the shapes of
an unconfined cell (outlines and the pellicle's twist) by least squares on the Gauss–Newton
model of ``objective = "shape"`` — a coarse problem (n_el 10, T/20, a 4 × 5 table)."""
import json

import pytest

from helpers import load_benchmark


@pytest.fixture(scope="module")
def tr():
    return load_benchmark("table_recovery")


def test_outlines_and_twist_recover_the_table_to_5_percent(tr, tmp_path):
    out = tmp_path / "runs.json"
    res = tr.main(["--n-el", "10", "--steps", "20", "--table", "4", "5", "--start", "0.19",
                   "--every", "1", "--twist", "--max-nfev", "40", "--out", str(out)])
    assert abs(res["start_error"] - 0.19) < 1e-12
    # measured 3.9 % (from 19 %), the misfit 250× lower
    assert res["final_error"] <= 0.05, res["final_error"]
    assert res["history"][-1]["misfit"] < 1e-2 * res["history"][0]["misfit"]
    runs = json.loads(out.read_text())
    assert list(runs) == ["start 0.19, every 1, outlines and twist, n_el 10, T/20, table 4x5"]


def test_the_error_ignores_the_column_means(tr):
    """Shapes see ∂P/∂t only: a constant per σ-column is no error, anything else is."""
    import numpy as np
    P = np.arange(20.0).reshape(4, 5) ** 1.5
    assert tr.error(P + np.arange(5.0)[None, :], P) < 1e-15
    assert abs(tr.error(tr.perturbed(P, 0.3), P) - 0.3) < 1e-12
