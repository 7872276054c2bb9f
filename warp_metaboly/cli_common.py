"""What the commands share: the device option, Warp's start, an existing ``--out``, the notes
printed before a run, and the exit code of failed cells.

Like every ``cli*`` module it imports the package's compute modules inside its functions, so
that ``warp-metaboly --help`` (and a mistyped option) loads neither Warp nor zarr.
"""
from __future__ import annotations

import os
import sys

from .exitcodes import ExitCode


def device_arg(arg: str | None, flag: str = "--device") -> str:
    """The device to run on (default: cuda:0 when present); a device this machine lacks
    stops the command here with exit code 2, before anything is computed or written
    (``flag`` names the option in the message)."""
    from .warpinit import resolve_device    # CLI start-up: loads Warp
    try:
        return resolve_device(arg)
    except ValueError as e:
        print(f"warp-metaboly: {flag}: {e}", file=sys.stderr)
        raise SystemExit(2) from None


def quiet_warp():
    """Warp initialised, its start-up banner kept off the command's output."""
    from .warpinit import init_warp         # CLI start-up: loads Warp
    return init_warp()


def refuse_existing(command: str, args) -> bool:
    """True (with the message on stderr) when ``args.out`` exists and neither --resume nor
    --overwrite was given: nothing is computed or written then."""
    if os.path.exists(args.out) and not (args.overwrite or args.resume):
        print(f"warp-metaboly {command}: {args.out} exists (use --resume to complete it, "
              f"--overwrite to replace it)", file=sys.stderr)
        return True
    return False


def failed_cells(command: str, status, names, store: str) -> int:
    """CELLS_FAILED, with a line naming how many and which, when a cell's worst status is
    neither converged nor recovered; else OK."""
    import numpy as np                      # CLI start-up: only once a command has run
    from .status import STATUS_NAMES, Status    # CLI start-up: loads Warp
    worst = np.max(np.asarray(status), axis=-1) if np.ndim(status) > 1 else np.asarray(status)
    bad = [i for i, w in enumerate(worst)
           if w >= 0 and w not in (Status.CONVERGED, Status.RECOVERED)]
    if not bad:
        return ExitCode.OK
    shown = ", ".join(f"{names[i]!r} ({STATUS_NAMES.get(int(worst[i]), int(worst[i]))})"
                      for i in bad[:3]) + (", …" if len(bad) > 3 else "")
    print(f"warp-metaboly {command}: {len(bad)} of {len(worst)} cells failed: {shown}; their "
          f"status is in {store} (the frames after a failure are frozen)", file=sys.stderr)
    return ExitCode.CELLS_FAILED


def print_gpu_small_note(n_cells: int, device: str) -> None:
    """On stderr, :func:`warp_metaboly.sweep_plan.gpu_small_note` when it has one."""
    from .sweep_plan import gpu_small_note  # CLI start-up: loads Warp
    note = gpu_small_note(n_cells, device)
    if note:
        print(note, file=sys.stderr, flush=True)
