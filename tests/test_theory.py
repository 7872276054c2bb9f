"""Tests of warp_metaboly.theory (SI Notes 1–4) and its CLI.

Reference values are computed here independently of the library (hand algebra, other
quadratures, scipy.stats, mpmath, Fresnel integrals) or are the numbers printed in the SI.
"""
from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from warp_metaboly import cli_theory
from warp_metaboly import theory as T
from warp_metaboly.params import ConfigError

UM = 1e-6


# ----------------------------------------------------------------------------------------
# Note 4: power phase
# ----------------------------------------------------------------------------------------

def _residuals_34_38(pp: T.PowerPhase, r: float) -> np.ndarray:
    """Eqs. (34)–(38) transcribed from the SI, independently of power_phase_system."""
    cs = math.cos(pp.theta_star)
    r0 = r * cs
    c, xi = pp.c, pp.xi
    return np.array([
        (xi * pp.v_s + pp.v_f) / (1 + xi),                               # (34), scaled
        pp.v_b - (pp.v_s + c * cs),                                      # (35)
        pp.v - (pp.v_s + pp.dl_dt),                                      # (36)
        (2 * math.pi * (r - r0) * c * cs + 2 * math.pi * r0 * pp.dl_dt) / (2 * math.pi * r),
        (math.pi * r**2 * pp.v_f - math.pi * (r**2 - r0**2) * pp.v_b - math.pi * r0**2 * pp.v)
        / (math.pi * r**2),                                              # (38)
    ])


def test_power_phase_hand_values_theta60_xi1():
    # cos 60° = 1/2, ξ = 1, c = −1: (39) v_s = ½·½·½ = 1/8, (40) v_f = −1/8,
    # (41) v = (1 + ¼)·½ = 5/8, (42) v_b = −(½+1)/2·½ = −3/8, (43) dl/dt = ½.
    pp = T.power_phase(math.pi / 3, -1.0, 1.0)
    assert pp.v_s == pytest.approx(0.125, abs=1e-15)
    assert pp.v_f == pytest.approx(-0.125, abs=1e-15)
    assert pp.v == pytest.approx(0.625, abs=1e-15)
    assert pp.v_b == pytest.approx(-0.375, abs=1e-15)
    assert pp.dl_dt == pytest.approx(0.5, abs=1e-15)
    n = pp.normalized()
    assert n["v"] == pytest.approx(0.625) and n["v_f"] == pytest.approx(-0.125)


@settings(max_examples=300, deadline=None)
@given(theta=st.floats(1e-3, math.pi / 2 - 1e-3),
       log_xi=st.floats(-9, 9),
       c=st.floats(0.01, 100).flatmap(lambda m: st.sampled_from([m, -m])),
       r=st.floats(1e-7, 1e2))
def test_closed_form_equals_linear_solve(theta, log_xi, c, r):
    xi = 10.0 ** log_xi
    a = T.power_phase(theta, c, xi, r=r)
    b = T.power_phase_numeric(theta, c, xi, r=r)
    for k in T.POWER_PHASE_UNKNOWNS:
        assert abs(getattr(a, k) - getattr(b, k)) <= 1e-12 * abs(c), k
    # and the closed form satisfies the SI's equations as printed
    assert np.max(np.abs(_residuals_34_38(a, r))) <= 1e-13 * abs(c)


@pytest.mark.parametrize("theta_deg", [5, 30, 45, 70, 89])
@pytest.mark.parametrize("xi", [0.0, 1e-6, 0.3, 1.0, 7.0, 1e6, math.inf])
def test_closed_form_equals_linear_solve_grid(theta_deg, xi):
    th = math.radians(theta_deg)
    a = T.power_phase(th, -2.5, xi)
    b = T.power_phase_numeric(th, -2.5, xi, r=4.5e-6)
    for k in T.POWER_PHASE_UNKNOWNS:
        assert abs(getattr(a, k) - getattr(b, k)) <= 1e-12 * 2.5, k


def test_linear_solve_does_not_depend_on_r():
    th = math.radians(37)
    ref = T.power_phase_numeric(th, -1.0, 0.7, r=1.0)
    for r in (1e-6, 3.0, 1e4):
        pp = T.power_phase_numeric(th, -1.0, 0.7, r=r)
        assert pp.r0 == pytest.approx(r * math.cos(th))
        for k in T.POWER_PHASE_UNKNOWNS:
            assert getattr(pp, k) == pytest.approx(getattr(ref, k), abs=1e-14)


@pytest.mark.parametrize("theta_deg", [10, 40, 60, 85])
def test_limits_44_45_recovered_numerically(theta_deg):
    th, c = math.radians(theta_deg), -1.3
    cs = math.cos(th)
    # Eq. (44), ξ → ∞, transcribed from the SI
    hi = T.power_phase_numeric(th, c, 1e9)
    assert hi.v == pytest.approx(-(1 - cs) * c, abs=1e-8)
    assert hi.v_s == pytest.approx(0.0, abs=1e-8)
    assert hi.v_f == pytest.approx((1 - cs) * cs * c, abs=1e-8)
    # Eq. (45), ξ → 0
    lo = T.power_phase_numeric(th, c, 1e-9)
    assert lo.v == pytest.approx(-(1 - cs**2) * c, abs=1e-8)
    assert lo.v_s == pytest.approx(-(1 - cs) * cs * c, abs=1e-8)
    assert lo.v_f == pytest.approx(0.0, abs=1e-8)
    # the library's limit objects agree, also on v_b and dl/dt, and the approach is O(1/ξ)
    for pp, lim in ((hi, T.power_phase_limit(th, c, "friction")),
                    (lo, T.power_phase_limit(th, c, "hydraulic"))):
        for k in T.POWER_PHASE_UNKNOWNS:
            assert abs(getattr(pp, k) - getattr(lim, k)) < 1e-8 * abs(c), k
    # ξ = 0 and ξ = ∞ are exact
    for xi, name in ((math.inf, "friction"), (0.0, "hydraulic")):
        a, b = T.power_phase(th, c, xi), T.power_phase_limit(th, c, name)
        for k in T.POWER_PHASE_UNKNOWNS:
            assert getattr(a, k) == pytest.approx(getattr(b, k), abs=1e-15)


