"""``warp-metaboly plot STORE --out DIR [--cell N] [--kind ...]``: the figures of a store.

``add_parser(subparsers)`` adds the ``plot`` command (``set_defaults(func=run)``); ``main(argv)``
is a stand-alone entry point (used by the tests). Kinds: ``shapes`` (``plot.plot_shapes``,
all cells), ``kymograph``, ``activation``, ``animation`` (one file per cell: ``--cell N``, or
every cell when omitted), ``speed`` (``figures.speed_vs_confinement``, all cells), ``local``
(``figures.speed_vs_local_confinement``: per-cycle speed against the local d_cap/d_cell,
made by ``all`` only when some cell's wall is not uniform); ``all``
(default) makes every kind. A sweep store (``warp-metaboly sweep``) has ``phase``
(``phase.phase_diagram``) and, when its spec has a ``[grid.numerics]`` table, ``convergence``
(``convergence.convergence_figure``, its table printed too). Prints each path written and
returns 0 (with a warning line when the store is incomplete: an interrupted run or sweep);
with a one-line message on stderr it returns STORE (3) when the store does not exist or
cannot be read (a corrupt ``zarr.json`` is named), BAD_INPUT (2) when ``--cell`` or
``--kind`` does not fit the store. The store is only read.
"""
from __future__ import annotations

import argparse
import os
import sys
from typing import Sequence

KINDS = ("shapes", "kymograph", "activation", "speed", "local", "animation")
SWEEP_KINDS = ("phase", "convergence")
PER_CELL = ("kymograph", "activation", "animation")


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("plot", help="figures of a store: shapes, kymograph, activation "
                                           "map, speed vs confinement, animation")
    p.add_argument("store", help="a store written by warp-metaboly run, demo or sweep (.zarr)")
    p.add_argument("--out", required=True, help="output directory (created if needed)")
    p.add_argument("--cell", type=int, default=None,
                   help="cell index for the per-cell figures (default: every cell)")
    p.add_argument("--kind", choices=("all",) + KINDS + SWEEP_KINDS, default="all",
                   help="figure kind (a sweep store has 'phase' and, with [grid.numerics], "
                        "'convergence'; 'all': every kind the store has)")
    p.set_defaults(func=run)
    return p


def _fail(msg: str, code: int = 2) -> int:
    print(f"warp-metaboly plot: {msg}", file=sys.stderr)
    return code


def _incomplete(store: str, sweep: bool) -> str | None:
    """A warning when the store is not complete (an interrupted run or sweep): how much
    of it was computed, and how to complete it."""
    import numpy as np      # the CLI starts without NumPy and zarr: they load in the command
    import zarr
    g = zarr.open_group(store, mode="r")
    if g.attrs.get("complete") is True:
        return None
    what = "points" if sweep else "frames"
    done = ""
    if "status" in g:
        st = np.asarray(g["status"][...])
        n_done = int(np.sum(st >= 0)) if sweep else int(np.sum(np.all(st >= 0, axis=0)))
        total = st.size if sweep else (st.shape[1] if st.ndim > 1 else st.size)
        done = f": {n_done} of {total} {what} computed"
    return (f"warning: {store} is incomplete{done} (an interrupted run; the same command "
            f"with --resume completes it); the figures show what is there")


