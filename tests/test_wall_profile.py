"""[D8] A general capillary wall r(z) (``Cell.wall_profile``): the interpolant, the kernels
(finite differences in float64), the special cases that must reproduce the uniform and the
tapered tube, ζ of a profile (SI Note 2), configs, and the speed against the local
confinement along a taper given as a profile."""
import math

import numpy as np
import pytest
from helpers import STEP, numerics
from test_kernels import R_TOUCH, fd_projected_gradient, states

from warp_metaboly import theory as T
from warp_metaboly.batch import make_batch
from warp_metaboly.config import dump_toml, load_config
from warp_metaboly.params import Activation, Cell, ConfigError, Numerics, WallProfile
from warp_metaboly.solver import StepSolver
from warp_metaboly.wall import (
    load_wall_profile,
    taper_as_profile,
    wall_profile_from_function,
    write_wall_profile,
    zeta_of_profile,
)

NOCOMP = Activation(compensate=False)


def wavy(r0=R_TOUCH * 4.5, amp=0.3, k=1 / 7.0, z0=-40.0, z1=40.0, n=23):
    """A non-linear, non-uniformly sampled wall around r0."""
    z = np.linspace(z0, z1, n)
    z[1:-1] += 0.3 * (z[1] - z[0]) * np.sin(np.arange(1, n - 1))     # uneven spacing
    return WallProfile(z, r0 + amp * np.sin(k * z + 0.4))


def test_interpolant_is_scipys_pchip_and_constant_beyond_the_ends():
    from scipy.interpolate import PchipInterpolator
    p = wavy()
    z, r = np.asarray(p.z), np.asarray(p.r)
    x = np.linspace(z[0], z[-1], 2001)
    f = PchipInterpolator(z, r)
    assert np.abs(p.radius(x) - f(x)).max() <= 1e-13
    assert np.abs(p.slope(x[:-1]) - f.derivative()(x[:-1])).max() <= 1e-12   # 0 from z_{n-1} on
    # C¹ at the samples: one-sided slopes agree
    e = 1e-7
    assert np.abs(p.slope(z[1:-1] - e) - p.slope(z[1:-1] + e)).max() <= 1e-6
    assert p.radius(-1e3) == r[0] and p.radius(1e3) == r[-1] and p.slope(1e3) == 0.0
    # a line is reproduced exactly, whatever the sampling
    q = WallProfile([-50.0, -10.0, 3.0, 60.0], [4.0 - 0.01 * 50, 4.0 - 0.1, 4.03, 4.6])
    assert np.abs(q.radius(x / 2) - (4.0 + 0.01 * x / 2)).max() <= 1e-14


def test_gradient_with_a_nonlinear_profile_matches_finite_differences():
    """float64 FD of R_Δt (every wall term: contact, friction, plug) for profile cells,
    an untapered and a tapered cell in the same PROFILE batch (their offset is 0)."""
    kw = dict(rest_shear=0.0, activation=NOCOMP, mu_bar=1e-3, zeta=1e-3)
    cells = [Cell(wall_profile=wavy(), **kw),
             Cell(wall_profile=wavy(amp=0.5, k=1 / 5.0, z0=-15.0, z1=12.0, n=9), **kw),
             Cell(confinement=R_TOUCH, taper=0.01, **kw)]
    b = make_batch(cells, numerics(n_el=6), device="cpu")
    assert b.features.profile
    s = StepSolver(b)
    x, xold = states(b, np.random.default_rng(5), amp=0.5)
    _, g = s.value_and_grad(x, xold, STEP)
    assert np.all(b["kappa"].numpy().max(axis=1) > 0.0)           # all touch at Xⁿ
    gfd = fd_projected_gradient(s, x, xold)
    for c in range(3):
        err = np.abs(gfd[c] - g[c]).max() / np.abs(gfd[c]).max()
        assert err < 1e-6, (c, err)


