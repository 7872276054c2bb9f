"""The layout of every figure the package draws: drawn from small data, no text lies outside
the canvas and no two texts (tick labels, axis labels, titles, legends, annotations) overlap.

A text's box is its ``get_window_extent`` after ``fig.canvas.draw()``; a legend counts as one
box (its frame) against the other texts, and its entries are checked among themselves."""
import itertools
import math

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.text import Text

from helpers import TINY_SWEEP_NUMERICS

TOL = 1.0      # px: boxes that only touch are not an overlap

RUN = """
description = "layout test: three walls, a taper and a free cell"
[numerics]
n_el = 6
steps_per_cycle = 20
cycles = 1.0
output_every = 2
squeeze_cycles = 0.25
ramp_cycles = 0.25
[[cell]]
name = "d=1.0"
confinement = 1.0
[[cell]]
name = "d=1.375"
confinement = 1.375
[[cell]]
name = "d=1.8"
confinement = 1.8
[[cell]]
name = "taper"
confinement = 1.0
taper = 0.02
[[cell]]
name = "free"
confinement = "none"
"""

SWEEP = """
description = "layout test: confinement x amplitude"
""" + TINY_SWEEP_NUMERICS + """[sweep]
batch_size = 4
trajectories = "none"
[grid]
confinement = [0.875, 1.0, 1.375, 1.8]
[grid.activation]
shear = [3.0, 4.0]
"""

NUMERICS_SWEEP = """
description = "layout test: two resolutions"
""" + TINY_SWEEP_NUMERICS.replace("n_el = 6\n", "") + """[sweep]
batch_size = 2
trajectories = "none"
[grid]
confinement = [1.0, 1.375]
[grid.numerics]
n_el = [6, 8]
"""


# ---------------------------------------------------------------------------------------

def _boxes(fig):
    """(name, Bbox) of every drawn text of ``fig`` and the legends' frames, and the list of
    each legend's entries (checked among themselves)."""
    if fig.canvas is None or not isinstance(fig.canvas, FigureCanvasAgg):
        FigureCanvasAgg(fig)
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    legends = [a.get_legend() for a in fig.axes if a.get_legend() is not None] + fig.legends
    in_legend = {id(t) for lg in legends for t in lg.findobj(Text)}
    out, seen = [], set()

    def add(t, where):
        if id(t) in seen or id(t) in in_legend or not t.get_visible() or not t.get_text():
            return
        seen.add(id(t))
        bb = t.get_window_extent(r)
        if bb.width > 0 and bb.height > 0:
            out.append((f"{where}: {t.get_text()!r}", bb))

    for t in fig.texts:
        add(t, "figure")
    if getattr(fig, "_suptitle", None) is not None:
        add(fig._suptitle, "suptitle")
    for i, ax in enumerate(fig.axes):
        if not ax.get_visible():
            continue
        for t in (ax.title, ax._left_title, ax._right_title):
            add(t, f"axes {i} title")
        for name, axis in (("x", ax.xaxis), ("y", ax.yaxis)):
            if not axis.get_visible():         # a twin's shared axis
                continue
            add(axis.label, f"axes {i} {name}label")
            add(axis.offsetText, f"axes {i} {name} offset")
            for tick in axis._update_ticks():          # the ticks drawn, not every Tick object
                for lab in (tick.label1, tick.label2):
                    add(lab, f"axes {i} {name}tick")
        for t in ax.texts:
            add(t, f"axes {i} text")
    groups = []
    for k, lg in enumerate(legends):
        out.append((f"legend {k}", lg.get_window_extent(r)))
        groups.append([(f"legend {k} entry {t.get_text()!r}", t.get_window_extent(r))
                       for t in lg.get_texts() if t.get_text()])
    return out, groups


def _overlap(a, b) -> bool:
    return (min(a.x1, b.x1) - max(a.x0, b.x0) > TOL) and (min(a.y1, b.y1) - max(a.y0, b.y0) > TOL)


def layout_problems(fig) -> list[str]:
    """Texts outside the canvas and pairs of texts that overlap (empty: a clean layout)."""
    boxes, groups = _boxes(fig)
    W, H = fig.canvas.get_width_height()
    bad = [f"{n} outside the {W}x{H} canvas ({b.x0:.0f}, {b.y0:.0f}, {b.x1:.0f}, {b.y1:.0f})"
           for n, b in boxes + [e for g in groups for e in g]
           if b.x0 < -TOL or b.y0 < -TOL or b.x1 > W + TOL or b.y1 > H + TOL]
    for group in [boxes] + groups:
        bad += [f"{n1} overlaps {n2}" for (n1, b1), (n2, b2) in
                itertools.combinations(group, 2) if _overlap(b1, b2)]
    return bad


