"""Every code block of README.md runs as written, from a scratch directory (the Python
examples twice, as a user re-runs them), or, for the two quickstart commands and the long
sweep runs, is the command line that .ci/run and the CLI's parser accept; its tables of
columns, statuses, exit codes and store arrays match what the package writes."""
import os
import re
import shlex
import tomllib

import pytest

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
README = open(os.path.join(ROOT, "README.md"), encoding="utf-8").read()
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)

#: (text just before the block, its language): every block of the README, each claimed by
#: the test named beside it (the last by tests/test_sweep.py)
BLOCKS = {
    ("## Quickstart", "bash"): "test_quickstart_commands",
    ("## Quickstart", "text"): "test_demo_prints_the_readme_excerpt",
    ("## Your own cell", "toml"): "test_toml_example_loads_with_its_stated_values",
    ("## Your own cell", "bash"): "test_own_cell_commands_run",
    ("### From Python", "python"): "test_python_example_runs_twice",
    ("A config file runs the same way", "python"): "test_config_python_example_runs_twice",
    ("### A capillary of any profile r(z)", "python"): "test_wall_profile_example_runs",
    ("## Fitting parameters to measurements", "bash"): "test_fit_command_runs",
    ("From Python, the gradients and the same fit:", "python"): "test_fit_python_example_runs",
    ("## Sweeps and phase diagrams", "bash"): "test_sweep_commands",
    ("From Python, the same in three lines:", "python"): "test_sweep_python_example_runs",
    ("Five lines to a slice of the grid:", "python"):
        "test_sweep.py::test_readme_xarray_snippet_runs_on_a_sweep_store",
}

# the TOML example's [numerics] at a resolution that runs in seconds
COARSE_NUMERICS = ("[numerics]\nn_el = 8\nsteps_per_cycle = 40\ncycles = 2.0\n"
                   "output_every = 5\nsqueeze_cycles = 0.25\nramp_cycles = 0.25\n")


def _block_match(marker: str, lang: str) -> re.Match:
    assert README.count(marker) == 1, f"README: {marker!r} should occur once"
    start = README.index(marker) + len(marker)
    for m in FENCE.finditer(README, start):
        if m.group(1) == lang:
            return m
    raise AssertionError(f"README: no ```{lang} block after {marker!r}")


def block(marker: str, lang: str) -> str:
    return _block_match(marker, lang).group(2)


def section(heading: str) -> str:
    """The README's text from ``heading`` to the next heading of any level."""
    rest = README.split(heading + "\n", 1)[1]
    return re.split(r"^#{1,6} ", rest, flags=re.M)[0]


def table_rows(text: str) -> list[list[str]]:
    """The body rows of the first Markdown table in ``text``, cells stripped."""
    lines = text.splitlines()
    first = next(i for i, ln in enumerate(lines) if ln.startswith("|"))
    rows = []
    for ln in lines[first:]:
        if not ln.startswith("|"):
            break
        rows.append(ln)
    assert len(rows) >= 3 and set(rows[1].replace("|", "")) <= set("-: "), text[:200]
    return [[c.strip() for c in r.strip().strip("|").split("|")] for r in rows[2:]]


def commands(text: str) -> list[list[str]]:
    """Each line of a shell block as argv (comments dropped)."""
    return [shlex.split(ln, comments=True) for ln in text.strip().splitlines()
            if ln.strip() and not ln.lstrip().startswith("#")]


def toml_example(coarse: bool = False) -> str:
    text = block("## Your own cell", "toml")
    if coarse:
        numerics = re.search(r"^\[numerics\].*?(?=^\[\[cell\]\])", text, re.S | re.M)
        assert numerics, "the TOML example has a [numerics] table before its cells"
        text = text.replace(numerics.group(0), COARSE_NUMERICS + "\n")
    return text


def test_every_block_is_claimed_by_a_test():
    claimed = {_block_match(marker, lang).start() for marker, lang in BLOCKS}
    found = {m.start(): (m.group(1), m.group(2).splitlines()[:1]) for m in FENCE.finditer(README)}
    unclaimed = {pos: b for pos, b in found.items() if pos not in claimed}
    assert not unclaimed, f"README blocks no test runs: {list(unclaimed.values())}"
    assert len(claimed) == len(BLOCKS)


