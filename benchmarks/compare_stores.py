"""Point-for-point comparison of two sweep stores of one spec (run here with different
worker counts): every per-point array except timings and session ids.

    python benchmarks/compare_stores.py A.zarr B.zarr
"""
import sys

import numpy as np
import zarr

SKIP = {"wall_time", "session", "batch"}   # timings, ids, and the batch split itself


def main(a, b):
    ga, gb = zarr.open_group(a, mode="r"), zarr.open_group(b, mode="r")
    worst, identical = 0.0, True
    for name, arr in ga.arrays():
        if name in SKIP or name not in gb:
            continue
        x, y = np.asarray(arr[...]), np.asarray(gb[name][...])
        if x.dtype.kind in "fc":
            same = np.array_equal(x, y, equal_nan=True)
            d = np.nanmax(np.abs(x - y) / np.maximum(np.abs(x), 1e-300)) if x.size else 0.0
            d = 0.0 if not np.isfinite(d) and same else d
        else:
            same = np.array_equal(x, y)
            d = 0.0 if same else np.inf
        identical &= bool(same)
        worst = max(worst, float(d))
        if not same:
            print(f"{name}: differs, max relative difference {d:.3e}")
    print(f"compare_stores: {'bit-identical' if identical else 'not identical'} "
          f"(max relative difference {worst:.3e}) over every per-point array but {sorted(SKIP)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:3]))