def _run(cells, steps=6):
    from warp_metaboly.simulate import Simulation
    num = Numerics(n_el=8, steps_per_cycle=20, cycles=0.3, squeeze_cycles=0.15,
                   ramp_cycles=0.1, output_every=1)
    sim = Simulation(cells, num, "cpu")
    sim.relax_rest_shape(4)
    out = []
    for k in range(steps):
        sim.solver.step(k)
        out.append(sim.batch.state())
    return np.array(out), sim.solver.status.numpy()


def test_a_linear_profile_is_the_taper_and_a_flat_one_the_uniform_tube():
    """Through the squeeze (D9) into contact: the same states to 1e-9 µm. The taper runs
    in a batch without the profile feature (the original code), the profiles in one with."""
    tau = 5e-4
    ref, st0 = _run([Cell(confinement=0.9, taper=tau), Cell(confinement=0.9)])
    prof = [Cell(wall_profile=taper_as_profile(0.9, tau, z0=-400.0, z1=400.0, n=7)),
            Cell(wall_profile=WallProfile((-90.0, 10.0, 100.0), (4.05, 4.05, 4.05)))]
    got, st1 = _run(prof)
    assert np.all(st0 == 1) and np.all(st1 == 1)
    assert np.abs(got - ref).max() <= 1e-9, np.abs(got - ref).max()
    assert np.abs(ref[:, 0] - ref[:, 1]).max() > 1e-3          # the taper did matter
    assert np.abs(ref[:, 0, 1::4]).max() < 350.0                 # inside the samples


def test_penetration_check_follows_the_profile():
    """The NumPy twin of k_penetration measures ρ − r(z) against the profile."""
    p = WallProfile((-30.0, 0.0, 30.0), (5.0, 4.05, 5.0))
    cells = [Cell(wall_profile=p), Cell(confinement=0.9)]
    b = make_batch(cells, numerics(), device="cpu")
    s = StepSolver(b)
    x = b.initial_state().astype(float).reshape(2, b.n_ctrl, 4)
    s.prepare(STEP)
    I = b.n_ctrl // 2
    x[:, I, 1] = 20.0                                  # a control point at z = 20 µm
    x[:, I, 0] = 5.25                                  # 1.2 µm beyond r = 4.05 (bound 1 µm)
    b.set_state(x.reshape(2, -1))
    pen = s.penetration_exceeded()
    assert not pen[0] and pen[1]                       # r(20) ≈ 4.47 for the profile
    import warp as wp

    from warp_metaboly import solver as S
    status = wp.array(np.ones(2, dtype=np.int32), dtype=wp.int32, device="cpu")
    wp.launch(s.SK["k_penetration"], dim=2, inputs=[b["x"], b["stepv"], b["cellp"], b["wall"],
              b.n_ctrl, S.PENETRATION_DELTAS, S.PENETRATION_REL, status], device="cpu")
    assert list(status.numpy()) == [S.CONVERGED, S.PENETRATED]