def test_quickstart_commands():
    from warp_metaboly.cli import build_parser
    lines = block("## Quickstart", "bash").strip().splitlines()
    assert lines == ['pip install . && warp-metaboly demo', 'pip install ".[test]" && pytest -q']
    ci = open(os.path.join(ROOT, ".ci", "run"), encoding="utf-8").read().strip().splitlines()
    assert ci[-1] == lines[1], ".ci/run runs the README's test command verbatim"
    install, demo = (shlex.split(part) for part in lines[0].split("&&"))
    assert install == ["pip", "install", "."] and demo[0] == "warp-metaboly"
    assert build_parser().parse_args(demo[1:]).command == "demo"
    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        project = tomllib.load(f)["project"]
    assert project["scripts"]["warp-metaboly"] == "warp_metaboly.cli:main"
    assert "pytest" in " ".join(project["optional-dependencies"]["test"])


def test_accurate_demo_command_parses_and_runs_the_levels_the_readme_names():
    """The inline `warp-metaboly demo --speed-rtol 0.02 --device cpu` of the demo section
    (a 3-minute run: parsed and planned here, not run): BDF2, and d = 1.8 at n_el 256, T/800."""
    from warp_metaboly import accuracy
    from warp_metaboly.cli import build_parser
    from warp_metaboly.config import demo_config
    cmd = "warp-metaboly demo --speed-rtol 0.02 --device cpu"
    assert f"`{cmd}`" in section("## Quickstart")
    args = build_parser().parse_args(shlex.split(cmd)[1:])
    assert args.command == "demo" and args.speed_rtol == 0.02
    cfg = demo_config(args.speed_rtol)
    assert cfg.numerics.time_scheme == "bdf2" and cfg.numerics.speed_rtol == 0.02
    edge = accuracy.choose(cfg.cells[cfg.names.index("d=1.8")], cfg.numerics)
    assert (edge.n_el, edge.steps_per_cycle) == (256, 800)
    assert "d = 1.8 at n_el 256, T/800" in section("## Quickstart")


def _numbers_agree(expected: str, got: str) -> bool:
    """Two printed lines agree: words exactly, numbers to within 1.5 units of the last digit
    the README prints (so iteration counts within one)."""
    e, g = expected.split(), got.split()
    if len(e) != len(g):
        return False
    for a, b in zip(e, g):
        try:
            x, y = float(a), float(b)
        except ValueError:
            if a != b:
                return False
            continue
        mantissa, _, exponent = a.lower().partition("e")
        decimals = len(mantissa.partition(".")[2])
        if abs(x - y) > 1.5 * 10.0 ** (int(exponent or 0) - decimals):
            return False
    return True


def test_demo_prints_the_readme_excerpt(tmp_path, monkeypatch, capsys):
    """The demo, run as the quickstart runs it (on the CPU), prints the README's excerpt:
    the same lines, the same cells and numbers; only the wall time may differ."""
    from warp_metaboly.cli import main
    monkeypatch.chdir(tmp_path)
    assert main(["demo", "--device", "cpu"]) == 0
    cap = capsys.readouterr()
    out = [ln.rstrip() for ln in cap.out.splitlines()]
    # the accurate form's cost, from the run-time model (measured on the CPU: 27x)
    m = re.search(r"--speed-rtol 0.02' runs every cell within 2 % .*about (\d+)x the simulation "
                  r"time", cap.err)
    assert m and 10 <= int(m.group(1)) <= 60, cap.err
    it = iter(out)
    for want in block("## Quickstart", "text").strip().splitlines():
        if want.startswith("wall time:"):
            assert any(re.fullmatch(r"wall time: [0-9.]+ s on cpu", ln) for ln in it), want
            continue
        assert any(_numbers_agree(want, ln) for ln in it), f"{want!r} not in the output:\n" + \
            "\n".join(out)
    assert (tmp_path / "warp_metaboly_demo" / "demo_shapes.png").exists()
    header = next(ln for ln in block("## Quickstart", "text").splitlines() if "net dz" in ln)
    columns = [r[0].strip("`") for r in table_rows(section("### The table `demo` and `run` print"))]
    positions = [header.find(c) for c in columns]
    assert -1 not in positions and positions == sorted(positions), (columns, header)


