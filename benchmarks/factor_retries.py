"""What the shift retries of k_factor cost, counted in columns (CPU, host loop).

    python benchmarks/factor_retries.py [CYCLES]

k_factor factorizes B + µI, µ = 1e-9·scale grown ×10 until every pivot is positive; a failed
attempt stops at its first bad pivot. Attempts per factorization (1.46 over the demo's cells)
overstate what a one-pass modified Cholesky could save: this replays each launch's failed
attempts in NumPy from the projected band and the final µ that the kernel recorded, and counts
the columns they ran. On a GPU one thread factorizes one cell, so a launch lasts as long as its
slowest cell: that is reported too (the launch's maximum over its cells)."""
import dataclasses
import os
import sys

import numpy as np

os.environ["WARP_METABOLY_LOOP"] = "host"   # one Python call per k_factor launch

from warp_metaboly import solver as S                     # noqa: E402
from warp_metaboly.config import demo_config              # noqa: E402
from warp_metaboly.kernels.assemble import BAND           # noqa: E402
from warp_metaboly.kernels.linalg import F_MU, F_SCALE    # noqa: E402
from warp_metaboly.simulate import Simulation             # noqa: E402


def abort_column(B, mu):
    """The column at which band_cholesky of B + µI stops (n where it succeeds): its
    arithmetic, in NumPy."""
    n = B.shape[0]
    L = B.copy()
    L[:, 0] += mu
    dmax = np.abs(L[:, 0]).max()
    for j in range(n):
        s = L[j, 0] - np.sum(L[j, 1:] ** 2)
        if not (s > 1e-14 * dmax):
            return j
        L[j, 0] = np.sqrt(s)
        col = np.zeros(BAND)
        for d in range(BAND):
            if j + d + 1 < n:
                col[d] = L[j + d + 1, d + 1] / L[j, 0]
                L[j + d + 1, d + 1] = col[d]
        for a in range(BAND):
            if j + a + 1 < n:
                for b in range(a):
                    L[j + a + 1, a - b] -= col[a] * col[b]
    return n


def main():
    cycles = float(sys.argv[1]) if len(sys.argv) > 1 else 2.0
    launches = []
    factor = S.StepSolver.factor

    def recording(self, mask):
        factor(self, mask)
        m = mask.numpy().astype(bool)
        launches.append((self.b["band"].numpy()[m].copy(), self.pre.numpy()[m].copy()))

    demo = demo_config()      # the demo's cells and numerics, for CYCLES cycles
    num = dataclasses.replace(demo.numerics, cycles=cycles)
    S.StepSolver.factor = recording
    try:
        sim = Simulation(demo.cells, num)
        sim.relax_rest_shape()
        sim.run(lambda *a: None)
    finally:
        S.StepSolver.factor = factor

    att, work, aborts, slow_att, slow_work = [], [], [], [], []
    for bands, pre in launches:
        la, lw = [], []
        for B, p in zip(bands, pre):
            n = B.shape[0]
            k = int(round(np.log10(p[F_MU] / (1e-9 * p[F_SCALE]))))
            w = 1.0
            for t in range(k):
                j = abort_column(B, 1e-9 * p[F_SCALE] * 10.0 ** t)
                aborts.append(j / n)
                w += (j + 1) / n
            la.append(k + 1)
            lw.append(w)
        att += la
        work += lw
        slow_att.append(max(la))
        slow_work.append(max(lw))
    a = np.array(aborts)
    print(f"{len(launches)} k_factor launches, {len(att)} factorizations "
          f"(the demo's {len(demo.cells)} cells, n_el {num.n_el}, T/{num.steps_per_cycle}, "
          f"{cycles:g} cycles, preparation included)")
    print(f"per factorization: {np.mean(att):.3f} attempts, {np.mean(work):.3f} full "
          "factorizations of column work")
    print(f"slowest cell per launch: {np.mean(slow_att):.3f} attempts, "
          f"{np.mean(slow_work):.3f} full factorizations of column work")
    if len(a):
        print(f"{len(a)} failed attempts stop at column fraction: median {np.median(a):.2f}, "
              f"quartiles {np.percentile(a, 25):.2f}–{np.percentile(a, 75):.2f}")


if __name__ == "__main__":
    main()
