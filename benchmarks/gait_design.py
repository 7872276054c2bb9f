"""The gaits design: an activation pattern whose unconfined limit cycle keeps the surface
area within a few percent of its mean while its bulge still reaches the d_cap/d_cell = 1.8
wall (radius 8.1 µm), posed as a minimax problem on the adjoint gradients.

For each bulge target R: minimize t over θ = (shear, width, wavelength) of the Euglena-like
family (D7) subject to −t ≤ A_k/Ā − 1 ≤ t at every step k of the last cycle (the "area"
series of ``warp_metaboly.gradients``) and max_k max_j ρ ≥ R (the "radius" objective), by
SciPy's SLSQP; one run gives both objectives and their derivatives. The optimum over R is the
trade-off curve of area change against free bulge radius. ``verify`` re-runs the default
and each optimum finer (unconfined: area change and volume change; the d = 1.8 cell and the
demo's other confinements: µm per cycle in each of three cycles).

    python benchmarks/gait_design.py design OUT.json [--targets 8.1 8.2 ...]
    python benchmarks/gait_design.py verify OUT.json
    python benchmarks/gait_design.py design MORE.json --free activation.shear ... Y --targets 8.2
    python benchmarks/gait_design.py combine OUT.json MORE.json ...   (MORE's as "variants")
    python benchmarks/gait_design.py figure OUT.json OUT.png

benchmarks/results/gait_design_cpu.{json,png}: the pattern's three (R 8.4 … 8.15), with Y free
and with Y, D, τ_stall, v_max free as variants (docs/model.md, "Gaits design").
"""
import argparse
import dataclasses
import json
import sys
import time

import numpy as np
from warp_metaboly.warpinit import init_warp

wp = init_warp()

from scipy.optimize import minimize                      # noqa: E402

from warp_metaboly import gradients                      # noqa: E402
from warp_metaboly.activation import bulge                # noqa: E402
from warp_metaboly.params import MAX_WIDTH_PER_WAVELENGTH, Activation, Cell, Numerics  # noqa: E402
from warp_metaboly.simulate import simulate               # noqa: E402

#: name: (default, lower, upper); ``--free`` picks the design's θ (default: the pattern's three)
RANGES = {"activation.shear": (4.0, 0.5, 10.0), "activation.width": (0.15, 0.03, 1.0),
          "activation.wavelength": (1.0, 1.0, 3.0), "tau_stall": (1.0, 0.1, 10.0),
          "v_max": (0.5, 0.05, 5.0), "D": (5.0, 0.5, 50.0), "Y": (400.0, 100.0, 1600.0)}
FREE = ("activation.shear", "activation.width", "activation.wavelength")
#: the design's resolution: n_el 80, T/200 (the default pattern's largest area change 3.32 %
#: against 3.73 % at n_el 320, T/800, 8 points: the design ranks, ``verify`` measures)
DESIGN = Numerics(n_el=80, steps_per_cycle=200, cycles=3.0, output_every=200,
                  error_estimate="none")
#: where the unconfined numbers are measured (the area change moves ≤ 0.05 points from 4 to
#: 8 points, 0.09 from n_el 160, T/800)
FINE_FREE = Numerics(n_el=320, steps_per_cycle=800, n_gauss=8, cycles=3.0, output_every=8,
                     error_estimate="none")
#: the contact edge's resolution (docs/status.md: d = 1.8 within 0.74 % of n_el 512, T/1600)
FINE_EDGE = Numerics(n_el=256, steps_per_cycle=800, n_gauss=16, xtol=1e-7, cycles=3.0,
                     output_every=8, error_estimate="none")
#: the demo's other confinements (d = 0.875, 1.0, 1.375: within 1-7 % of n_el 80, T/400 at the
#: default, docs/status.md)
FINE_MOVIE = Numerics(n_el=80, steps_per_cycle=400, cycles=3.0, output_every=8,
                      error_estimate="none")
