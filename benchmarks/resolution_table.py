"""Write the table behind ``numerics.speed_rtol`` (``warp_metaboly/data/resolution_table.json``)
from sweep stores of the ladder (``sweeps/resolution_table.toml``, ``sweeps/edge_convergence.toml``).

    warp-metaboly sweep sweeps/resolution_table.toml --out restab.zarr --workers 2
    python benchmarks/resolution_table.py restab.zarr benchmarks/results/edge_convergence_cpu.zarr.tar.gz

All stores must share one ``numerics.time_scheme``; the table is written for it (the package
holds one per scheme, ``warp_metaboly.accuracy.TABLE_FILES``).

Each point's level is its numerics block's (n_el, steps_per_cycle, n_gauss); a level not on
the ladder (:data:`LADDER`) is refused. Where two stores hold the same confinement and
level, the first store given wins. Per confinement, the error of each level is
``|v_k − v_ref| / max(|v_ref|, floor)`` with v_ref the finest level measured there and
floor = ``phase.ERROR_FLOOR`` body lengths per cycle; the finest level's entry is its change
from the level before it (module doc of ``warp_metaboly.accuracy``). Prints the table and,
with ``--txt``, writes it as text too.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tarfile
import tempfile

import numpy as np

#: (n_el, steps_per_cycle, n_gauss, xtol floor): level 0 is the package default; from
#: n_el 256 on the line search meets R's rounding floor before the default xtol
LADDER = ((20, 100, 4, None), (32, 100, 16, None), (64, 200, 16, None), (128, 400, 16, None),
          (256, 800, 16, 1e-7), (512, 1600, 16, 1e-7))
DATA = os.path.join(os.path.dirname(__file__), "..", "warp_metaboly", "data")


def _open(path: str, tmp: str):
    import xarray as xr
    if path.endswith(".tar.gz"):
        with tarfile.open(path) as tf:
            tf.extractall(tmp, filter="data")
            top = {m.name.split("/")[0] for m in tf.getmembers()}
        path = os.path.join(tmp, sorted(top)[0])
    return xr.open_zarr(path), path


def measurements(paths: list[str]) -> tuple[dict, list[dict], str]:
    """{(confinement, level): (speed µm/s, body length µm, period s)} over the stores (the
    first store wins), each store's provenance, and their one time scheme."""
    out, sources, schemes = {}, [], set()
    levels = [lv[:3] for lv in LADDER]
    with tempfile.TemporaryDirectory() as tmp:
        for path in paths:
            ds, _ = _open(path, tmp)
            a = ds.attrs
            blocks = a.get("numerics_blocks") or [a["numerics"]]
            schemes.update(b.get("time_scheme", "euler") for b in blocks)
            if len(schemes) > 1:
                raise SystemExit(f"{path}: time schemes {sorted(schemes)} mixed; one table is "
                                 f"of one scheme")
            n_cells = int(a["n_points"]) // len(blocks)
            st = ds["status"].values
            for p in range(int(a["n_points"])):
                b = blocks[p // n_cells]
                key = (int(b["n_el"]), int(b["steps_per_cycle"]), int(b["n_gauss"]))
                if key not in levels:
                    raise SystemExit(f"{path}: point {p} has level {key}, not on the ladder "
                                     f"{levels}")
                d = round(float(ds["confinement"].values[p]), 6)
                if st[p] < 0 or (d, levels.index(key)) in out:
                    continue
                out[(d, levels.index(key))] = (float(ds["speed"].values[p]),
                                               float(ds["body_length"].values[p]),
                                               float(ds["activation_period"].values[p]))
            sources.append({"store": os.path.basename(path.rstrip("/")),
                            "description": a.get("description", ""),
                            "package_version": a.get("package_version"),
                            "numerics": {k: a["numerics"][k] for k in
                                         ("cycles", "xtol", "output_every")},
                            "cell": a["spec"].get("cell")})
    return out, sources, schemes.pop()


def errors(meas: dict, floor_bl: float) -> tuple[list[float], np.ndarray, np.ndarray]:
    conf = sorted({d for d, _ in meas})
    K = len(LADDER)
    speed = np.full((len(conf), K), np.nan)
    err = np.full((len(conf), K), np.nan)
    for i, d in enumerate(conf):
        for k in range(K):
            if (d, k) in meas:
                speed[i, k] = meas[(d, k)][0]
        have = np.flatnonzero(np.isfinite(speed[i]))
        if have.size < 2:
            continue
        ref = have[-1]
        _, length, period = meas[(d, ref)]
        scale = max(abs(speed[i, ref]), floor_bl * length / period)
        for k in have[:-1]:
            err[i, k] = abs(speed[i, k] - speed[i, ref]) / scale
        err[i, ref] = abs(speed[i, ref] - speed[i, have[-2]]) / scale
    return conf, speed, err


def main(argv=None) -> int:
    from warp_metaboly.phase import ERROR_FLOOR
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("stores", nargs="+", help="sweep stores (directories or .zarr.tar.gz)")
    ap.add_argument("--out", help="the table's JSON (default: the package's for the stores' "
                                  "time scheme)")
    ap.add_argument("--txt", help="also write the table as text here")
    args = ap.parse_args(argv)
    from warp_metaboly.accuracy import TABLE_FILES
    meas, sources, scheme = measurements(args.stores)
    out = args.out or os.path.join(DATA, TABLE_FILES[scheme])
    conf, speed, err = errors(meas, ERROR_FLOOR)
    doc = {"levels": [{"n_el": n, "steps_per_cycle": s, "n_gauss": g, "xtol": x}
                      for n, s, g, x in LADDER],
           "confinement": conf,
           "speed_um_per_s": [[None if not np.isfinite(v) else float(v) for v in row]
                              for row in speed],
           "error": [[None if not np.isfinite(v) else float(v) for v in row] for row in err],
           "protocol": {"what": "relative error of the last cycle's speed against the finest "
                                "level measured at that confinement (the finest: its change "
                                "from the level before), over max(|v_ref|, floor)",
                        "floor_body_lengths_per_cycle": ERROR_FLOOR, "time_scheme": scheme,
                        "sources": sources,
                        "command": "python benchmarks/resolution_table.py " +
                                   " ".join(os.path.basename(s.rstrip("/")) for s in args.stores)}}
    with open(out, "w") as f:
        json.dump(doc, f, indent=1)
        f.write("\n")
    head = "d      " + "".join(f"{n:>4}/T{s:<5}g{g:<3}" for n, s, g, _ in LADDER)
    lines = [f"speed error of each level (%, time_scheme {scheme}), against the finest "
             f"measured at each d", head]
    for i, d in enumerate(conf):
        lines.append(f"{d:<7g}" + "".join(
            f"{'-':>15}" if not np.isfinite(e) else f"{100 * e:>14.2f} " for e in err[i]))
    text = "\n".join(lines)
    print(text)
    if args.txt:
        with open(args.txt, "w") as f:
            f.write(text + "\n")
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
