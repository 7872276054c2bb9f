"""``python -m warp_metaboly …`` is ``warp-metaboly …`` (where the console script is not on
PATH, e.g. a ``pip install --target`` site)."""
import sys

from .cli import main

sys.exit(main())