def test_intermediate_xi_between_limits():
    # SI: "in the general case, the cell, sliding, and fluid velocities are intermediate"
    th, c = math.radians(50), -1.0
    hi, lo = T.power_phase_limit(th, c, "friction"), T.power_phase_limit(th, c, "hydraulic")
    for xi in np.logspace(-4, 4, 33):
        pp = T.power_phase(th, c, float(xi))
        for k in ("v", "v_s", "v_f"):
            a, b = sorted((getattr(hi, k), getattr(lo, k)))
            assert a - 1e-15 <= getattr(pp, k) <= b + 1e-15


def test_friction_ratio_eq33_and_units():
    mu, lc, zeta, r = 1e4, 10 * UM, 5e16, 4.5 * UM
    alpha = zeta * r**2                                   # Eq. (31)
    assert T.friction_ratio(mu, lc, zeta, r) == pytest.approx(2 * mu * lc / (alpha * r))
    assert T.friction_ratio(mu, lc, zeta, r) == pytest.approx(0.0438957, rel=1e-5)
    # dimensionless: the same in µm–s–nN
    xi_um = T.friction_ratio(T.convert(mu, "friction"), 10.0, T.convert(zeta, "resistance"), 4.5)
    assert xi_um == pytest.approx(T.friction_ratio(mu, lc, zeta, r), rel=1e-12)
    assert T.friction_ratio(mu, lc, 0.0, r) == math.inf


@pytest.mark.parametrize("theta", [0.0, -0.1, math.pi / 2, 2.0, float("nan")])
def test_power_phase_rejects_theta_outside_open_interval(theta):
    with pytest.raises(ConfigError, match="theta_star"):
        T.power_phase(theta, -1.0, 1.0)
    with pytest.raises(ConfigError, match="theta_star"):
        T.power_phase_numeric(theta, -1.0, 1.0)


def test_power_phase_rejects_bad_xi_r_c():
    with pytest.raises(ConfigError, match="xi"):
        T.power_phase(0.5, -1.0, -1e-3)
    with pytest.raises(ConfigError, match="r = -1"):
        T.power_phase(0.5, -1.0, 1.0, r=-1.0)
    with pytest.raises(ConfigError, match="c"):
        T.power_phase(0.5, float("inf"), 1.0)
    with pytest.raises(ConfigError, match="limit"):
        T.power_phase_limit(0.5, -1.0, "neither")
    err = pytest.raises(ConfigError, T.power_phase, 2.0, -1.0, 1.0).value
    assert isinstance(err, ValueError) and err.field == "theta_star" and err.value == 2.0


def test_plot_power_phase_png(tmp_path):
    path = T.plot_power_phase(tmp_path / "fig" / "pp.png", theta_stars_deg=(20, 45, 70))
    import os
    assert os.path.getsize(path) > 10_000
    with open(path, "rb") as fh:
        assert fh.read(8) == b"\x89PNG\r\n\x1a\n"


def test_plot_power_phase_on_axes():
    from matplotlib.figure import Figure
    fig = Figure()
    ax = fig.subplots()
    assert T.plot_power_phase(ax, theta_stars_deg=(30,)) is ax
    assert len(ax.lines) == 3                             # v, v_s, v_f for one θ*
    y = ax.lines[0].get_ydata()                           # v/|c| at small → large ξ
    cs = math.cos(math.radians(30))
    assert y[0] == pytest.approx(1 - cs**2, rel=1e-2) and y[-1] == pytest.approx(1 - cs, rel=1e-2)


# ----------------------------------------------------------------------------------------
# Note 2: hydraulic resistance and friction fit
# ----------------------------------------------------------------------------------------

def _cone_integral(r0, r1, L):
    # ∫₀ᴸ (r0 + s x)⁻⁴ dx = (r0⁻³ − r1⁻³)/(3s), s = (r1 − r0)/L (independent algebra)
    s = (r1 - r0) / L
    return (r0**-3 - r1**-3) / (3 * s)


def test_taper_samples_function_and_closed_form_agree():
    r0, r1, L, eta = 12 * UM, 4 * UM, 3e-3, 1e-3
    ref = 8 * eta * _cone_integral(r0, r1, L)
    x, r = T.taper_profile(r0, r1, L)
    assert T.hydraulic_resistance(x, r).zeta_approx == pytest.approx(ref, rel=1e-12)
    x, r = T.taper_profile(r0, r1, L, n=17)
    assert T.hydraulic_resistance(x, r).zeta == pytest.approx(ref, rel=1e-12)
    assert T.taper_resistance(r0, r1, L) == pytest.approx(ref, rel=1e-12)
    fn = T.hydraulic_resistance_fn(lambda t: r0 + (r1 - r0) * t / L, L)
    assert fn.zeta_approx == pytest.approx(ref, rel=1e-10)
    assert fn.zeta_exact is None and fn.zeta == fn.zeta_approx


