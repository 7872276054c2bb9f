"""``warp-metaboly fit CONFIG.toml --data DATA.csv --free mu_bar zeta --out STORE``: fit cell
parameters to measured per-cell speeds (or powers) by bounded L-BFGS-B on the exact gradients
(:func:`warp_metaboly.fit.fit`), one line per iteration, the result in a zarr store
(:mod:`warp_metaboly.fit_store`).

DATA is a CSV file with a header and one row per cell of the config, in its order: a column
named after the objective (``speed`` in µm/s, ``power`` in nN·µm/s) and, optionally, ``name``
(then each row's name must be the config's cell name, so a reordered file is refused rather
than fitted to the wrong cells). Every problem — the file, its columns, its rows, the free
parameters, the bounds — is refused before any compute with the field named, and a store at
--out is replaced only with --overwrite, and only once the fit has ended.
"""
from __future__ import annotations

import argparse
import csv
import math
import os
import sys

from .cli_common import device_arg
from .errors import ConfigError
from .exitcodes import UserFacingError

__all__ = ["add_parser", "read_targets", "run"]

OBJECTIVES = ("speed", "power")


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "fit", help="fit cell parameters to measured speeds or powers (exact gradients)",
        description="Fit the free parameters of a TOML config's cells so that each cell's "
                    "speed (or power) matches DATA, by bounded L-BFGS-B on the gradients "
                    "through every step; the result and each iteration into a zarr store.",
        epilog="example: warp-metaboly fit cells.toml --data speeds.csv --free mu_bar zeta "
               "--out fit.zarr")
    p.add_argument("config", help="the cells' TOML file (as for 'warp-metaboly run'); their "
                                  "values of the free parameters are the fit's start")
    p.add_argument("--data", required=True,
                   help="CSV with a header: a column 'speed' (µm/s) or 'power' (nN·µm/s), one "
                        "row per cell in the config's order, optionally a 'name' column")
    p.add_argument("--free", nargs="+", required=True, metavar="NAME",
                   help="parameters to fit: mu_bar zeta Y D K tau_stall v_max "
                        "activation.shear activation.width activation.wavelength "
                        "activation.period")
    p.add_argument("--objective", choices=OBJECTIVES, default="speed",
                   help="what DATA measures (default: speed)")
    p.add_argument("--per-cell", action="store_true",
                   help="one parameter set per cell (default: one set shared by all cells)")
    p.add_argument("--cycles", type=float, default=1.0,
                   help="cycles at the end of the run that the objective averages (default 1)")
    p.add_argument("--span", type=float, default=4.0,
                   help="bounds: this factor either way of each start value (default 4)")
    p.add_argument("--max-iter", type=int, default=50, help="L-BFGS-B iterations (default 50)")
    p.add_argument("--out", required=True, help="output store (directory, .zarr)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the store at --out if it exists (default: refuse)")
    p.add_argument("--device", help="cpu, cuda or cuda:N (default: cuda:0 when present)")
    p.set_defaults(func=run)
    return p


def read_targets(path: str, names, objective: str) -> list[float]:
    """The per-cell targets of the CSV file ``path`` (module doc); ConfigError naming the file
    and what is wrong."""
    field = f"--data {path}"
    if not os.path.isfile(path):
        raise ConfigError(field, path, "must be an existing CSV file")
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise ConfigError(field, path, f"needs a header and one row per cell ({len(names)})")
    cols = [c.strip() for c in (rows[0].keys() or ())]
    if objective not in cols:
        raise ConfigError(f"{field}: column {objective!r}", cols,
                          f"a column named {objective!r} ({'µm/s' if objective == 'speed' else 'nN·µm/s'})")
    if len(rows) != len(names):
        raise ConfigError(field, f"{len(rows)} rows",
                          f"one row per cell of the config: {len(names)}")
    out = []
    for i, row in enumerate(rows):
        row = {k.strip(): (v or "").strip() for k, v in row.items() if k is not None}
        if "name" in row and row["name"] != names[i]:
            raise ConfigError(f"{field}: row {i + 1} name", row["name"],
                              f"the config's cell {i} is named {names[i]!r}")
        try:
            v = float(row[objective])
        except ValueError:
            raise ConfigError(f"{field}: row {i + 1} {objective}", row[objective],
                              "a finite number") from None
        if not math.isfinite(v):
            raise ConfigError(f"{field}: row {i + 1} {objective}", v, "a finite number")
        out.append(v)
    return out


def run(args) -> int:
    import numpy as np

    from .adjoint import parameter_value
    from .cli_common import quiet_warp
    from .cli_errors import check_out
    from .config import field_units, load_config
    from .fit import check_options, fit
    from .fit_store import write_fit_store
    from .simulate import run_attrs

    check_out(args.out)
    if os.path.exists(args.out) and not args.overwrite:
        raise UserFacingError(f"{args.out} exists (use --overwrite to replace it once the "
                              f"fit has ended)")
    check_options(args.free, args.span, args.max_iter,
                  names={"free": "--free", "span": "--span", "max_iter": "--max-iter"})
    cfg = load_config(args.config)
    targets = read_targets(args.data, list(cfg.names), args.objective)
    quiet_warp()
    device = device_arg(args.device or cfg.device)
    cells = list(cfg.cells)
    start = np.array([[parameter_value(c, n) for n in args.free]
                      for c in (cells[:1] if not args.per_cell else cells)])
    free = ", ".join(args.free)
    print(f"warp-metaboly fit: {len(cells)} cells, {free} "
          f"({'one set per cell' if args.per_cell else 'shared'}) to their {args.objective}, "
          f"on {device}", flush=True)

    def report(k, rec):
        vals = np.asarray(rec["values"])
        shown = "; ".join(" ".join(f"{v:.6g}" for v in row) for row in vals[:4])
        more = f" … ({len(vals)} sets)" if len(vals) > 4 else ""
        print(f"  iteration {k:3d}: misfit {rec['misfit']:.3e}  {free} = {shown}{more}",
              flush=True)

    res = fit(cells, cfg.numerics, targets, free=args.free, objective=args.objective,
              shared=not args.per_cell, span=args.span, device=device, cycles=args.cycles,
              max_iter=args.max_iter, on_iteration=report)
    units = {n: field_units("Activation", n.split(".", 1)[1]) if "." in n
             else field_units("Cell", n) for n in args.free}
    attrs = run_attrs(cfg.raw, cells, cfg.numerics, device)
    attrs.update({"cycles": args.cycles, "span": args.span, "data": os.path.abspath(args.data)})
    write_fit_store(args.out, res, list(cfg.names), targets, attrs, start, units,
                    args.objective)
    print(f"{'converged' if res.success else 'stopped'}: {res.message}; misfit "
          f"{res.misfit:.3e} after {len(res.history)} iterations, {res.evaluations} runs")
    for i, row in enumerate(np.asarray(res.values)):
        label = "all cells" if not args.per_cell else cfg.names[i]
        print(f"  {label}: " + ", ".join(f"{n} = {v:.6g}" for n, v in zip(args.free, row)))
    print(f"store: {args.out}")
    return 0
