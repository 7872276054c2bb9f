"""``warp-metaboly check STORE``: verify every chunk of a run or sweep store.

Prints one header line (layout, complete or how far it got, chunks checked, chunks not
written yet) and one line per missing, truncated or corrupt chunk, by array and chunk index
(:func:`warp_metaboly.integrity.verify_store`). Exit 0 when the store is intact (an unfinished
but intact store included), :attr:`~warp_metaboly.exitcodes.ExitCode.STORE` otherwise. Reads
only: the store is not changed and its lock is not taken.
"""
from __future__ import annotations

import sys

from .exitcodes import ExitCode


def add_parser(subparsers):
    p = subparsers.add_parser("check", help="verify every chunk of a store (checksums, "
                                            "missing or cut files); exit 3 if damaged")
    p.add_argument("store", help="a run or sweep store (.zarr directory)")
    p.add_argument("--all", action="store_true",
                   help="list every damaged chunk (default: the first 40)")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from .integrity import verify_store
    rep = verify_store(args.store)
    lines = rep.lines(limit=len(rep.problems) if args.all else 40)
    out = sys.stdout if rep.ok else sys.stderr
    print("\n".join(lines), file=out)
    if not rep.ok:
        if rep.layout:
            print(f"warp-metaboly check: {args.store} is damaged; '--resume' of the command "
                  f"that wrote it recomputes what it can, '--overwrite' replaces it",
                  file=sys.stderr)
        return int(ExitCode.STORE)
    if not rep.complete:
        print(f"incomplete: '--resume' of the command that wrote it completes it")
    return int(ExitCode.OK)
