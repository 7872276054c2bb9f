"""``warp-metaboly bench stress | work-precision | throughput | scale | adjoint | gradient-check [options] [--out DIR] [--device D]``.

Benchmarks are commands, not timed tests: each prints its table and writes JSON (and a
Markdown table or PNG) into ``--out``.
"""
from __future__ import annotations

import argparse
import sys

from .cli_common import device_arg, quiet_warp


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("bench", help="benchmarks: stress (numerical stability matrix), "
                                            "work-precision, throughput, scale, adjoint, "
                                            "gradient-check, error-estimate, motor-rule")
    sub = p.add_subparsers(dest="bench", required=True)
    s = sub.add_parser("stress", help="hard scenes: finished / recovered / failed, worst "
                                      "volume, area, penetration and force-balance errors")
    s.add_argument("--subset", choices=("full", "ci"), default="full",
                   help="full: 245 scenes (default); ci: 8 small scenes")
    s.add_argument("--numerics", nargs="+", default=None,
                   help="only these numerics groups (dt=T/20 dt=T/100 dt=T/2000 graded f32)")
    s.add_argument("--n-el", type=int, default=None,
                   help="knot spans of every group (default: 20 full, 6 ci)")
    s.add_argument("--out", default="bench_stress", help="output directory")
    s.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda:0 "
                                                  "when present)")
    s.set_defaults(func=run_stress_cmd)
    a = sub.add_parser("adjoint", help="cost of all parameters' speed gradients "
                                       "(warp_metaboly.adjoint) against the forward run")
    a.add_argument("--cells", type=int, default=64, help="cells in the batch (default 64)")
    a.add_argument("--n-el", type=int, default=20, help="knot spans (default 20)")
    a.add_argument("--steps-per-cycle", type=int, default=100, help="default 100")
    a.add_argument("--cycles", type=float, default=1.0,
                   help="cycles after the preparation (default 1)")
    a.add_argument("--out", default="bench_adjoint", help="output directory")
    a.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda:0 "
                                                  "when present)")
    a.set_defaults(func=run_adjoint_cmd)
    gc = sub.add_parser("gradient-check", help="every scalar parameter's gradient of each "
                                               "objective against central differences, on a "
                                               "device (warp_metaboly.gradient_check)")
    gc.add_argument("--objective", nargs="+", default=["speed", "power"],
                    choices=("speed", "power", "area", "radius"),
                    help="objectives to check (default: speed power)")
    gc.add_argument("--out", default="bench_gradient_check", help="output directory")
    gc.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda:0 "
                                                   "when present)")
    gc.set_defaults(func=run_gradient_check_cmd)
    w = sub.add_parser("work-precision", help="error of the gait (speed per cycle, final "
                                              "shape) against wall time per knob")
    w.add_argument("--subset", choices=("full", "ci"), default="full",
                   help="full: n_el, dt, tolerance, solver and precision at the default "
                        "scene (default); ci: a few coarse runs")
    w.add_argument("--confinement", type=float, default=1.0,
                   help="d_cap/d_cell of the scene (default 1.0, the standard scene)")
    w.add_argument("--out", default="bench_work_precision", help="output directory")
    w.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda:0 when present)")
    w.add_argument("--reference-device", default=None,
                   help="where the reference run goes (default: --device); 'cpu' for a GPU "
                        "benchmark, where one cell is latency-bound")
    w.set_defaults(func=run_wp_cmd)
    t = sub.add_parser("throughput", help="cell-steps per second against batch size, with the "
                                          "NumPy reference one cell at a time")
    t.add_argument("--sizes", type=int, nargs="+", default=None,
                   help="batch sizes (default: 1 … 64 on a CPU, 1 … 1e5 on a GPU)")
    t.add_argument("--precision", nargs="+", choices=("f32", "f64"), default=["f64", "f32"],
                   help="floating-point precisions to time, one row each (default: f64 f32)")
    t.add_argument("--steps", type=int, default=10, help="timed steps per batch")
    t.add_argument("--out", default="bench_throughput", help="output directory")
    t.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda:0 when present)")
    t.set_defaults(func=run_tp_cmd)
    c = sub.add_parser("scale", help="one whole run of many cells (preparation and cycles), "
                                     "timed: the 1e4 cells x 3 cycles target")
    c.add_argument("--cells", type=int, default=None,
                   help="cells (default: 10000 on a GPU, 64 on a CPU)")
    c.add_argument("--cycles", type=float, default=3.0,
                   help="activation cycles after the preparation (default 3)")
    c.add_argument("--precision", nargs="+", choices=("f32", "f64"), default=["f32", "f64"],
                   help="floating-point precisions, one row each (default: f32 f64)")
    c.add_argument("--solver", nargs="+", choices=("newton", "lbfgs"), default=["newton"],
                   help="one row per solver and precision; later rows' speeds are compared "
                        "with the first's")
    c.add_argument("--out", default="bench_scale", help="output directory")
    c.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda:0 when present)")
    c.set_defaults(func=run_scale_cmd)
    _subset_bench(sub, "error-estimate", "the speed-error estimate of every cell against a "
                  "run at 2x n_el and 2x steps", "full: 36 cells over d 0.6-2.5 and 3 "
                  "frictions (default); ci: 2 small cells", run_error_estimate_cmd)
    _subset_bench(sub, "motor-rule", "the motor's own rule (numerics.motor_panels): its error "
                  "against v_eps and panels, the motor term's convergence, its cost",
                  "full: 6 panel counts x 4 v_eps, n_el 64, 7 cells for the cost (default); "
                  "ci: a few small cases", run_motor_rule_cmd)
    return p