def assert_clean(fig):
    problems = layout_problems(fig)
    assert not problems, "\n".join(problems)


@pytest.fixture
def capture(monkeypatch):
    """The figures saved while the test runs (``Figure.savefig`` recorded, then run)."""
    figs = []
    orig = Figure.savefig

    def savefig(self, *a, **k):
        figs.append(self)
        return orig(self, *a, **k)
    monkeypatch.setattr(Figure, "savefig", savefig)
    return figs


def test_the_checker_sees_overlaps_and_clipping():
    fig = Figure(figsize=(3, 2), layout="constrained")
    ax = fig.add_subplot()
    ax.set_xlabel("x")
    assert layout_problems(fig) == []
    fig = Figure(figsize=(3, 2))
    fig.subplots_adjust(bottom=0.0)
    ax = fig.add_subplot()
    ax.set_xlabel("x")
    assert any("outside" in p and "xlabel" in p for p in layout_problems(fig))
    ax.text(0.5, 0.5, "a long label", transform=ax.transAxes)
    ax.text(0.52, 0.52, "another label", transform=ax.transAxes)
    ax.text(1.5, 0.5, "far right", transform=ax.transAxes)
    problems = layout_problems(fig)
    assert any("overlaps" in p and "a long label" in p for p in problems)
    assert any("outside" in p and "far right" in p for p in problems)


# ---------------------------------------------------------------------------------------
# a run store: the gait figures


@pytest.fixture(scope="module")
def run_store(tmp_path_factory):
    from warp_metaboly.config import load_config
    from warp_metaboly.simulate import simulate
    cfg = load_config(RUN)
    store = str(tmp_path_factory.mktemp("layout") / "run.zarr")
    simulate(cfg.cells, cfg.numerics, names=cfg.names, store=store, device="cpu",
             config_raw=cfg.raw)
    from warp_metaboly.store import read_store
    return store, read_store(store)


def test_shapes(run_store, tmp_path, capture):
    from warp_metaboly.plot import plot_shapes
    store, _ = run_store
    plot_shapes(store, tmp_path / "s.png")
    assert_clean(capture[-1])


def test_shapes_of_one_cell(run_store, tmp_path, capture):
    from warp_metaboly.plot import plot_shapes
    _, d = run_store
    one = {k: (v[:1] if isinstance(v, np.ndarray) and v.ndim and v.shape[0] == 5 else v)
           for k, v in d.items()}
    plot_shapes(one, tmp_path / "s1.png")
    fig = capture[-1]
    assert_clean(fig)
    texts = [t.get_text() for lg in fig.legends for t in lg.get_texts()]
    assert texts and not any("-0.0" in t for t in texts)


@pytest.mark.parametrize("cell", [0, 4])
def test_kymograph(run_store, tmp_path, capture, cell):
    from warp_metaboly import figures as F
    F.kymograph(run_store[1], tmp_path / "k.png", cell)
    assert_clean(capture[-1])


def test_activation_map(run_store, tmp_path, capture):
    from warp_metaboly import figures as F
    F.activation_map(run_store[1], tmp_path / "a.png", 0)
    assert_clean(capture[-1])


def test_speed_vs_confinement(run_store, tmp_path, capture):
    from warp_metaboly import figures as F
    F.speed_vs_confinement(run_store[1], tmp_path / "v.png")
    fig = capture[-1]
    assert_clean(fig)
    ax = fig.axes[0]
    # the confinements are sparse: markers only, no line drawn through them
    joined = [ln for ln in ax.get_lines() if ln.get_linestyle() not in ("None", "none", "")
              and np.ptp(np.asarray(ln.get_ydata(), float)) > 0]      # not the zero line
    assert not joined
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert not any(lab == "converged" for lab in labels)
    assert any("solver" in lab for lab in labels)


def test_speed_vs_local_confinement(run_store, tmp_path, capture):
    from warp_metaboly import figures as F
    F.speed_vs_local_confinement(run_store[1], tmp_path / "l.png")
    assert_clean(capture[-1])


