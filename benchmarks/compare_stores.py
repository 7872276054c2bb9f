"""Point-for-point comparison of two sweep stores of one spec (run here with different
worker counts): every per-point array except timings and session ids.

    python benchmarks/compare_stores.py A.zarr B.zarr

Either may be a packed store (``*.tar.gz`` of one ``*.zarr`` folder), as a GPU call returns
it (``phase_gpu.zarr.tar.gz``) and as the CPU reference of the phase spec is committed
(``benchmarks/results/phase_confinement_friction_cpu.zarr.tar.gz``, 2223 points, 30 min of
two CPU workers to remake):

    python benchmarks/compare_stores.py phase_gpu.zarr.tar.gz \
        benchmarks/results/phase_confinement_friction_cpu.zarr.tar.gz

When A holds fewer points than B (a slice of B's spec, e.g. the GPU session's ``slice``
stage against the CPU phase store), A's points are found in B by their swept coordinates
and compared there; the per-point device is then skipped too.
"""
import sys
import tarfile
import tempfile
from pathlib import Path

import numpy as np
import zarr

SKIP = {"wall_time", "session", "batch"}   # timings, ids, and the batch split itself


def _compare(pairs):
    """(identical, worst relative difference) over ``pairs`` of (name, x, y); prints each
    array that differs."""
    worst, identical = 0.0, True
    for name, x, y in pairs:
        if x.dtype.kind in "fc":
            same = np.array_equal(x, y, equal_nan=True)
            with np.errstate(invalid="ignore", divide="ignore"):
                d = np.nanmax(np.abs(x - y) / np.maximum(np.abs(x), 1e-300)) if x.size else 0.0
            d = 0.0 if not np.isfinite(d) and same else float(d)
        else:
            same = np.array_equal(x, y)
            d = 0.0 if same else np.inf
        identical &= bool(same)
        worst = max(worst, d)
        if not same:
            print(f"{name}: differs, max relative difference {d:.3e}")
    return identical, worst


def subset(a, b):
    """A's points inside B, matched on the coordinates of the point dimension."""
    import xarray as xr
    A, B = xr.open_zarr(a), xr.open_zarr(b)
    names = [k for k, v in A.coords.items() if v.dims == ("point",) and k != "point"
             and v.dtype.kind in "fiub"]          # the swept values, not the point labels
    keys = lambda ds: list(zip(*[ds[k].values.tolist() for k in names]))
    where = {k: i for i, k in enumerate(keys(B))}
    try:
        idx = np.array([where[k] for k in keys(A)])
    except KeyError as e:
        raise SystemExit(f"compare_stores: point {dict(zip(names, e.args[0]))} of {a} is not in {b}")
    skip = SKIP | {"device"}
    identical, worst = _compare(
        (name, np.asarray(v.values),
         np.take(np.asarray(B[name].values), idx, axis=v.dims.index("point")))
        for name, v in A.data_vars.items()
        if name not in skip and name in B and "point" in v.dims)
    print(f"compare_stores: {A.sizes['point']} points of {a} found in {b} by {names}: "
          f"{'bit-identical' if identical else 'not identical'} (max relative difference "
          f"{worst:.3e}) over every per-point variable but {sorted(skip)}")
    return 0


def unpacked(path, into):
    """A store's folder: ``path`` itself, or the one ``*.zarr`` folder a ``.tar.gz`` holds,
    unpacked under ``into``."""
    if not str(path).endswith((".tar.gz", ".tgz")):
        return str(path)
    dest = Path(tempfile.mkdtemp(dir=into))
    with tarfile.open(path) as t:
        # the "data" filter (no absolute paths, links out of dest) where Python has it (3.10.12+)
        t.extractall(dest, **({"filter": "data"} if hasattr(tarfile, "data_filter") else {}))
    stores = [p for p in dest.iterdir() if p.is_dir() and p.suffix == ".zarr"]
    if len(stores) != 1:
        raise SystemExit(f"compare_stores: {path} holds {len(stores)} *.zarr folders, not one")
    return str(stores[0])


def main(a, b):
    with tempfile.TemporaryDirectory() as tmp:
        return _main(unpacked(a, tmp), unpacked(b, tmp))


def _main(a, b):
    ga, gb = zarr.open_group(a, mode="r"), zarr.open_group(b, mode="r")
    if "status" in ga and "status" in gb and ga["status"].shape[0] < gb["status"].shape[0]:
        return subset(a, b)
    identical, worst = _compare((name, np.asarray(arr[...]), np.asarray(gb[name][...]))
                                for name, arr in ga.arrays()
                                if name not in SKIP and name in gb)
    print(f"compare_stores: {'bit-identical' if identical else 'not identical'} "
          f"(max relative difference {worst:.3e}) over every per-point array but {sorted(SKIP)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:3]))