def test_zeta_of_a_profile_is_eq21_of_the_si():
    """ζ = 8η∫r⁻⁴dz in nN·s/µm⁵: the cone's closed form, the same integral of the
    interpolant by quadrature, and the SI's order of magnitude for a pulled capillary."""
    cone = taper_as_profile(1.0, 1e-3, z0=0.0, z1=2000.0)
    zc = zeta_of_profile(cone)
    assert zc == pytest.approx(T.taper_resistance(4.5, 6.5, 2000.0, units="um-s-nN"),
                               rel=1e-12)
    p = wavy(r0=6.0, amp=1.0, z0=-300.0, z1=300.0, n=31)
    # reference: Gauss–Legendre on every interval of the interpolant (smooth there)
    gx, gw = np.polynomial.legendre.leggauss(20)
    e = np.linspace(-300.0, 300.0, 4 * 30 + 1)
    e = np.unique(np.concatenate([e, p.z]))
    mid, half = 0.5 * (e[1:] + e[:-1]), 0.5 * np.diff(e)
    xs = (mid[:, None] + half[:, None] * gx[None, :]).ravel()
    exact = 8e-6 * float(np.sum((half[:, None] * gw[None, :]).ravel() * p.radius(xs) ** -4.0))
    errs = [abs(zeta_of_profile(p, refine=n) / exact - 1.0) for n in (64, 256)]
    assert errs[1] < 2e-6 and errs[0] / errs[1] == pytest.approx(16.0, rel=0.1)  # O(refine⁻²)
    assert zeta_of_profile(p) == zeta_of_profile(p, refine=256)                  # the default
    # the contact region left out (Eq. 21, left side) lowers ζ by its share
    part = zeta_of_profile(p, x_cell=0.0, lc=20.0)
    assert 0.9 * exact < part < exact
    # a capillary tapering from 20 to 4.5 µm (radius 10 → 4.5) over 2.5 mm: ~5e16 N·s/m⁵
    si = zeta_of_profile(wall_profile_from_function(lambda z: 10.0 - 5.5 * z / 2500.0,
                                                    0.0, 2500.0, 3))
    assert 1e-5 < si < 1e-4                             # 1e16 – 1e17 N·s/m⁵
    Cell(wall_profile=p, zeta=zeta_of_profile(p)).validate()


def test_profiles_from_files_and_toml_round_trip(tmp_path):
    p = wavy(r0=4.5)
    npz = write_wall_profile(tmp_path / "w.npz", p)
    csv = tmp_path / "w.csv"
    csv.write_text("z_mm, r_mm\n" + "".join(f"{a / 1e3!r}, {b / 1e3!r}\n"
                                             for a, b in zip(p.z, p.r)))
    assert load_wall_profile(npz).r == p.r
    q = load_wall_profile(csv, unit="mm")
    assert np.allclose(q.z, p.z, rtol=1e-14) and np.allclose(q.r, p.r, rtol=1e-14)
    z_txt = ", ".join(repr(v) for v in p.z)
    r_txt = ", ".join(repr(v) for v in p.r)
    cfg = load_config(f'[[cell]]\nname = "arrays"\n[cell.wall_profile]\nz = [{z_txt}]\n'
                      f'r = [{r_txt}]\n'
                      f'[[cell]]\nname = "file"\n[cell.wall_profile]\nfile = "{npz}"\n'
                      f'[[cell]]\nname = "csv"\n[cell.wall_profile]\nfile = "{csv}"\n'
                      f'unit = "mm"\n'
                      f'[[cell]]\nname = "tube"\nconfinement = 1.0\n')
    a, f, c, tube = cfg.cells
    assert a.wall_profile == p and f.wall_profile.r == p.r and f.wall_profile.source == npz
    assert np.allclose(c.wall_profile.r, p.r, rtol=1e-14)
    assert tube.wall_profile is None and a.confinement is None
    assert a.wall_confinement == pytest.approx(p.radius(0.0) / 4.5)
    assert load_config(dump_toml(cfg.raw)) == cfg                 # samples kept in the raw
    # the store's coordinates: confinement and radius at z = 0
    from warp_metaboly.store import cell_coords
    cc = cell_coords(cfg.cells, cfg.names)
    assert cc["capillary_radius"][0] == pytest.approx(p.radius(0.0))
    assert cc["confinement"][0] == pytest.approx(p.radius(0.0) / 4.5)


