"""Command line: ``warp-metaboly run | demo | sweep | plot | theory | bench | check | fit``.

The ``cli*`` modules import the package's compute modules inside the commands, so that
``warp-metaboly --help`` and a mistyped option load neither Warp nor zarr nor matplotlib
(``tests/test_imports.py`` lists them as the deferred imports).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

# cli's own names for the shared helpers (tests replace cli._gpu_small_note)
from .cli_common import device_arg as _device
from .cli_common import failed_cells as _failed_cells
from .cli_common import print_gpu_small_note as _gpu_small_note
from .cli_common import quiet_warp as _quiet_warp
from .cli_common import refuse_existing  # noqa: F401 - public path cli.refuse_existing


def _progress(label: str):
    """The progress of a run (:class:`warp_metaboly.progress.Progress`): a bar on a terminal,
    a line per 25 % else; the ETA once it means something."""
    from .progress import Progress
    return Progress(label)


def _simulate_with_progress(label: str, device: str, **kw):
    """``simulate(**kw)`` with its progress and, on a machine's first run, the kernel
    compile announced (:class:`warp_metaboly.warpinit.compile_notice`); returns the frames
    and the wall time of the whole call (compile, preparation, run and store), the one
    time a command prints."""
    from .simulate import simulate
    from .warpinit import compile_notice
    progress = _progress(label)
    t0 = time.perf_counter()
    try:
        with compile_notice(device):
            fr = simulate(device=device, on_progress=progress, **kw)
    finally:
        progress.close()
    return fr, time.perf_counter() - t0


def cmd_run(args) -> int:
    """``warp-metaboly run``: its failures are raised and become messages and exit codes in
    :func:`warp_metaboly.cli_errors.run_command`."""
    from .config import load_document
    from .exitcodes import ExitCode, UserFacingError
    from .params import ConfigError
    from .sweep import sweep_from_dict
    from .sweep_plan import outline
    doc = load_document(Path(args.config))      # a path, never TOML text
    # counted before the cells are expanded: a run too large for the machine is refused in
    # a second, not after minutes of expansion
    rough = outline(doc, check=False)
    if rough is not None and rough.blocks:
        raise ConfigError("grid.numerics", [k for k, _ in rough.numerics_axes],
                          "a run is one batch with one numerics: run this spec with "
                          "'warp-metaboly sweep'")
    device = None
    # with speed_rtol the cost depends on each cell's confinement: estimated once expanded
    if rough is not None and not rough.config.numerics.speed_rtol:
        _quiet_warp()
        device = _device(args.device or rough.config.device)
        _run_estimate(args, _numerics(args, rough.config.numerics), rough.n_cells, device,
                      warn=not args.dry_run)
    spec = sweep_from_dict(doc)                  # a sweep spec runs as one batch too
    if spec.blocks:
        raise ConfigError("grid.numerics", [k for k, _ in spec.numerics_axes],
                          "a run is one batch with one numerics: run this spec with "
                          "'warp-metaboly sweep'")
    cfg = spec.config
    numerics = _numerics(args, cfg.numerics)
    if device is None:
        _quiet_warp()
        device = _device(args.device or cfg.device)
    if numerics.speed_rtol and not args.dry_run:
        _run_estimate(args, numerics, cfg.cells, device, warn=True)
        from .accuracy import describe
        print(describe(cfg.cells, numerics), file=sys.stderr, flush=True)
    if args.dry_run:
        for line in _run_estimate(args, numerics, cfg.cells, device):
            print(line)
        print(f"store: {args.out}: " + ("exists" if os.path.exists(args.out) else "new"))
        print("nothing was computed or written (--dry-run)")
        return ExitCode.OK
    if refuse_existing("run", args):
        return ExitCode.BAD_INPUT
    from .cli_errors import check_out, skeleton
    check_out(args.out)
    resume, overwrite = args.resume, args.overwrite
    if resume and skeleton(args.out):
        # its creation stopped before any frame (a full disk, a kill): made anew
        print(f"note: {args.out} holds no computed frame (its creation was interrupted); "
              f"it is made anew", file=sys.stderr, flush=True)
        resume, overwrite = False, True
    _edge_note(cfg.cells, numerics)
    from .sweep_plan import run_hint
    hint = run_hint(args.config, cfg.n_cells, device)
    if hint:
        print(hint, file=sys.stderr, flush=True)
    if (args.device or cfg.device) in (None, "auto"):
        _gpu_small_note(cfg.n_cells, device)
    from .simulate import ResumeError
    raw = dict(cfg.raw)
    raw["numerics"] = dict(raw.get("numerics", {}), precision=numerics.precision)
    try:
        fr, wall = _simulate_with_progress("run", device, cells=cfg.cells, numerics=numerics,
                                           names=cfg.names, store=args.out, config_raw=raw,
                                           overwrite=overwrite, resume=resume,
                                           budget=args.budget)
    except ResumeError as e:
        raise UserFacingError(str(e) + _config_diff(args.out, raw), ExitCode.STORE) from None
    except ValueError as e:             # a store it cannot use, or its argument checks
        from .cli_errors import from_value_error
        raise from_value_error(e, args.out, args) from None
    _summary(fr, cfg.names)
    print(f"store: {args.out} (wall time {wall:.1f} s on {device})")
    return _failed_cells("run", fr.status, cfg.names, args.out)


def _config_diff(store: str, raw: dict) -> str:
    """"; it differs in …": the fields where the store's recorded config and this one
    differ ("" when they agree or the store's cannot be read)."""
    from .config import differences
    from .store import json_safe
    try:
        import zarr     # the CLI starts without zarr and NumPy: they load in the command
        stored = zarr.open_group(store, mode="r").attrs.get("config")
    except Exception:  # noqa: BLE001 - the difference is a courtesy; the refusal stands
        return ""
    if stored is None:
        return ""
    diff = differences(json_safe(raw), stored)
    return f"; it differs in {', '.join(diff)}" if diff else ""


def _numerics(args, numerics):
    if args.precision:
        return dataclasses.replace(numerics, precision=args.precision).validate()
    return numerics


def _run_estimate(args, numerics, cells, device: str, warn: bool = False) -> list[str]:
    """The memory and time of a run (:mod:`warp_metaboly.resources`) of ``cells`` (a list,
    or a count: then all at ``numerics``, as before ``speed_rtol`` chooses): refused with
    the numbers (exit code RESOURCES) when it does not fit, unless ``--force``; the warnings
    printed with ``warn``; the ``--dry-run`` lines returned."""
    from . import accuracy, resources
    groups = ([(numerics, cells)] if isinstance(cells, int) else
              accuracy.counts(cells, numerics))
    n_cells = sum(n for _, n in groups)
    est = resources.estimate([(m.resolved(), n) for m, n in groups], device, kind="run")
    levels = None if isinstance(cells, int) else accuracy.describe(cells, numerics)
    warnings = resources.check(est, args.out, force=args.force, dry_run=args.dry_run)
    if warn:
        for w in warnings:
            print(w, file=sys.stderr, flush=True)
    return ([f"cells: {n_cells} on {device}"] + ([levels] if levels else [])
            + resources.describe(est) + warnings)


def _edge_note(cells, numerics) -> None:
    from .resolution import cells_note
    note = cells_note(cells, numerics)
    if note:
        print(note, file=sys.stderr, flush=True)


def _summary(fr, names) -> None:
    import numpy as np      # as zarr above
    from .solver import STATUS_NAMES
    w = max(12, max(len(n) for n in names))
    print(f"{'cell':>{w}} {'net dz [µm]':>12} {'last cycle [µm]':>16} {'± est [µm]':>11} "
          f"{'settled':>7} {'vol var':>8} {'max ρ':>7} {'status':>10} {'max it':>6}")
    err = fr.error
    for c, name in enumerate(names):
        zc = fr["centroid_z"][c]
        V = fr["volume"][c]
        worst = int(np.max(fr.status[c]))
        # the last whole cycle's displacement and its error bar, in µm (speed × period)
        T = err["period"][c] if err is not None else float("nan")
        per = err["speed"][c] * T if err is not None else float("nan")
        est = err["speed_error_estimate"][c] * T if err is not None else float("nan")
        flag = ("yes" if err["settled"][c] else "no") if err is not None else "-"
        print(f"{name:>{w}} {zc[-1] - zc[0]:12.3f} {per:16.3f} {est:11.3f} {flag:>7} "
              f"{(V.max() - V.min()) / V[0]:8.1e} "
              f"{np.nanmax(fr['max_radius'][c]):7.3f} {STATUS_NAMES.get(worst, worst):>10} "
              f"{int(fr.iterations[c].max()):6d}")
    if fr.numerics and len(set(fr.numerics)) > 1:     # numerics.speed_rtol chose per cell
        print("resolution: " + "; ".join(
            f"{name} n_el {m.n_el}, T/{m.steps_per_cycle}, {m.n_gauss} Gauss points"
            for name, m in zip(names, fr.numerics)))


def _accurate_demo_cost(cfg, device: str) -> float:
    """How many times the default demo's simulation ``demo --speed-rtol 0.02`` takes: the
    run-time estimate of each resolution group it chooses, against the default's
    (``resources.estimate``; measured on the CPU: 186.7 against 6.9 s, 27x)."""
    import collections

    from . import accuracy, resources
    from .config import demo_config
    fine = demo_config(0.02)
    groups = collections.Counter(accuracy.choose(c, fine.numerics) for c in fine.cells)
    return (sum(resources.estimate([(m, n)], device).seconds for m, n in groups.items())
            / resources.estimate([(cfg.numerics, cfg.n_cells)], device).seconds)


def cmd_demo(args) -> int:
    _quiet_warp()
    from .config import demo_config
    from .plot import plot_shapes
    cfg = demo_config(args.speed_rtol)
    device = _device(args.device)
    os.makedirs(args.out, exist_ok=True)
    store = os.path.join(args.out, "demo.zarr")
    how = (f"BDF2, each cell's resolution for a speed error of {args.speed_rtol:g}"
           if args.speed_rtol is not None else f"n_el = {cfg.numerics.n_el}")
    print(f"warp-metaboly demo: {cfg.n_cells} cells ({', '.join(cfg.names)}), "
          f"{cfg.numerics.cycles:g} cycles after preparation, {how}, on {device}")
    if args.speed_rtol is not None:
        from . import accuracy
        print(accuracy.describe(cfg.cells, cfg.numerics), flush=True)
    _edge_note(cfg.cells, cfg.numerics)
    if args.speed_rtol is None:
        print("note: 'warp-metaboly demo --speed-rtol 0.02' runs every cell within 2 % "
              f"(BDF2, each cell at its measured resolution; about "
              f"{_accurate_demo_cost(cfg, device):.0f}x the simulation time)",
              file=sys.stderr, flush=True)
    if args.device in (None, "auto"):
        _gpu_small_note(cfg.n_cells, device)
    fr, wall = _simulate_with_progress("demo", device, cells=cfg.cells,
                                       numerics=cfg.numerics, names=cfg.names, store=store,
                                       config_raw=cfg.raw, overwrite=True)
    _summary(fr, cfg.names)
    png = plot_shapes(store, os.path.join(args.out, "demo_shapes.png"))
    print(f"store: {store}\nfigure: {png}\nwall time: {wall:.1f} s on {device}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    p = argparse.ArgumentParser(prog="warp-metaboly",
                                description="Batched simulation of euglenid metaboly in capillaries")
    p.add_argument("--version", action="version", version=__version__)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="simulate the cells of a TOML config into a zarr store",
                       description="Simulate the cells of a TOML config into a zarr store; "
                                   "then 'warp-metaboly plot STORE --out DIR' draws it.",
                       epilog="example: warp-metaboly run my_cell.toml --out my_cell.zarr")
    r.add_argument("config", help="the run's TOML file: [numerics] and one [[cell]] table per "
                                   "cell, or a [grid] of them (README: 'your own cell')")
    r.add_argument("--out", required=True, help="output store (directory, .zarr)")
    r.add_argument("--device", help="cpu, cuda or cuda:N (default: cuda:0 when present)")
    r.add_argument("--precision", choices=("f32", "f64"),
                   help="floating-point precision, instead of the config's [numerics] "
                        "precision (default there: f64)")
    r.add_argument("--overwrite", action="store_true",
                   help="replace the store at --out if it exists (default: refuse)")
    r.add_argument("--resume", action="store_true",
                   help="complete an interrupted store of the same config")
    r.add_argument("--budget", action="store_true",
                   help="also the per-cycle power budget into the store (budget_* arrays; "
                        "slow: the reference evaluates every step)")
    r.add_argument("--dry-run", action="store_true",
                   help="validate the config and print the memory and time it needs; "
                        "nothing is computed or written")
    r.add_argument("--force", action="store_true",
                   help="run even when the estimate says it does not fit this machine")
    r.set_defaults(func=cmd_run)
    d = sub.add_parser("demo", help="the SI's four confinements and a free cell, 3 cycles")
    d.add_argument("--out", default="warp_metaboly_demo", help="output directory")
    d.add_argument("--speed-rtol", type=float, metavar="R",
                   help="run the cells under BDF2, each at the resolution whose measured speed "
                        "error is within R (e.g. 0.02; numerics.speed_rtol); slower: the "
                        "d = 1.8 cell needs a fine mesh")
    d.add_argument("--device", help="cpu, cuda or cuda:N (default: cuda:0 when present)")
    d.set_defaults(func=cmd_demo)
    from . import cli_bench, cli_plot, cli_sweep, cli_theory
    cli_sweep.add_parser(sub)
    cli_bench.add_parser(sub)
    cli_plot.add_parser(sub)
    cli_theory.add_parser(sub)
    from . import cli_check, cli_fit
    cli_check.add_parser(sub)
    cli_fit.add_parser(sub)
    return p


def main(argv=None) -> int:
    """The command line; a failure ends in a message and an exit code
    (:mod:`warp_metaboly.cli_errors`, :class:`~warp_metaboly.exitcodes.ExitCode`)."""
    from .cli_errors import run_command
    args = build_parser().parse_args(argv)
    return run_command(args)


if __name__ == "__main__":
    sys.exit(main())