def _subset_bench(sub, name: str, help: str, subset_help: str, func) -> None:
    """A bench of a full or a ci subset, written into --out (default bench_<name>)."""
    b = sub.add_parser(name, help=help)
    b.add_argument("--subset", choices=("full", "ci"), default="full", help=subset_help)
    b.add_argument("--out", default="bench_" + name.replace("-", "_"), help="output directory")
    b.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda:0 "
                                                  "when present)")
    b.set_defaults(func=func)


def _run_subset_bench(args, run, table, seconds) -> int:
    """Run a :func:`_subset_bench`'s bench, print its table and where it wrote (its report
    is named for the command)."""
    quiet_warp()
    name = args.bench.replace("-", "_")
    rep = run(args.subset, args.out, device_arg(args.device))
    print("\n".join(table(rep)))
    print(f"written: {args.out}/{name}.json, {args.out}/{name}.png "
          f"({seconds(rep):.0f} s on {rep['device']})")
    return 0


def run_motor_rule_cmd(args) -> int:
    from .motor_bench import run_motor_bench, table
    return _run_subset_bench(args, run_motor_bench, table, lambda rep: rep["wall_time"])


def run_error_estimate_cmd(args) -> int:
    from .error_bench import run_error_bench, table
    return _run_subset_bench(args, run_error_bench, table,
                             lambda rep: rep["wall_time"]["total"])


def run_adjoint_cmd(args) -> int:
    from .params import ConfigError, Numerics
    quiet_warp()
    from .adjoint_bench import run_adjoint_bench
    try:
        if args.cells < 1:
            raise ConfigError("--cells", args.cells, "must be >= 1")
        num = Numerics(n_el=args.n_el, steps_per_cycle=args.steps_per_cycle,
                       cycles=args.cycles, output_every=1).validate()
    except ConfigError as e:
        print(f"warp-metaboly bench adjoint: {e}", file=sys.stderr)
        return 2
    rep = run_adjoint_bench(args.cells, num, device_arg(args.device), args.out)
    print(f"{rep['cells']} cells, n_el {args.n_el}, T/{args.steps_per_cycle}, "
          f"{args.cycles:g} cycles after the preparation, {len(rep['parameters'])} parameters: "
          f"forward {rep['forward_s']:.2f} s, gradients {rep['gradients_s']:.2f} s, "
          f"{rep['ratio']:.2f}x ({rep['per_parameter']:.3f}x per parameter); "
          f"{rep['valid_cells']} cells valid")
    print(f"written: {rep['file']} ({rep['device']})")
    return 0


def run_gradient_check_cmd(args) -> int:
    quiet_warp()
    from .gradient_check import SCALARS, run_check
    rep = run_check(args.objective, device_arg(args.device), args.out)
    for obj, o in rep["objectives"].items():
        worst = max(SCALARS, key=lambda n: max(o["parameters"][n]["error"]))
        print(f"{obj}: {len(SCALARS)} parameters, {len(rep['confinements'])} confinements, largest "
              f"error {o['max_error']:.2e} ({worst}), {'passed' if o['passed'] else 'FAILED'}")
    print(f"{rep['wall_s']:.1f} s; written: {rep['file']} ({rep['device']})")
    return 0 if rep["passed"] else 1


