"""``warp-metaboly bench stress``: a matrix of hard scenes, each finished, recovered or failed.

The full matrix (:func:`scenes` ``"full"``) is the product of 49 cells and 5 numerics:

cells
    confinement d_cap/d_cell ∈ {0.6, 0.875, 1.375, 2.5} × µ̄ ∈ {0, 1e-5, 1e-2} (0, the
    SI's, 1000×) × ζ ∈ {0, 5e-5, 5e-2} (0, the SI's, 1000×), plus the free cell; and at
    0.875 and 1.375: D/10, 10·D, K×100, shear 5.0 (the default is 3.5), the period / 3
    (v⁰ three times the default's) and v_max / 3 (the pattern asks 3× the motor bound).
    0.6 is near the narrowest tube the validation admits (``Cell.min_confinement``, 0.5883
    for the default cell); below it a cell is refused as bad input, not simulated. Every
    cell takes the contact stiffness of ``contact = "auto"`` (:mod:`warp_metaboly.contact`:
    198 nN/µm at 0.6, 1 from 0.85 on), recorded per scene as ``k_contact``.
numerics (n_el = 20, the default; preparation 0.25 + 0.25 cycles, then 0.5 cycles)
    Δt = T/20, T/100, T/2000; T/100 with elements graded toward the poles (pole_grading
    0.6); T/100 in float32. ``n_el`` sets another resolution: at 12 the six d = 0.6 scenes
    at 1000× the SI's friction with T/2000 or pole grading fail, because the squeezed cell
    folds its poles through the axis on coarse spans (16 fails at T/2000 too; 20 and 24
    finish; :mod:`warp_metaboly.resolution`), at no saving in wall time (107.1 against 107.5
    s, CPU).

``"ci"`` is a subset of 8 scenes at n_el = 6 that runs in CI. Per scene: ``outcome``
(``finished``: every step converged; ``recovered``: some needed sub-steps; ``failed``: frozen
after every sub-step level, with ``reason`` the solver status of the first failed attempt
and ``fail_step``; ``refused``: rejected by validation, with the message), the worst volume
error |V − V̄|/V̄, the area variation (max − min)/mean, the worst wall penetration
(max ρ − r)/r (0 without a wall), the worst axial force-balance residual
|F_fric + F_hyd| / max(|F_fric|, |F_hyd|) over frames in contact (NaN without friction and
plug), the most Newton iterations of one step (``max_iterations``, the preparation's
included), and ``silent_nan``: a non-finite observable in a frame whose status is not failed —
which must never happen. Results: JSON (``stress.json``) and a Markdown table
(``stress.md``) in the output directory.
"""
from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import warp as wp

from . import __version__
from .benchio import save_report
from .params import Activation, Cell, ConfigError, Numerics
from .simulate import Simulation
from .solver import CONVERGED, FAILED, RECOVERED, STATUS_NAMES

__all__ = ["Scene", "scenes", "run_stress", "summarize_counts"]

FULL_CONFINEMENTS = (0.6, 0.875, 1.375, 2.5)
MU_BARS = (0.0, 1e-5, 1e-2)
ZETAS = (0.0, 5e-5, 5e-2)


@dataclass(frozen=True)
class Scene:
    name: str
    cell_kw: dict
    numerics_name: str


def _numerics(subset: str, n_el: int | None = None) -> dict[str, Numerics]:
    n_el = n_el or (20 if subset == "full" else 6)
    cyc = 0.5 if subset == "full" else 0.25
    base = dict(n_el=n_el, squeeze_cycles=0.25, ramp_cycles=0.25, cycles=cyc, n_nodes=33)
    out = {"dt=T/20": Numerics(steps_per_cycle=20, output_every=1, **base),
           "dt=T/100": Numerics(steps_per_cycle=100, output_every=5, **base),
           "dt=T/2000": Numerics(steps_per_cycle=2000, output_every=100, **base),
           "graded": Numerics(steps_per_cycle=100, output_every=5, pole_grading=0.6, **base),
           "f32": Numerics(steps_per_cycle=100, output_every=5, precision="f32", **base)}
    if subset == "ci":
        out = {k: out[k] for k in ("dt=T/20", "f32")}
    return out