def test_contact_exclusion_uniform_tube():
    r, L, lc, eta = 4.5 * UM, 2e-3, 10 * UM, 1e-3
    x = np.array([0.0, 0.4e-3, 1.1e-3, L])
    res = T.hydraulic_resistance(x, np.full(4, r), x_cell=1.0e-3, lc=lc)
    assert res.zeta_approx == pytest.approx(8 * eta * L / r**4, rel=1e-13)
    assert res.zeta_exact == pytest.approx(8 * eta * (L - lc) / r**4, rel=1e-13)
    assert res.contact_fraction == pytest.approx(lc / L, rel=1e-10)
    assert res.r_cell == pytest.approx(r)


def test_exponential_profile_samples_and_function():
    # r = r0 e^{−x/λ}: ∫_a^b r⁻⁴ = λ (e^{4b/λ} − e^{4a/λ}) / (4 r0⁴)
    r0, lam, L, eta = 10 * UM, 2e-3, 2e-3, 1e-3
    x_cell, lc = 1.5e-3, 30 * UM

    def I(a, b):
        return lam * (math.exp(4 * b / lam) - math.exp(4 * a / lam)) / (4 * r0**4)
    full = 8 * eta * I(0, L)
    exact = 8 * eta * (I(0, x_cell - lc / 2) + I(x_cell + lc / 2, L))
    fn = T.hydraulic_resistance_fn(lambda t: r0 * math.exp(-t / lam), L, x_cell=x_cell, lc=lc)
    assert fn.zeta_approx == pytest.approx(full, rel=1e-10)
    assert fn.zeta_exact == pytest.approx(exact, rel=1e-10)
    xs = np.linspace(0, L, 2001)        # a "measured" profile: piecewise linear, O(h²)
    smp = T.hydraulic_resistance(xs, r0 * np.exp(-xs / lam), x_cell=x_cell, lc=lc)
    assert smp.zeta_approx == pytest.approx(full, rel=1e-5)
    assert smp.zeta_exact == pytest.approx(exact, rel=1e-5)
    assert smp.zeta_approx != pytest.approx(full, rel=1e-9)   # it is an approximation


def test_hydraulic_resistance_units():
    x, r = T.taper_profile(10 * UM, 4 * UM, 2e-3)
    si = T.hydraulic_resistance(x, r, x_cell=1.9e-3, lc=20 * UM)
    um = T.hydraulic_resistance(x / UM, r / UM, x_cell=1.9e3, lc=20.0, units="um-s-nN")
    assert um.eta == pytest.approx(1e-6)                 # water in nN·s/µm²
    assert um.zeta_exact == pytest.approx(si.zeta_exact * 1e-21, rel=1e-12)
    assert um.zeta_approx == pytest.approx(si.zeta_approx * 1e-21, rel=1e-12)


def test_hydraulic_bad_input():
    x = np.linspace(0, 1e-3, 5)
    with pytest.raises(ConfigError, match=r"r\[2\]"):
        T.hydraulic_resistance(x, [4e-6, 4e-6, 0.0, 4e-6, 4e-6])
    with pytest.raises(ConfigError, match=r"r\[0\]"):
        T.hydraulic_resistance(x, [-4e-6, 4e-6, 4e-6, 4e-6, 4e-6])
    with pytest.raises(ConfigError, match=r"len\(r\)"):
        T.hydraulic_resistance(x, [4e-6] * 4)
    with pytest.raises(ConfigError, match=r"x\[3\]"):
        T.hydraulic_resistance([0, 1e-4, 2e-4, 2e-4, 3e-4], [4e-6] * 5)
    with pytest.raises(ConfigError, match="x_cell"):
        T.hydraulic_resistance(x, [4e-6] * 5, x_cell=1e-3, lc=20e-6)   # contact sticks out
    with pytest.raises(ConfigError, match="together"):
        T.hydraulic_resistance(x, [4e-6] * 5, x_cell=5e-4)
    with pytest.raises(ConfigError, match="radius"):
        T.hydraulic_resistance_fn(lambda t: 4e-6 - 1e-2 * t, 1e-3)     # r < 0 at the end
    with pytest.raises(ConfigError, match="r0"):
        T.taper_resistance(-1e-6, 4e-6, 1e-3)
    with pytest.raises(ConfigError, match="units"):
        T.hydraulic_resistance(x, [4e-6] * 5, units="cgs")


def _synthetic(mu, r, lc, zeta, rel_noise, rng, pressures=(40, 80, 120, 160, 200), reps=4,
               absolute=False):
    p = np.repeat(np.asarray(pressures, float), reps)
    k = 2 * lc * mu / r + r**2 * zeta                      # Eq. (22), written out here
    v = p / k
    scale = np.mean(v) if absolute else v                  # constant or proportional noise
    return p, v + rel_noise * scale * rng.standard_normal(p.size)


@pytest.mark.parametrize("regress", ["v_on_p", "p_on_v"])
@pytest.mark.parametrize("fit_intercept", [False, True])
def test_friction_fit_noise_free_exact(regress, fit_intercept):
    mu, r, lc, zeta = 3.7e4, 4.2 * UM, 18 * UM, 5e16
    p, v = _synthetic(mu, r, lc, zeta, 0.0, np.random.default_rng(0))
    f = T.fit_wall_friction(p, v, r=r, lc=lc, zeta=zeta, regress=regress,
                            fit_intercept=fit_intercept)
    assert f.mu_wall == pytest.approx(mu, rel=1e-9)
    assert f.slope == pytest.approx(2 * lc * mu / r + r**2 * zeta, rel=1e-12)
    assert f.friction_slope + f.hydraulic_slope == pytest.approx(f.slope, rel=1e-12)
    assert f.mu_wall_se < 1e-6 * mu
    assert abs(f.intercept) < 1e-6