def test_local_confinement_marks_the_first_cycle(run_store, tmp_path, capture):
    from warp_metaboly import figures as F
    from warp_metaboly.gait import speed_vs_local_confinement
    d = run_store[1]
    s = speed_vs_local_confinement(d)
    C = s["speed"].shape[0]
    three = dict(s)                        # three cycles per cell, in the shape gait gives
    three["speed"] = np.stack([[1.5, 1.0, 0.9]] * C) * np.arange(1, C + 1)[:, None]
    three["local_confinement"] = np.stack([[1.0, 1.02, 1.04]] * C) + 0.1 * np.arange(C)[:, None]
    three["cycle_centroid"] = np.stack([[0.0, 10.0, 20.0]] * C)
    F.speed_vs_local_confinement(d, tmp_path / "l3.png", local=three)
    fig = capture[-1]
    assert_clean(fig)
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert any(lab.startswith("first cycle") for lab in labels)


def test_animation_frames(run_store, tmp_path, monkeypatch):
    from matplotlib.animation import PillowWriter
    from warp_metaboly import figures as F
    frames = []

    def grab(self, **k):
        fig = self.fig
        frames.append((layout_problems(fig), fig.axes[0].get_title()))
    monkeypatch.setattr(PillowWriter, "grab_frame", grab)
    monkeypatch.setattr(PillowWriter, "finish", lambda self: None)
    F.animation(run_store[1], tmp_path / "a.gif", 0)
    assert frames
    for problems, title in frames:
        assert not problems, "\n".join(problems)
        assert "-0.00" not in title


def test_time_format_has_no_negative_zero():
    from warp_metaboly.figures import format_time
    assert format_time(-0.0001, 2) == "0.00"
    assert format_time(-0.0, 1) == "0.0"
    assert format_time(-0.5, 1) == "-0.5"


# ---------------------------------------------------------------------------------------
# sweep stores: the phase and convergence figures


@pytest.fixture(scope="module")
def sweep_store(tmp_path_factory):
    from warp_metaboly.sweep import load_sweep, run_sweep
    out = str(tmp_path_factory.mktemp("layout_sweep") / "sweep.zarr")
    run_sweep(load_sweep(SWEEP), out, device="cpu")
    return out


def test_phase_heat_map(sweep_store, tmp_path, capture):
    from warp_metaboly import phase
    phase.phase_diagram(sweep_store, tmp_path / "p.png")
    fig = capture[-1]
    assert_clean(fig)
    assert "cpu" in fig._suptitle.get_text().lower()


def test_phase_heat_map_masks_points_not_computed(sweep_store, monkeypatch):
    from warp_metaboly import phase
    load = phase._load

    def half_done(store):                  # the last confinement never computed
        d = load(store)
        gone = d["confinement"] == d["confinement"].max()
        d["status"] = np.where(gone, -1, d["status"])
        d["body_lengths_per_cycle"] = np.where(gone, 0.0, d["body_lengths_per_cycle"])
        return d
    monkeypatch.setattr(phase, "_load", half_done)
    from matplotlib.collections import PatchCollection
    fig = phase._figure(sweep_store)
    d = half_done(sweep_store)
    done = d["status"] >= 0
    (tiles,) = [c for c in fig.axes[1].collections if isinstance(c, PatchCollection)]
    centres = [path.get_extents() for path in tiles.get_paths()]
    pairs = {(x, y) for x, y in zip(d["confinement"][done], d["activation_shear"][done])}
    assert len(centres) == len(tiles.get_array()) == len(pairs)   # one tile per computed pair
    xmax = d["confinement"].max()
    assert all(b.x1 < xmax for b in centres)   # nothing painted where nothing was computed
    steps = np.diff(np.unique(d["confinement"]))
    assert all(b.width < steps.min() for b in centres)   # no tile spreads to a neighbour
    assert_clean(fig)


def test_phase_line_panel(sweep_store, tmp_path, monkeypatch, capture):
    from warp_metaboly import phase
    load = phase._load

    def one_amplitude(store):
        d = load(store)
        keep = d["activation_shear"] == d["activation_shear"].max()
        return {k: (v[keep] if isinstance(v, np.ndarray) else v) for k, v in d.items()}
    monkeypatch.setattr(phase, "_load", one_amplitude)
    phase.phase_diagram(sweep_store, tmp_path / "p1.png")
    assert_clean(capture[-1])


@pytest.fixture(scope="module")
def numerics_store(tmp_path_factory):
    from warp_metaboly.sweep import load_sweep, run_sweep
    out = str(tmp_path_factory.mktemp("layout_conv") / "conv.zarr")
    run_sweep(load_sweep(NUMERICS_SWEEP), out, device="cpu")
    return out


def test_convergence(numerics_store, tmp_path, capture):
    from warp_metaboly.convergence import convergence_figure
    convergence_figure(numerics_store, tmp_path / "c.png")
    assert_clean(capture[-1])
    assert "cpu" in capture[-1].axes[0].get_title()