WALL_1_8 = 0.9 * 9.0                         # µm: the d = 1.8 wall, d_cell = 9 µm


def cell_of(theta, confinement=None, free=FREE) -> Cell:
    act, cell = {}, {}
    for name, v in zip(free, theta):
        if name.startswith("activation."):
            act[name.split(".", 1)[1]] = float(v)
        else:
            cell[name] = float(v)
    return Cell(confinement=confinement, activation=Activation(**act), **cell)


class Problem:
    """Runs at θ, cached: SLSQP asks for the objective and each constraint separately."""

    def __init__(self, numerics, free):
        self.numerics, self.free, self.cache, self.calls = numerics, tuple(free), {}, 0
        self.order = []                  # the keys in the order they were first run
        self.scale = np.array([RANGES[n][0] for n in free])

    def at(self, y):
        key = tuple(np.round(y, 14))
        if key not in self.cache:
            self.order.append(key)
            t0 = time.time()
            area, radius = gradients([cell_of(y * self.scale, free=self.free)], self.numerics,
                                     objective=("area", "radius"), wrt=self.free, device="cpu")
            self.calls += 1
            self.cache[key] = dict(
                ok=bool(area.valid[0]), area=float(area.value[0]), radius=float(radius.value[0]),
                series=area.residual[0],
                series_jac=np.stack([area.jacobian[n][0] for n in self.free], axis=1) * self.scale,
                radius_grad=np.array([radius.grad[n][0] for n in self.free]) * self.scale,
                wall=time.time() - t0)
            r = self.cache[key]
            print(f"  θ = {np.round(y * self.scale, 5).tolist()}: area {100 * r['area']:.3f} %, "
                  f"radius {r['radius']:.4f} µm ({r['wall']:.0f} s)", flush=True)
        return self.cache[key]


def design(R, start, prob: Problem) -> dict:
    """min t s.t. |A_k/Ā − 1| ≤ t, radius ≥ R, width ≤ wavelength/3, over y = θ/default."""
    r0 = prob.at(start)
    first = prob.order.index(tuple(np.round(start, 14)))
    z0 = np.append(start, r0["area"])
    n, free, scale = len(prob.free), prob.free, prob.scale
    cons = [
        dict(type="ineq", fun=lambda z: np.concatenate([z[n] - prob.at(z[:n])["series"],
                                                        z[n] + prob.at(z[:n])["series"]]),
             jac=lambda z: np.block([[-prob.at(z[:n])["series_jac"], np.ones((len(prob.at(z[:n])["series"]), 1))],
                                     [prob.at(z[:n])["series_jac"], np.ones((len(prob.at(z[:n])["series"]), 1))]])),
        dict(type="ineq", fun=lambda z: np.array([prob.at(z[:n])["radius"] - R]),
             jac=lambda z: np.append(prob.at(z[:n])["radius_grad"], 0.0)[None, :]),
    ]
    if "activation.width" in free:   # the bulge train's images: width ≤ MAX_WIDTH_PER_WAVELENGTH · wavelength
        iw = free.index("activation.width")
        il = free.index("activation.wavelength") if "activation.wavelength" in free else None

        def gap(z):
            lam = z[il] * scale[il] if il is not None else 1.0
            return np.array([MAX_WIDTH_PER_WAVELENGTH * lam - z[iw] * scale[iw]])

        def dgap(z):
            g = np.zeros((1, n + 1))
            g[0, iw] = -scale[iw]
            if il is not None:
                g[0, il] = MAX_WIDTH_PER_WAVELENGTH * scale[il]
            return g
        cons.append(dict(type="ineq", fun=gap, jac=dgap))
    bounds = [(RANGES[f][1] / c, RANGES[f][2] / c) for f, c in zip(free, scale)] + [(0.0, 1.0)]
    t0, calls0 = time.time(), prob.calls
    res = minimize(lambda z: z[n], z0, jac=lambda z: np.eye(n + 1)[n], method="SLSQP",
                   bounds=bounds, constraints=cons, options=dict(maxiter=40, ftol=1e-6))
    prob.at(res.x[:n])
    # the best feasible point the optimizer evaluated (a run whose step fails has no value:
    # NaN stops SLSQP, and the last point before it is kept)
    tried = set(prob.order[first:]) | {tuple(np.round(start, 14))}
    feasible = [(prob.cache[k]["area"], k) for k in tried
                if prob.cache[k]["ok"] and np.isfinite(prob.cache[k]["area"])
                and prob.cache[k]["radius"] >= R - 1e-4]
    if not feasible:
        raise RuntimeError(f"no feasible point evaluated for radius >= {R}")
    _, key = min(feasible)
    best = prob.cache[key]
    return dict(target_radius=R, start=(np.asarray(start) * scale).tolist(),
                theta=(np.array(key) * scale).tolist(), area=best["area"],
                radius=best["radius"], success=bool(res.success), message=str(res.message),
                iterations=int(res.nit), runs=prob.calls - calls0, wall_s=time.time() - t0,
                failed_runs=sum(not r["ok"] for r in prob.cache.values()))