def _cells(subset: str) -> list[tuple[str, dict]]:
    if subset == "ci":
        return [("free", {}), ("d=0.875", {"confinement": 0.875}),
                ("d=0.875 mu1e-2 zeta5e-2", {"confinement": 0.875, "mu_bar": 1e-2,
                                             "zeta": 5e-2}),
                ("d=1.375 D/10", {"confinement": 1.375, "D": 0.5})]
    out = [("free", {})]
    for d in FULL_CONFINEMENTS:
        for mu in MU_BARS:
            for z in ZETAS:
                out.append((f"d={d:g} mu={mu:g} zeta={z:g}",
                            {"confinement": d, "mu_bar": mu, "zeta": z}))
    for d in (0.875, 1.375):
        out += [(f"d={d:g} D/10", {"confinement": d, "D": 0.5}),
                (f"d={d:g} 10D", {"confinement": d, "D": 50.0}),
                (f"d={d:g} K*100", {"confinement": d, "K": 1000.0}),
                (f"d={d:g} shear 5", {"confinement": d, "activation": {"shear": 5.0}}),
                (f"d={d:g} period/3", {"confinement": d, "activation": {"period": 16.7 / 3}}),
                (f"d={d:g} v_max/3", {"confinement": d, "v_max": 0.5 / 3})]
    return out


def scenes(subset: str = "full") -> list[Scene]:
    """Every scene of the matrix (module doc), numerics-major."""
    if subset not in ("full", "ci"):
        raise ValueError(f"subset = {subset!r}: must be 'full' or 'ci'")
    return [Scene(f"{nn} / {cn}", kw, nn) for nn in _numerics(subset) for cn, kw in _cells(subset)]


def _make_cell(kw: dict) -> Cell:
    kw = dict(kw)
    act = kw.pop("activation", None)
    return Cell(activation=Activation(**act) if act else Activation(), **kw)


def _run_group(cells: list[Cell], numerics: Numerics, device: str) -> list[dict]:
    sim = Simulation(cells, numerics, device)
    rec = {k: [] for k in ("volume", "area", "max_radius", "friction_force",
                           "hydraulic_force", "contact_length", "status", "iters",
                           "finite")}

    def on_frame(j, obs, fields, status, iters):
        # copies: on the CPU the observables are views of one buffer that the next frame
        # overwrites (Simulation.observe), so a kept view would read as the last frame
        for k in ("volume", "area", "max_radius", "friction_force", "hydraulic_force",
                  "contact_length"):
            rec[k].append(np.array(obs[k], dtype=float, copy=True))
        rec["status"].append(np.array(status, copy=True))
        rec["iters"].append(np.array(iters, copy=True))
        fin = np.all([np.isfinite(np.asarray(obs[k], dtype=float)) for k in
                      ("volume", "area", "centroid_z", "energy")], axis=0)
        for f in fields.values():
            fin &= np.all(np.isfinite(f), axis=1)
        rec["finite"].append(fin)

    t0 = time.perf_counter()
    sim.run(on_frame)
    wall = time.perf_counter() - t0
    A = {k: np.array(v) for k, v in rec.items()}     # (frames, cells)
    vbar = np.asarray(sim.rest_volume, dtype=float)
    out = []
    for c, cell in enumerate(cells):
        st = A["status"][:, c]
        failed = bool(np.any(st == FAILED) or sim.solver.failed[c])
        if failed:
            outcome = "failed"
        elif np.any(st == RECOVERED):
            outcome = "recovered"
        elif np.all(st == CONVERGED):
            outcome = "finished"
        else:
            outcome = "failed"
        ok_frames = st != FAILED
        silent = bool(np.any(~A["finite"][:, c] & ok_frames))
        V, S = A["volume"][:, c], A["area"][:, c]
        good = ok_frames & A["finite"][:, c]
        r = cell.capillary_radius
        pen = 0.0
        if math.isfinite(r) and good.any():
            pen = max(0.0, float(np.max(A["max_radius"][good, c]) - r) / r)
        ff, fh = A["friction_force"][:, c], A["hydraulic_force"][:, c]
        touching = good & (A["contact_length"][:, c] > 0) & (np.abs(ff) > 0)
        if cell.mu_bar > 0 and cell.zeta > 0 and math.isfinite(r) and touching.any():
            den = np.maximum(np.abs(ff[touching]), np.abs(fh[touching]))
            resid = float(np.max(np.abs(ff[touching] + fh[touching]) / den))
        else:
            resid = math.nan
        reason = ""
        if outcome == "failed":
            code = int(sim.solver.fail_reason[c]) or int(np.max(st))
            reason = STATUS_NAMES.get(code, str(code))
        out.append({
            "outcome": outcome, "reason": reason,
            "fail_step": int(sim.solver.fail_step[c]),
            "volume_error": float(np.max(np.abs(V[good] - vbar[c]) / vbar[c])) if good.any()
            else math.nan,
            "area_variation": float(np.ptp(S[good]) / np.mean(S[good])) if good.any()
            else math.nan,
            "penetration": pen, "force_residual": resid, "silent_nan": silent,
            "k_contact": cell.k_contact, "max_iterations": int(np.max(A["iters"][:, c])),
            "group_wall_time": wall})
    return out


