"""The SI's limits (Note 5) at the default resolution (n_el 20, T/100, 3 cycles after the
preparation), on any device: the GPU run of the Gaits issue beside tests/test_limits.py
(which runs the same check coarse on the CPU).

    python benchmarks/gpu_limits.py OUT.json [--device cuda:0]

High friction (against the hydraulics, ξ ≫ 1, not against the motors: tests/test_limits.py
says why): µ̄ = 1e-4, 3.16e-4, 1e-3 s/µm at ζ = 5e-9 (speed change over the decade); high hydraulic
resistance: ζ = 5e-3, 1.58e-2, 5e-2 at µ̄ = 1e-5 (speed change over the decade, and |Q| against
π r² |v|), each at d_cap/d_cell = 0.875, 1.0 and 1.375.
"""
import argparse
import json
import time

import numpy as np

from warp_metaboly.gait import cycle_speeds
from warp_metaboly.params import Cell, Numerics
from warp_metaboly.simulate import simulate

CONF = (0.875, 1.0, 1.375)
MU = (1e-4, 3.16e-4, 1e-3)
ZETA_FRICTION = 5e-9
ZETA = (5e-3, 1.58e-2, 5e-2)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--device", default="cuda:0")
    a = ap.parse_args()
    num = Numerics(cycles=3.0)
    cells, keys = [], []
    for d in CONF:
        for m in MU:
            cells.append(Cell(confinement=d, mu_bar=m, zeta=ZETA_FRICTION))
            keys.append(("friction", d, m))
        for z in ZETA:
            cells.append(Cell(confinement=d, mu_bar=1e-5, zeta=z))
            keys.append(("hydraulic", d, z))
    t = time.perf_counter()
    fr = simulate(cells, num, device=a.device)
    wall = time.perf_counter() - t
    F = num.steps_per_cycle // num.output_every
    rows = []
    for c, (kind, d, p) in enumerate(keys):
        v = cycle_speeds(fr.t[c], fr["centroid_z"][c], F)[-1]
        q = float(np.mean(np.abs(fr["flow_rate"][c][-F:])))
        r = cells[c].capillary_radius
        rows.append({"limit": kind, "confinement": d, "param": p, "speed_um_s": float(v),
                     "mean_abs_Q": q, "Q_over_pi_r2_v": q / (np.pi * r * r * abs(v)),
                     "worst_status": int(fr.status[c].max())})
    summary = []
    for kind, pname in (("friction", "mu_bar"), ("hydraulic", "zeta")):
        for d in CONF:
            sel = [r for r in rows if r["limit"] == kind and r["confinement"] == d]
            v = np.array([r["speed_um_s"] for r in sel])
            s = {"limit": kind, "confinement": d, pname: [r["param"] for r in sel],
                 "speeds_um_s": v.tolist(),
                 "rel_change_over_decade": float(abs(v[-1] - v[0]) / abs(v[0]))}
            if kind == "hydraulic":
                s["max_Q_over_pi_r2_v"] = max(r["Q_over_pi_r2_v"] for r in sel)
            summary.append(s)
            print(json.dumps(s), flush=True)
    import warp as wp
    rep = {"device": str(wp.get_device(a.device)), "numerics": "n_el 20, T/100, 3 cycles",
           "wall_time_s": wall, "rows": rows, "summary": summary}
    json.dump(rep, open(a.out, "w"), indent=1)
    print(f"limits: {len(cells)} cells in {wall:.1f} s on {rep['device']}")


if __name__ == "__main__":
    main()