def test_friction_fit_recovers_note2_range():
    # Three confinements, µ_wall spanning the SI's measured range 1e4–1e5 Pa·s/m, four
    # repeats per pressure as in Supp. Fig. 2c, 3 % velocity noise: the known answer must
    # come back within 4 standard errors, and the fitted set must span 1e4–1e5.
    rng = np.random.default_rng(2019)
    cases = [(1e4, 4.5 * UM, 10 * UM), (3e4, 4.0 * UM, 20 * UM), (1e5, 3.5 * UM, 30 * UM)]
    fitted = []
    for mu, r, lc in cases:
        p, v = _synthetic(mu, r, lc, 5e16, 0.03, rng)
        f = T.fit_wall_friction(p, v, r=r, lc=lc)        # ζ defaults to the SI's 5e16
        assert f.zeta == 5e16 and f.dof == p.size - 1
        assert abs(f.mu_wall - mu) < 4 * f.mu_wall_se
        assert f.mu_wall_se < 0.35 * mu
        fitted.append(f.mu_wall)
    assert 0.5e4 < fitted[0] < 2e4 and 0.5e5 < fitted[2] < 2e5
    assert fitted[0] < fitted[1] < fitted[2]


@pytest.mark.parametrize("errors", ["absolute", "relative"])
def test_friction_fit_standard_error_is_calibrated(errors):
    # The reported SE must match the actual scatter of µ̂ over repeated experiments when
    # the noise model is the one assumed. Proportional noise fitted by plain OLS gives a
    # too-small SE (~1/1.36 of the scatter), which is why errors="relative" exists.
    mu, r, lc = 5e4, 4 * UM, 25 * UM
    ratios = {}
    for assumed in ("absolute", "relative"):
        rng = np.random.default_rng(7)
        est, se = [], []
        for _ in range(400):
            p, v = _synthetic(mu, r, lc, 5e16, 0.05, rng, absolute=(errors == "absolute"))
            f = T.fit_wall_friction(p, v, r=r, lc=lc, errors=assumed)
            est.append(f.mu_wall)
            se.append(f.mu_wall_se)
        ratios[assumed] = np.std(est, ddof=1) / np.mean(se)
        assert abs(np.mean(est) - mu) < 4 * np.std(est) / math.sqrt(len(est))
    assert 0.88 < ratios[errors] < 1.12
    if errors == "relative":
        assert ratios["absolute"] > 1.2


def test_friction_fit_matches_scipy_linregress():
    from scipy.stats import linregress
    rng = np.random.default_rng(3)
    p, v = _synthetic(2e4, 4.5 * UM, 12 * UM, 5e16, 0.05, rng)
    v = v + 2e-6                                            # an offset to fit
    lr = linregress(v, p)
    f = T.fit_wall_friction(p, v, r=4.5 * UM, lc=12 * UM, regress="p_on_v", fit_intercept=True)
    assert f.slope == pytest.approx(lr.slope, rel=1e-10)
    assert f.slope_se == pytest.approx(lr.stderr, rel=1e-8)
    assert f.intercept == pytest.approx(lr.intercept, rel=1e-8)
    assert f.intercept_se == pytest.approx(lr.intercept_stderr, rel=1e-8)
    # v on p: slope and its SE by the delta method from linregress(p, v)
    lr2 = linregress(p, v)
    g = T.fit_wall_friction(p, v, r=4.5 * UM, lc=12 * UM, fit_intercept=True)
    assert g.slope == pytest.approx(1 / lr2.slope, rel=1e-10)
    assert g.slope_se == pytest.approx(lr2.stderr / lr2.slope**2, rel=1e-8)
    assert g.intercept == pytest.approx(-lr2.intercept / lr2.slope, rel=1e-8)


def test_friction_fit_zeta_se_and_units():
    rng = np.random.default_rng(5)
    r, lc = 4 * UM, 20 * UM
    p, v = _synthetic(4e4, r, lc, 5e16, 0.02, rng)
    f0 = T.fit_wall_friction(p, v, r=r, lc=lc)
    f1 = T.fit_wall_friction(p, v, r=r, lc=lc, zeta_se=1e16)
    assert f1.mu_wall_se == pytest.approx(r / (2 * lc) * math.hypot(f0.slope_se, r**2 * 1e16))
    fu = T.fit_wall_friction(T.convert(p, "pressure"), T.convert(v, "velocity"), r=4.0, lc=20.0,
                             units="um-s-nN")
    assert fu.zeta == pytest.approx(5e-5)
    assert fu.mu_wall == pytest.approx(f0.mu_wall * 1e-9, rel=1e-9)
    assert fu.mu_wall_se == pytest.approx(f0.mu_wall_se * 1e-9, rel=1e-9)