def summarize_counts(results: list[dict]) -> dict[str, Any]:
    counts = {k: sum(r["outcome"] == k for r in results)
              for k in ("finished", "recovered", "failed", "refused")}
    reasons: dict[str, int] = {}
    for r in results:
        if r["outcome"] in ("failed", "refused"):
            key = r["reason"] if r["outcome"] == "failed" else "refused: " + r["reason"]
            reasons[key] = reasons.get(key, 0) + 1
    simulated = len(results) - counts["refused"]
    ok = counts["finished"] + counts["recovered"]
    return {"scenes": len(results), **counts, "silent_nan": sum(r["silent_nan"] for r in results),
            "finished_or_recovered_fraction": ok / simulated if simulated else math.nan,
            "failure_reasons": reasons}


def _fmt(x) -> str:
    if isinstance(x, float):
        return "–" if math.isnan(x) else f"{x:.2e}"
    return str(x)


def run_stress(subset: str = "full", out_dir: str | None = None, device: str = "cpu",
               log=print, groups=None, n_el: int | None = None) -> dict:
    """Run the matrix (every group at ``n_el`` when given); returns ``{"device", "subset",
    "summary", "scenes": [...]}`` and, with ``out_dir``, writes ``stress.json`` and
    ``stress.md`` there."""
    nums = {k: v.validate(f"numerics[{k}]") for k, v in _numerics(subset, n_el).items()}
    if groups:
        unknown = [g for g in groups if g not in nums]
        if unknown:
            raise ValueError(f"numerics groups {unknown}: must be among {list(nums)}")
        nums = {k: v for k, v in nums.items() if k in groups}
    all_scenes = [s for s in scenes(subset) if s.numerics_name in nums]
    results: list[dict] = []
    t0 = time.perf_counter()
    for nn, num in nums.items():
        group = [s for s in all_scenes if s.numerics_name == nn]
        cells, idx = [], []
        res_group: list[dict | None] = [None] * len(group)
        for i, s in enumerate(group):
            try:
                cells.append(_make_cell(s.cell_kw).validate())
                idx.append(i)
            except ConfigError as e:
                res_group[i] = {"outcome": "refused", "reason": str(e), "fail_step": -1,
                                "volume_error": math.nan, "area_variation": math.nan,
                                "penetration": math.nan, "force_residual": math.nan,
                                "silent_nan": False, "k_contact": math.nan,
                                "max_iterations": -1,
                                "group_wall_time": 0.0}
        if cells:
            for i, r in zip(idx, _run_group(cells, num, device)):
                res_group[i] = r
        for s, r in zip(group, res_group):
            results.append({"scene": s.name, "numerics": nn, "cell": s.cell_kw,
                            "precision": num.precision, **r})
        done = [r for r in results if r["numerics"] == nn]
        log(f"stress: {nn}: {len(done)} scenes, "
            f"{sum(r['outcome'] in ('finished', 'recovered') for r in done)} finished or "
            f"recovered, {time.perf_counter() - t0:.1f} s")
    summary = summarize_counts(results)
    pens = [r["penetration"] for r in results if r["outcome"] in ("finished", "recovered")]
    worst_pen = max(pens) if pens else math.nan
    report = {"device": str(wp.get_device(device)), "subset": subset,
              "package_version": __version__, "warp_version": wp.config.version,
              "wall_time": time.perf_counter() - t0,
              "numerics": {k: dataclasses.asdict(v) for k, v in nums.items()},
              "summary": summary, "worst_penetration": worst_pen, "scenes": results}
    if out_dir is not None:
        save_report(out_dir, "stress", report)
        lines = [f"# Stress matrix ({subset}, {report['device']}, "
                 f"{report['wall_time']:.0f} s)", "",
                 "| " + " | ".join(f"{k}" for k in ("scenes", "finished", "recovered",
                                                    "failed", "refused", "silent_nan")) + " |",
                 "|---" * 6 + "|",
                 "| " + " | ".join(str(summary[k]) for k in ("scenes", "finished", "recovered",
                                                            "failed", "refused",
                                                            "silent_nan")) + " |", "",
                 f"failure reasons: {summary['failure_reasons'] or 'none'}", "",
                 f"worst penetration (finished or recovered scenes): {_fmt(worst_pen)}", "",
                 "| scene | outcome | reason | vol err | area var | penetration | "
                 "force resid | k_contact | max it |", "|---|---|---|---|---|---|---|---|---|"]
        for r in results:
            lines.append(f"| {r['scene']} | {r['outcome']} | {r['reason'][:60]} | "
                         f"{_fmt(r['volume_error'])} | {_fmt(r['area_variation'])} | "
                         f"{_fmt(r['penetration'])} | {_fmt(r['force_residual'])} | "
                         f"{r['k_contact']:.4g} | {r['max_iterations']} |")
        with open(os.path.join(out_dir, "stress.md"), "w", encoding="utf-8") as f:
            f.write("\n".join(lines) + "\n")
    return report
