"""The package's public API: the names ``warp_metaboly`` exports, and that importing it is cheap."""
import subprocess
import sys

import pytest

import warp_metaboly

API = ["Cell", "Numerics", "Activation", "simulate", "load_config", "run_sweep", "load_sweep",
       "open_store", "Status", "__version__"]


@pytest.mark.parametrize("name", API)
def test_each_public_name_exists_and_is_listed(name):
    assert name in warp_metaboly.__all__
    assert name in dir(warp_metaboly)
    assert getattr(warp_metaboly, name) is not None


def test_the_public_names_are_the_defining_modules_objects():
    from warp_metaboly import Activation, Cell, Numerics, simulate
    from warp_metaboly import config, params, store, sweep
    from warp_metaboly.simulate import simulate as simulate_function
    from warp_metaboly.status import Status
    assert (Cell, Numerics, Activation) == (params.Cell, params.Numerics, params.Activation)
    assert simulate is simulate_function and callable(simulate)
    assert warp_metaboly.load_config is config.load_config
    assert (warp_metaboly.run_sweep, warp_metaboly.load_sweep) == (sweep.run_sweep,
                                                                   sweep.load_sweep)
    assert warp_metaboly.open_store is store.open_store
    assert warp_metaboly.Status is Status
    assert isinstance(Numerics(), Numerics) and isinstance(Cell(), Cell)


def test_simulate_stays_the_function_after_its_module_is_imported(tmp_path):
    """Importing the submodule first binds it on the package; the public function must win.
    (The children run from a scratch directory: python -c puts the cwd first on sys.path,
    and from a source checkout that is the tree, where warp_metaboly.kernels does not
    exist — pyproject maps it from kernels/ into the installed package.)"""
    code = ("import sys, types\n"
            "import warp_metaboly.simulate\n"
            "from warp_metaboly import simulate\n"
            "module = sys.modules['warp_metaboly.simulate']\n"
            "assert isinstance(module, types.ModuleType), module\n"
            "assert simulate is module.simulate, simulate\n"
            "from warp_metaboly.simulate import Simulation\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=tmp_path)


def test_an_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'Cel'"):
        warp_metaboly.Cel  # noqa: B018


def test_importing_the_package_loads_neither_warp_nor_scipy_nor_zarr(tmp_path):
    code = ("import sys, warp_metaboly\n"
            "heavy = [m for m in ('warp', 'scipy', 'zarr', 'numpy') if m in sys.modules]\n"
            "print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=tmp_path).stdout.strip()
    assert out == ""


def test_no_module_takes_a_public_name_for_the_submodule_of_that_name():
    """``from . import simulate`` inside the package gives the function, not the module:
    the package's own modules import ``from .simulate import ...`` instead."""
    import ast
    from pathlib import Path
    clash = {n for n in warp_metaboly._API if (Path(warp_metaboly.__file__).parent
                                              / f"{n}.py").exists()}
    assert clash == {"simulate"}
    found = []
    for p in sorted(Path(warp_metaboly.__file__).parent.glob("*.py")):
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module is None:
                found += [f"{p.name}:{node.lineno}" for a in node.names if a.name in clash]
    assert found == []