def run_design(out, targets, free, start=None):
    prob = Problem(DESIGN, free)
    d0 = prob.at(np.ones(len(free)))
    start = np.ones(len(free)) if start is None else np.asarray(start, float) / prob.scale
    doc = dict(numerics=dataclasses.asdict(DESIGN), free=list(free),
               default=dict(theta=prob.scale.tolist(), area=d0["area"], radius=d0["radius"]),
               designs=[])
    for R in targets:
        print(f"bulge radius ≥ {R} µm", flush=True)
        d = design(R, start, prob)
        print(f"  -> θ {np.round(d['theta'], 4).tolist()}: area {100 * d['area']:.3f} %, radius "
              f"{d['radius']:.4f} ({d['message']}, {d['iterations']} iterations, {d['runs']} runs, "
              f"{d['wall_s']:.0f} s)", flush=True)
        doc["designs"].append(d)
        json.dump(doc, open(out, "w"), indent=1)
        start = np.array(d["theta"]) / prob.scale   # the next target starts from this optimum


def _cycles(frames, n=3):
    cz = frames.obs["centroid_z"]
    per = (cz.shape[1] - 1) // n
    return [(cz[:, (k + 1) * per] - cz[:, k * per]).tolist() for k in range(n)]


def run_verify(out, default=True):
    doc = json.load(open(out))
    free = doc["free"]
    sets = [("default", doc["default"]["theta"])] * default + [(f"R {d['target_radius']}", d["theta"])
                                                        for d in doc["designs"]]
    doc["verify"] = {name: dataclasses.asdict(n) for name, n in
                     (("free", FINE_FREE), ("edge", FINE_EDGE), ("movie", FINE_MOVIE))}
    doc["verify"]["sets"] = []
    for name, theta in sets:
        t0 = time.time()
        fr = simulate([cell_of(theta, free=free)], FINE_FREE, device="cpu")
        per = (fr.obs["area"].shape[1] - 1) // 3
        a, v = fr.obs["area"][0, -per - 1:], fr.obs["volume"][0, -per - 1:]
        row = dict(name=name, theta=theta, area=float(np.abs(a / a.mean() - 1).max()),
                   area_p2p=float((a.max() - a.min()) / a.mean()),
                   volume=float(np.abs(v / v.mean() - 1).max()),
                   radius=float(fr.obs["max_radius"][0, -per - 1:].max()))
        fe = simulate([cell_of(theta, 1.8, free)], FINE_EDGE, device="cpu")
        row["d1.8_um_per_cycle"] = [c[0] for c in _cycles(fe)]
        row["d1.8_status"] = int(np.max(fe.status))
        fm = simulate([cell_of(theta, d, free) for d in (0.875, 1.0, 1.375)],
                      FINE_MOVIE, device="cpu")
        row["movie_um_per_cycle"] = {str(d): [c[i] for c in _cycles(fm)]
                                     for i, d in enumerate((0.875, 1.0, 1.375))}
        row["wall_s"] = time.time() - t0
        print(json.dumps(row), flush=True)
        doc["verify"]["sets"].append(row)
        json.dump(doc, open(out, "w"), indent=1)


