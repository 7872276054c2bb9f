"""The store of a fit (``warp-metaboly fit``, :func:`write_fit_store`): zarr v3, readable by
``xarray.open_zarr``.

Layout (dimension names in brackets; units in each array's ``units`` attribute):

- ``value`` [problem, parameter]: the fitted values; ``start`` [problem, parameter] where the
  fit began; one problem when the parameters are shared by all cells, else one per cell;
- ``target``, ``objective`` [cell]: the data and the fitted model's objective per cell;
- ``misfit`` [iteration], ``history`` [iteration, problem, parameter]: each L-BFGS-B iteration;
- coordinates ``parameter``, ``cell`` (the cells' names), ``problem``, ``iteration``;
- root attrs: the run config (as a run store's: package and Warp versions, device, numerics,
  preparation), the fit's options (``free``, ``objective``, ``shared``, ``cycles``, bounds) and
  its outcome (``success``, ``message``, ``final_misfit``, ``evaluations``, ``refused``).

The store is written once the fit has ended, into a temporary directory renamed into place,
so a killed fit leaves no half store and an existing store is not touched before then.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from typing import Sequence

import numpy as np

__all__ = ["OBJECTIVE_UNITS", "write_fit_store"]

#: units of each objective's per-cell value
OBJECTIVE_UNITS = {"speed": "µm/s", "power": "nN·µm/s", "shape": "µm²"}


def _array(g, name, data, dims, units="", long_name=""):
    data = np.asarray(data)
    dtype = str if data.dtype.kind in "US" else data.dtype
    fill = "" if dtype is str else (0 if data.dtype.kind in "iu" else np.nan)
    arr = g.create_array(name, shape=data.shape, dtype=dtype, fill_value=fill,
                         dimension_names=list(dims),
                         attributes={"units": units, "long_name": long_name})
    if data.size:
        arr[...] = data
    return arr


def write_fit_store(path: str, result, names: Sequence[str], target, attrs: dict,
                    start: np.ndarray, units: dict[str, str], objective: str) -> str:
    """Write ``result`` (a :class:`warp_metaboly.fit.FitResult`) to ``path`` (replacing it
    only once the new store is complete); returns ``path``."""
    import zarr

    free = list(result.free)
    values = np.asarray(result.values, dtype=float)
    P = values.shape[0]
    hist = result.history
    parent = os.path.dirname(os.path.abspath(path)) or "."
    tmp = tempfile.mkdtemp(prefix=".fit-", dir=parent)
    try:
        g = zarr.open_group(os.path.join(tmp, "store.zarr"), mode="w", zarr_format=3)
        _array(g, "parameter", np.array(free, dtype=str), ["parameter"])
        _array(g, "cell", np.array(list(names), dtype=str), ["cell"])
        _array(g, "problem", np.arange(P), ["problem"])
        _array(g, "iteration", np.array([h["iteration"] for h in hist], dtype=np.int64),
               ["iteration"])
        u = ",".join(units.get(n, "") for n in free)
        _array(g, "value", values, ["problem", "parameter"], u, "fitted values")
        _array(g, "start", np.asarray(start, dtype=float), ["problem", "parameter"], u,
               "values the fit started from")
        ou = OBJECTIVE_UNITS.get(objective, "")
        if objective != "shape":
            _array(g, "target", np.asarray(target, dtype=float), ["cell"], ou, "data")
        _array(g, "objective", np.asarray(result.objective, dtype=float), ["cell"], ou,
               f"the fitted model's {objective}")
        _array(g, "misfit", np.array([h["misfit"] for h in hist], dtype=float),
               ["iteration"], "1", "misfit after each iteration")
        _array(g, "history", np.array([h["values"] for h in hist], dtype=float).reshape(
            len(hist), P, len(free)), ["iteration", "problem", "parameter"], u,
            "values after each iteration")
        g.attrs.update({**attrs, "kind": "fit", "free": free, "objective": objective,
                        "shared": P == 1, "success": bool(result.success),
                        "message": str(result.message), "final_misfit": float(result.misfit),
                        "evaluations": int(result.evaluations), "refused": int(result.refused)})
        zarr.consolidate_metadata(os.path.join(tmp, "store.zarr"))
        if os.path.exists(path):
            shutil.rmtree(path)
        os.replace(os.path.join(tmp, "store.zarr"), path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return path
