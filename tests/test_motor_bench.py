"""``warp-metaboly bench motor-rule`` [D12]: its small subset as a command."""
import json

from warp_metaboly.cli import main


def cli(argv, capsys):
    capsys.readouterr()
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_motor_rule_bench_runs_and_its_rule_beats_sampling(tmp_path, capsys):
    rc, out, err = cli(["bench", "motor-rule", "--subset", "ci", "--out", tmp_path,
                        "--device", "cpu"], capsys)
    assert rc == 0, err
    rep = json.loads((tmp_path / "motor_rule.json").read_text())
    assert (tmp_path / "motor_rule.png").stat().st_size > 0
    for r in rep["rule"]:                   # the peak integrated, not sampled
        assert r["error_panels"] < 2e-3 and r["error_gauss"] > 50 * r["error_panels"], r
    t = rep["motor_term"]
    assert abs(t["panels"]["2"] / t["panels"]["8"] - 1) < abs(t["surface_16"] / t["panels"]["8"] - 1)
    assert "panels per span" in out and "cost, 1 cell at" in out
