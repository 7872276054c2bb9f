"""The README's Python example runs as written (from a scratch directory)."""
import os

import pytest


def test_readme_python_example_runs(tmp_path, monkeypatch, capsys):
    pytest.importorskip("xarray")
    readme = open(os.path.join(os.path.dirname(__file__), "..", "README.md")).read()
    block = readme.split("## Python")[1].split("```python")[1].split("```")[0]
    monkeypatch.chdir(tmp_path)
    exec(compile(block, "README.md", "exec"), {})
    out = capsys.readouterr().out
    assert "µm/s; worst status: 1" in out and "cpu" in out
    assert (tmp_path / "run.zarr" / "zarr.json").exists()


def test_readme_sweep_python_example_runs(tmp_path, monkeypatch, capsys):
    root = os.path.join(os.path.dirname(__file__), "..")
    readme = open(os.path.join(root, "README.md")).read()
    block = readme.split("From Python, the same in three lines:")[1].split("```python")[1]
    block = block.split("```")[0]
    monkeypatch.chdir(tmp_path)
    os.symlink(os.path.join(os.path.abspath(root), "sweeps"), tmp_path / "sweeps")
    exec(compile(block, "README.md", "exec"), {})
    out = capsys.readouterr().out
    assert "16 points in" in out and "failed: 0" in out, out
    assert (tmp_path / "quick_py.zarr" / "zarr.json").exists()


def test_readme_wall_profile_example_runs(tmp_path, monkeypatch, capsys):
    """The wall-profile example, at a coarse resolution (the README's runs in ~10 s)."""
    readme = open(os.path.join(os.path.dirname(__file__), "..", "README.md")).read()
    block = readme.split("### A capillary of any profile r(z)")[1].split("```python")[1]
    block = block.split("```")[0]
    coarse = ("Numerics(n_el=8, steps_per_cycle=40, cycles=2.0, squeeze_cycles=0.25, "
              "ramp_cycles=0.25)")
    assert "Numerics(cycles=6)" in block
    monkeypatch.chdir(tmp_path)
    exec(compile(block.replace("Numerics(cycles=6)", coarse), "README.md", "exec"), {})
    out = capsys.readouterr().out
    assert "zeta of this window: 6.3" in out and out.count("µm/cycle") == 2, out