def test_speed_against_the_local_confinement_along_a_taper(tmp_path):
    """A cell crawling along a taper given as a profile: ``run`` → ``analyze`` (the
    (cell, cycle) local_confinement in the store) → the figure; the local d_cap/d_cell
    follows r(z̄)/b at each cycle's mean centroid."""
    from warp_metaboly.cli import main
    from warp_metaboly.gait import analyze, speed_vs_local_confinement
    from warp_metaboly.store import read_store
    p = taper_as_profile(1.0, 2e-3, z0=-200.0, z1=200.0, n=5)
    npz = write_wall_profile(tmp_path / "taper.npz", p)
    cfg = tmp_path / "profile.toml"
    cfg.write_text("[numerics]\nn_el = 8\nsteps_per_cycle = 40\ncycles = 2.0\n"
                   "squeeze_cycles = 0.25\nramp_cycles = 0.25\n"
                   f'[[cell]]\nname = "taper profile"\n[cell.wall_profile]\nfile = "{npz}"\n')
    store = str(tmp_path / "p.zarr")
    assert main(["run", str(cfg), "--out", store, "--device", "cpu"]) == 0
    g = analyze(store)
    s = speed_vs_local_confinement(store)
    assert s["speed"].shape == (1, 2) and np.all(s["gait_valid"])
    zbar = s["cycle_centroid"][0]
    assert np.allclose(s["local_confinement"][0], (4.5 + 2e-3 * zbar) / 4.5, rtol=1e-12)
    assert np.allclose(s["speed"], g["speed"], equal_nan=True)
    d = read_store(store)
    assert np.allclose(d["local_confinement"], s["local_confinement"])
    # each cycle in its own length: the mean of max z - min z over that cycle's frames
    F = int(g["frames_per_cycle"][0])
    own = [np.mean(np.ptp(d["z"][0, k * F:(k + 1) * F], axis=1)) for k in range(2)]
    assert np.allclose(s["cycle_length"][0], own, rtol=1e-12)
    assert np.allclose(d["cycle_length"][0], own, rtol=1e-12)
    assert g["body_length"][0] == pytest.approx(own[-1], rel=1e-12)
    assert np.allclose(s["body_lengths_per_cycle"][0], s["speed"][0] * g["period"][0] / own)
    assert abs(np.mean(s["speed"])) > 0.01                       # it moves along the wall
    out = tmp_path / "figs"
    assert main(["plot", store, "--out", str(out), "--kind", "local"]) == 0
    assert (out / "p_speed_vs_local_confinement.png").is_file()
    from warp_metaboly.figures import kymograph
    kymograph(d, tmp_path / "k.png")


def test_features_and_the_wall_of_a_cell():
    from warp_metaboly.batch import features_for
    p = wavy(r0=4.5)
    assert features_for([Cell(wall_profile=p)]).profile
    assert not features_for([Cell(confinement=1.0, taper=0.01)]).profile
    c = Cell(wall_profile=p)
    assert c.has_wall and c.capillary_radius == pytest.approx(p.radius(0.0))
    assert np.allclose(c.wall_radius([0.0, 10.0]), p.radius(np.array([0.0, 10.0])))
    assert Cell(confinement=1.0, taper=0.01).wall_radius(10.0) == pytest.approx(4.6)
    assert math.isinf(Cell().wall_radius(0.0))
    with pytest.raises(ConfigError):
        wall_profile_from_function(lambda z: 4.5 - z, 0.0, 10.0, 5)     # too steep


def test_a_sweep_over_wall_profiles_has_coordinates():
    """Sweep points of profile cells: a wall_profile label and confinement r(0)/b."""
    from warp_metaboly.sweep import load_sweep, point_coords
    spec = load_sweep('[grid]\nwall_profile = [{z = [-50.0, 50.0], r = [4.5, 4.5], '
                      'source = "tube"}, {z = [-50.0, 50.0], r = [5.4, 6.3]}, "none"]\n')
    c = point_coords(spec)
    np.testing.assert_allclose(c["confinement"][0], [1.0, 1.3, np.inf])
    labels = list(c["wall_profile"][0])
    assert labels[0].startswith("tube [") and labels[1].startswith("profile [")
    assert labels[2] == ""
    assert len(set(spec.config.names)) == 3
