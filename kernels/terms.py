"""One ``@wp.func`` density per energy, dissipation or activity term of SI Note 5.

Each function is generic in the float type (``Any``), takes local quantities at one
quadrature point and returns a density per reference area (multiplied by dS₀ by the caller)
unless it says otherwise. The kernels get their local derivatives from ``wp.grad``; the
NumPy reference (``warp_metaboly/reference.py``) derives them by hand, and tests compare both
with finite differences. Equations and decisions [Dn] refer to docs/model.md.
"""
from typing import Any

import warp as wp

SQRT_E = 1.6487212707001282
PI = 3.141592653589793
# Never write type(x)(2.0 * PI): Warp 1.19 folds the product in float32 first.


@wp.func
def stretch_density(rho: Any, drho: Any, dz: Any, dpsi: Any, gam: Any, rho0: Any, a0: Any,
                    Y: Any):
    """Kirchhoff–Saint Venant (Y/2)|C − C̄(γ)|², Eqs. (46)–(47)."""
    one = type(rho)(1.0)
    c11 = (drho * drho + dz * dz + rho * rho * dpsi * dpsi) / (a0 * a0)
    c12 = rho * rho * dpsi / (rho0 * a0)
    q = rho / rho0
    e1 = c11 - one
    e2 = c12 - gam
    e3 = q * q - one - gam * gam
    return type(rho)(0.5) * Y * (e1 * e1 + type(rho)(2.0) * e2 * e2 + e3 * e3)


@wp.func
def mean_curvature(rho: Any, drho: Any, ddrho: Any, dz: Any, ddz: Any):
    """[D1] H = κ₁ + κ₂ of the surface of revolution (2/R on a sphere). [D2]: no pole clamp."""
    s2 = drho * drho + dz * dz
    s = wp.sqrt(s2)
    k1 = (drho * ddz - dz * ddrho) / (s2 * s)
    k2 = dz / (rho * s)
    return k1 + k2


@wp.func
def bend_density(H: Any, D: Any):
    """Helfrich (D/2) H² (SI Note 5, "Elastic energy")."""
    return type(H)(0.5) * D * H * H


@wp.func
def wall_radius(r0: Any, taper: Any, z: Any):
    """[D8] Capillary radius at axial position z: r(z) = r₀ + (dr/dz)·z (uniform: dr/dz = 0;
    the experiments' pulled capillaries are tapered, SI Supp. Fig. 2b). A general profile
    adds its offset r_p(z) − r_p(0) to this (taper 0 then; ``wall_profile_offset``)."""
    return r0 + taper * z


@wp.func
def hermite_value(t: Any, h: Any, d0: Any, d1: Any, m0: Any, m1: Any):
    """[D8] Cubic Hermite on one interval of a wall profile, t = (z − z_i)/h ∈ [0, 1]:
    values d0, d1 and slopes m0, m1 (per µm) at its ends (``interp.hermite_eval``). Written
    in z through t so that ``wp.grad`` gives the wall's dr/dz to the contact terms."""
    one = type(t)(1.0)
    two = type(t)(2.0)
    three = type(t)(3.0)
    t2 = t * t
    t3 = t2 * t
    return ((two * t3 - three * t2 + one) * d0 + (t3 - two * t2 + t) * h * m0
            + (three * t2 - two * t3) * d1 + (t3 - t2) * h * m1)


@wp.func
def hermite_slope(t: Any, h: Any, d0: Any, d1: Any, m0: Any, m1: Any):
    """[D8] d/dz of :func:`hermite_value`: the wall's slope dr/dz on the interval."""
    two = type(t)(2.0)
    three = type(t)(3.0)
    four = type(t)(4.0)
    six = type(t)(6.0)
    t2 = t * t
    return ((six * t2 - six * t) / h * (d0 - d1) + (three * t2 - four * t + type(t)(1.0)) * m0
            + (three * t2 - two * t) * m1)


@wp.func
def wall_interval(wall: wp.array3d(dtype=wp.float64), c: int, n: int, z: wp.float64):
    """[D8] Index i of the profile interval z_i ≤ z < z_{i+1} of cell c (n samples in
    wall[c, :, 0]); −1 below z_0, n − 1 at or above z_{n−1} (constant extrapolation).
    Bisection with a runtime loop (log₂ n turns; never unrolled)."""
    i = int(-1)
    if z >= wall[c, n - 1, 0]:
        i = n - 1
    elif z >= wall[c, 0, 0]:
        lo = int(0)
        hi = n - 1
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if wall[c, mid, 0] <= z:
                lo = mid
            else:
                hi = mid
        i = lo
    return i