# ---------------------------------------------------------------------------------------
# benchmark reports (synthetic, in the shape the benchmarks write)


def _wp_report(confinement=1.8):
    rows = []
    for knob, values in (("n_el", [12, 16, 20, 24, 32]),
                         ("steps_per_cycle", [50, 100, 200, 400]),
                         ("translation_rtol", [1e-2, 3e-3, 1e-3, 3e-4, 1e-4, 3e-5, 1e-5]),
                         ("precision", ["f32", "f64"])):
        for k, v in enumerate(values):
            err = 0.98 if (knob == "n_el" and k == 0) else 10.0 ** (-2 - k)
            rows.append({"knob": knob, "value": v, "speed_error": err,
                         "shape_error": err / 3, "wall_time": 2.0 + 0.01 * k,
                         "all_converged": not (knob == "steps_per_cycle" and k == 0)})
    return {"device": "cpu", "device_name": "AMD EPYC", "scene": {"confinement": confinement},
            "observed_order": {"h": 1.97, "dt": 1.02}, "runs": rows}


def test_work_precision(tmp_path, capture):
    from warp_metaboly.workprecision import _figure
    _figure(_wp_report(), str(tmp_path / "wp.png"))
    fig = capture[-1]
    assert_clean(fig)
    assert "cpu" in fig._suptitle.get_text()
    labels = [t.get_text() for lg in fig.legends for t in lg.get_texts()]
    assert any("did not converge" in lab for lab in labels)
    assert any("target" in lab for lab in labels)


def test_throughput(tmp_path, capture):
    from warp_metaboly.throughput import _figure
    rows = [{"precision": p, "batch": b, "cell_steps_per_s": 100.0 * b ** 0.8 * (2 if p == "f32" else 1),
             **({"jax_cell_steps_per_s": 30.0 * b ** 0.7} if p == "f64" else {})}
            for p in ("f32", "f64") for b in (1, 4, 16, 64, 256)]
    report = {"device": "cuda:0", "device_name": "NVIDIA H200", "rows": rows,
              "reference": {"cell_steps_per_s": 50.0},
              "numerics": {"n_el": 20, "steps_per_cycle": 100}}
    _figure(report, str(tmp_path / "t.png"))
    fig = capture[-1]
    assert_clean(fig)
    assert "NVIDIA H200" in fig.axes[0].get_title()


# ---------------------------------------------------------------------------------------
# theory figures (closed forms; no simulation)


def test_power_phase(tmp_path, capture):
    from warp_metaboly import theory as T
    T.plot_power_phase(tmp_path / "pp.png")
    assert_clean(capture[-1])


@pytest.mark.parametrize("units", ["SI", "um-s-nN"])
def test_friction_fit(tmp_path, capture, units):
    from warp_metaboly import theory as T
    rng = np.random.default_rng(0)
    um = 1e-6 if units == "SI" else 1.0
    r, lc = 4.5 * um, 12 * um
    zeta = 5e16 if units == "SI" else 5e-5
    mu = 2e4 if units == "SI" else 2e-8
    p = np.linspace(20, 200, 8) * (1.0 if units == "SI" else 1e-6)
    v = p / (2 * lc * mu / r + r * r * zeta) * (1 + 0.03 * rng.standard_normal(p.size))
    fits = [T.fit_wall_friction(p, v, r=r, lc=lc, zeta=zeta, units=units),
            T.fit_wall_friction(p, 0.5 * v, r=2 * r, lc=lc, zeta=zeta, units=units)]
    T.plot_friction_fit(tmp_path / "f.png", fits)
    assert_clean(capture[-1])


@pytest.mark.parametrize("units", ["SI", "um-s-nN"])
def test_strip(tmp_path, capture, units):
    from warp_metaboly import theory as T
    um = 1e-6 if units == "SI" else 1.0
    th = np.linspace(0, math.pi, 40)
    x, y = 20 * um * np.cos(th) + 30 * um, 12 * um * np.sin(th) + 40 * um
    res = T.strip_sliding(x, y, width=0.7 * um, units=units)
    T.plot_strip(tmp_path / "strip.png", res, points=np.c_[x, y])
    fig = capture[-1]
    assert_clean(fig)
    for ax in fig.axes:
        assert ax.get_ylabel(), "every y axis is labelled"
        for axis in (ax.xaxis, ax.yaxis):
            assert not axis.offsetText.get_text(), "no offset: lengths in readable units"
