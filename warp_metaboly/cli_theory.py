"""``warp-metaboly theory …``: the closed-form theory of SI Notes 1–4 from the command line.

``add_parser(subparsers)`` adds the ``theory`` command with four sub-commands (power-phase,
hydraulics, flagellar, strip), each bound through ``set_defaults(func=...)``; ``run(args)``
dispatches; ``main(argv)`` is a stand-alone entry point (used by the tests). Inputs and
outputs are in µm, s, nN by default, the units of the simulator and its configs; ``--si``
(or ``--units SI``) switches every one of them to m, s, N, Pa. Every number printed carries
its unit. Errors in the input print one line to stderr and return 2. (The library functions
of ``warp_metaboly.theory`` take ``units="SI"`` unless told otherwise.)
"""
from __future__ import annotations

import argparse
import math
import re
import sys
from typing import Sequence

import numpy as np

from . import theory as T
from .params import ConfigError


# ----------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------

def _floats(text: str, n: int | None = None, name: str = "value") -> list[float]:
    try:
        vals = [float(t) for t in text.replace(";", ",").split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name}: {text!r} is not a comma-separated list "
                                         "of numbers") from None
    if n is not None and len(vals) != n:
        raise argparse.ArgumentTypeError(f"{name}: expected {n} comma-separated numbers, "
                                         f"got {len(vals)} in {text!r}")
    return vals


def _taper(text: str) -> list[float]:
    return _floats(text, 3, "--taper r0,r1,L")