@wp.func
def wall_profile_offset(wall: wp.array3d(dtype=wp.float64), c: int, n: int, z: wp.float64):
    """[D8] (r(z) − r(0), dr/dz) of cell c's wall profile, the table wall[c, i] = (z_i,
    r_i − r(0), m_i) (``batch.wall_table``); constant beyond the ends (slope 0); (0, 0)
    for a cell without a profile (n = 0). Outside ``wp.grad`` only (it has a loop)."""
    out = wp.vec2d(wp.float64(0.0), wp.float64(0.0))
    if n > 0:
        i = wall_interval(wall, c, n, z)
        if i < 0:
            out = wp.vec2d(wall[c, 0, 1], wp.float64(0.0))
        elif i >= n - 1:
            out = wp.vec2d(wall[c, n - 1, 1], wp.float64(0.0))
        else:
            h = wall[c, i + 1, 0] - wall[c, i, 0]
            t = (z - wall[c, i, 0]) / h
            d0 = wall[c, i, 1]
            d1 = wall[c, i + 1, 1]
            m0 = wall[c, i, 2]
            m1 = wall[c, i + 1, 2]
            out = wp.vec2d(hermite_value(t, h, d0, d1, m0, m1), hermite_slope(t, h, d0, d1, m0, m1))
    return out


@wp.func
def contact_potential(rho: Any, r: Any, k: Any, delta: Any):
    """[D8] 𝒱(ρ) = (k/3)((ρ − r)/δ)³ for ρ ≥ r (p = 3), else 0."""
    d = (rho - r) / delta
    e = type(rho)(0.0)
    if d > type(rho)(0.0):
        e = k * d * d * d / type(rho)(3.0)
    return e


@wp.func
def contact_pressure(rho: Any, r: Any, k: Any, delta: Any):
    """𝒱'(ρ) = (k/δ)((ρ − r)/δ)², the normal contact pressure."""
    d = (rho - r) / delta
    p = type(rho)(0.0)
    if d > type(rho)(0.0):
        p = k * d * d / delta
    return p


@wp.func
def friction_density(pressure: Any, dz_step: Any, rho: Any, dpsi_step: Any, mu_bar: Any,
                     dt: Any):
    """Δt·W_wall density: µ̄𝒱'(ρ)/(2Δt)·[Δz² + (ρΔψ)²] (SI "Friction with the capillary wall")."""
    rp = rho * dpsi_step
    return mu_bar * pressure / (type(rho)(2.0) * dt) * (dz_step * dz_step + rp * rp)


@wp.func
def motor_density(dgam: Any, v0: Any, tau_stall: Any, w: Any, v_eps: Any, dt: Any):
    """[D4] Δt·(1/w)·a_ε(wΔγ/Δt, v⁰), a_ε = τ_stall/(2|v⁰|_ε)(v² − 2vv⁰).

    The potential that reproduces Eq. (48) exactly (the SI's printed one lacks the 1/2);
    |v⁰|_ε = sqrt(v⁰² + v_ε²) regularizes the locked motor.
    """
    v = w * dgam / dt
    m = wp.sqrt(v0 * v0 + v_eps * v_eps)
    return dt / w * tau_stall / (type(v)(2.0) * m) * (v * v - type(v)(2.0) * v * v0)


@wp.func
def volume_density(rho: Any, dz: Any):
    """π ρ² z': volume of revolution per unit u (integrated with ω, not dS₀)."""
    return type(rho)(PI) * rho * rho * dz


@wp.func
def flow_density(rho: Any, drho: Any, dz: Any, drho_step: Any, dz_step: Any, kappa: Any,
                 dt: Any):
    """[D5] κ·2πρ(ρ̇z' − ρ'ż) per unit u: the contact-averaged displaced-fluid flux."""
    return kappa * type(rho)(2.0) * type(rho)(PI) * rho * (drho_step * dz - drho * dz_step) / dt


