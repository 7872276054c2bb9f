"""Recover a ``table`` activation pattern from the shapes of an unconfined cell.

    python benchmarks/table_recovery.py [--start 0.19] [--every 5] [--twist] [--out FILE]

Synthetic data: a free cell driven by a known 8 × 9 table (the travelling bulge, compensation
off; ``--table NT NS`` for another grid) is run at n_el 16, T/40 (``--n-el``, ``--steps``)
for one cycle after the preparation, and its generating curves
(ρ, z in the cell's frame, and with ``--twist`` the pellicle's rotation ψ) are kept every
``--every`` steps. From a start ``--start`` away, SciPy's ``least_squares`` (trust region on
the Gauss–Newton model that ``objective = "shape"`` returns) fits all 72 table values. The
table's σ-column means are the null space of shapes (v⁰ = w·A·∂P/∂t sees only ∂P/∂t), so the
error is the relative L² of the pattern with each column's mean removed. Prints each
evaluation; ``--out`` adds the run to a JSON file of runs keyed by their settings.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import tempfile
import time

import numpy as np
from scipy.optimize import least_squares

from warp_metaboly import Activation, Cell, Numerics, simulate
from warp_metaboly.adjoint import ShapeTarget, gradients
from warp_metaboly.pattern import write_pattern

NUM = Numerics(n_el=16, steps_per_cycle=40, cycles=1.0, output_every=1, squeeze_cycles=0.25,
               ramp_cycles=0.25, xtol=1e-10, translation_rtol=1e-10)
TABLE = (8, 9)


def bulge(sigma, t_frac):
    """The travelling bulge sampled onto the table (as in tests/test_adjoint.py)."""
    x = (1.0 - sigma - t_frac) % 1.0
    return np.sin(np.pi * sigma) * (np.exp(-x ** 2 / 0.045) + np.exp(-(x - 1.0) ** 2 / 0.045))


def modulo_means(P: np.ndarray) -> np.ndarray:
    """P without its σ-column means (the part that shapes can determine)."""
    return P - P.mean(axis=0, keepdims=True)


def error(Q: np.ndarray, P: np.ndarray) -> float:
    """Relative L² distance of Q from P on the space-time grid, modulo column means."""
    return float(np.linalg.norm(modulo_means(Q - P)) / np.linalg.norm(modulo_means(P)))


def perturbed(P: np.ndarray, start: float, seed: int = 0) -> np.ndarray:
    """P plus a smooth-and-rough perturbation scaled to ``start`` relative error."""
    rng = np.random.default_rng(seed)
    d = modulo_means(rng.standard_normal(P.shape))
    return P + start * np.linalg.norm(modulo_means(P)) / np.linalg.norm(d) * d


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--start", type=float, default=0.19)
    ap.add_argument("--every", type=int, default=5, help="steps between kept shapes")
    ap.add_argument("--twist", action="store_true", help="the target holds ψ too")
    ap.add_argument("--max-nfev", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-el", type=int, default=NUM.n_el)
    ap.add_argument("--steps", type=int, default=NUM.steps_per_cycle, help="steps per cycle")
    ap.add_argument("--table", type=int, nargs=2, default=TABLE, metavar=("NT", "NS"))
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    num = dataclasses.replace(NUM, n_el=a.n_el, steps_per_cycle=a.steps)
    tmp = tempfile.mkdtemp(prefix="table_recovery_")
    P = np.load(write_pattern(os.path.join(tmp, "true.npz"), bulge, n_s=a.table[1],
                              n_t=a.table[0]))["pattern"]
    act = Activation(kind="table", table=os.path.join(tmp, "true.npz"), shear=4.0,
                     compensate=False)
    fr = simulate([Cell(activation=act)], num, device="cpu")
    spc = num.steps_per_cycle
    # frame 0 is the start of the run's window; frame j the state j steps later
    keep = np.arange(a.every, spc + 1, a.every)
    z = fr.fields["z"][:, keep] - fr.obs["centroid_z"][:, keep, None]
    psi = None
    if a.twist:
        psi = fr.fields["psi"][:, keep]
        psi = psi - psi.mean(axis=2, keepdims=True)
    target = ShapeTarget(times=tuple(keep / spc), rho=fr.fields["rho"][:, keep], z=z,
                         frame="cell", psi=psi)
    Q0 = perturbed(P, a.start, a.seed)
    log = []
    t0 = time.perf_counter()

    def evaluate(q):
        path = os.path.join(tmp, f"q{len(log)}.npy")
        np.save(path, q.reshape(P.shape))
        cell = Cell(activation=dataclasses.replace(act, table=path))
        g = gradients([cell], num, objective="shape", target=target, wrt=("table",),
                      device="cpu")
        r = g.residual[0]
        J = g.jacobian["table"][0].reshape(r.size, -1)
        log.append({"misfit": float(g.value[0]), "error": error(q.reshape(P.shape), P),
                    "wall": time.perf_counter() - t0})
        print(f"eval {len(log):3d}  misfit {g.value[0]:.3e} µm²  pattern error "
              f"{log[-1]['error']:.4f}  ({log[-1]['wall']:.0f} s)", flush=True)
        return r, J

    cache = {}

    def fun(q):
        key = q.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = evaluate(q)
        return cache[key][0]

    def jac(q):
        fun(q)
        return cache[q.tobytes()][1]

    # activation.shear · max|P| ≤ 10 is the pattern's allowed range
    bound = 10.0 / act.shear * (1.0 - 1e-9)
    sol = least_squares(fun, Q0.ravel(), jac=jac, method="trf", x_scale="jac",
                        bounds=(-bound, bound),
                        max_nfev=a.max_nfev, xtol=1e-12, ftol=1e-12, gtol=1e-12)
    Q = sol.x.reshape(P.shape)
    out = {"start": a.start, "every": a.every, "twist": a.twist, "times": len(keep),
           "table": list(P.shape), "numerics": dataclasses.asdict(num), "start_error": error(Q0, P),
           "final_error": error(Q, P),
           "final_misfit": float(2.0 * sol.cost / (keep.size * target.rho.shape[2])),
           "evaluations": len(log), "status": int(sol.status), "message": sol.message,
           "history": log}
    print(f"pattern error {out['start_error']:.4f} -> {out['final_error']:.4f} "
          f"(modulo column means), misfit {out['final_misfit']:.3e} µm², {len(log)} "
          f"evaluations, {log[-1]['wall']:.0f} s")
    if a.out:                   # one file holds every run, keyed by its settings
        runs = {}
        if os.path.exists(a.out):
            with open(a.out) as f:
                runs = json.load(f)
        key = (f"start {a.start:g}, every {a.every}, {'outlines and twist' if a.twist else 'outlines'}, "
               f"n_el {num.n_el}, T/{spc}, table {P.shape[0]}x{P.shape[1]}")
        runs[key] = out
        with open(a.out, "w") as f:
            json.dump(runs, f, indent=1)
    return out


if __name__ == "__main__":
    main()