def run(args) -> int:
    from .exitcodes import ExitCode
    store = args.store
    if not os.path.isfile(os.path.join(store, "zarr.json")):
        return _fail(f"no store at {store!r} (expected a zarr store written by "
                     f"warp-metaboly run or demo)", ExitCode.STORE)
    from .sweep_store import is_sweep_store
    from .phase import phase_diagram
    stem = os.path.splitext(os.path.basename(os.path.normpath(store)))[0]
    sweep = is_sweep_store(store)
    warning = _incomplete(store, sweep)
    if warning:
        print(warning, file=sys.stderr, flush=True)
    if sweep:
        if args.kind not in ("all",) + SWEEP_KINDS:
            return _fail(f"--kind {args.kind} needs a run store; {store!r} is a sweep store "
                         f"(kinds: {', '.join(SWEEP_KINDS)})")
        from .convergence import convergence_figure, convergence_table, format_table, \
            numerics_keys
        from .sweep_store import open_sweep
        varied = bool(numerics_keys(dict(open_sweep(store).attrs)))
        if args.kind == "convergence" and not varied:
            return _fail(f"--kind convergence needs a sweep with a [grid.numerics] table; "
                         f"{store!r} has one numerics")
        os.makedirs(args.out, exist_ok=True)
        if args.kind in ("all", "phase"):
            print(phase_diagram(store, os.path.join(args.out, f"{stem}_phase.png")))
        if varied and args.kind in ("all", "convergence"):
            print(format_table(convergence_table(store)))
            print(convergence_figure(store, os.path.join(args.out, f"{stem}_convergence.png")))
        return 0
    if args.kind in SWEEP_KINDS:
        return _fail(f"--kind {args.kind} needs a sweep store (warp-metaboly sweep); "
                     f"{store!r} is a run store")
    from . import figures as F
    from .plot import plot_shapes
    try:
        d = F.load(store)
    except (ValueError, OSError) as e:
        from .cli_errors import bad_metadata
        bad = bad_metadata(store)
        return _fail(f"cannot read {store!r}: " + (f"{bad} is corrupt" if bad else str(e)),
                     ExitCode.STORE)
    n_cells = d["t"].shape[0]
    if args.cell is not None and not 0 <= args.cell < n_cells:
        return _fail(f"--cell {args.cell} outside [0, {n_cells - 1}] ({n_cells} cells in "
                     f"{store!r})")
    cells = range(n_cells) if args.cell is None else [args.cell]
    kinds = KINDS if args.kind == "all" else (args.kind,)
    if args.kind == "all" and not _nonuniform_walls(d):
        kinds = tuple(k for k in kinds if k != "local")
    os.makedirs(args.out, exist_ok=True)
    stem = os.path.splitext(os.path.basename(os.path.normpath(store)))[0]
    out = lambda name: os.path.join(args.out, f"{stem}_{name}")  # noqa: E731
    jobs = []           # (figure function, its arguments): counted first, for the bar
    for kind in kinds:
        if kind == "shapes":
            jobs.append((plot_shapes, (store, out("shapes.png"))))
        elif kind == "speed":
            jobs.append((F.speed_vs_confinement, (d, out("speed_vs_confinement.png"))))
        elif kind == "local":
            jobs.append((F.speed_vs_local_confinement, (d, out("speed_vs_local_confinement.png"))))
        else:
            for c in cells:
                if kind == "kymograph":
                    jobs.append((F.kymograph, (d, out(f"kymograph_cell{c}.png"), c)))
                elif kind == "activation":
                    jobs.append((F.activation_map, (d, out(f"activation_cell{c}.png"), c)))
                elif kind == "animation":
                    jobs.append((F.animation, (d, out(f"animation_cell{c}.gif"), c)))
    from .progress import Progress
    progress = Progress("plot", unit="figure", plain=False)     # stdout: the paths only
    written = []
    try:
        for i, (fn, fargs) in enumerate(jobs):
            written.append(fn(*fargs))
            progress(i + 1, len(jobs))
    finally:
        progress.close()
    for w in written:
        print(w)
    return 0


def _nonuniform_walls(d) -> bool:
    """Some cell's wall is a taper or a profile (the recorded config says so)."""
    for raw in d.get("attrs", {}).get("config", {}).get("cell", []):
        wp_ = raw.get("wall_profile") if hasattr(raw, "get") else None
        if isinstance(wp_, dict) or (hasattr(raw, "get") and raw.get("taper", 0.0) not in (0, 0.0)):
            return True
    return False


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="warp-metaboly")
    sub = p.add_subparsers(dest="command", required=True)
    add_parser(sub)
    args = p.parse_args(["plot", *(argv or [])] if not argv or argv[0] != "plot" else argv)
    from .cli_errors import run_command
    return run_command(args)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