@wp.func
def smoothstep(x: Any):
    y = wp.clamp(x, type(x)(0.0), type(x)(1.0))
    return y * y * (type(x)(3.0) - type(x)(2.0) * y)


@wp.func
def bulge(sigma: Any, t: Any, shear: Any, period: Any, width: Any, wavelength: Any,
          direction: Any, phase: Any, kind: Any):
    """[D7] B(σ, t) and ∂B/∂t (``warp_metaboly.activation.bulge``): kind 1 the travelling
    bulge (Euglena-like), kind 2 a standing bulge at mid-body that swells and subsides
    (Peranema-like, reciprocal), kind 3 two travelling bulges in flight, born every T/2
    (Distigma-like)."""
    env = shear * wp.sin(type(sigma)(PI) * sigma)
    B = type(sigma)(0.0)
    Bt = type(sigma)(0.0)
    if kind > type(sigma)(1.5) and kind < type(sigma)(2.5):
        xs = (sigma - type(sigma)(0.5)) / width
        G = wp.exp(type(sigma)(-0.5) * xs * xs)
        w = type(sigma)(2.0) * type(sigma)(PI) * (t / period + phase)
        B = G * type(sigma)(0.5) * (type(sigma)(1.0) - wp.cos(w))
        Bt = G * type(sigma)(PI) / period * wp.sin(w)
    else:
        y = type(sigma)(1.0) - sigma
        if direction < type(sigma)(0.0):
            y = sigma
        c = wavelength / period
        lam = wavelength
        if kind > type(sigma)(2.5):
            lam = type(sigma)(0.5) * wavelength     # bulges half a train apart, same speed
        arg = y - c * t - phase * wavelength
        xm = arg - lam * wp.floor(arg / lam)
        for k in range(-2, 2):
            xs = (xm + type(sigma)(float(k)) * lam) / width
            G = wp.exp(type(sigma)(-0.5) * xs * xs)
            B = B + G
            Bt = Bt + xs * G * (c / width)
    return wp.vec2d(wp.float64(env * B), wp.float64(env * Bt))


@wp.func
def table_pattern(tab: wp.array3d(dtype=wp.float64), c: int, q: int, nt: int, t: wp.float64,
                  period: wp.float64, phase: wp.float64, shear: wp.float64):
    """[D7] kind "table": A·P(σ_q, t) and its ∂/∂t from the row tab[c, q, :] (P sampled at
    σ_q, nt times of one period), periodic Catmull-Rom in t (``activation.table_in_time``)."""
    u = t / period + phase
    u = (u - wp.floor(u)) * wp.float64(nt)
    fi = wp.floor(u)
    f = u - fi
    i = int(fi) % nt
    p0 = tab[c, q, (i + nt - 1) % nt]
    p1 = tab[c, q, i]
    p2 = tab[c, q, (i + 1) % nt]
    p3 = tab[c, q, (i + 2) % nt]
    a = p2 - p0
    b = wp.float64(2.0) * p0 - wp.float64(5.0) * p1 + wp.float64(4.0) * p2 - p3
    cc = -p0 + wp.float64(3.0) * p1 - wp.float64(3.0) * p2 + p3
    half = wp.float64(0.5)
    v = half * (wp.float64(2.0) * p1 + a * f + b * f * f + cc * f * f * f)
    dv = half * (a + wp.float64(2.0) * b * f + wp.float64(3.0) * cc * f * f)
    return wp.vec2d(shear * v, shear * dv * wp.float64(nt) / period)


@wp.func
def pole_envelope(sigma: Any, p: Any):
    """[D7, D10] e(σ) = sin(πσ)^p, 1 for p = 0 (``warp_metaboly.activation.envelope``)."""
    e = type(sigma)(1.0)
    if p != type(sigma)(0.0):
        e = wp.pow(wp.max(wp.sin(type(sigma)(PI) * sigma), type(sigma)(0.0)), p)
    return e


# [D12] the motor's own rule (warp_metaboly/motor_rule.py is the same arithmetic in NumPy)
MOTOR_SMOOTH = 0.1
GL4_T0 = 0.06943184420297371
GL4_T1 = 0.33000947820757187
GL4_W0 = 0.17392742256872692
GL4_W1 = 0.3260725774312731