def test_friction_fit_bad_input():
    with pytest.raises(ConfigError, match=r"len\(v_cell\)"):
        T.fit_wall_friction([1, 2, 3], [1e-6, 2e-6], r=4e-6, lc=1e-5)
    with pytest.raises(ConfigError, match="r = -4e-06"):
        T.fit_wall_friction([1, 2, 3], [1e-6, 2e-6, 3e-6], r=-4e-6, lc=1e-5)
    with pytest.raises(ConfigError, match="lc"):
        T.fit_wall_friction([1, 2, 3], [1e-6, 2e-6, 3e-6], r=4e-6, lc=0.0)
    with pytest.raises(ConfigError, match="regress"):
        T.fit_wall_friction([1, 2, 3], [1e-6, 2e-6, 3e-6], r=4e-6, lc=1e-5, regress="x")
    with pytest.raises(ConfigError, match="p_in"):
        T.fit_wall_friction([1, 2], [1e-6, 2e-6], r=4e-6, lc=1e-5, fit_intercept=True)


def test_plot_friction_fit_png(tmp_path):
    rng = np.random.default_rng(1)
    fits = [T.fit_wall_friction(*_synthetic(mu, r, lc, 5e16, 0.03, rng), r=r, lc=lc)
            for mu, r, lc in [(1e4, 4.5 * UM, 10 * UM), (1e5, 3.5 * UM, 30 * UM)]]
    path = T.plot_friction_fit(str(tmp_path / "fric.png"), fits)
    import os
    assert os.path.getsize(path) > 10_000


# ----------------------------------------------------------------------------------------
# Note 3: flagellar feasibility
# ----------------------------------------------------------------------------------------

def test_drag_factor_against_mpmath():
    mpmath = pytest.importorskip("mpmath")
    mpmath.mp.dps = 50
    for e in (1e-6, 1e-3, 0.05, 0.0999, 0.1, 0.1001, 0.5, 0.9, 0.983666610188635, 0.999):
        E = mpmath.mpf(e)
        ref = 8 * E**3 / (3 * ((1 + E**2) * mpmath.log((1 + E) / (1 - E)) - 2 * E))
        assert T.spheroid_drag_factor(e) == pytest.approx(float(ref), rel=1e-13)
    assert T.spheroid_drag_factor(0.0) == 1.0              # sphere: Stokes drag


def test_note3_force_10_9_pN():
    ff = T.flagellar_force()
    # independent: 6πηa·v·χ with χ from the artanh form of Eq. (25)
    e = math.sqrt(1 - (4.5 / 25) ** 2)
    chi = 8 * e**3 / (3 * ((1 + e**2) * 2 * math.atanh(e) - 2 * e))
    assert ff.F_p == pytest.approx(6 * math.pi * 1e-3 * 25e-6 * 68e-6 * chi, rel=1e-12)
    assert round(ff.F_p * 1e12, 1) == 10.9                # SI prints 10.9 pN
    assert ff.F_p * 1e12 == pytest.approx(10.879, abs=1e-3)
    um = T.flagellar_force(units="um-s-nN")
    assert um.F_p == pytest.approx(ff.F_p * 1e9, rel=1e-12)   # N → nN


def test_note3_confined_velocities():
    F = T.flagellar_force().F_p
    (r1, lc1, mu1, printed1), (r2, lc2, mu2, printed2) = T.NOTE3_CASES
    v1 = T.confined_flagellar_velocity(r1, lc1, mu1)
    v2 = T.confined_flagellar_velocity(r2, lc2, mu2)
    # Eq. (28) by hand
    assert v1.v_cell == pytest.approx(F / (math.pi * (5e16 * r1**4 + 2 * r1 * lc1 * mu1)), rel=1e-12)
    assert v2.v_cell == pytest.approx(F / (math.pi * (5e16 * r2**4 + 2 * r2 * lc2 * mu2)), rel=1e-12)
    # The SI prints "~0.05 µm/s" for the second case: 0.0476 µm/s follows from its inputs.
    assert v2.v_cell / UM == pytest.approx(0.0476, abs=5e-4)
    assert round(v2.v_cell / UM, 2) == printed2 / UM == 0.05
    # The SI prints "~0.15 µm/s" for the first case, but its inputs give 0.165 µm/s (which
    # rounds to 0.17, 10 % above the printed value): we test what follows from the inputs,
    # and only that the printed value is within the SI's "~" (15 %).
    assert v1.v_cell / UM == pytest.approx(0.1653, abs=1e-4)
    assert abs(v1.v_cell - printed1) / printed1 < 0.15
    # force balance F_p + F_fluid + F_wall = 0 (Eq. 28)
    for v in (v1, v2):
        assert v.F_p + v.F_fluid + v.F_wall == pytest.approx(0.0, abs=1e-12 * v.F_p)
    assert v1.wall_share < 0.05 < 0.5 < v2.wall_share    # hydraulics vs friction dominated
    um = T.confined_flagellar_velocity(4.5, 10.0, 0.5e-5, units="um-s-nN")
    assert um.v_cell == pytest.approx(v1.v_cell / UM, rel=1e-12)


def test_note3_bad_input():
    with pytest.raises(ConfigError, match="r = -4"):
        T.confined_flagellar_velocity(-4e-6, 1e-5, 1e4)
    with pytest.raises(ConfigError, match="b"):
        T.flagellar_force(a=4e-6, b=5e-6)                 # oblate: not Eq. (25)
    with pytest.raises(ConfigError, match="mu_wall"):
        T.confined_flagellar_velocity(4e-6, 1e-5, -1.0)
    with pytest.raises(ConfigError, match="e"):
        T.spheroid_drag_factor(1.0)


# ----------------------------------------------------------------------------------------
# Note 1: strip sliding
# ----------------------------------------------------------------------------------------

