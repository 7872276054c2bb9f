"""[D7] The pattern files of ``kind = "table"`` activations: read, write, and their digests.
"""
from __future__ import annotations

import hashlib
import os

import numpy as np

_TABLES: dict = {}


def load_pattern(path: str) -> np.ndarray:
    """The pattern P (n_t, n_s) of a ``kind = "table"`` activation: a ``.npy`` array or the
    ``pattern`` array of a ``.npz`` (``write_pattern``). Rows are times t_i = i·T/n_t of one
    period (periodic: no repeated end row), columns σ_j = j/(n_s − 1) from the posterior
    (σ = 0) to the anterior pole. Cached per (path, mtime)."""
    key = (os.path.abspath(path), os.path.getmtime(path))
    if key not in _TABLES:
        data = np.load(path, allow_pickle=False)
        P = data["pattern"] if isinstance(data, np.lib.npyio.NpzFile) else data
        _TABLES[key] = np.array(P, dtype=np.float64)
    return _TABLES[key]


def pattern_digests(cells) -> dict[str, str]:
    """{path: sha256 of its bytes} of the user patterns (kind "table") of ``cells``: stores
    record them, and a sweep's spec digest includes them, so that a changed file is not
    mistaken for the one a store was made from."""
    out = {}
    for c in cells:
        p = c.activation.table if c.activation.kind == "table" else None
        if p and p not in out:
            with open(p, "rb") as f:
                out[p] = hashlib.sha256(f.read()).hexdigest()
    return out


def write_pattern(path: str, f, n_s: int = 65, n_t: int = 64) -> str:
    """Sample a Python function ``f(sigma, t_frac) -> P`` (vectorized; t_frac = t/T in
    [0, 1), periodic) onto the (n_t, n_s) grid of :func:`load_pattern` and save it as
    ``.npz``; returns the path. Use it with ``Activation(kind="table", table=path)``."""
    sig = np.linspace(0.0, 1.0, n_s)
    tf = np.arange(n_t) / n_t
    P = np.asarray(f(sig[None, :], tf[:, None]), dtype=np.float64) * np.ones((n_t, n_s))
    np.savez(path, pattern=P, sigma=sig, t_frac=tf)
    return path if path.endswith(".npz") else path + ".npz"