@wp.func
def motor_gl_term(t: wp.float64, wgt: wp.float64, B: wp.float64, A: wp.float64,
                  eps: wp.float64):
    """One Gauss–Legendre node's share of :func:`motor_segment` (tⁿ/|w|_ε, tⁿw/|w|_ε)."""
    x = B + A * t
    ir = wgt / wp.sqrt(x * x + eps * eps)
    return wp.vector(ir, ir * t, ir * t * t, ir * x, ir * x * t, ir * x * t * t)


@wp.func
def motor_j(x: wp.float64, eps: wp.float64):
    """Antiderivatives of 1, w, w², w³ over |w|_ε at x (asinh, r, (xr − ε²asinh)/2, r³/3 − ε²r)."""
    r = wp.sqrt(x * x + eps * eps)
    j0 = wp.log(x / eps + wp.sqrt(wp.float64(1.0) + (x / eps) * (x / eps)))
    if x < wp.float64(0.0):          # asinh(x) = −asinh(−x): no cancellation for x ≪ 0
        y = -x / eps
        j0 = -wp.log(y + wp.sqrt(wp.float64(1.0) + y * y))
    return wp.vec4d(j0, r, wp.float64(0.5) * (x * r - eps * eps * j0),
                    r * r * r / wp.float64(3.0) - eps * eps * r)


@wp.func
def motor_segment(va: wp.float64, vb: wp.float64, eps: wp.float64):
    """(I0, I1, I2, K0, K1, K2) = ∫₀¹ tⁿ/|w|_ε dt, ∫₀¹ tⁿ w/|w|_ε dt, w linear va → vb:
    Gauss–Legendre where w hardly changes, the closed form elsewhere (motor_rule.segment)."""
    A = vb - va
    B = va
    ra = wp.sqrt(va * va + eps * eps)
    rb = wp.sqrt(vb * vb + eps * eps)
    if wp.abs(A) <= wp.float64(MOTOR_SMOOTH) * wp.min(ra, rb):
        out = motor_gl_term(wp.float64(GL4_T0), wp.float64(GL4_W0), B, A, eps)
        out += motor_gl_term(wp.float64(GL4_T1), wp.float64(GL4_W1), B, A, eps)
        out += motor_gl_term(wp.float64(1.0) - wp.float64(GL4_T1), wp.float64(GL4_W1), B, A, eps)
        out += motor_gl_term(wp.float64(1.0) - wp.float64(GL4_T0), wp.float64(GL4_W0), B, A, eps)
        return out
    d = motor_j(vb, eps) - motor_j(va, eps)
    ia = wp.float64(1.0) / A
    i0 = d[0] * ia
    i1 = (d[1] - B * d[0]) * ia * ia
    i2 = (d[2] - wp.float64(2.0) * B * d[1] + B * B * d[0]) * ia * ia * ia
    k0 = d[1] * ia
    k1 = (d[2] - B * d[1]) * ia * ia
    k2 = (d[3] - wp.float64(2.0) * B * d[2] + B * B * d[1]) * ia * ia * ia
    return wp.vector(i0, i1, i2, k0, k1, k2)


@wp.func
def motor_panel_weights(va: wp.float64, vm: wp.float64, vb: wp.float64, eps: wp.float64):
    """A panel's node weights (ω₀, ω½, ω₁, κ₀, κ½, κ₁) (motor_rule.panel_weights)."""
    L = motor_segment(va, vm, eps)
    R = motor_segment(vm, vb, eps)
    s0 = wp.float64(0.5) * (L[0] + R[0])
    s1 = wp.float64(0.25) * (L[1] + R[0] + R[1])
    s2 = wp.float64(0.125) * (L[2] + R[0] + wp.float64(2.0) * R[1] + R[2])
    t0 = wp.float64(0.5) * (L[3] + R[3])
    t1 = wp.float64(0.25) * (L[4] + R[3] + R[4])
    t2 = wp.float64(0.125) * (L[5] + R[3] + wp.float64(2.0) * R[4] + R[5])
    return wp.vector(s0 - wp.float64(3.0) * s1 + wp.float64(2.0) * s2,
                     wp.float64(4.0) * (s1 - s2), wp.float64(2.0) * s2 - s1,
                     t0 - wp.float64(3.0) * t1 + wp.float64(2.0) * t2,
                     wp.float64(4.0) * (t1 - t2), wp.float64(2.0) * t2 - t1)
