"""``warp-metaboly bench gradient-check`` and ``bench adjoint``: the gradient check of
tests/test_adjoint.py and the gradients' cost, as commands that write their JSON (one cell
of the check; n_el 8, T/20 for the cost)."""
import json

from warp_metaboly import gradient_check
from warp_metaboly.cli import main


def test_gradient_check_command_writes_its_report(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(gradient_check, "CONFINEMENTS", (1.0,))
    assert main(["bench", "gradient-check", "--objective", "radius", "--device", "cpu",
                 "--out", str(tmp_path)]) == 0
    rep = json.loads((tmp_path / "gradient_check_cpu.json").read_text())
    assert rep["device"] == "cpu" and rep["confinements"] == [1.0]
    radius = rep["objectives"]["radius"]
    assert radius["passed"] and radius["valid"]
    assert set(radius["parameters"]) == set(gradient_check.SCALARS)
    assert "radius: 11 parameters, 1 confinements" in capsys.readouterr().out


def test_adjoint_command_writes_the_cost_ratio(tmp_path):
    assert main(["bench", "adjoint", "--cells", "4", "--n-el", "8", "--steps-per-cycle", "20",
                 "--device", "cpu", "--out", str(tmp_path)]) == 0
    rep = json.loads((tmp_path / "adjoint_cpu.json").read_text())
    assert rep["cells"] == 4 and rep["valid_cells"] == 4 and rep["forward_speed_equal"]
    assert rep["ratio"] > 1.0
