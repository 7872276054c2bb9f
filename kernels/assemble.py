"""Batched energy, gradient and banded-Hessian kernels of the step functional R_Δt (Eq. 49).

Kernel families, each a factory cached per (dtype, features): ``point_funcs`` (the point-level
densities and types every family shares), ``prep_kernels`` (per step), ``eval_kernels`` (R_Δt
and its gradient), ``observe_kernels`` and ``hessian_kernels`` (point Hessians and the band),
and with ``Features.motor_split`` [D12] ``motor_eval_kernels`` and ``motor_hessian_kernels``
(the motor's own rule: moments per span once a step, from which its integral, its γ-partials
and its band entries follow exactly);
``build(dtype, features)`` returns all of one variant by name. Terms a scene does not need (no
wall, no friction, no plug, no activity, no wall profile) are removed with ``wp.static``
rather than multiplied by zero.

Layout (one batch = C cells with the same knot vector):
- state ``x[c, 4·I + f]``, control point I, field f ∈ (ρ, z, ψ, γ) = 0..3;
- per-cell parameters ``cellp[c]`` (columns P_*, read in kernels by name: ``CellParams``);
  per-step values ``stepv[c, S_*]``;
- per-quadrature-point tables ``refq[c, q]`` = (ρ₀, a₀, dS₀, ω, σ, W = πρ₀²z₀′ω, dS₀ᵐ) (the
  last: the motor's weight at its own rule's nodes, ``Features.motor_split`` [D12], read by
  ``k_motor_moments``), ``oldq[c, q]`` = the
  previous state (ρⁿ, zⁿ, ψⁿ, γⁿ), ``kappa[c, q]`` [D5], ``v0q[c, q]`` [D7];
- wall profiles [D8]: ``wall[c, i]`` = (z_i, r_i − r(0), m_i), the samples of cell c's
  r(z), their offsets from r(0) and the PCHIP node slopes (``batch.wall_table``), n_c =
  ``CellParams.wall_n`` of them (0: no profile);
- basis: ``first[q]`` (first of the 4 nonzero basis functions) and ``Nb[q, j, d]``.
Evaluation is three passes: per point (values and local partials), per cell (sums, the
global multipliers of the volume and flow-rate terms), per DOF (gather, no atomics, so sums
are deterministic on every device).
"""

import functools
from dataclasses import dataclass

import warp as wp

from .terms import (motor_panel_weights, bulge, wall_radius, bend_density, contact_potential, contact_pressure,
                    flow_density, friction_density, hermite_value, mean_curvature, motor_density,
                    pole_envelope, smoothstep, stretch_density, table_pattern, volume_density,
                    wall_interval, wall_profile_offset)

# per-cell parameter columns
(P_Y, P_D, P_K, P_KC, P_DELTA, P_MU, P_ZETA, P_TAU, P_W, P_VEPS, P_CG, P_DT, P_R, P_VBAR,
 P_SHEAR, P_PERIOD, P_WIDTH, P_WAVE, P_DIR, P_PHASE, P_RSTART, P_TSQ, P_TRAMP, P_CGFREE,
 P_VMAX, P_G0, P_COMP, P_ENV, P_TAPER, P_KIND, P_TABNT, P_WN, P_DTW, P_BDF) = range(34)
NP = 34
# per-step columns: clock, wall radius, activation ramp, gauge drag in force this step, β̇ [D7]
S_T, S_RWALL, S_RAMP, S_CG, S_BDOT, S_CGPSI = range(6)
NS = 6
# per-cell reductions (float64)
(R_VAL, R_VOL, R_Q, R_LAMV, R_LAMQ, R_MZ, R_MPSI, R_ELOC, R_AEFF, R_FFRIC, R_E,
 R_AREA, R_ZC, R_CONTACT, R_ABS) = range(15)
NR = 15
# local quantities ξ at a point: (ρ, ρ', ρ'', z, z', z'', ψ, ψ', γ); field and derivative order
XI_FIELD = (0, 0, 0, 1, 1, 1, 2, 2, 3)
XI_DERIV = (0, 1, 2, 0, 1, 2, 0, 1, 0)
# field f's derivatives sit at ξ[XI_START[f] : XI_START[f] + XI_COUNT[f]] (the band kernels)
XI_START = wp.constant(wp.vec4i(*[XI_FIELD.index(f) for f in range(4)]))
XI_COUNT = wp.constant(wp.vec4i(*[XI_FIELD.count(f) for f in range(4)]))
NXI = 9
NH = NXI * (NXI + 1) // 2
BAND = wp.constant(19)   # half-bandwidth: 15 from cubic support, +4 fill-in of the projected z ties
NBAND = wp.constant(20)


@wp.func_native("WP_TILE_SYNC();")
def block_sync():
    """Barrier of the thread block (a no-op for one lane, the CPU's default block)."""
    ...


