"""The note that a wall near contact onset needs more than the default resolution."""
import os

from warp_metaboly.resolution import EDGE_MIN_N_EL, edge_note, edge_points, spec_note
from warp_metaboly.sweep import load_sweep

HERE = os.path.dirname(__file__)
SWEEPS = os.path.join(HERE, os.pardir, "sweeps")


def test_edge_points_are_the_coarse_walls_near_contact_only():
    ds = [1.0, 1.6, 1.6, None, 2.2, 1.45, 1.95]
    n = [20, 20, EDGE_MIN_N_EL, 20, 20, 24, 16]
    assert edge_points(ds, n) == [1, 5, 6]
    assert edge_note([1.0, None, 2.2], [20] * 3) is None


def test_note_names_the_points_and_the_remedy():
    note = edge_note([1.6, 1.8, 1.6], [20, 20, 24])
    assert "3 point(s)" in note and "1.6, 1.8" in note and "20/24" in note
    assert f"n_el = {EDGE_MIN_N_EL}" in note
    assert 'speed_rtol = 0.02 with time_scheme = "bdf2"' in note


def test_spec_note_reads_per_block_numerics():
    spec = load_sweep("[[cell]]\nconfinement = 1.6\n[[cell]]\nconfinement = 1.0\n"
                      "[grid.numerics]\nn_el = [20, 32]\n")
    note = spec_note(spec)
    assert note is not None and "1 point(s)" in note and "n_el 20" in note


def test_shipped_specs():
    assert spec_note(load_sweep(os.path.join(SWEEPS, "phase_confinement_friction.toml"))) is None
    # the quick survey runs d = 1.8 at the default n_el on purpose, and is told so
    assert "1.8" in spec_note(load_sweep(os.path.join(SWEEPS, "quick.toml")))


def test_run_prints_the_note(tmp_path, capsys):
    from warp_metaboly.cli import main
    cfg = tmp_path / "c.toml"
    cfg.write_text("[numerics]\nn_el = 6\nsteps_per_cycle = 4\ncycles = 0.5\noutput_every = 1\n"
                   "[[cell]]\nconfinement = 1.6\n[[cell]]\nconfinement = 1.0\n")
    assert main(["run", str(cfg), "--out", str(tmp_path / "x.zarr"), "--device", "cpu"]) == 0
    err = capsys.readouterr().err
    assert "note: 1 point(s) at d_cap/d_cell 1.6 run at n_el 6" in err


def test_run_of_many_cells_on_a_multicore_cpu_hints_at_sweep_workers(tmp_path, capsys,
                                                                     monkeypatch):
    import warp_metaboly.cli as cli
    import warp_metaboly.sweep_plan as plan
    cfg = tmp_path / "c.toml"
    cfg.write_text("[numerics]\nn_el = 6\nsteps_per_cycle = 4\ncycles = 0.5\noutput_every = 1\n"
                   "[grid]\nconfinement = [0.9, 1.0]\n")
    monkeypatch.setattr(plan, "RUN_HINT_CELLS", 2)
    for cores, hinted in ((4, True), (1, False)):
        monkeypatch.setattr(plan.os, "cpu_count", lambda: cores)
        out = tmp_path / f"r{cores}.zarr"
        assert cli.main(["run", str(cfg), "--out", str(out), "--device", "cpu"]) == 0
        err = capsys.readouterr().err
        assert (f"--workers {cores}' runs these 2 cells" in err) == hinted, err


def test_a_small_batch_on_a_default_gpu_gets_a_note_and_an_explicit_device_does_not(
        tmp_path, capsys, monkeypatch):
    import warp_metaboly.cli as cli
    import warp_metaboly.cli_sweep as cli_sweep
    from warp_metaboly.sweep_plan import GPU_SMALL_CELLS, gpu_small_note
    assert gpu_small_note(5, "cpu") is None
    assert gpu_small_note(GPU_SMALL_CELLS, "cuda:0") is None
    note = gpu_small_note(GPU_SMALL_CELLS - 1, "cuda:1")
    assert note and "--device cpu" in note and "cuda:1" in note
    # the CLI's wiring: this CPU stands in for a GPU that "auto" picked; no kernel runs on
    # a GPU, only the note's condition (device not given) is tested
    seen = []
    monkeypatch.setattr(cli, "_gpu_small_note", lambda n, dev: seen.append((n, dev)))
    monkeypatch.setattr(cli_sweep, "print_gpu_small_note", lambda n, dev: seen.append((n, dev)))
    cfg = tmp_path / "c.toml"
    cfg.write_text("[numerics]\nn_el = 6\nsteps_per_cycle = 4\ncycles = 0.5\noutput_every = 1\n"
                   "[[cell]]\nconfinement = 1.0\n")
    assert cli.main(["run", str(cfg), "--out", str(tmp_path / "a.zarr")]) == 0
    assert cli.main(["run", str(cfg), "--out", str(tmp_path / "b.zarr"), "--device", "cpu"]) == 0
    assert len(seen) == 1 and seen[0][0] == 1
    # the sweep asks too, with its point count, and not with a device named
    spec = tmp_path / "s.toml"
    spec.write_text("[numerics]\nn_el = 6\nsteps_per_cycle = 4\ncycles = 0.5\noutput_every = 1\n"
                    "[grid]\nconfinement = [0.9, 1.0]\n")
    assert cli.main(["sweep", str(spec), "--out", str(tmp_path / "s1.zarr")]) == 0
    assert cli.main(["sweep", str(spec), "--out", str(tmp_path / "s2.zarr"),
                     "--device", "cpu"]) == 0
    assert seen[1:] == [(2, "cpu")]


def test_a_narrow_tube_at_coarse_spans_gets_the_squeeze_note():
    from warp_metaboly.resolution import SQUEEZE_MIN_N_EL, notes, squeeze_points
    ds = [0.6, 0.6, 0.64, 0.65, 1.0, None]
    n = [12, SQUEEZE_MIN_N_EL, 16, 12, 12, 12]
    assert squeeze_points(ds, n) == [0, 2]
    note = notes(ds, n)
    assert "2 point(s) at d_cap/d_cell 0.6, 0.64" in note and "fold through the axis" in note
    assert f"n_el = {SQUEEZE_MIN_N_EL}" in note and "\n" not in note
    both = notes([1.6, 0.6], [12, 12]).split("\n")
    assert len(both) == 2 and "contact onset" in both[0] and "fold" in both[1]
    assert notes([1.0, 0.9], [12, 12]) is None
