"""warp_metaboly: batched simulation of euglenid metaboly in capillaries (SI Note 5).

The public API::

    from warp_metaboly import Cell, Numerics, Activation, simulate, load_config
    from warp_metaboly import run_sweep, load_sweep, open_store, Status

Each name is imported from its module on first use, so ``import warp_metaboly`` (and the
``warp-metaboly`` command's ``--help``) loads neither Warp nor SciPy nor zarr.
"""
from __future__ import annotations

import importlib
import sys
import types
from typing import TYPE_CHECKING

__version__ = "0.2.0"

#: public name -> the module that defines it
_API = {
    "Activation": "params",
    "Cell": "params",
    "Numerics": "params",
    "simulate": "simulate",
    "load_config": "config",
    "run_sweep": "sweep",
    "load_sweep": "sweep",
    "open_store": "store",
    "Status": "status",
    "gradients": "adjoint",
}

__all__ = ["__version__", *_API]

if TYPE_CHECKING:   # for type checkers and IDEs; at run time __getattr__ loads each name
    from .config import load_config
    from .params import Activation, Cell, Numerics
    from .simulate import simulate
    from .status import Status
    from .store import open_store
    from .sweep import load_sweep, run_sweep


def __getattr__(name: str):
    module = _API.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value     # later look-ups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_API))


class _Package(types.ModuleType):
    """The package, whose public names win over its submodules' names: importing the
    submodule ``warp_metaboly.simulate`` would otherwise bind the module over the function
    ``warp_metaboly.simulate`` (``sys.modules["warp_metaboly.simulate"]`` is the module)."""

    def __setattr__(self, name: str, value) -> None:
        if (name in _API and isinstance(value, types.ModuleType)
                and value.__name__ == f"{__name__}.{name}"):
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
