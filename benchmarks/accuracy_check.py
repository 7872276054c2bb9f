"""Does ``numerics.speed_rtol`` meet its target away from the friction its table was measured at?

    python benchmarks/accuracy_check.py [--rtol 0.02] [--mu-bar 1e-6 1e-4] [--out FILE.json]

Cells at the confinements of :data:`CONFINEMENTS` × the frictions given run once under
``speed_rtol`` (each at the level ``warp_metaboly.accuracy`` chooses) and once at the
reference: the level of the ladder after the finest chosen one (n_el and Δt halved, 16
Gauss points), both over ``--cycles`` cycles. Printed per cell: the level,
the last cycle's speed, the reference's, the error relative to max(|v_ref|, floor) (the
table's measure) against the target, and the run's embedded estimate.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import numpy as np

CONFINEMENTS = (0.875, 1.0, 1.375, 1.6)


def main(argv=None) -> int:
    from warp_metaboly import accuracy
    from warp_metaboly.params import Cell, Numerics
    from warp_metaboly.phase import ERROR_FLOOR
    from warp_metaboly.simulate import simulate
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rtol", type=float, default=0.02)
    ap.add_argument("--mu-bar", type=float, nargs="+", default=[1e-6, 1e-4])
    ap.add_argument("--confinement", type=float, nargs="+", default=list(CONFINEMENTS))
    ap.add_argument("--cycles", type=float, default=3.0)
    ap.add_argument("--out", help="write the results as JSON here")
    args = ap.parse_args(argv)
    cells = [Cell(confinement=d, mu_bar=m, zeta=5e-5) for m in args.mu_bar
             for d in args.confinement]
    num = Numerics(cycles=args.cycles, output_every=10, xtol=1e-7, speed_rtol=args.rtol)
    t0 = time.perf_counter()
    run = simulate(cells, num, device="cpu")
    t_run = time.perf_counter() - t0
    levels = accuracy.table().levels
    chosen = [next(i for i, lv in enumerate(levels) if lv.n_el == m.n_el) for m in run.numerics]
    ref_level = levels[min(max(chosen) + 1, len(levels) - 1)]
    ref_num = dataclasses.replace(num, speed_rtol=0.0, n_el=ref_level.n_el,
                                  n_gauss=ref_level.n_gauss,
                                  steps_per_cycle=ref_level.steps_per_cycle,
                                  output_every=10 * ref_level.steps_per_cycle // 100,
                                  error_estimate="none")
    t0 = time.perf_counter()
    ref = simulate(cells, ref_num, device="cpu")
    t_ref = time.perf_counter() - t0
    v, vr = run.error["speed"], ref.error["speed"]
    length = np.array([np.ptp(z[-1]) for z in ref.fields["z"]])
    period = np.array([c.activation.period for c in cells])
    scale = np.maximum(np.abs(vr), ERROR_FLOOR * length / period)
    err = np.abs(v - vr) / scale
    est = run.error["speed_error_estimate"] / scale
    rows = []
    print(f"speed_rtol {args.rtol:g}; reference {ref_level.label}; {args.cycles:g} cycles; "
          f"run {t_run:.1f} s, reference {t_ref:.1f} s (CPU)")
    print(f"{'mu_bar':>8} {'d':>6} {'level':>26} {'v [um/cyc]':>11} {'ref':>9} "
          f"{'error':>7} {'estimate':>9}  within")
    for c, m, e, s, a, b in zip(cells, run.numerics, err, est, v, vr):
        ok = bool(e <= args.rtol)
        print(f"{c.mu_bar:8.0e} {c.confinement:6.3f} "
              f"{f'{m.n_el}, T/{m.steps_per_cycle}, {m.n_gauss} pts':>26} "
              f"{a * c.activation.period:11.3f} {b * c.activation.period:9.3f} "
              f"{100 * e:6.2f}% {100 * s:8.2f}%  {'yes' if ok else 'NO'}")
        rows.append({"mu_bar": c.mu_bar, "confinement": c.confinement, "n_el": m.n_el,
                     "steps_per_cycle": m.steps_per_cycle, "n_gauss": m.n_gauss,
                     "speed": float(a), "speed_reference": float(b), "error": float(e),
                     "estimate": float(s), "within": ok})
    within = sum(r["within"] for r in rows)
    print(f"{within} of {len(rows)} cells within {args.rtol:g}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"speed_rtol": args.rtol, "cycles": args.cycles, "zeta": 5e-5,
                       "reference": dataclasses.asdict(ref_level), "device": "cpu",
                       "wall_run_s": t_run, "wall_reference_s": t_ref, "cells": rows,
                       "within": within, "command": "python benchmarks/accuracy_check.py " +
                       " ".join(argv if argv is not None else sys.argv[1:])}, f, indent=1)
            f.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