def test_toml_example_loads_with_its_stated_values(tmp_path):
    from warp_metaboly import load_config
    path = tmp_path / "my_cell.toml"
    path.write_text(toml_example(), encoding="utf-8")
    cfg = load_config(path)
    n = cfg.numerics
    assert (n.n_el, n.steps_per_cycle, n.cycles, n.output_every) == (20, 100, 3.0, 5)
    assert cfg.names == ["narrow", "wide, slippery"]
    narrow, wide = cfg.cells
    assert narrow.confinement == 1.0 and narrow.mu_bar == 1e-5
    assert narrow.activation.shear == 4.0 and narrow.activation.period == 16.7
    assert 2 * narrow.b == 9.0                       # "the resting cell's 2b = 9 µm"
    assert wide.confinement == 1.375
    assert wide.mu_bar == pytest.approx(1e-6)        # "1e-6 s/um"
    assert wide.zeta == pytest.approx(1e-4)          # "stored as 1e-4 nN·s/µm⁵"


def test_own_cell_commands_run(tmp_path, monkeypatch, capsys):
    """The shell block of "Your own cell", line by line as written, on the TOML example at
    coarse numerics."""
    from warp_metaboly.cli import main
    monkeypatch.chdir(tmp_path)
    (tmp_path / "my_cell.toml").write_text(toml_example(coarse=True), encoding="utf-8")
    lines = commands(block("## Your own cell", "bash"))
    assert [argv[:2] for argv in lines] == [["warp-metaboly", "run"], ["warp-metaboly", "run"],
                                            ["warp-metaboly", "check"], ["warp-metaboly", "plot"]]
    assert lines[0][-1] == "--dry-run"
    assert main(lines[0][1:]) == 0 and not (tmp_path / "my_cell.zarr").exists()
    for argv in lines[1:]:
        assert main(argv[1:]) == 0, argv
    out = capsys.readouterr().out
    # run again, as the README says: refused with exit 2 and the store kept, then replaced
    assert main(lines[1][1:]) == 2
    assert "my_cell.zarr exists (use --resume to complete it, --overwrite to replace it)" in \
        capsys.readouterr().err
    assert main(lines[1][1:] + ["--overwrite"]) == 0
    assert "narrow" in out and "wide, slippery" in out and "converged" in out, out
    assert (tmp_path / "my_cell.zarr" / "zarr.json").exists()
    assert list((tmp_path / "figs").glob("*.png")), "plot drew no figure"


def _units(text: str) -> str:
    return (text.replace("µ", "u").replace("³", "^3").replace("²", "^2").replace("⁵", "^5")
            .replace("·", "*"))


def _check_store_table(path, heading_text: str) -> None:
    """The README's store table after ``heading_text`` against the store at ``path``: every
    array named exists with those dimensions and units."""
    import zarr
    g = zarr.open_group(str(path), mode="r")
    rows = table_rows(README.split(heading_text, 1)[1])
    assert rows
    for names_cell, dims_cell, units_cell, _ in rows:
        names = re.findall(r"`([^`]+)`", names_cell)
        units = [u.strip() for u in units_cell.split(",")]
        units = units * len(names) if len(units) == 1 else units
        assert len(units) == len(names), names_cell
        for name, unit in zip(names, units):
            assert name in g, f"README store table: {name} is not in {path}"
            a = g[name]
            assert tuple(a.metadata.dimension_names) == tuple(dims_cell.split(", ")), name
            assert a.attrs.get("units") == (_units(unit) or None), (name, unit)


def _check_attrs(path, sentence_start: str) -> None:
    import zarr
    attrs = zarr.open_group(str(path), mode="r").attrs
    paragraph = README.split(sentence_start, 1)[1].split("\n\n", 1)[0]
    names = re.findall(r"`([a-z_]+)`", paragraph)
    assert names and not [n for n in names if n not in attrs], (names, sorted(attrs))


def test_python_example_runs_twice(tmp_path, monkeypatch, capsys):
    pytest.importorskip("xarray")
    code = compile(block("### From Python", "python"), "README.md", "exec")
    monkeypatch.chdir(tmp_path)
    for _ in range(2):      # a user runs it again in the same directory
        exec(code, {})
        out = capsys.readouterr().out
        assert "µm/s; worst status: 1" in out and "cpu" in out, out
    assert (tmp_path / "run.zarr" / "zarr.json").exists()
    _check_store_table(tmp_path / "run.zarr", "A run store (")
    _check_attrs(tmp_path / "run.zarr", "Root attributes:")


def test_config_python_example_runs_twice(tmp_path, monkeypatch, capsys):
    code = compile(block("A config file runs the same way", "python"), "README.md", "exec")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "my_cell.toml").write_text(toml_example(coarse=True), encoding="utf-8")
    for _ in range(2):
        exec(code, {})
        out = capsys.readouterr().out
        assert "narrow" in out and "wide, slippery" in out and out.rstrip().endswith("True"), out