def read_csv_columns(path: str, ncols: int, what: str) -> list[np.ndarray]:
    """The first ``ncols`` numeric columns of a CSV file; '#' comments and one header line
    (any non-numeric first line) are skipped."""
    rows: list[list[float]] = []
    try:
        with open(path, encoding="utf-8") as fh:
            lines = fh.read().splitlines()
    except OSError as exc:
        raise ConfigError(what, path, f"cannot be read ({exc.strerror})") from None
    first = True
    for lineno, line in enumerate(lines, 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = [p.strip() for p in line.replace(";", ",").split(",")]
        if len(parts) == 1:
            parts = line.split()
        try:
            vals = [float(p) for p in parts[:ncols]]
        except ValueError:
            if first:           # a header line such as "x,r"
                first = False
                continue
            raise ConfigError(f"{what} line {lineno}", line, f"needs {ncols} numbers") from None
        first = False
        if len(vals) < ncols:
            raise ConfigError(f"{what} line {lineno}", line, f"needs {ncols} numbers")
        rows.append(vals)
    if not rows:
        raise ConfigError(what, path, "contains no data rows")
    a = np.asarray(rows, dtype=float)
    return [a[:, i] for i in range(ncols)]


def _lab(units: str, kind: str) -> str:
    return T.unit_system(units).labels[kind]


def _fmt(value: float, units: str, kind: str) -> str:
    return f"{value:.6g} {_lab(units, kind)}"


# ----------------------------------------------------------------------------------------
# Sub-commands
# ----------------------------------------------------------------------------------------

def cmd_power_phase(args) -> int:
    u = args.units
    if args.xi is not None and any(v is not None for v in (args.mu_wall, args.lc, args.r_xi)):
        raise ConfigError("--xi", args.xi, "give either --xi or --mu-wall/--lc/--r, not both")
    if args.xi is not None:
        xi, xi_src = args.xi, "given"
    elif all(v is not None for v in (args.mu_wall, args.lc, args.r_xi)):
        zeta = args.zeta if args.zeta is not None else T.convert(5e16, "resistance", "SI", u)
        xi = T.friction_ratio(args.mu_wall, args.lc, zeta, args.r_xi)
        xi_src = (f"Eq. (33) from µ_wall = {_fmt(args.mu_wall, u, 'friction')}, "
                  f"ℓ_c = {_fmt(args.lc, u, 'length')}, ζ = {_fmt(zeta, u, 'resistance')}, "
                  f"r = {_fmt(args.r_xi, u, 'length')}")
    else:
        raise ConfigError("--xi", None, "give --xi, or all of --mu-wall, --lc and --r")
    vel = _lab(u, "velocity")
    for th_deg in args.theta_deg:
        if not 0.0 < th_deg < 90.0:
            raise ConfigError("--theta-deg", th_deg, "must be in (0, 90) degrees")
        th = math.radians(th_deg)
        pp = T.power_phase(th, args.c, xi, r=args.r_xi)
        num = T.power_phase_numeric(th, args.c, xi, r=1.0 if args.r_xi is None else args.r_xi)
        diff = max(abs(getattr(pp, k) - getattr(num, k)) for k in T.POWER_PHASE_UNKNOWNS)
        print(f"Power phase (SI Note 4): θ* = {th_deg:g}°, c = {args.c:g} {vel}, "
              f"ξ = {xi:.6g} ({xi_src})")
        print(f"  r0/r = cos θ* = {math.cos(th):.6g}  (Eq. 29)")
        names = {"v": "cell velocity v", "v_s": "sliding velocity v_s",
                 "v_f": "fluid velocity v_f", "v_b": "bulge velocity v_b",
                 "dl_dt": "tip rel. contact dl/dt"}
        for k in T.POWER_PHASE_UNKNOWNS:
            val = getattr(pp, k)
            rel = f"   ({val / abs(args.c):+.6f} |c|)" if args.c != 0 else ""
            print(f"  {names[k]:<24s} = {val:+.6e} {vel}{rel}")
        print(f"  closed form (39)-(43) vs linear solve of (34)-(38): max |Δ| = {diff:.1e} {vel}")
    if args.plot:
        path = T.plot_power_phase(args.plot, theta_stars_deg=args.theta_deg,
                                  c=args.c if args.c != 0 else -1.0)
        print(f"figure written: {path}")
    return 0


def cmd_hydraulics(args) -> int:
    u = args.units
    res = None
    if args.profile and args.taper:
        raise ConfigError("--profile", args.profile, "give --profile or --taper, not both")
    if args.profile:
        x, r = read_csv_columns(args.profile, 2, "--profile")
        res = T.hydraulic_resistance(x, r, eta=args.eta, x_cell=args.x_cell, lc=args.lc,
                                     units=u)
        src = f"profile {args.profile} ({x.size} samples, r linear between them)"
    elif args.taper:
        r0, r1, L = args.taper
        x, r = T.taper_profile(r0, r1, L)
        res = T.hydraulic_resistance(x, r, eta=args.eta, x_cell=args.x_cell, lc=args.lc,
                                     units=u)
        src = (f"taper r0 = {_fmt(r0, u, 'length')} → r1 = {_fmt(r1, u, 'length')} over "
               f"L = {_fmt(L, u, 'length')}")
    if res is not None:
        print(f"Hydraulic resistance (SI Note 2, Eq. 21) of {src}, η = {_fmt(res.eta, u, 'viscosity')}")
        print(f"  ζ ≈ 8η∫₀ᴸ r⁻⁴ dx          = {_fmt(res.zeta_approx, u, 'resistance')}")
        if res.zeta_exact is not None:
            print(f"  ζ without contact region = {_fmt(res.zeta_exact, u, 'resistance')}  "
                  f"(x_cell = {_fmt(res.x_cell, u, 'length')}, ℓ_c = {_fmt(res.lc, u, 'length')}, "
                  f"r(x_cell) = {_fmt(res.r_cell, u, 'length')}; "
                  f"contact share {100 * res.contact_fraction:.3g} %)")
    if args.fit:
        if args.r is None or args.lc is None:
            raise ConfigError("--fit", args.fit, "needs --r and --lc (radius and contact "
                                                 "length at the measurement position)")
        if args.zeta is not None:
            zeta, zsrc = args.zeta, "given"
        elif res is not None:
            zeta, zsrc = res.zeta, "from the profile above"
        else:
            zeta, zsrc = T.convert(5e16, "resistance", "SI", u), "SI Note 2 value"
        p, v = read_csv_columns(args.fit, 2, "--fit")
        fit = T.fit_wall_friction(p, v, r=args.r, lc=args.lc, zeta=zeta, regress=args.regress,
                                  fit_intercept=args.intercept, errors=args.errors, units=u)
        print(f"Wall friction fit (SI Note 2, Eqs. 22-23) from {args.fit} ({p.size} points, "
              f"regress {fit.regress}, {fit.errors} errors), r = {_fmt(fit.r, u, 'length')}, "
              f"ℓ_c = {_fmt(fit.lc, u, 'length')}, ζ = {_fmt(zeta, u, 'resistance')} ({zsrc})")
        print(f"  slope p_in/v_cell = {fit.slope:.6g} ± {fit.slope_se:.3g} {_lab(u, 'friction')}"
              f"  (hydraulic part r²ζ = {_fmt(fit.hydraulic_slope, u, 'friction')})")
        if args.intercept:
            print(f"  intercept p_in(v=0) = {fit.intercept:.6g} ± {fit.intercept_se:.3g} "
                  f"{_lab(u, 'pressure')}")
        print(f"  µ_wall = {fit.mu_wall:.6g} ± {fit.mu_wall_se:.3g} {_lab(u, 'friction')}")
        if fit.mu_wall < 0:
            print("  warning: µ_wall < 0: the slope is below r²ζ; ζ is too large for these data")
        if args.plot:
            print(f"figure written: {T.plot_friction_fit(args.plot, fit)}")
    if res is None and not args.fit:
        raise ConfigError("hydraulics", None, "give --profile CSV or --taper r0,r1,L, "
                                              "and/or --fit CSV")
    return 0


def cmd_flagellar(args) -> int:
    u = args.units
    ff = T.flagellar_force(eta=args.eta, a=args.a, b=args.b, v_free=args.v_free, units=u)
    print("Flagellar propulsion (SI Note 3, Eqs. 24-25)")
    print(f"  η = {_fmt(ff.eta, u, 'viscosity')}, a = {_fmt(ff.a, u, 'length')}, "
          f"b = {_fmt(ff.b, u, 'length')}, v_free = {_fmt(ff.v_free, u, 'velocity')}")
    print(f"  e = {ff.e:.6g}, χ(e) = {ff.chi:.6g}")
    F_pN = T.convert(ff.F_p, "force", u, "SI") * 1e12
    print(f"  F_p = {_fmt(ff.F_p, u, 'force')}  (= {F_pN:.4g} pN)")
    zeta = args.zeta
    given = [v is not None for v in (args.r, args.lc, args.mu_wall)]
    if any(given) and not all(given):
        raise ConfigError("--r/--lc/--mu-wall", None, "give all three, or none for Note 3's cases")
    if all(given):
        cases = [(args.r, args.lc, args.mu_wall, None)]
    else:
        cases = [(T.convert(r, "length", "SI", u), T.convert(lc, "length", "SI", u),
                  T.convert(mu, "friction", "SI", u), T.convert(vp, "velocity", "SI", u))
                 for r, lc, mu, vp in T.NOTE3_CASES]
    print("Confined flagellar velocity (Eq. 28)")
    for r, lc, mu, printed in cases:
        cf = T.confined_flagellar_velocity(r, lc, mu, F_p=ff.F_p, zeta=zeta, units=u)
        v_um = T.convert(cf.v_cell, "velocity", u, "um-s-nN")
        extra = f"; SI prints ~{T.convert(printed, 'velocity', u, 'um-s-nN'):g} µm/s" \
            if printed is not None else ""
        print(f"  r = {_fmt(r, u, 'length')}, ℓ_c = {_fmt(lc, u, 'length')}, "
              f"µ_wall = {_fmt(mu, u, 'friction')}, ζ = {_fmt(cf.zeta, u, 'resistance')}: "
              f"v_cell = {_fmt(cf.v_cell, u, 'velocity')} (= {v_um:.3g} µm/s{extra}; "
              f"wall share of resistance {100 * cf.wall_share:.3g} %)")
    return 0


def cmd_strip(args) -> int:
    u = args.units
    x, y = read_csv_columns(args.polyline, 2, "--polyline")
    res = T.strip_sliding(x, y, width=args.width, smoothing=args.smoothing,
                          degree=args.degree, n_out=args.n_out, scale=args.scale,
                          y_down=args.y_down, units=u)
    L = _lab(u, "length")
    print(f"Strip sliding (SI Note 1, Eqs. 14-15) from {args.polyline} ({x.size} points, "
          f"anterior end first), degree-{res.degree} spline, smoothing {res.smoothing:g} {L}²")
    print(f"  strip length = {res.length:.6g} {L}, width w = {res.width:.6g} {L}, "
          f"fit RMS residual = {res.rms_residual:.3g} {L}")
    i = int(np.argmax(np.abs(res.gamma)))
    print(f"  γ at posterior end = {res.gamma[-1]:.6g} (dimensionless); max |γ| = "
          f"{abs(res.gamma[i]):.6g} at s = {res.s[i]:.6g} {L}")
    print(f"  sliding w·γ at posterior end = {res.sliding[-1]:.6g} {L}")
    print(f"  max |w·γ| = {abs(res.sliding[i]):.6g} {L}")
    print(f"  κ range = [{res.kappa.min():.6g}, {res.kappa.max():.6g}] 1/{L}")
    if args.out:
        np.savetxt(args.out, np.column_stack([res.s, res.kappa, res.gamma, res.sliding]),
                   delimiter=",", header=f"s_{L},kappa_per_{L},gamma,sliding_{L}",
                   comments="")
        print(f"table written: {args.out} ({res.s.size} rows: s, κ, γ, w·γ)")
    if args.plot:
        pts = np.column_stack([x, -y if args.y_down else y]) * args.scale
        print(f"figure written: {T.plot_strip(args.plot, res, points=pts)}")
    return 0


# ----------------------------------------------------------------------------------------
# Parser
# ----------------------------------------------------------------------------------------

def _guarded(fn):
    """Run a sub-command; bad input prints one line and gives exit status 2."""
    def wrapper(args) -> int:
        try:
            return fn(args)
        except (ConfigError, ValueError) as exc:
            print(f"warp-metaboly theory: error: {exc}", file=sys.stderr)
            return 2
    wrapper.__name__ = fn.__name__
    wrapper.__doc__ = fn.__doc__
    return wrapper


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``theory`` command (with its sub-commands) to an argparse ``subparsers``."""
    p = subparsers.add_parser(
        "theory", help="closed-form theory of SI Notes 1-4",
        description="Closed-form theory of the SI (Notes 1-4). Inputs and outputs are in "
                    "µm, s, nN (pressure nN/µm², viscosity nN·s/µm², µ_wall nN·s/µm³, "
                    "ζ nN·s/µm⁵), the simulator's units, unless --si (or --units SI), "
                    "which switches all of them to m, s, N, Pa.")
    sub = p.add_subparsers(dest="theory_cmd", metavar="{power-phase,hydraulics,flagellar,strip}")
    sub.required = True

    def common(sp):
        # Python < 3.13 argparse takes "-1e-6" for an option flag, but a backward bulge
        # needs --c -1e-6; accept any "-<digit>" or "-.<digit>" as a number here.
        sp._negative_number_matcher = re.compile(r"^-\.?\d")
        sp.add_argument("--units", choices=tuple(T.UNIT_SYSTEMS), default="um-s-nN",
                        help="unit system of every input and output (default um-s-nN: "
                             "µm, s, nN)")
        sp.add_argument("--si", dest="units", action="store_const", const="SI",
                        help="SI units (m, s, N, Pa) for every input and output; the same "
                             "as --units SI")

    pp = sub.add_parser("power-phase", help="Note 4: velocities of the idealized power phase")
    common(pp)
    pp.add_argument("--theta-deg", type=float, nargs="+", required=True,
                    help="strip angle θ* in the bulge, degrees (0, 90); several allowed")
    pp.add_argument("--c", type=float, required=True,
                    help="velocity of the activation pattern (µm/s, m/s with --si; < 0 for a "
                         "backward bulge)")
    pp.add_argument("--xi", type=float, help="ξ = 2µ_wall ℓ_c/(ζ r³) (Eq. 33); 'inf' allowed")
    pp.add_argument("--mu-wall", type=float, help="µ_wall (nN·s/µm³; Pa·s/m with --si), to compute ξ instead")
    pp.add_argument("--lc", type=float, help="contact length ℓ_c (µm; m with --si), to compute ξ")
    pp.add_argument("--r", dest="r_xi", type=float, help="bulge radius r (µm; m with --si), to compute ξ")
    pp.add_argument("--zeta", type=float,
                    help="ζ (nN·s/µm⁵, default 5e-5; N·s/m⁵ with --si, default 5e16), "
                         "to compute ξ")
    pp.add_argument("--plot", metavar="PATH", help="write the v, v_s, v_f vs ξ figure (PNG)")
    pp.set_defaults(func=_guarded(cmd_power_phase))

    hp = sub.add_parser("hydraulics", help="Note 2: hydraulic resistance ζ and µ_wall fit")
    common(hp)
    hp.add_argument("--profile", metavar="CSV", help="capillary profile, columns x,r (µm; m with --si)")
    hp.add_argument("--taper", type=_taper, metavar="r0,r1,L",
                    help="conical capillary: radius r0 at x=0 to r1 at x=L (µm; m with --si)")
    hp.add_argument("--eta", type=float,
                    help="viscosity (nN·s/µm², default 1e-6, water; Pa·s with --si, 1e-3)")
    hp.add_argument("--x-cell", type=float, help="cell position (µm; m with --si), to exclude the contact")
    hp.add_argument("--lc", type=float, help="contact length ℓ_c (µm; m with --si)")
    hp.add_argument("--fit", metavar="CSV", help="measurements, columns p_in (nN/µm²), v_cell (µm/s); "
                         "Pa and m/s with --si")
    hp.add_argument("--r", type=float, help="capillary radius at the measurement (µm; m with --si), for --fit")
    hp.add_argument("--zeta", type=float,
                    help="ζ for --fit (nN·s/µm⁵; N·s/m⁵ with --si); default from the "
                         "profile, else SI Note 2's 5e-5 (5e16 with --si)")
    hp.add_argument("--regress", choices=("v_on_p", "p_on_v"), default="v_on_p",
                    help="regression direction (default v on p: p_in is the controlled variable)")
    hp.add_argument("--intercept", action="store_true", help="also fit an intercept")
    hp.add_argument("--errors", choices=("absolute", "relative"), default="absolute",
                    help="noise model of the response: constant (OLS, default) or "
                         "proportional to it (weighted LS)")
    hp.add_argument("--plot", metavar="PATH", help="write the v_cell vs p_in figure (PNG)")
    hp.set_defaults(func=_guarded(cmd_hydraulics))

    fp = sub.add_parser("flagellar", help="Note 3: flagellar force and confined velocity")
    common(fp)
    fp.add_argument("--eta", type=float,
                    help="viscosity (nN·s/µm², default 1e-6; Pa·s with --si, 1e-3)")
    fp.add_argument("--a", type=float, help="semi-major axis (µm, default 25; m with --si)")
    fp.add_argument("--b", type=float, help="semi-minor axis (µm, default 4.5; m with --si)")
    fp.add_argument("--v-free", type=float, help="free swimming speed (µm/s, default 68; m/s with --si)")
    fp.add_argument("--zeta", type=float,
                    help="ζ (nN·s/µm⁵, default 5e-5; N·s/m⁵ with --si, 5e16)")
    fp.add_argument("--r", type=float, help="capillary radius (µm; m with --si); default: Note 3's two cases")
    fp.add_argument("--lc", type=float, help="contact length (µm; m with --si)")
    fp.add_argument("--mu-wall", type=float, help="wall friction (nN·s/µm³; Pa·s/m with --si)")
    fp.set_defaults(func=_guarded(cmd_flagellar))

    sp = sub.add_parser("strip", help="Note 1: strip curvature, shear γ(s) and sliding w·γ")
    common(sp)
    sp.add_argument("--polyline", metavar="CSV", required=True,
                    help="digitized strip, columns x,y, anterior end first (µm × --scale; "
                         "m × --scale with --si)")
    sp.add_argument("--width", type=float,
                    help="strip width w (µm, default 0.7; m with --si, 0.7e-6)")
    sp.add_argument("--scale", type=float, default=1.0,
                    help="length per polyline unit, e.g. the pixel size in µm (m with --si; "
                         "default 1)")
    sp.add_argument("--y-down", action="store_true", help="image coordinates (y downwards)")
    sp.add_argument("--smoothing", type=float, default=0.0,
                    help="spline smoothing, sum of squared residuals (µm²; m² with --si); "
                         "0 interpolates")
    sp.add_argument("--degree", type=int, default=5, choices=(3, 4, 5),
                    help="degree of the smoothing spline (default 5)")
    sp.add_argument("--n-out", type=int, default=501, help="output samples along the strip")
    sp.add_argument("--out", metavar="CSV", help="write s, κ, γ, w·γ")
    sp.add_argument("--plot", metavar="PATH", help="write a figure of the fit and γ(s) (PNG)")
    sp.set_defaults(func=_guarded(cmd_strip))
    return p


def run(args) -> int:
    """Dispatch parsed ``theory`` arguments to their sub-command; returns the exit status."""
    return int(args.func(args))


def main(argv: Sequence[str] | None = None) -> int:
    """Stand-alone ``warp-metaboly theory``: ``main(["power-phase", "--theta-deg", "40", …])``
    (a leading "theory" is accepted too)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] != ["theory"]:
        argv = ["theory", *argv]
    parser = argparse.ArgumentParser(prog="warp-metaboly")
    add_parser(parser.add_subparsers(dest="command", required=True))
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