def _clothoid(s, k0, k1):
    """Exact curve with κ(s) = k0 + k1 s from Fresnel integrals (θ(0) = 0, x(0) = 0)."""
    from scipy.special import fresnel
    s0, th0, sc = k0 / k1, -k0**2 / (2 * k1), math.sqrt(math.pi / k1)
    S, C = fresnel((s + s0) / sc)
    S0, C0 = fresnel(s0 / sc)
    return (sc * (math.cos(th0) * (C - C0) - math.sin(th0) * (S - S0)),
            sc * (math.cos(th0) * (S - S0) + math.sin(th0) * (C - C0)))


def _uneven(L, n, rng):
    # digitizing is never perfectly even: spacing varies by ±40 %
    h = 1 + 0.4 * rng.uniform(-1, 1, n - 1)
    return np.concatenate([[0.0], np.cumsum(h)]) * L / h.sum()


@pytest.mark.parametrize("n", [400, 1000])
@pytest.mark.parametrize("sign", [1, -1])
def test_strip_circular_arc(n, sign):
    rng = np.random.default_rng(n)
    R, L = 8 * UM, 30 * UM
    s = _uneven(L, n, rng)
    x, y = R * np.sin(s / R), sign * R * (1 - np.cos(s / R))
    res = T.strip_sliding(x, y, width=0.7 * UM)
    g_exact = sign * res.s / R
    assert np.max(np.abs(res.gamma - g_exact)) < 1e-6 * np.max(np.abs(g_exact))
    assert res.length == pytest.approx(L, rel=1e-9)
    assert res.s[0] == 0.0 and res.gamma[0] == 0.0
    mid = slice(len(res.s) // 10, -len(res.s) // 10)
    assert np.allclose(res.kappa[mid], sign / R, rtol=1e-5)
    assert np.allclose(res.sliding, 0.7 * UM * res.gamma)


@pytest.mark.parametrize("n", [500, 2000])
def test_strip_clothoid(n):
    rng = np.random.default_rng(n + 1)
    k0, k1, L = 0.02, 0.01, 30.0                            # 1/µm, 1/µm², µm
    s = _uneven(L, n, rng)
    x, y = _clothoid(s, k0, k1)
    # rotate and shift: γ must not depend on where the strip sits or points
    a = 0.7
    X, Y = 5 + np.cos(a) * x - np.sin(a) * y, -3 + np.sin(a) * x + np.cos(a) * y
    res = T.strip_sliding(X, Y, width=0.7, units="um-s-nN")
    g_exact = k0 * res.s + 0.5 * k1 * res.s**2
    assert np.max(np.abs(res.gamma - g_exact)) < 1e-6 * np.max(np.abs(g_exact))
    assert res.length == pytest.approx(L, rel=1e-9)
    # γ is the integral of the returned κ (Simpson on the output grid)
    from scipy.integrate import cumulative_simpson
    g_int = cumulative_simpson(res.kappa, x=res.s, initial=0.0)
    assert np.max(np.abs(g_int - res.gamma)) < 1e-6 * np.max(np.abs(res.gamma))
    mid = slice(len(res.s) // 10, -len(res.s) // 10)
    assert np.allclose(res.kappa[mid], k0 + k1 * res.s[mid], rtol=1e-4)


def test_strip_image_coordinates_and_scale():
    # the same arc in pixels (0.1 µm/pixel) with y downwards
    R, L, n = 8.0, 30.0, 600
    s = np.linspace(0, L, n)
    x, y = R * np.sin(s / R), R * (1 - np.cos(s / R))     # turns counter-clockwise, κ > 0
    ref = T.strip_sliding(x, y, units="um-s-nN")
    pix = T.strip_sliding(x / 0.1, -y / 0.1, scale=0.1, y_down=True, units="um-s-nN")
    assert np.allclose(pix.gamma, ref.gamma, atol=1e-9)
    flipped = T.strip_sliding(x / 0.1, y / 0.1, scale=0.1, y_down=True, units="um-s-nN")
    assert np.allclose(flipped.gamma, -ref.gamma, atol=1e-9)
    assert ref.width == pytest.approx(0.7)                # [D3] default in µm
    assert T.strip_sliding(x * UM, y * UM).width == pytest.approx(0.7e-6)


def test_strip_noisy_with_smoothing():
    rng = np.random.default_rng(11)
    R, L, n, sig = 8.0, 30.0, 400, 0.01
    s = np.linspace(0, L, n)
    x = R * np.sin(s / R) + sig * rng.standard_normal(n)
    y = R * (1 - np.cos(s / R)) + sig * rng.standard_normal(n)
    sm = T.strip_sliding(x, y, smoothing=2 * n * sig**2, units="um-s-nN")
    raw = T.strip_sliding(x, y, units="um-s-nN")
    err_sm = np.max(np.abs(sm.gamma - sm.s / R)) / (L / R)
    err_raw = np.max(np.abs(raw.gamma - raw.s / R)) / (L / R)
    assert err_sm < 2e-2
    assert err_raw > 5 * err_sm                           # interpolating noise is poor
    assert sm.rms_residual == pytest.approx(math.sqrt(2) * sig, rel=0.3)
    # a smoothing spline is not arc-length parametrized (it is shorter than the polyline):
    # γ must still be the integral of κ over the true arc length
    from scipy.integrate import cumulative_simpson
    g_int = cumulative_simpson(sm.kappa, x=sm.s, initial=0.0)
    assert np.max(np.abs(g_int - sm.gamma)) < 1e-5 * np.max(np.abs(sm.gamma))


def test_strip_duplicate_points_are_dropped():
    s = np.linspace(0, 20.0, 300)
    x, y = 10 * np.sin(s / 10), 10 * (1 - np.cos(s / 10))
    xd, yd = np.insert(x, 100, x[100]), np.insert(y, 100, y[100])
    a = T.strip_sliding(x, y, units="um-s-nN")
    b = T.strip_sliding(xd, yd, units="um-s-nN")
    assert np.allclose(a.gamma, b.gamma, atol=1e-12)


def test_strip_bad_input():
    x = np.linspace(0, 1e-5, 50)
    with pytest.raises(ConfigError, match=r"len\(y\)"):
        T.strip_sliding(x, x[:-1] ** 2)
    with pytest.raises(ConfigError, match="width"):
        T.strip_sliding(x, x**2, width=-1e-6)
    with pytest.raises(ConfigError, match="len"):
        T.strip_sliding(x[:4], x[:4] ** 2)                 # fewer than degree + 1 points
    with pytest.raises(ConfigError, match="smoothing"):
        T.strip_sliding(x, x**2, smoothing=-1.0)
    with pytest.raises(ConfigError, match=r"x\[3\]"):
        T.strip_sliding(np.where(np.arange(50) == 3, np.nan, x), x**2)


def test_plot_strip_png(tmp_path):
    s = np.linspace(0, 20.0, 200)
    res = T.strip_sliding(*_clothoid(s, 0.01, 0.01), units="um-s-nN")
    import os
    assert os.path.getsize(T.plot_strip(tmp_path / "strip.png", res)) > 5_000


# ----------------------------------------------------------------------------------------
# Units
# ----------------------------------------------------------------------------------------

def test_convert_factors_of_the_units_table():
    # docs/theory.md "Units": 1 Pa·s/m = 1e-9 nN·s/µm³, 1 N·s/m⁵ = 1e-21 nN·s/µm⁵, η 1e-3 → 1e-6
    assert T.convert(1.0, "friction") == pytest.approx(1e-9)
    assert T.convert(5e16, "resistance") == pytest.approx(5e-5)
    assert T.convert(1e-3, "viscosity") == pytest.approx(1e-6)
    assert T.convert(1.0, "pressure") == pytest.approx(1e-3)
    assert T.convert(1e-12, "force") == pytest.approx(1e-3)
    assert T.convert(2.0, "length", "um-s-nN", "SI") == pytest.approx(2e-6)
    with pytest.raises(ConfigError, match="kind"):
        T.convert(1.0, "mass")


# ----------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------

def _value(out: str, label: str) -> tuple[float, str]:
    m = re.search(re.escape(label) + r"\s*=\s*([-+0-9.eE]+)\s+(\S+)", out)
    assert m, f"{label!r} not in output:\n{out}"
    return float(m.group(1)), m.group(2)


def test_cli_power_phase(capsys, tmp_path):
    png = tmp_path / "pp.png"
    rc = cli_theory.main(["power-phase", "--si", "--theta-deg", "60", "--c", "-2e-6",
                          "--xi", "1", "--plot", str(png)])
    out = capsys.readouterr().out
    assert rc == 0
    # θ* = 60°, ξ = 1: v = (5/8)|c|, v_s = |c|/8, v_f = −|c|/8, v_b = −(3/8)|c|, dl/dt = |c|/2
    for label, want in (("cell velocity v", 1.25e-6), ("sliding velocity v_s", 0.25e-6),
                        ("fluid velocity v_f", -0.25e-6), ("bulge velocity v_b", -0.75e-6),
                        ("tip rel. contact dl/dt", 1e-6)):
        val, unit = _value(out, label)
        assert unit == "m/s" and val == pytest.approx(want, rel=1e-6)
    assert png.stat().st_size > 10_000


def test_cli_power_phase_xi_from_friction_um(capsys):
    rc = cli_theory.main(["power-phase", "--units", "um-s-nN", "--theta-deg", "45", "--c", "-1",
                          "--mu-wall", "1e-5", "--lc", "10", "--r", "4.5"])
    out = capsys.readouterr().out
    assert rc == 0
    xi = 2 * 1e-5 * 10 / (5e-5 * 4.5**3)
    val, unit = _value(out, "cell velocity v")
    cs = math.cos(math.pi / 4)
    assert unit == "µm/s" and val == pytest.approx((1 + cs / (1 + xi)) * (1 - cs), rel=1e-6)


def test_cli_flagellar_defaults(capsys):
    assert cli_theory.main(["flagellar"]) == 0
    out = capsys.readouterr().out
    assert "10.88 pN" in out
    assert "= 0.165 µm/s" in out and "= 0.0476 µm/s" in out
    assert cli_theory.main(["flagellar", "--si", "--r", "4e-6", "--lc", "30e-6",
                            "--mu-wall", "2.5e5"]) == 0
    val, unit = _value(capsys.readouterr().out, "v_cell")
    assert unit == "m/s" and val == pytest.approx(4.7567e-8, rel=1e-4)
    # the same case in the default units, µm, s, nN: 2.5e5 Pa·s/m = 2.5e-4 nN·s/µm³
    assert cli_theory.main(["flagellar", "--r", "4", "--lc", "30", "--mu-wall", "2.5e-4"]) == 0
    val, unit = _value(capsys.readouterr().out, "v_cell")
    assert unit == "µm/s" and val == pytest.approx(4.7567e-2, rel=1e-4)


def test_cli_theory_takes_um_s_nN_by_default_and_si_with_a_flag(capsys):
    # the simulator, its configs and stores are in µm, s, nN: the theory command too
    for argv, speed, unit in ((["--c", "-2"], 1.25, "µm/s"),
                              (["--si", "--c", "-2e-6"], 1.25e-6, "m/s"),
                              (["--units", "SI", "--c", "-2e-6"], 1.25e-6, "m/s")):
        rc = cli_theory.main(["power-phase", "--theta-deg", "60", "--xi", "1", *argv])
        out = capsys.readouterr().out
        assert rc == 0
        val, got = _value(out, "cell velocity v")
        assert got == unit and val == pytest.approx(speed, rel=1e-9)
    # Note 2's default ζ is the same resistance in either system
    assert cli_theory.main(["power-phase", "--theta-deg", "45", "--c", "-1", "--mu-wall",
                            "1e-5", "--lc", "10", "--r", "4.5"]) == 0
    assert "ζ = 5e-05 nN·s/µm⁵" in capsys.readouterr().out


def test_cli_hydraulics_taper_profile_and_fit(capsys, tmp_path):
    r0, r1, L = 12e-6, 4e-6, 3e-3
    ref = 8e-3 * _cone_integral(r0, r1, L)
    assert cli_theory.main(["hydraulics", "--si", "--taper", f"{r0},{r1},{L}"]) == 0
    val, unit = _value(capsys.readouterr().out, "ζ ≈ 8η∫₀ᴸ r⁻⁴ dx")
    assert unit == "N·s/m⁵" and val == pytest.approx(ref, rel=1e-5)
    prof = tmp_path / "prof.csv"
    xs = np.linspace(0, L, 7)
    np.savetxt(prof, np.column_stack([xs, r0 + (r1 - r0) * xs / L]), delimiter=",",
               header="x_m,r_m", comments="")
    fit_csv = tmp_path / "fit.csv"
    r, lc, mu = 4.5e-6, 10e-6, 2e4
    p = np.array([50.0, 100, 150, 200])
    np.savetxt(fit_csv, np.column_stack([p, p / (2 * lc * mu / r + r**2 * 5e16)]),
               delimiter=",", header="p_in_Pa,v_cell_m_per_s", comments="")
    png = tmp_path / "fit.png"
    rc = cli_theory.main(["hydraulics", "--si", "--profile", str(prof), "--x-cell", "1e-3",
                          "--lc", "1e-5", "--fit", str(fit_csv), "--r", str(r),
                          "--zeta", "5e16", "--plot", str(png)])
    out = capsys.readouterr().out
    assert rc == 0
    m = re.search(r"µ_wall = ([-+0-9.eE]+) ± ([0-9.eE+-]+) Pa·s/m", out)
    assert m, out
    assert float(m.group(1)) == pytest.approx(mu, rel=1e-8)
    assert float(m.group(2)) < 1e-6 * mu                  # noise-free data
    assert "ζ without contact region" in out and png.stat().st_size > 5_000


def test_cli_strip(capsys, tmp_path):
    s = np.linspace(0, 30.0, 500)
    x, y = _clothoid(s, 0.02, 0.01)
    poly = tmp_path / "strip.csv"
    np.savetxt(poly, np.column_stack([x, y]) * UM, delimiter=",", header="x,y", comments="")
    out_csv = tmp_path / "gamma.csv"
    rc = cli_theory.main(["strip", "--si", "--polyline", str(poly), "--width", "0.7e-6",
                          "--out", str(out_csv)])
    out = capsys.readouterr().out
    assert rc == 0
    g_end = 0.02 * 30 + 0.5 * 0.01 * 30**2                 # 5.1 rad
    val, _ = _value(out, "γ at posterior end")
    assert val == pytest.approx(g_end, rel=1e-6)
    val, unit = _value(out, "sliding w·γ at posterior end")
    assert unit == "m" and val == pytest.approx(0.7e-6 * g_end, rel=1e-6)
    tab = np.loadtxt(out_csv, delimiter=",", skiprows=1)
    assert tab.shape == (501, 4)
    assert np.allclose(tab[:, 2], 0.02 * tab[:, 0] / UM + 0.005 * (tab[:, 0] / UM) ** 2,
                       atol=1e-6 * g_end)


def test_cli_bad_input_exit_2(capsys, tmp_path):
    assert cli_theory.main(["power-phase", "--theta-deg", "95", "--c", "-1", "--xi", "1"]) == 2
    assert "--theta-deg = 95" in capsys.readouterr().err
    prof = tmp_path / "bad.csv"
    prof.write_text("x,r\n0,4e-6\n1e-3,-4e-6\n")
    assert cli_theory.main(["hydraulics", "--profile", str(prof)]) == 2
    assert "r[1] = -4e-06" in capsys.readouterr().err
    assert cli_theory.main(["power-phase", "--theta-deg", "40", "--c", "-1"]) == 2
    assert "--xi" in capsys.readouterr().err


def test_add_parser_integrates_with_a_main_cli(capsys):
    import argparse
    top = argparse.ArgumentParser(prog="warp-metaboly")
    sub = top.add_subparsers(dest="command", required=True)
    sub.add_parser("run")                                  # a colleague's command
    cli_theory.add_parser(sub)
    args = top.parse_args(["theory", "flagellar", "--units", "um-s-nN"])
    assert args.func(args) == 0 and cli_theory.run(args) == 0
    assert "0.0108789 nN" in capsys.readouterr().out