def test_status_table_names_every_status():
    from warp_metaboly.status import STATUS_NAMES
    rows = table_rows(section("### Status names"))
    table = {int(code.replace("−", "-")): name for code, name, _ in rows}
    assert table == STATUS_NAMES


def test_exit_code_table_names_every_code():
    from warp_metaboly.exitcodes import ExitCode
    rows = table_rows(section("### Exit codes"))
    assert [int(r[0]) for r in rows] == sorted(int(c) for c in ExitCode)


def test_wall_profile_example_runs(tmp_path, monkeypatch, capsys):
    """The wall-profile example, at a coarse resolution (the README's runs in ~10 s)."""
    src = block("### A capillary of any profile r(z)", "python")
    coarse = ("Numerics(n_el=8, steps_per_cycle=40, cycles=2.0, squeeze_cycles=0.25, "
              "ramp_cycles=0.25)")
    assert "Numerics(cycles=6)" in src
    monkeypatch.chdir(tmp_path)
    exec(compile(src.replace("Numerics(cycles=6)", coarse), "README.md", "exec"), {})
    out = capsys.readouterr().out
    assert "zeta of this window: 6.3" in out and out.count("µm/cycle") == 2, out


def test_sweep_commands(tmp_path, monkeypatch, capsys):
    """Every sweep command line parses as written; the --dry-run one runs (the others are
    the sweep itself, run by test_sweep_python_example_runs and tests/test_sweep.py)."""
    from warp_metaboly.cli import build_parser, main
    lines = commands(block("## Sweeps and phase diagrams", "bash"))
    assert all(argv[0] == "warp-metaboly" for argv in lines)
    parsed = [build_parser().parse_args(argv[1:]) for argv in lines]
    assert [p.command for p in parsed] == ["sweep"] * 4 + ["plot"]
    dry = [argv for argv, p in zip(lines, parsed) if getattr(p, "dry_run", False)]
    assert len(dry) == 1
    monkeypatch.chdir(tmp_path)
    os.symlink(os.path.join(ROOT, "sweeps"), tmp_path / "sweeps")
    assert main(dry[0][1:]) == 0
    out = capsys.readouterr().out
    assert "points: 16 =" in out and "nothing was computed or written" in out, out
    assert not (tmp_path / "quick.zarr").exists()


def test_sweep_python_example_runs(tmp_path, monkeypatch, capsys):
    code = compile(block("From Python, the same in three lines:", "python"), "README.md", "exec")
    monkeypatch.chdir(tmp_path)
    os.symlink(os.path.join(ROOT, "sweeps"), tmp_path / "sweeps")
    for _ in range(2):      # overwrite=True: a second run replaces the store
        exec(code, {})
        out = capsys.readouterr().out
        assert "16 points in" in out and "failed: 0" in out, out
    store = tmp_path / "quick_py.zarr"
    assert (store / "zarr.json").exists()
    _check_store_table(store, "A sweep store (")
    _check_attrs(store, "Its root attributes hold")


def test_fit_command_runs(tmp_path):
    """The README's fit command, as written, on the cells and speeds of tests/test_fit_cli.py
    (the true µ̄ = 1e-5 from a start of 2e-5)."""
    import subprocess
    import sys
    from test_fit_cli import CONFIG, write_speeds
    (tmp_path / "cells.toml").write_text(CONFIG)
    write_speeds(tmp_path)
    (argv,) = commands(block("## Fitting parameters to measurements", "bash"))
    assert argv[:2] == ["warp-metaboly", "fit"]
    r = subprocess.run([sys.executable, "-m", "warp_metaboly", *argv[1:], "--device", "cpu"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "store: fit.zarr" in r.stdout and (tmp_path / "fit.zarr").is_dir()


def test_fit_python_example_runs(tmp_path, monkeypatch, capsys):
    """The README's Python fit, as written: µ̄ comes back to 1e-5 (to 1e-4 relative)."""
    monkeypatch.chdir(tmp_path)
    code = block("From Python, the gradients and the same fit:", "python")
    ns = {}
    exec(compile(code, "README.md", "exec"), ns)
    assert abs(ns["res"].values[0, 0] / 1e-5 - 1.0) < 1e-4, ns["res"].values
    assert ns["g"].grad["mu_bar"].shape == (2,)