@wp.func
def tri_split(t: int):
    """(r, s) with t = r(r + 1)/2 + s, 0 ≤ s ≤ r: the t-th entry of a lower triangle stored
    row by row (a block kernel's lane index over the entries it shares out)."""
    r = int((wp.sqrt(wp.float64(8 * t + 1)) - wp.float64(1.0)) * wp.float64(0.5))
    if r * (r + 1) // 2 > t:          # guard the float root at exact triangular numbers
        r -= 1
    if (r + 1) * (r + 2) // 2 <= t:
        r += 1
    return wp.vec2i(r, t - r * (r + 1) // 2)


def packed(a: int, b: int) -> int:
    """Index of entry (a, b) of a symmetric 9×9 matrix stored as its lower triangle (hxi);
    evaluated when a kernel is built (wp.static), where its operands are constants."""
    return max(a, b) * (max(a, b) + 1) // 2 + min(a, b)


# float64 constants: Warp folds a constant expression such as f64(2.0 * pi) in float32
PI64 = wp.constant(wp.float64(3.141592653589793))
TWO_PI = wp.constant(wp.float64(6.283185307179586))


@dataclass(frozen=True)
class Features:
    """Which terms a batch needs; each False compiles the term out. ``profile``: some cell
    has a general wall r(z) (``Cell.wall_profile``) — the interval lookup and the Hermite
    offset [D8]; off, the wall is r₀ + taper·z as before (the same code, bit for bit).
    ``motor_split``: the motor term has its own rule (``numerics.motor_panels`` [D12]): its
    nodes follow the surface's points, which carry every other term."""
    wall: bool = True
    friction: bool = True
    plug: bool = True
    activity: bool = True
    profile: bool = False
    motor_split: bool = False

    def __post_init__(self):
        if not self.wall and (self.friction or self.plug or self.profile):
            object.__setattr__(self, "friction", False)
            object.__setattr__(self, "plug", False)
            object.__setattr__(self, "profile", False)


@functools.cache
def cell_param_types(dtype):
    """The struct of a cell's parameters for ``dtype`` and the func that reads it from
    ``cellp`` (shared by every kernel family that reads cell parameters)."""
    @wp.struct
    class CellParams:
        """A cell's parameters by name (the row ``cellp[c]`` that ``batch.cell_parameter_row``
        writes): moduli Y, D, K, contact k_c and δ, µ̄, ζ, the motor law (τ, w, v_ε), the
        gauge drags, Δt (the clock's step) and dt_w (the dissipation's: Δt for backward Euler,
        Δt/α for BDF2, whose extrapolation coefficient is bdf), the wall radius r and taper, the target volume V̄, the activation
        (shear, period, width, wavelength, direction, phase, kind, table size), the squeeze
        and ramp, v_max, the resting shear and its envelope, the profile's sample count."""
        Y: dtype
        D: dtype
        K: dtype
        k_c: dtype
        delta: dtype
        mu_bar: dtype
        zeta: dtype
        tau: dtype
        w: dtype
        v_eps: dtype
        c_g: dtype
        dt: dtype
        r: dtype
        v_bar: dtype
        shear: dtype
        period: dtype
        width: dtype
        wavelength: dtype
        direction: dtype
        phase: dtype
        r_start: dtype
        t_squeeze: dtype
        t_ramp: dtype
        c_g_free: dtype
        v_max: dtype
        gamma0: dtype
        compensate: dtype
        envelope: dtype
        taper: dtype
        kind: dtype
        table_nt: dtype
        wall_n: dtype
        dt_w: dtype
        bdf: dtype

    @wp.func
    def cell_params(cellp: wp.array2d(dtype=dtype), c: int):
        """Cell c's parameters as :class:`CellParams` (the one place that knows the columns;
        what a kernel does not read is never loaded)."""
        p = CellParams()
        p.Y = cellp[c, P_Y]
        p.D = cellp[c, P_D]
        p.K = cellp[c, P_K]
        p.k_c = cellp[c, P_KC]
        p.delta = cellp[c, P_DELTA]
        p.mu_bar = cellp[c, P_MU]
        p.zeta = cellp[c, P_ZETA]
        p.tau = cellp[c, P_TAU]
        p.w = cellp[c, P_W]
        p.v_eps = cellp[c, P_VEPS]
        p.c_g = cellp[c, P_CG]
        p.dt = cellp[c, P_DT]
        p.r = cellp[c, P_R]
        p.v_bar = cellp[c, P_VBAR]
        p.shear = cellp[c, P_SHEAR]
        p.period = cellp[c, P_PERIOD]
        p.width = cellp[c, P_WIDTH]
        p.wavelength = cellp[c, P_WAVE]
        p.direction = cellp[c, P_DIR]
        p.phase = cellp[c, P_PHASE]
        p.r_start = cellp[c, P_RSTART]
        p.t_squeeze = cellp[c, P_TSQ]
        p.t_ramp = cellp[c, P_TRAMP]
        p.c_g_free = cellp[c, P_CGFREE]
        p.v_max = cellp[c, P_VMAX]
        p.gamma0 = cellp[c, P_G0]
        p.compensate = cellp[c, P_COMP]
        p.envelope = cellp[c, P_ENV]
        p.taper = cellp[c, P_TAPER]
        p.kind = cellp[c, P_KIND]
        p.table_nt = cellp[c, P_TABNT]
        p.wall_n = cellp[c, P_WN]
        p.dt_w = cellp[c, P_DTW]
        p.bdf = cellp[c, P_BDF]
        return p

    return CellParams, cell_params


@functools.cache
def point_funcs(dtype, features: Features):
    """The point-level funcs and types of one (dtype, features) variant: ξ from the
    control points, a point's constants (:class:`PointConsts`), the densities of every
    term and their sums (what ``wp.grad`` differentiates), the wall at a point."""
    WALL, FRICTION, PLUG, ACTIVE = features.wall, features.friction, features.plug, features.activity
    PROFILE = features.profile
    SPLIT = features.motor_split
    vec9 = wp.types.vector(length=NXI, dtype=dtype)
    vec9d = wp.types.vector(length=NXI, dtype=wp.float64)
    vecR = wp.types.vector(length=7, dtype=dtype)
    vec4 = wp.types.vector(length=4, dtype=dtype)

    @wp.struct
    class PointConsts:
        """What a point's densities need besides ξ, by name: its reference geometry (ρ₀, a₀,
        the arc weight dS₀, the axial weight ω), the previous state there (ρⁿ, zⁿ, ψⁿ, γⁿ),
        the contact weight κ [D5], the motor velocity v⁰, the cell's moduli and contact, the
        wall at z = 0 and its taper, µ̄, the motor law (τ, w, v_ε), Δt, the frozen multipliers
        λ_V, λ_Q, and (profile walls [D8]) the Hermite interval of the point's z."""
        rho0: dtype
        a0: dtype
        dS0: dtype
        omega: dtype
        rho_n: dtype
        z_n: dtype
        psi_n: dtype
        gamma_n: dtype
        kappa: dtype
        v0: dtype
        Y: dtype
        D: dtype
        k_c: dtype
        delta: dtype
        r_wall: dtype
        mu_bar: dtype
        tau: dtype
        w: dtype
        v_eps: dtype
        dt: dtype
        lam_v: dtype
        lam_q: dtype
        taper: dtype
        wall_z: dtype
        wall_h: dtype
        wall_d0: dtype
        wall_d1: dtype
        wall_m0: dtype
        wall_m1: dtype

    vecT = wp.types.vector(length=8, dtype=dtype)
    f64 = wp.float64
    ZERO = dtype(0.0)

    # --- point functions -------------------------------------------------------------
    CellParams, cell_params = cell_param_types(dtype)

    @wp.func
    def wall_at_point(z: dtype, pc: PointConsts):
        """[D8] r(z) at a point: r₀(t) + taper·z, plus (PROFILE) the profile's Hermite offset
        on the interval packed into pc (a polynomial in z: ``wp.grad`` gives dr/dz exactly;
        the interval is the one of the point's z at packing, ``wall_local``)."""
        rw = wall_radius(pc.r_wall, pc.taper, z)
        if wp.static(PROFILE):
            rw = rw + hermite_value((z - pc.wall_z) / pc.wall_h, pc.wall_h, pc.wall_d0, pc.wall_d1, pc.wall_m0, pc.wall_m1)
        return rw

    @wp.func
    def wall_at(c: int, z: f64, cellp: wp.array2d(dtype=dtype), stepv: wp.array2d(dtype=dtype),
                wall: wp.array3d(dtype=f64)):
        """[D8] r(z) of cell c at the step's squeeze radius (outside wp.grad): r₀(t) + taper·z
        plus the profile offset."""
        cp = cell_params(cellp, c)
        rw = f64(wall_radius(stepv[c, S_RWALL], cp.taper, dtype(z)))
        if wp.static(PROFILE):
            rw = rw + wall_profile_offset(wall, c, int(cp.wall_n), z)[0]
        return rw

    @wp.func
    def point_terms(xi: vec9, pc: PointConsts):
        """Local densities at one point: stretch, bend, contact, friction, motor (× dS₀),
        volume, flow (× ω) and contact pressure × dS₀ (the contact weight c_q); with the
        motor on its own rule [D12] its term is not on these points (zero)."""
        rho = xi[0]
        drho = xi[1]
        dz = xi[4]
        e_st = stretch_density(rho, drho, dz, xi[7], xi[8], pc.rho0, pc.a0, pc.Y)
        H = mean_curvature(rho, drho, xi[2], dz, xi[5])
        e_b = bend_density(H, pc.D)
        e_c = ZERO
        e_f = ZERO
        e_q = ZERO
        cw = ZERO
        if wp.static(WALL):
            rw = wall_at_point(xi[3], pc)
            e_c = contact_potential(rho, rw, pc.k_c, pc.delta)
            p = contact_pressure(rho, rw, pc.k_c, pc.delta)
            cw = p * pc.dS0
            if wp.static(FRICTION):
                e_f = friction_density(p, xi[3] - pc.z_n, rho, xi[6] - pc.psi_n, pc.mu_bar, pc.dt)
        if wp.static(PLUG):
            e_q = flow_density(rho, drho, dz, rho - pc.rho_n, xi[3] - pc.z_n, pc.kappa, pc.dt) * pc.omega
        e_m = ZERO
        if wp.static(not SPLIT):
            v0 = ZERO
            if wp.static(ACTIVE):
                v0 = pc.v0
            e_m = motor_density(xi[8] - pc.gamma_n, v0, pc.tau, pc.w, pc.v_eps, pc.dt)
        dS0 = pc.dS0
        return vecT(e_st * dS0, e_b * dS0, e_c * dS0, e_f * dS0, e_m * dS0,
                    volume_density(rho, dz) * pc.omega, e_q, cw)

    @wp.func
    def point_local(xi: vec9, pc: PointConsts):
        t = point_terms(xi, pc)
        return t[0] + t[1] + t[2] + t[3] + t[4]

    @wp.func
    def point_volume(xi: vec9, pc: PointConsts):
        return volume_density(xi[0], xi[4]) * pc.omega

    @wp.func
    def point_flow(xi: vec9, pc: PointConsts):
        return flow_density(xi[0], xi[1], xi[4], xi[0] - pc.rho_n, xi[3] - pc.z_n, pc.kappa, pc.dt) * pc.omega

    @wp.func
    def point_total(xi: vec9, pc: PointConsts):
        """Local part of R_Δt plus the frozen multipliers of the two global terms: its
        Hessian is the banded part of the Hessian of R_Δt."""
        f = point_local(xi, pc) + pc.lam_v * point_volume(xi, pc)
        if wp.static(PLUG):
            f = f + pc.lam_q * point_flow(xi, pc)
        return f

    # --- helpers -------------------------------------------------------------------------
    @wp.func
    def local_xi(x: wp.array2d(dtype=dtype), c: int, q: int, first: wp.array(dtype=wp.int32),
                 Nb: wp.array3d(dtype=dtype)):
        xi = vec9()
        f0 = first[q]
        for j in range(4):
            I = f0 + j
            n0 = Nb[q, j, 0]
            n1 = Nb[q, j, 1]
            n2 = Nb[q, j, 2]
            r = x[c, 4 * I + 0]
            z = x[c, 4 * I + 1]
            p = x[c, 4 * I + 2]
            g = x[c, 4 * I + 3]
            xi[0] = xi[0] + r * n0
            xi[1] = xi[1] + r * n1
            xi[2] = xi[2] + r * n2
            xi[3] = xi[3] + z * n0
            xi[4] = xi[4] + z * n1
            xi[5] = xi[5] + z * n2
            xi[6] = xi[6] + p * n0
            xi[7] = xi[7] + p * n1
            xi[8] = xi[8] + g * n0
        return xi

    @wp.func
    def wall_local(c: int, z: dtype, n: int, wall: wp.array3d(dtype=f64), pc: PointConsts):
        """[D8] The profile interval of z into pc.wall_* (``wall_at_point``): beyond the
        ends (and without a profile, n = 0) a constant (d0 = d1, slopes 0) with z_i = z."""
        out = pc
        out.wall_z = z
        out.wall_h = dtype(1.0)
        out.wall_d0 = ZERO
        out.wall_d1 = ZERO
        out.wall_m0 = ZERO
        out.wall_m1 = ZERO
        if n > 0:
            i = wall_interval(wall, c, n, f64(z))
            if i < 0:
                out.wall_d0 = dtype(wall[c, 0, 1])
                out.wall_d1 = out.wall_d0
            elif i >= n - 1:
                out.wall_d0 = dtype(wall[c, n - 1, 1])
                out.wall_d1 = out.wall_d0
            else:
                out.wall_z = dtype(wall[c, i, 0])
                out.wall_h = dtype(wall[c, i + 1, 0] - wall[c, i, 0])
                out.wall_d0 = dtype(wall[c, i, 1])
                out.wall_d1 = dtype(wall[c, i + 1, 1])
                out.wall_m0 = dtype(wall[c, i, 2])
                out.wall_m1 = dtype(wall[c, i + 1, 2])
        return out

    @wp.func
    def pack(c: int, q: int, z: dtype, cellp: wp.array2d(dtype=dtype),
             stepv: wp.array2d(dtype=dtype), red: wp.array2d(dtype=f64),
             refq: wp.array2d(dtype=vecR), oldq: wp.array2d(dtype=vec4),
             kappa: wp.array2d(dtype=dtype), v0q: wp.array2d(dtype=dtype),
             wall: wp.array3d(dtype=f64)):
        """The constants of point q of cell c (:class:`PointConsts`) for a point at axial
        position z (the profile's interval is looked up for it)."""
        cp = cell_params(cellp, c)
        pc = PointConsts()
        rf = refq[c, q]
        od = oldq[c, q]
        pc.rho0 = rf[0]
        pc.a0 = rf[1]
        pc.dS0 = rf[2]
        pc.omega = rf[3]
        pc.rho_n = od[0]
        pc.z_n = od[1]
        pc.psi_n = od[2]
        pc.gamma_n = od[3]
        pc.kappa = kappa[c, q]
        pc.v0 = v0q[c, q]
        pc.Y = cp.Y
        pc.D = cp.D
        pc.k_c = cp.k_c
        pc.delta = cp.delta
        pc.r_wall = stepv[c, S_RWALL]
        pc.mu_bar = cp.mu_bar
        pc.tau = cp.tau
        pc.w = cp.w
        pc.v_eps = cp.v_eps
        pc.dt = cp.dt_w
        pc.lam_v = dtype(red[c, R_LAMV])
        pc.lam_q = dtype(red[c, R_LAMQ])
        pc.taper = cp.taper
        if wp.static(PROFILE):
            pc = wall_local(c, z, int(cp.wall_n), wall, pc)
        return pc

    return dict(WALL=WALL, FRICTION=FRICTION, PLUG=PLUG, ACTIVE=ACTIVE, PROFILE=PROFILE, vec9=vec9, vec9d=vec9d, vecR=vecR, vec4=vec4, vecT=vecT, f64=f64, ZERO=ZERO, PointConsts=PointConsts, CellParams=CellParams, cell_params=cell_params, wall_at_point=wall_at_point, wall_at=wall_at, point_terms=point_terms, point_local=point_local, point_volume=point_volume, point_flow=point_flow, point_total=point_total, local_xi=local_xi, wall_local=wall_local, pack=pack)


#: the names every kernel family binds from :func:`point_funcs` (closure variables of its
#: kernels), in the order :func:`point_names` returns them
POINT_NAMES = ("WALL", "FRICTION", "PLUG", "ACTIVE", "PROFILE", "vec9", "vec9d", "vecR", "vec4",
               "vecT", "f64", "ZERO", "PointConsts", "CellParams", "cell_params", "wall_at_point",
               "wall_at", "point_terms", "point_local", "point_volume", "point_flow",
               "point_total", "local_xi", "wall_local", "pack")


def point_names(dtype, features: Features) -> tuple:
    """:func:`point_funcs`'s values in :data:`POINT_NAMES` order (for a family to bind)."""
    P = point_funcs(dtype, features)
    return tuple(P[n] for n in POINT_NAMES)


@functools.cache
def prep_kernels(dtype, features: Features):
    """The per-step preparation [D5–D9]: clock, wall and ramp, the activation's β̇ and v⁰, the previous state at the points, κ and the gauge drags."""
    (WALL, FRICTION, PLUG, ACTIVE, PROFILE, vec9, vec9d, vecR, vec4, vecT, f64, ZERO, PointConsts,
     CellParams, cell_params, wall_at_point, wall_at, point_terms, point_local, point_volume,
     point_flow, point_total, local_xi, wall_local, pack) = point_names(dtype, features)

    # --- per-step preparation ------------------------------------------------------------
    @wp.func
    def set_time(c: int, step: int, cellp: wp.array2d(dtype=dtype), stepv: wp.array2d(dtype=dtype)):
        cp = cell_params(cellp, c)
        dt = f64(cp.dt)
        tau = f64(step + 1) * dt
        tsq = f64(cp.t_squeeze)
        tr = f64(cp.t_ramp)
        stepv[c, S_T] = dtype(tau - tsq - tr)
        r = cp.r
        rw = r
        if tsq > f64(0.0) and wp.isfinite(r):
            s = smoothstep(tau / tsq)
            rw = dtype(f64(cp.r_start) + (f64(r) - f64(cp.r_start)) * s)
        stepv[c, S_RWALL] = rw
        ramp = f64(1.0)
        if tr > f64(0.0):
            ramp = smoothstep((tau - tsq) / tr)
        elif tau <= tsq:
            ramp = f64(0.0)
        stepv[c, S_RAMP] = dtype(ramp)

    @wp.kernel(enable_backward=False, module="unique")
    def k_set_time(step: int, cellp: wp.array2d(dtype=dtype), stepv: wp.array2d(dtype=dtype)):
        """[D9] Clock, wall radius (squeeze) and activation ramp at t^{n+1} of step ``step``."""
        set_time(wp.tid(), step, cellp, stepv)

    @wp.kernel(enable_backward=False, module="unique")
    def k_set_time_arr(step: wp.array(dtype=wp.int32), cellp: wp.array2d(dtype=dtype),
                       stepv: wp.array2d(dtype=dtype)):
        """k_set_time with the step index read on the device (what a CUDA graph replays)."""
        set_time(wp.tid(), step[0], cellp, stepv)

    @wp.func
    def pattern_at(c: int, q: int, sg: f64, t: f64, cellp: wp.array2d(dtype=dtype),
                   tab: wp.array3d(dtype=f64)):
        """[D7] (B, ∂B/∂t) of cell c at its quadrature point q: the formula kinds, or a user
        table (kind 4) already sampled at σ_q (batch.pattern_table), periodic in t."""
        cp = cell_params(cellp, c)
        if f64(cp.kind) > f64(3.5):
            return table_pattern(tab, c, q, int(cp.table_nt), t,
                                 f64(cp.period), f64(cp.phase),
                                 f64(cp.shear))
        return bulge(sg, t, f64(cp.shear), f64(cp.period),
                     f64(cp.width), f64(cp.wavelength), f64(cp.direction),
                     f64(cp.phase), f64(cp.kind))

    @wp.kernel(enable_backward=False, module="unique")
    def k_beta(nq: int, cellp: wp.array2d(dtype=dtype), stepv: wp.array2d(dtype=dtype),
               refq: wp.array2d(dtype=vecR), tab: wp.array3d(dtype=f64)):
        """[D7] β̇ of the volume-compensating offset β·e(σ): Newton on
        Σ W √(1+(B+βe)²) = Σ W √(1+(γ₀e)²) from β = γ₀/2 (as ``activation.offset``), then
        β̇ = −Σ W h B_t / Σ W h e."""
        c = wp.tid()
        cp = cell_params(cellp, c)
        if cp.compensate == dtype(0.0):
            stepv[c, S_BDOT] = ZERO
            return
        g0 = f64(cp.gamma0)
        pe = f64(cp.envelope)
        t = f64(stepv[c, S_T])
        target = f64(0.0)
        for q in range(nq):
            gr = g0 * pole_envelope(f64(refq[c, q][4]), pe)
            target += f64(refq[c, q][5]) * wp.sqrt(f64(1.0) + gr * gr)
        beta = f64(0.5) * g0
        for it in range(60):
            F = -target
            dF = f64(0.0)
            for q in range(nq):
                sg = f64(refq[c, q][4])
                bb = pattern_at(c, q, sg, t, cellp, tab)
                e = pole_envelope(sg, pe)
                g = bb[0] + beta * e
                sq = wp.sqrt(f64(1.0) + g * g)
                F += f64(refq[c, q][5]) * sq
                dF += f64(refq[c, q][5]) * g / sq * e
            step = F / dF
            beta = beta - step
            if wp.abs(step) <= f64(1e-14) * (f64(1.0) + wp.abs(beta)):
                break
        num = f64(0.0)
        den = f64(0.0)
        for q in range(nq):
            sg = f64(refq[c, q][4])
            bb = pattern_at(c, q, sg, t, cellp, tab)
            e = pole_envelope(sg, pe)
            g = bb[0] + beta * e
            h = g / wp.sqrt(f64(1.0) + g * g)
            num += f64(refq[c, q][5]) * h * bb[1]
            den += f64(refq[c, q][5]) * h * e
        stepv[c, S_BDOT] = dtype(-num / den)

    @wp.kernel(enable_backward=False, module="unique")
    def k_v0(cellp: wp.array2d(dtype=dtype), stepv: wp.array2d(dtype=dtype),
             refq: wp.array2d(dtype=vecR), v0q: wp.array2d(dtype=dtype),
             tab: wp.array3d(dtype=f64)):
        """[D7] v⁰ = ramp·clip(w(∂B/∂t + β̇e), ±v_max) at t^{n+1}."""
        c, q = wp.tid()
        cp = cell_params(cellp, c)
        sg = f64(refq[c, q][4])
        bb = pattern_at(c, q, sg, f64(stepv[c, S_T]), cellp, tab)
        vmax = f64(cp.v_max)
        e = pole_envelope(sg, f64(cp.envelope))
        rate = f64(cp.w) * (bb[1] + f64(stepv[c, S_BDOT]) * e)
        v0q[c, q] = dtype(f64(stepv[c, S_RAMP]) * wp.clamp(rate, -vmax, vmax))

    @wp.kernel(enable_backward=False, module="unique")
    def k_old_values(x: wp.array2d(dtype=dtype), first: wp.array(dtype=wp.int32),
                     Nb: wp.array3d(dtype=dtype), oldq: wp.array2d(dtype=vec4)):
        c, q = wp.tid()
        xi = local_xi(x, c, q, first, Nb)
        oldq[c, q] = vec4(xi[0], xi[3], xi[6], xi[8])

    @wp.kernel(enable_backward=False, module="unique")
    def k_kappa(nq: int, oldq: wp.array2d(dtype=vec4), refq: wp.array2d(dtype=vecR),
                cellp: wp.array2d(dtype=dtype), stepv: wp.array2d(dtype=dtype),
                wall: wp.array3d(dtype=f64), kappa: wp.array2d(dtype=dtype)):
        """[D5] Cumulative contact weight of the previous state, frozen for the step."""
        c = wp.tid()
        cp = cell_params(cellp, c)
        total = f64(0.0)
        for q in range(nq):
            p = contact_pressure(oldq[c, q][0], dtype(wall_at(c, f64(oldq[c, q][1]), cellp, stepv, wall)), cp.k_c, cp.delta)
            total += f64(p * refq[c, q][2])
        acc = f64(0.0)
        for q in range(nq):
            cq = f64(0.0)
            if total > f64(0.0):
                p = contact_pressure(oldq[c, q][0], dtype(wall_at(c, f64(oldq[c, q][1]), cellp, stepv, wall)), cp.k_c, cp.delta)
                cq = f64(p * refq[c, q][2])
                kappa[c, q] = dtype((acc + f64(0.5) * cq) / total - f64(0.5))
            else:
                kappa[c, q] = ZERO
            acc += cq

    @wp.kernel(enable_backward=False, module="unique")
    def k_gauge(nq: int, oldq: wp.array2d(dtype=vec4), refq: wp.array2d(dtype=vecR),
                cellp: wp.array2d(dtype=dtype), stepv: wp.array2d(dtype=dtype),
                wall: wp.array3d(dtype=f64), S: wp.array2d(dtype=f64)):
        """[D6] Gauge drag of the step: the tiny c_g while friction holds the rigid modes (the
        previous state touches the wall and µ̄ > 0), the free-cell c_g,free otherwise (nothing
        else holds them; any value pins exactly, a larger one keeps them above rounding)."""
        c = wp.tid()
        cp = cell_params(cellp, c)
        total = f64(0.0)
        if wp.static(WALL):
            for q in range(nq):
                p = contact_pressure(oldq[c, q][0], dtype(wall_at(c, f64(oldq[c, q][1]), cellp, stepv, wall)), cp.k_c, cp.delta)
                total += f64(p * refq[c, q][2])
        # translation is held by friction or by the plug, rotation by friction alone: each
        # mode gets the tiny drag only where something else holds it, the free one otherwise
        # (which pins it exactly: R_Δt − W_gauge is invariant along a mode nothing holds)
        cgz = cp.c_g_free
        cgp = cp.c_g_free
        if total > f64(0.0):
            if f64(cp.mu_bar) > f64(0.0):
                cgz = cp.c_g
                cgp = cp.c_g
            elif wp.static(PLUG):
                if f64(cp.zeta) > f64(0.0):
                    cgz = cp.c_g
        stepv[c, S_CG] = cgz
        stepv[c, S_CGPSI] = cgp
        S[c, 2] = f64(cgz) / f64(cp.dt_w)
        S[c, 3] = f64(cgp) / f64(cp.dt_w)

    return dict(k_set_time=k_set_time, k_set_time_arr=k_set_time_arr, k_beta=k_beta, k_v0=k_v0, k_old_values=k_old_values, k_kappa=k_kappa, k_gauge=k_gauge)


@functools.cache
def eval_kernels(dtype, features: Features):
    """The evaluation of R_Δt and its gradient: per point, per cell, the gathers onto the control points (per row on CUDA, per cell on the CPU) and the BC projection."""
    (WALL, FRICTION, PLUG, ACTIVE, PROFILE, vec9, vec9d, vecR, vec4, vecT, f64, ZERO, PointConsts,
     CellParams, cell_params, wall_at_point, wall_at, point_terms, point_local, point_volume,
     point_flow, point_total, local_xi, wall_local, pack) = point_names(dtype, features)

    # --- evaluation ------------------------------------------------------------------------
    @wp.kernel(enable_backward=False, module="unique")
    def k_point(mask: wp.array(dtype=wp.int32), x: wp.array2d(dtype=dtype),
                first: wp.array(dtype=wp.int32), Nb: wp.array3d(dtype=dtype),
                cellp: wp.array2d(dtype=dtype), stepv: wp.array2d(dtype=dtype),
                red: wp.array2d(dtype=f64), refq: wp.array2d(dtype=vecR),
                oldq: wp.array2d(dtype=vec4), kappa: wp.array2d(dtype=dtype),
                v0q: wp.array2d(dtype=dtype), wall: wp.array3d(dtype=f64),
                e_loc: wp.array2d(dtype=dtype), e_vol: wp.array2d(dtype=dtype),
                e_flow: wp.array2d(dtype=dtype), d_loc: wp.array2d(dtype=vec9),
                d_vol: wp.array2d(dtype=vec9), d_flow: wp.array2d(dtype=vec9)):
        """Values and local partials ∂/∂ξ of the local, volume and flow densities."""
        c, q = wp.tid()
        if mask[c] == 0:
            return
        xi = local_xi(x, c, q, first, Nb)
        pc = pack(c, q, xi[3], cellp, stepv, red, refq, oldq, kappa, v0q, wall)
        # Gradients before values: in Warp 1.19 a forward call of a function placed before
        # wp.grad of the same function in one kernel makes that gradient zero.
        gl, gpl = wp.grad(point_local)(xi, pc)
        d_loc[c, q] = gl
        gv, gpv = wp.grad(point_volume)(xi, pc)
        d_vol[c, q] = gv
        if wp.static(PLUG):
            gf, gpf = wp.grad(point_flow)(xi, pc)
            d_flow[c, q] = gf
            e_flow[c, q] = point_flow(xi, pc)
        e_loc[c, q] = point_local(xi, pc)
        e_vol[c, q] = point_volume(xi, pc)

    @wp.kernel(enable_backward=False, module="unique")
    def k_reduce(mask: wp.array(dtype=wp.int32), ns: int, nq: int, nc: int,
                 x: wp.array2d(dtype=dtype),
                 xold: wp.array2d(dtype=dtype), cellp: wp.array2d(dtype=dtype),
                 stepv: wp.array2d(dtype=dtype),
                 e_loc: wp.array2d(dtype=dtype), e_vol: wp.array2d(dtype=dtype),
                 e_flow: wp.array2d(dtype=dtype), red: wp.array2d(dtype=f64)):
        """Per-cell sums in float64 and the multipliers λ_V = K(V − V̄), λ_Q = ζΔtQ/π: R over
        its nq slots, the volume and flow over the surface's ns points (the slots after them
        are the motor's spans, D12)."""
        c = wp.tid()
        cp = cell_params(cellp, c)
        if mask[c] == 0:
            return
        el = f64(0.0)
        ab = f64(0.0)
        vol = f64(0.0)
        Q = f64(0.0)
        for q in range(ns):
            el += f64(e_loc[c, q])
            ab += wp.abs(f64(e_loc[c, q]))
            vol += f64(e_vol[c, q])
            if wp.static(PLUG):
                Q += f64(e_flow[c, q])
        for q in range(ns, nq):
            el += f64(e_loc[c, q])
            ab += wp.abs(f64(e_loc[c, q]))
        mz = f64(0.0)
        mp = f64(0.0)
        for I in range(nc):
            mz += f64(x[c, 4 * I + 1] - xold[c, 4 * I + 1])
            mp += f64(x[c, 4 * I + 2] - xold[c, 4 * I + 2])
        mz = mz / f64(nc)
        mp = mp / f64(nc)
        K = f64(cp.K)
        dt = f64(cp.dt_w)
        cgz = f64(stepv[c, S_CG])
        cgp = f64(stepv[c, S_CGPSI])
        zeta = f64(cp.zeta)
        dv = vol - f64(cp.v_bar)
        val = el + f64(0.5) * K * dv * dv + f64(0.5) / dt * (cgz * mz * mz + cgp * mp * mp)
        lq = f64(0.0)
        if wp.static(PLUG):
            val += dt * zeta / TWO_PI * Q * Q
            lq = zeta * dt * Q / PI64
        red[c, R_VAL] = val
        red[c, R_VOL] = vol
        red[c, R_Q] = Q
        red[c, R_LAMV] = K * dv
        red[c, R_LAMQ] = lq
        red[c, R_MZ] = mz
        red[c, R_MPSI] = mp
        red[c, R_ELOC] = el
        # the scale of R's rounding: the magnitudes it is summed from (the motors' work is
        # negative, so |R| alone can be far below it)
        red[c, R_ABS] = ab + (val - el)

    @wp.func
    def field_of(a: int):
        f = 3
        if a < 3:
            f = 0
        elif a < 6:
            f = 1
        elif a < 8:
            f = 2
        return f

    @wp.func
    def deriv_of(a: int):
        d = 0
        if a < 3:
            d = a
        elif a < 6:
            d = a - 3
        elif a < 8:
            d = a - 6
        return d

    @wp.func
    def gather_row(c: int, i: int, n_el: int, ng: int, Nb: wp.array3d(dtype=dtype),
                   src: wp.array2d(dtype=vec9), wa: f64, srcb: wp.array2d(dtype=vec9), wb: f64,
                   srcc: wp.array2d(dtype=vec9), wc: f64):
        I = i // 4
        f = i % 4
        acc = f64(0.0)
        e0 = wp.max(I - 3, 0)
        e1 = wp.min(I, n_el - 1)
        for e in range(e0, e1 + 1):
            j = I - e
            for g in range(ng):
                q = e * ng + g
                sa = src[c, q]
                sb = srcb[c, q]
                sc = srcc[c, q]
                for a in range(9):
                    if field_of(a) == f:
                        s = wa * f64(sa[a])
                        if wb != f64(0.0):
                            s = s + wb * f64(sb[a])
                        if wc != f64(0.0):
                            s = s + wc * f64(sc[a])
                        acc += f64(Nb[q, j, deriv_of(a)]) * s
        return acc

    @wp.func
    def with_gauge(c: int, i: int, nc: int, acc: f64, red: wp.array2d(dtype=f64),
                   cellp: wp.array2d(dtype=dtype), stepv: wp.array2d(dtype=dtype)):
        """Row i of the gradient with the two gauge drags' terms [D6] added (z and ψ rows)."""
        cp = cell_params(cellp, c)
        f = i % 4
        if f == 1:
            acc += f64(stepv[c, S_CG]) / f64(cp.dt_w) / f64(nc) * red[c, R_MZ]
        if f == 2:
            acc += f64(stepv[c, S_CGPSI]) / f64(cp.dt_w) / f64(nc) * red[c, R_MPSI]
        return acc

    @wp.kernel(enable_backward=False, module="unique")
    def k_gather_grad(mask: wp.array(dtype=wp.int32), n_el: int, ng: int,
                      Nb: wp.array3d(dtype=dtype), d_loc: wp.array2d(dtype=vec9),
                      d_vol: wp.array2d(dtype=vec9), d_flow: wp.array2d(dtype=vec9),
                      red: wp.array2d(dtype=f64), cellp: wp.array2d(dtype=dtype),
                      stepv: wp.array2d(dtype=dtype), g: wp.array2d(dtype=dtype)):
        """∂R/∂x_i = Σ_q (∂f_loc + λ_V ∂f_vol + λ_Q ∂f_flow)·∂ξ/∂x_i + gauge."""
        c, i = wp.tid()
        if mask[c] == 0:
            return
        lq = f64(0.0)
        if wp.static(PLUG):
            lq = red[c, R_LAMQ]
        acc = gather_row(c, i, n_el, ng, Nb, d_loc, f64(1.0), d_vol, red[c, R_LAMV], d_flow, lq)
        g[c, i] = dtype(with_gauge(c, i, n_el + 3, acc, red, cellp, stepv))

    @wp.kernel(enable_backward=False, module="unique")
    def k_gather(mask: wp.array(dtype=wp.int32), n_el: int, ng: int, Nb: wp.array3d(dtype=dtype),
                 src: wp.array2d(dtype=vec9), out: wp.array2d(dtype=f64)):
        c, i = wp.tid()
        if mask[c] == 0:
            return
        out[c, i] = gather_row(c, i, n_el, ng, Nb, src, f64(1.0), src, f64(0.0), src, f64(0.0))

    @wp.func
    def gather_cells(c: int, n_el: int, ng: int, Nb: wp.array3d(dtype=dtype),
                     src: wp.array2d(dtype=vec9), wa: f64, srcb: wp.array2d(dtype=vec9),
                     wb: f64, srcc: wp.array2d(dtype=vec9), wc: f64,
                     out: wp.array2d(dtype=f64)):
        """out[c, :] ← every row's :func:`gather_row` at once, one thread per cell: each
        point's weighted partials are formed once and scattered onto its element's four
        control points. Each entry receives the same terms in the same order (elements,
        points, then its field's derivatives ascending), so it is bit-identical."""
        n = 4 * (n_el + 3)
        for i in range(n):
            out[c, i] = f64(0.0)
        for e in range(n_el):
            for gq in range(ng):
                q = e * ng + gq
                sa = src[c, q]
                sb = srcb[c, q]
                sc = srcc[c, q]
                sw = vec9d()
                for a in range(wp.static(NXI)):
                    v = wa * f64(sa[a])
                    if wb != f64(0.0):
                        v = v + wb * f64(sb[a])
                    if wc != f64(0.0):
                        v = v + wc * f64(sc[a])
                    sw[a] = v
                for l in range(wp.static(4)):
                    for f in range(wp.static(4)):
                        i = 4 * (e + l) + wp.static(f)
                        acc = out[c, i]
                        for da in range(wp.static(XI_FIELD.count(f))):
                            acc += f64(Nb[q, l, da]) * sw[wp.static(XI_FIELD.index(f) + da)]
                        out[c, i] = acc

    @wp.kernel(enable_backward=False, module="unique")
    def k_gather_grad_cells(mask: wp.array(dtype=wp.int32), n_el: int, ng: int,
                            Nb: wp.array3d(dtype=dtype), d_loc: wp.array2d(dtype=vec9),
                            d_vol: wp.array2d(dtype=vec9), d_flow: wp.array2d(dtype=vec9),
                            red: wp.array2d(dtype=f64), cellp: wp.array2d(dtype=dtype),
                            stepv: wp.array2d(dtype=dtype), acc: wp.array2d(dtype=f64),
                            g: wp.array2d(dtype=dtype)):
        """:func:`k_gather_grad`, one thread per cell (:func:`gather_cells` into the float64
        ``acc``, then the gauge terms and the cast): bit-identical, for the CPU."""
        c = wp.tid()
        if mask[c] == 0:
            return
        lq = f64(0.0)
        if wp.static(PLUG):
            lq = red[c, R_LAMQ]
        gather_cells(c, n_el, ng, Nb, d_loc, f64(1.0), d_vol, red[c, R_LAMV], d_flow, lq, acc)
        nc = n_el + 3
        for i in range(4 * nc):
            g[c, i] = dtype(with_gauge(c, i, nc, acc[c, i], red, cellp, stepv))

    @wp.kernel(enable_backward=False, module="unique")
    def k_gather_cells(mask: wp.array(dtype=wp.int32), n_el: int, ng: int,
                       Nb: wp.array3d(dtype=dtype), src: wp.array2d(dtype=vec9),
                       out: wp.array2d(dtype=f64)):
        """:func:`k_gather`, one thread per cell: bit-identical, for the CPU."""
        c = wp.tid()
        if mask[c] == 0:
            return
        gather_cells(c, n_el, ng, Nb, src, f64(1.0), src, f64(0.0), src, f64(0.0), out)

    @wp.kernel(enable_backward=False, module="unique")
    def k_project(mask: wp.array(dtype=wp.int32), nc: int, g: wp.array2d(dtype=dtype)):
        """The BC projector P: ρ_0 = ρ_{n−1} = 0 fixed, z_0 ≡ z_1 and z_{n−2} ≡ z_{n−1} tied."""
        c = wp.tid()
        if mask[c] == 0:
            return
        g[c, 0] = ZERO
        g[c, 4 * (nc - 1)] = ZERO
        m = dtype(0.5) * (g[c, 1] + g[c, 5])
        g[c, 1] = m
        g[c, 5] = m
        a = 4 * (nc - 2) + 1
        m2 = dtype(0.5) * (g[c, a] + g[c, a + 4])
        g[c, a] = m2
        g[c, a + 4] = m2

    out = dict(k_point=k_point, k_reduce=k_reduce, k_gather_grad=k_gather_grad, k_gather=k_gather, k_gather_grad_cells=k_gather_grad_cells, k_gather_cells=k_gather_cells, k_project=k_project)
    if features.motor_split:
        out.update(motor_eval_kernels(dtype, features))
    return out


#: [D12] a span's motor moments: the weighted mass matrix M_jl = Σ_nodes N_j N_l ω dS₀ᵐ
#: packed as its lower triangle (``packed``'s order, 10 entries), then B_j = Σ_nodes N_j κ dS₀ᵐ
#: (ω, κ: the nodes' weights of 1/|v⁰|_ε and v⁰/|v⁰|_ε, ``motor_panel_weights``)
vecM = wp.types.vector(length=14, dtype=wp.float64)
vec5d = wp.types.vector(length=5, dtype=wp.float64)


@functools.cache
def motor_funcs(dtype, features: Features):
    """[D12] The motor on its own rule, per span: its density is quadratic in Δγ with a
    weight that depends on the step alone (v⁰ at t^{n+1}, v_ε), so its integral over a span
    is ½a ΔγᵀMΔγ − τ BᵀΔγ (a = τ_stall·w/Δt, Δγ the span's four γ controls minus X̂'s) with
    the moments M, B of :data:`vecM` summed once per step, not once per iterate (the
    nodes' weights in closed form, docs/model.md D12)."""
    P = point_funcs(dtype, features)
    CellParams, f64 = P["CellParams"], P["f64"]

    @wp.func
    def motor_span(c: int, e: int, x: wp.array2d(dtype=dtype), xold: wp.array2d(dtype=dtype),
                   cp: CellParams, M: vecM):
        """Span e's motor integral and its partials by the span's four γ controls."""
        a = f64(cp.tau) * f64(cp.w) / f64(cp.dt_w)
        tau = f64(cp.tau)
        i = 4 * e + 3
        d0 = f64(x[c, i] - xold[c, i])
        d1 = f64(x[c, i + 4] - xold[c, i + 4])
        d2 = f64(x[c, i + 8] - xold[c, i + 8])
        d3 = f64(x[c, i + 12] - xold[c, i + 12])
        m0 = M[0] * d0 + M[1] * d1 + M[3] * d2 + M[6] * d3
        m1 = M[1] * d0 + M[2] * d1 + M[4] * d2 + M[7] * d3
        m2 = M[3] * d0 + M[4] * d1 + M[5] * d2 + M[8] * d3
        m3 = M[6] * d0 + M[7] * d1 + M[8] * d2 + M[9] * d3
        E = (d0 * (f64(0.5) * a * m0 - tau * M[10]) + d1 * (f64(0.5) * a * m1 - tau * M[11])
             + d2 * (f64(0.5) * a * m2 - tau * M[12]) + d3 * (f64(0.5) * a * m3 - tau * M[13]))
        return vec5d(E, a * m0 - tau * M[10], a * m1 - tau * M[11], a * m2 - tau * M[12],
                     a * m3 - tau * M[13])

    return dict(motor_span=motor_span)


@functools.cache
def motor_eval_kernels(dtype, features: Features):
    """[D12] The motor's own rule: its moments per span at the step's start
    (``k_motor_moments``), its integral per span into the energy's slot n_surface + e and
    its γ-partials (``k_motor_span``), added onto the γ rows of the gradient the surface's
    gather wrote (``k_gather_motor``, per cell: deterministic on every device)."""
    P = point_funcs(dtype, features)
    vecR, f64, cell_params, vec9 = P["vecR"], P["f64"], P["cell_params"], P["vec9"]
    ACTIVE = features.activity
    motor_span = motor_funcs(dtype, features)["motor_span"]

    @wp.kernel(enable_backward=False, module="unique")
    def k_motor_moments(q0: int, mp: int, cellp: wp.array2d(dtype=dtype),
                        refq: wp.array2d(dtype=vecR), v0q: wp.array2d(dtype=dtype),
                        Nb: wp.array3d(dtype=dtype), motm: wp.array2d(dtype=vecM)):
        """Span e's moments from its mp panels (2·mp + 1 nodes from q0 + e·(2·mp + 1)): the
        nodes' weights ω, κ (``motor_panel_weights``) times dS₀ᵐ (the panel's width in it)."""
        c, e = wp.tid()
        ve = f64(cell_params(cellp, c).v_eps)
        acc = vecM()
        base = q0 + e * (2 * mp + 1)
        for k in range(mp):
            q = base + 2 * k
            va = f64(0.0)
            vm = f64(0.0)
            vb = f64(0.0)
            if wp.static(ACTIVE):
                va = f64(v0q[c, q])
                vm = f64(v0q[c, q + 1])
                vb = f64(v0q[c, q + 2])
            wk = motor_panel_weights(va, vm, vb, ve)
            for i in range(3):
                qi = q + i
                dsm = f64(refq[c, qi][6])
                om = wk[i] * dsm
                ka = wk[3 + i] * dsm
                n0 = f64(Nb[qi, 0, 0])
                n1 = f64(Nb[qi, 1, 0])
                n2 = f64(Nb[qi, 2, 0])
                n3 = f64(Nb[qi, 3, 0])
                acc += vecM(om * n0 * n0, om * n1 * n0, om * n1 * n1, om * n2 * n0,
                            om * n2 * n1, om * n2 * n2, om * n3 * n0, om * n3 * n1,
                            om * n3 * n2, om * n3 * n3, ka * n0, ka * n1, ka * n2, ka * n3)
        motm[c, e] = acc

    @wp.kernel(enable_backward=False, module="unique")
    def k_motor_span(mask: wp.array(dtype=wp.int32), q0: int, x: wp.array2d(dtype=dtype),
                     xold: wp.array2d(dtype=dtype), cellp: wp.array2d(dtype=dtype),
                     motm: wp.array2d(dtype=vecM), e_loc: wp.array2d(dtype=dtype),
                     d_loc: wp.array2d(dtype=vec9)):
        c, e = wp.tid()
        if mask[c] == 0:
            return
        r = motor_span(c, e, x, xold, cell_params(cellp, c), motm[c, e])
        e_loc[c, q0 + e] = dtype(r[0])
        d = vec9()
        d[0] = dtype(r[1])
        d[1] = dtype(r[2])
        d[2] = dtype(r[3])
        d[3] = dtype(r[4])
        d_loc[c, q0 + e] = d

    @wp.kernel(enable_backward=False, module="unique")
    def k_gather_motor(mask: wp.array(dtype=wp.int32), n_el: int, q0: int,
                       d_loc: wp.array2d(dtype=vec9), g: wp.array2d(dtype=dtype)):
        c = wp.tid()
        if mask[c] == 0:
            return
        for e in range(n_el):
            d = d_loc[c, q0 + e]
            for j in range(4):
                g[c, 4 * (e + j) + 3] = g[c, 4 * (e + j) + 3] + d[j]

    return dict(k_motor_moments=k_motor_moments, k_motor_span=k_motor_span,
                k_gather_motor=k_gather_motor)


@functools.cache
def observe_kernels(dtype, features: Features):
    """The per-cell observables of a step (``k_observe``)."""
    SPLIT = features.motor_split
    motor_span = motor_funcs(dtype, features)["motor_span"]
    (WALL, FRICTION, PLUG, ACTIVE, PROFILE, vec9, vec9d, vecR, vec4, vecT, f64, ZERO, PointConsts,
     CellParams, cell_params, wall_at_point, wall_at, point_terms, point_local, point_volume,
     point_flow, point_total, local_xi, wall_local, pack) = point_names(dtype, features)

    @wp.kernel(enable_backward=False, module="unique")
    def k_observe(nq: int, x: wp.array2d(dtype=dtype), first: wp.array(dtype=wp.int32),
                  Nb: wp.array3d(dtype=dtype), cellp: wp.array2d(dtype=dtype),
                  stepv: wp.array2d(dtype=dtype), red: wp.array2d(dtype=f64),
                  refq: wp.array2d(dtype=vecR), oldq: wp.array2d(dtype=vec4),
                  kappa: wp.array2d(dtype=dtype), v0q: wp.array2d(dtype=dtype),
                  wall: wp.array3d(dtype=f64), n_el: int, xold: wp.array2d(dtype=dtype),
                  motm: wp.array2d(dtype=vecM), out: wp.array2d(dtype=f64)):
        """Per-cell observables of the step just taken (docs/model.md, "Observables"), over
        the surface's nq points (and with the motor's own rule [D12] its n_el spans).

        out: 0 E, 1 V, 2 area, 3 centroid z, 4 contact length, 5 Q, 6 friction force,
        7 hydraulic force, 8 A_eff, 9 stretch, 10 bend, 11 contact, 12 friction diss.·Δt,
        13 motor·Δt.
        """
        c = wp.tid()
        cp = cell_params(cellp, c)
        E = f64(0.0)
        vol = f64(0.0)
        area = f64(0.0)
        zc = f64(0.0)
        lc = f64(0.0)
        ff = f64(0.0)
        aeff = f64(0.0)
        st = f64(0.0)
        be = f64(0.0)
        co = f64(0.0)
        fr = f64(0.0)
        mo = f64(0.0)
        dt = f64(cp.dt_w)
        if wp.static(SPLIT):
            for e in range(n_el):
                mo += motor_span(c, e, x, xold, cp, motm[c, e])[0]
        for q in range(nq):
            xi = local_xi(x, c, q, first, Nb)
            pc = pack(c, q, xi[3], cellp, stepv, red, refq, oldq, kappa, v0q, wall)
            t = point_terms(xi, pc)
            w = f64(refq[c, q][3])
            rho = f64(xi[0])
            st += f64(t[0])
            be += f64(t[1])
            co += f64(t[2])
            fr += f64(t[3])
            mo += f64(t[4])
            vol += f64(t[5])
            zc += f64(t[5]) * f64(xi[3])
            area += TWO_PI * rho * wp.sqrt(f64(xi[1] * xi[1] + xi[4] * xi[4])) * w
            if rho > f64(wall_at_point(xi[3], pc)):
                lc += f64(xi[4]) * w
            if wp.static(WALL):
                p = contact_pressure(xi[0], wall_at_point(xi[3], pc), pc.k_c, pc.delta)
                ff += f64(cp.mu_bar) * f64(p) * f64(xi[3] - pc.z_n) / dt * f64(pc.dS0)
            aeff -= f64(kappa[c, q]) * f64(2.0) * rho * f64(xi[1]) * w
        dv = vol - f64(cp.v_bar)
        E = st + be + co + f64(0.5) * f64(cp.K) * dv * dv
        Q = f64(0.0)
        if wp.static(PLUG):
            Q = red[c, R_Q]
        out[c, 0] = E
        out[c, 1] = vol
        out[c, 2] = area
        out[c, 3] = zc / vol
        out[c, 4] = lc
        out[c, 5] = Q
        out[c, 6] = ff
        out[c, 7] = f64(cp.zeta) * aeff * Q
        out[c, 8] = aeff
        out[c, 9] = st
        out[c, 10] = be
        out[c, 11] = co
        out[c, 12] = fr
        out[c, 13] = mo

    return dict(k_observe=k_observe)


@functools.cache
def hessian_kernels(dtype, features: Features):
    """The banded Hessian: the point Hessians (per point; by lanes on CUDA) and the band assembly (per row, per cell, or by block)."""
    (WALL, FRICTION, PLUG, ACTIVE, PROFILE, vec9, vec9d, vecR, vec4, vecT, f64, ZERO, PointConsts,
     CellParams, cell_params, wall_at_point, wall_at, point_terms, point_local, point_volume,
     point_flow, point_total, local_xi, wall_local, pack) = point_names(dtype, features)

    # --- Hessian -------------------------------------------------------------------------
    HREL = 1e-5 if dtype == wp.float64 else 3e-3

    @wp.kernel(enable_backward=False, module="unique")
    def k_point_hess(mask: wp.array(dtype=wp.int32), x: wp.array2d(dtype=dtype),
                     first: wp.array(dtype=wp.int32), Nb: wp.array3d(dtype=dtype),
                     cellp: wp.array2d(dtype=dtype), stepv: wp.array2d(dtype=dtype),
                     red: wp.array2d(dtype=f64), refq: wp.array2d(dtype=vecR),
                     oldq: wp.array2d(dtype=vec4), kappa: wp.array2d(dtype=dtype),
                     v0q: wp.array2d(dtype=dtype), wall: wp.array3d(dtype=f64),
                     hxi: wp.array3d(dtype=f64),
                     d_vol: wp.array2d(dtype=vec9), d_flow: wp.array2d(dtype=vec9)):
        """9×9 local Hessian of ``point_total`` by central differences of its exact
        gradient (lower triangle, float64), and the local partials of V and Q."""
        c, q = wp.tid()
        if mask[c] == 0:
            return
        xi = local_xi(x, c, q, first, Nb)
        pc = pack(c, q, xi[3], cellp, stepv, red, refq, oldq, kappa, v0q, wall)
        gv, gpv = wp.grad(point_volume)(xi, pc)
        d_vol[c, q] = gv
        if wp.static(PLUG):
            gf, gpf = wp.grad(point_flow)(xi, pc)
            d_flow[c, q] = gf
        for a in range(9):
            h = dtype(HREL) * (dtype(1.0) + wp.abs(xi[a]))
            xp = xi
            xm = xi
            xp[a] = xi[a] + h
            xm[a] = xi[a] - h
            gp, gpp = wp.grad(point_total)(xp, pc)
            gm, gpm = wp.grad(point_total)(xm, pc)
            hh = f64(xp[a] - xm[a])
            for b in range(9):
                col = f64(gp[b] - gm[b]) / hh
                if b == a:
                    hxi[c, q, a * (a + 1) // 2 + a] = col
                elif b < a:
                    k = a * (a + 1) // 2 + b
                    hxi[c, q, k] = hxi[c, q, k] + f64(0.5) * col
                else:
                    k = b * (b + 1) // 2 + a
                    hxi[c, q, k] = hxi[c, q, k] + f64(0.5) * col

    PTS = 3    # points per block of k_point_hess_block: 3 × 9 directions = 27 of 32 lanes

    @wp.kernel(enable_backward=False, module="unique", module_options={"block_dim": 32})
    def k_point_hess_block(mask: wp.array(dtype=wp.int32), nq: int, x: wp.array2d(dtype=dtype),
                           first: wp.array(dtype=wp.int32), Nb: wp.array3d(dtype=dtype),
                           cellp: wp.array2d(dtype=dtype), stepv: wp.array2d(dtype=dtype),
                           red: wp.array2d(dtype=f64), refq: wp.array2d(dtype=vecR),
                           oldq: wp.array2d(dtype=vec4), kappa: wp.array2d(dtype=dtype),
                           v0q: wp.array2d(dtype=dtype), wall: wp.array3d(dtype=f64),
                           hxi: wp.array3d(dtype=f64),
                           d_vol: wp.array2d(dtype=vec9), d_flow: wp.array2d(dtype=vec9)):
        """:func:`k_point_hess` with one lane per (point, direction): a block takes PTS
        points of a cell, each of its 9 lanes per point differences the gradient along its
        own direction (2 gradient evaluations instead of 18 in one thread), the columns meet
        in shared memory and are symmetrized in k_point_hess's order, bit for bit."""
        blk, lane = wp.tid()
        G = (nq + PTS - 1) // PTS
        c = blk // G
        if mask[c] == 0:
            return                     # the whole block: c is the block's
        g0 = (blk - c * G) * PTS
        nb = wp.block_dim()
        T = wp.tile_zeros(shape=(wp.static(PTS * 9), 9), dtype=f64, storage="shared")
        rounds = (PTS * 9 + nb - 1) // nb
        for r in range(rounds):
            l = r * nb + lane
            pp = l // 9
            a = l - 9 * pp
            q = g0 + pp
            act = l < PTS * 9 and q < nq
            col = vec9d()
            if act:
                xi = local_xi(x, c, q, first, Nb)
                pc = pack(c, q, xi[3], cellp, stepv, red, refq, oldq, kappa, v0q, wall)
                if a == 0:
                    gv, gpv = wp.grad(point_volume)(xi, pc)
                    d_vol[c, q] = gv
                    if wp.static(PLUG):
                        gf, gpf = wp.grad(point_flow)(xi, pc)
                        d_flow[c, q] = gf
                h = dtype(HREL) * (dtype(1.0) + wp.abs(xi[a]))
                xp = xi
                xm = xi
                xp[a] = xi[a] + h
                xm[a] = xi[a] - h
                gp, gpp = wp.grad(point_total)(xp, pc)
                gm, gpm = wp.grad(point_total)(xm, pc)
                hh = f64(xp[a] - xm[a])
                for b in range(9):
                    col[b] = f64(gp[b] - gm[b]) / hh
            for b in range(9):
                wp.tile_scatter_masked(T, wp.min(l, PTS * 9 - 1), b, col[b], act)
        # entry (A, B), A > B: direction B's half first, then A's (k_point_hess's loop order)
        for t in range(lane, PTS * NH, nb):
            pp = t // NH
            kk = t - NH * pp
            q = g0 + pp
            if q < nq:
                AB = tri_split(kk)
                A = AB[0]
                B = AB[1]
                v = T[9 * pp + A, A]
                if B < A:
                    v = (f64(0.0) + f64(0.5) * T[9 * pp + B, A]) + f64(0.5) * T[9 * pp + A, B]
                hxi[c, q, kk] = v

    @wp.kernel(enable_backward=False, module="unique")
    def k_band_fields(mask: wp.array(dtype=wp.int32), n_el: int, ng: int,
                      Nb: wp.array3d(dtype=dtype), hxi: wp.array3d(dtype=f64),
                      band: wp.array3d(dtype=f64)):
        """Row i of the lower band of Σ_q Bᵀ ∇²f B (B: ξ from control points), one thread per
        (cell, row): each entry gathers over the elements its two control points share,
        visiting only row i's and column j's field offsets (a 3 × 3 masked nest; a warp's
        lanes hold rows of all four fields, and a 9 × 9 nest masked by field diverged about
        4-way: 4.5× slower on an H200). Each entry accumulates elements, points, then a, b
        ascending: the band of :func:`k_band_cells`, bit for bit."""
        c, i = wp.tid()
        if mask[c] == 0:
            return
        I = i // 4
        fi = i % 4
        for k in range(wp.static(NBAND)):
            band[c, i, k] = f64(0.0)
        # runtime k, e, q loops: unrolling k too took NVRTC minutes per variant
        kmax = wp.min(16, i + 1)
        for k in range(kmax):
            j = i - k
            J = j // 4
            fj = j % 4
            if I - J <= 3:
                acc = f64(0.0)
                e0 = wp.max(I - 3, 0)
                e1 = wp.min(J, n_el - 1)
                for e in range(e0, e1 + 1):
                    for gq in range(ng):
                        q = e * ng + gq
                        for da in range(wp.static(3)):
                            if da < XI_COUNT[fi]:
                                a = XI_START[fi] + da
                                na = f64(Nb[q, I - e, da])
                                for db in range(wp.static(3)):
                                    if db < XI_COUNT[fj]:
                                        b = XI_START[fj] + db
                                        nb = f64(Nb[q, J - e, db])
                                        kk = wp.max(a, b) * (wp.max(a, b) + 1) // 2 \
                                            + wp.min(a, b)
                                        acc += na * hxi[c, q, kk] * nb
                band[c, i, k] = acc

    vecH = wp.types.vector(length=NH, dtype=f64)
    mat43 = wp.types.matrix(shape=(4, 3), dtype=f64)

    @wp.kernel(enable_backward=False, module="unique")
    def k_band_cells(mask: wp.array(dtype=wp.int32), n_el: int, ng: int,
                     Nb: wp.array3d(dtype=dtype), hxi: wp.array3d(dtype=f64),
                     band: wp.array3d(dtype=f64)):
        """:func:`k_band_fields`'s band, one thread per cell: each element's points are scattered
        onto the 16×16 block of its four control points, instead of every (row, column) pair
        gathering over the elements it shares. Each entry receives the same terms in the
        same order (elements, then their points ascending, then a, b ascending), so the band
        is bit-identical. Each point's 45 Hessian entries and 12 basis values are read once;
        every loop below the point is unrolled and pruned at build time (``wp.static`` of the
        loop variables: the lower triangle j ≤ i, each field's derivatives, the packed index),
        which leaves 81 multiply-adds per pair of control points and no masks — the masked form of the
        same unrolling took 22.9 s to compile, this one ≈ 1.3 s. The CPU default (one thread
        walks the whole launch there anyway); a GPU needs the (cell, row) threads of the
        other two."""
        c = wp.tid()
        if mask[c] == 0:
            return
        n = 4 * (n_el + 3)
        for i in range(n):
            for k in range(wp.static(NBAND)):
                band[c, i, k] = f64(0.0)
        for e in range(n_el):
            for gq in range(ng):
                q = e * ng + gq
                h = vecH()
                for kk in range(wp.static(NH)):
                    h[kk] = hxi[c, q, kk]
                N = mat43()
                for l in range(wp.static(4)):
                    for d in range(wp.static(3)):
                        N[l, d] = f64(Nb[q, l, d])
                for li in range(wp.static(4)):
                    for lj in range(wp.static(4)):
                        for fi in range(wp.static(4)):
                            for fj in range(wp.static(4)):
                                if wp.static(4 * lj + fj <= 4 * li + fi):
                                    i = 4 * e + wp.static(4 * li + fi)
                                    k = wp.static(4 * (li - lj) + fi - fj)
                                    acc = band[c, i, k]
                                    for da in range(wp.static(XI_FIELD.count(fi))):
                                        na = N[li, da]
                                        for db in range(wp.static(XI_FIELD.count(fj))):
                                            kk = wp.static(packed(XI_FIELD.index(fi) + da,
                                                                  XI_FIELD.index(fj) + db))
                                            acc += na * h[kk] * N[lj, db]
                                    band[c, i, k] = acc

    @wp.kernel(enable_backward=False, module="unique", module_options={"block_dim": 32})
    def k_band_block(mask: wp.array(dtype=wp.int32), n_el: int, ng: int,
                     Nb: wp.array3d(dtype=dtype), hxi: wp.array3d(dtype=f64),
                     band: wp.array3d(dtype=f64)):
        """:func:`k_band_cells`'s scatter by one thread block per cell (``wp.launch_tiled``),
        bit for bit: the elements in ascending order, a barrier between them (neighbours
        share three control points); an element's 136 lower-triangle entries of its 16×16
        block shared by the lanes, each entry summing the element's points in order. Each
        entry receives k_band_cells's terms in its order (elements, points, then a, b
        ascending); the field offsets are masked at run time (an entry's fields depend on
        its lane)."""
        c, lane = wp.tid()
        if mask[c] == 0:
            return
        nb = wp.block_dim()
        n = 4 * (n_el + 3)
        for e in range(lane, n * NBAND, nb):
            i = e // NBAND
            band[c, i, e - i * NBAND] = f64(0.0)
        block_sync()
        for e in range(n_el):
            for t in range(lane, 136, nb):
                rs = tri_split(t)
                r = rs[0]
                s2 = rs[1]
                li = r // 4
                fi = r - 4 * li
                lj = s2 // 4
                fj = s2 - 4 * lj
                i = 4 * e + r
                k = r - s2
                acc = band[c, i, k]
                for gq in range(ng):
                    q = e * ng + gq
                    for da in range(wp.static(3)):
                        if da < XI_COUNT[fi]:
                            a = XI_START[fi] + da
                            na = f64(Nb[q, li, da])
                            for db in range(wp.static(3)):
                                if db < XI_COUNT[fj]:
                                    b = XI_START[fj] + db
                                    kk = wp.max(a, b) * (wp.max(a, b) + 1) // 2 + wp.min(a, b)
                                    acc += na * hxi[c, q, kk] * f64(Nb[q, lj, db])
                band[c, i, k] = acc
            block_sync()

    out = dict(k_point_hess=k_point_hess, k_point_hess_block=k_point_hess_block, k_band_fields=k_band_fields, k_band_cells=k_band_cells, k_band_block=k_band_block)
    if features.motor_split:
        out.update(motor_hessian_kernels(dtype, features))
    return out


@functools.cache
def motor_hessian_kernels(dtype, features: Features):
    """[D12] The motor's own rule in the band: a·M of each span (exact, the density being
    quadratic in γ) added onto the γ rows of the surface's band, per cell."""
    cell_params = point_funcs(dtype, features)["cell_params"]
    f64 = wp.float64

    @wp.kernel(enable_backward=False, module="unique")
    def k_band_motor(mask: wp.array(dtype=wp.int32), n_el: int, cellp: wp.array2d(dtype=dtype),
                     motm: wp.array2d(dtype=vecM), band: wp.array3d(dtype=f64)):
        c = wp.tid()
        if mask[c] == 0:
            return
        cp = cell_params(cellp, c)
        a = f64(cp.tau) * f64(cp.w) / f64(cp.dt_w)
        for e in range(n_el):
            M = motm[c, e]
            for li in range(wp.static(4)):
                for lj in range(wp.static(4)):
                    if wp.static(lj <= li):
                        i = 4 * (e + li) + 3
                        kk = wp.static(4 * (li - lj))
                        band[c, i, kk] = band[c, i, kk] + a * M[wp.static(packed(li, lj))]

    return dict(k_band_motor=k_band_motor)


@functools.cache
def build(dtype, features: Features):
    """Every kernel of one (dtype, features) variant by name, with the vector types
    ``vec9``, ``vecR``, ``vec4``, ``vecT`` (the families are cached on their own)."""
    P = point_funcs(dtype, features)
    K = dict(point_terms=P["point_terms"], local_xi=P["local_xi"], pack=P["pack"],
             wall_at=P["wall_at"], vec9=P["vec9"], vecR=P["vecR"], vec4=P["vec4"],
             vecT=P["vecT"])
    for family in (prep_kernels, eval_kernels, observe_kernels, hessian_kernels):
        K.update(family(dtype, features))
    return K