def run_scale_cmd(args) -> int:
    quiet_warp()
    from .throughput import run_scale
    device = device_arg(args.device)
    n = args.cells or (10_000 if device.startswith("cuda") else 64)
    if n < 1 or not args.cycles > 0:
        print("warp-metaboly bench scale: --cells must be >= 1 and --cycles > 0",
              file=sys.stderr)
        return 2
    rep = run_scale(n, args.cycles, tuple(args.precision), device, out_dir=args.out,
                    solvers=tuple(args.solver))
    print(f"written: {args.out}/scale.json ({rep['device']})")
    return 0


def run_tp_cmd(args) -> int:
    quiet_warp()
    from .throughput import CPU_SIZES, GPU_SIZES, run_throughput
    device = device_arg(args.device)
    sizes = args.sizes or (GPU_SIZES if device.startswith("cuda") else CPU_SIZES)
    if min(sizes) < 1 or args.steps < 1:
        print("warp-metaboly bench throughput: --sizes and --steps must be >= 1",
              file=sys.stderr)
        return 2
    rep = run_throughput(sizes, tuple(args.precision), device, args.steps, out_dir=args.out,
                         jax_max_batch=1000 if device.startswith("cuda") else 64)
    ref = rep["reference"]
    for r in rep["rows"]:
        sp = f", {r['speedup_vs_reference']:.0f}x the reference" if ref else ""
        jx = (f"; JAX {r['jax_cell_steps_per_s']:.1f} ({r['cell_steps_per_s'] / r['jax_cell_steps_per_s']:.1f}x), "
              f"its steps off by up to {r['jax_max_state_difference']:.1e} µm"
              if "jax_cell_steps_per_s" in r else "")
        print(f"{r['precision']} batch {r['batch']:>6}: {r['cell_steps_per_s']:10.1f} "
              f"cell-steps/s{sp}{jx}")
    f = rep["features"]
    print(f"batch {f['batch']} {f['precision']}: unconfined {f['unconfined']:.1f}, confined "
          f"{f['confined d=1.0']:.1f} cell-steps/s "
          f"({f['unconfined'] / f['confined d=1.0']:.2f}x)")
    print(f"written: {args.out}/throughput.json, {args.out}/throughput.png ({rep['device']})")
    return 0


def run_wp_cmd(args) -> int:
    from .params import ConfigError
    quiet_warp()
    from .workprecision import run_work_precision
    device = device_arg(args.device)
    ref_device = (device_arg(args.reference_device, "--reference-device")
                  if args.reference_device else None)
    try:                # run_work_precision validates its scene before computing anything
        rep = run_work_precision(args.subset, args.out, device, confinement=args.confinement,
                                 reference_device=ref_device)
    except ConfigError as e:
        print(f"warp-metaboly bench work-precision: --confinement: {e}", file=sys.stderr)
        return 2
    o = rep["observed_order"]
    print(f"observed order: in h {o['h']:.2f}, in dt {o['dt']:.2f}")
    c = rep["default_choice"]
    if c:
        print(f"cheapest run with speed error <= 1 %: {c['knob']} = {c['value']} (n_el "
              f"{c['n_el']}, T/{c['steps_per_cycle']}, {c['solver']}, {c['precision']}, rtol "
              f"{c['translation_rtol']:g}): {c['speed_error']:.2e}, {c['wall_time']:.2f} s")
    else:
        print("no run reached a speed error <= 1 %")
    print(f"written: {args.out}/work_precision.json, {args.out}/work_precision.png "
          f"({rep['wall_time']:.0f} s on {rep['device']})")
    return 0


def run_stress_cmd(args) -> int:
    quiet_warp()
    from .stress import run_stress
    device = device_arg(args.device)
    try:
        rep = run_stress(args.subset, args.out, device, groups=args.numerics, n_el=args.n_el)
    except ValueError as e:
        print(f"warp-metaboly bench stress: {e}", file=sys.stderr)
        return 2
    s = rep["summary"]
    print(f"stress ({args.subset}, {rep['device']}, {rep['wall_time']:.1f} s): "
          f"{s['scenes']} scenes: {s['finished']} finished, {s['recovered']} recovered, "
          f"{s['failed']} failed, {s['refused']} refused; silent NaN: {s['silent_nan']}; "
          f"finished or recovered: {100 * s['finished_or_recovered_fraction']:.1f} %")
    if s["failure_reasons"]:
        print("failure reasons: " + ", ".join(f"{k}: {v}" for k, v in
                                              s["failure_reasons"].items()))
    print(f"written: {args.out}/stress.json, {args.out}/stress.md")
    return 1 if s["silent_nan"] else 0