def run_combine(out, more):
    doc = json.load(open(out))
    doc["variants"] = [json.load(open(m)) for m in more]
    json.dump(doc, open(out, "w"), indent=1)


def run_figure(out, png):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    doc = json.load(open(out))
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    d = doc["designs"]
    starts = [o for o in doc.get("variants", []) if o["free"] == doc["free"]]
    if starts:     # the pattern's three from other starts: local optima
        ax[0].plot([x["radius"] for o in starts for x in o["designs"]],
                   [100 * x["area"] for o in starts for x in o["designs"]], "P", color="grey",
                   label="the pattern's three from other starts")
    mechanics = [o for o in doc.get("variants", []) if o["free"] != doc["free"]]
    for o, mark in zip(mechanics, "^v<>"):
        line, = ax[0].plot([x["radius"] for x in o["designs"]], [100 * x["area"] for x in o["designs"]],
                           mark, label="free: " + ", ".join(n.replace("activation.", "") for n in o["free"]))
        for v in o.get("verify", {}).get("sets", []):
            ax[0].plot(v["radius"], 100 * v["area"], "x", color=line.get_color())
    ax[0].plot([x["radius"] for x in d], [100 * x["area"] for x in d], "o-",
               label="free: shear, width, wavelength (the pattern alone)")
    ax[0].plot(doc["default"]["radius"], 100 * doc["default"]["area"], "s", label="default (same)")
    for v in doc.get("verify", {}).get("sets", []):
        ax[0].plot(v["radius"], 100 * v["area"], "x", color="k")
    ax[0].axvline(WALL_1_8, color="grey", ls="--", lw=0.8, label="the d = 1.8 wall")
    ax[0].axhline(2.0, color="grey", ls=":", lw=0.8)
    ax[0].set_xlabel("free bulge radius, max ρ over the cycle (µm)")
    ax[0].set_ylabel("largest area change from the cycle mean (%)")
    ax[0].legend(fontsize=7)
    ax[0].set_title("SLSQP optima (n_el 80, T/200); x: verified at n_el 320, T/800, 8 points",
                    fontsize=9)
    sig = np.linspace(0.0, 1.0, 201)
    for name, theta in [("default", doc["default"]["theta"])] + \
            [(f"radius ≥ {x['target_radius']} µm", x["theta"]) for x in d]:
        act = cell_of(theta, free=doc["free"]).activation
        ax[1].plot(sig, bulge(sig, 0.5 * act.period, act)[0], label=f"{name}: A {act.shear:.2f}, "
                   f"ℓ {act.width:.3f}, Λ {act.wavelength:.2f}")
    ax[1].set_xlabel("σ (0 posterior, 1 anterior pole)")
    ax[1].set_ylabel("bulge shear B(σ, T/2)")
    ax[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png, dpi=120)


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("stage", choices=("design", "verify", "combine", "figure"))
    p.add_argument("out")
    p.add_argument("png", nargs="?")
    p.add_argument("--no-default", action="store_true", help="verify: only the designs")
    p.add_argument("more", nargs="*", help="combine: the variants' design files")
    p.add_argument("--targets", type=float, nargs="+", default=[8.4, 8.3, 8.2, 8.15])
    p.add_argument("--free", nargs="+", default=list(FREE), choices=list(RANGES))
    p.add_argument("--start", type=float, nargs="+", help="design: θ to start from (default: "
                   "the default cell's), one value per --free name")
    a = p.parse_args()
    {"design": lambda: run_design(a.out, a.targets, a.free, a.start), "verify": lambda: run_verify(a.out, not a.no_default),
     "combine": lambda: run_combine(a.out, [a.png] + a.more),
     "figure": lambda: run_figure(a.out, a.png)}[a.stage]()
