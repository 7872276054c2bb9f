"""Per-cell banded linear algebra of the Newton step, in float64 whatever the state's dtype.

The Hessian of R_Δt is banded (cubic B-spline support, DOFs interleaved) apart from rank-one
couplings: the volume penalty K∇V∇Vᵀ, the hydraulic plug (ζΔt/π)∇Q∇Qᵀ and the two gauge
drags [D6]. One thread per cell: project the band onto the BC subspace, factorize it
(Cholesky, with a Levenberg shift where it is not positive definite), add the rank-one terms
by Woodbury, then correct the two rigid modes (axial translation, rotation in ψ) by an
exact 2×2 coarse solve on the residual — those modes have eigenvalues ~1e-9 of the largest
(SOLVER-NOTES) and carry the locomotion, so they get their own solve instead of inheriting
the factorization's round-off.
"""

import functools

import warp as wp

from .assemble import BAND, NBAND

f64 = wp.float64
NW = wp.constant(4)  # rank-one columns: ∇V, ∇Q, gauge z, gauge ψ
# per-cell solver info columns
I_DMAX, I_DTRANS, I_DPHI0, I_MU, I_GNORM, I_STEPTRANS, I_RIGIDTOL = range(7)
NI = 7


@wp.func
def bget(A: wp.array3d(dtype=f64), c: int, i: int, j: int):
    ii = wp.max(i, j)
    k = ii - wp.min(i, j)
    v = f64(0.0)
    if k <= BAND:
        v = A[c, ii, k]
    return v


@wp.func
def bset(A: wp.array3d(dtype=f64), c: int, i: int, j: int, v: f64):
    ii = wp.max(i, j)
    k = ii - wp.min(i, j)
    if k <= BAND:
        A[c, ii, k] = v


@wp.func
def band_matvec(A: wp.array3d(dtype=f64), c: int, n: int, shift: f64, v: wp.array3d(dtype=f64),
                vs: int, out: wp.array3d(dtype=f64), os: int):
    for i in range(n):
        acc = shift * v[c, vs, i]
        for k in range(NBAND):
            j = i - k
            if j >= 0:
                acc += A[c, i, k] * v[c, vs, j]
            if k > 0 and i + k < n:
                acc += A[c, i + k, k] * v[c, vs, i + k]
        out[c, os, i] = acc


@wp.func
def band_cholesky(L: wp.array3d(dtype=f64), c: int, n: int):
    """In-place L Lᵀ of the lower band; returns 0 where a pivot is not positive."""
    ok = int(1)
    dmax = f64(0.0)
    for j in range(n):
        dmax = wp.max(dmax, wp.abs(L[c, j, 0]))
    for j in range(n):
        if ok == 1:
            s = L[c, j, 0]
            for k in range(1, wp.min(j, BAND) + 1):
                s -= L[c, j, k] * L[c, j, k]
            if not (s > f64(1e-14) * dmax):
                ok = 0
            else:
                ljj = wp.sqrt(s)
                L[c, j, 0] = ljj
                for i in range(j + 1, wp.min(n - 1, j + BAND) + 1):
                    t = L[c, i, i - j]
                    for m in range(wp.max(0, i - BAND), j):
                        t -= L[c, i, i - m] * L[c, j, j - m]
                    L[c, i, i - j] = t / ljj
    return ok


@wp.func
def band_solve(L: wp.array3d(dtype=f64), c: int, n: int, b: wp.array3d(dtype=f64), s: int):
    """Solve L Lᵀ x = b in place (slot s of b)."""
    for i in range(n):
        t = b[c, s, i]
        for m in range(wp.max(0, i - BAND), i):
            t -= L[c, i, i - m] * b[c, s, m]
        b[c, s, i] = t / L[c, i, 0]
    for ii in range(n):
        i = n - 1 - ii
        t = b[c, s, i]
        for m in range(i + 1, wp.min(n - 1, i + BAND) + 1):
            t -= L[c, m, m - i] * b[c, s, m]
        b[c, s, i] = t / L[c, i, 0]


@wp.func
def project_band(A: wp.array3d(dtype=f64), c: int, n: int, nc: int):
    """A ← P A P + (I − P)·scale for the BC projector P (docs/model.md)."""
    dsum = f64(0.0)
    for i in range(n):
        dsum += wp.abs(A[c, i, 0])
    scale = wp.max(dsum / f64(n), f64(1e-30))
    for t in range(2):
        a = 1
        if t == 1:
            a = 4 * (nc - 2) + 1
        b = a + 4
        for j in range(wp.max(0, a - BAND), wp.min(n - 1, b + BAND) + 1):
            if j != a and j != b:
                v = f64(0.5) * (bget(A, c, a, j) + bget(A, c, b, j))
                bset(A, c, a, j, v)
                bset(A, c, b, j, v)
        huu = f64(0.5) * (bget(A, c, a, a) + f64(2.0) * bget(A, c, a, b) + bget(A, c, b, b))
        bset(A, c, a, a, huu)
        bset(A, c, b, b, huu)
        bset(A, c, a, b, f64(0.0))
    for t in range(2):
        i = 0
        if t == 1:
            i = 4 * (nc - 1)
        for j in range(wp.max(0, i - BAND), wp.min(n - 1, i + BAND) + 1):
            bset(A, c, i, j, f64(0.0))
        bset(A, c, i, i, scale)
    return scale


@wp.func
def project_vec(v: wp.array3d(dtype=f64), c: int, s: int, nc: int):
    v[c, s, 0] = f64(0.0)
    v[c, s, 4 * (nc - 1)] = f64(0.0)
    m = f64(0.5) * (v[c, s, 1] + v[c, s, 5])
    v[c, s, 1] = m
    v[c, s, 5] = m
    a = 4 * (nc - 2) + 1
    m2 = f64(0.5) * (v[c, s, a] + v[c, s, a + 4])
    v[c, s, a] = m2
    v[c, s, a + 4] = m2


@functools.cache
def build(dtype):
    @wp.func
    def hv(A: wp.array3d(dtype=f64), c: int, n: int, shift: f64, U: wp.array3d(dtype=f64),
           S: wp.array2d(dtype=f64), v: wp.array3d(dtype=f64), vs: int,
           out: wp.array3d(dtype=f64), os: int):
        """out = (A + shift·I + Σ_k s_k u_k u_kᵀ) v."""
        band_matvec(A, c, n, shift, v, vs, out, os)
        for k in range(NW):
            sk = S[c, k]
            if sk != f64(0.0):
                dot = f64(0.0)
                for i in range(n):
                    dot += U[c, k, i] * v[c, vs, i]
                for i in range(n):
                    out[c, os, i] = out[c, os, i] + sk * dot * U[c, k, i]

    @wp.kernel(enable_backward=False, module="unique")
    def k_newton_dir(mask: wp.array(dtype=wp.int32), n: int, nc: int,
                     band: wp.array3d(dtype=f64), fact: wp.array3d(dtype=f64),
                     U: wp.array3d(dtype=f64), S: wp.array2d(dtype=f64),
                     buf: wp.array3d(dtype=f64), g: wp.array2d(dtype=dtype),
                     x: wp.array2d(dtype=dtype), xold: wp.array2d(dtype=dtype),
                     d: wp.array2d(dtype=dtype), info: wp.array2d(dtype=f64),
                     conv: wp.array(dtype=wp.int32), rigid_scale: wp.array(dtype=wp.vec2d),
                     xtol: f64, rtol: f64, eps: f64):
        """Newton direction d = −H⁻¹Pg per cell; flags cells whose correction is below the
        tolerances (then x + d is the converged state). buf slots: 0 d, 1–4 Z = B̃⁻¹U,
        5–6 rigid modes T, 7–8 H·T, 9 residual."""
        c = wp.tid()
        if mask[c] == 0:
            return
        for k in range(NW):
            project_vec(U, c, k, nc)
        scale = project_band(band, c, n, nc)
        # a tiny shift always: B alone is singular along the rigid modes off the wall (only
        # the rank-one gauge holds them); the sweeps below use the unshifted H
        mu = f64(1e-9) * scale
        ok = int(0)
        for attempt in range(14):
            if ok == 0:
                for i in range(n):
                    for k in range(NBAND):
                        fact[c, i, k] = band[c, i, k]
                    fact[c, i, 0] = fact[c, i, 0] + mu
                ok = band_cholesky(fact, c, n)
                if ok == 0:
                    mu = mu * f64(10.0)
        info[c, I_MU] = mu
        # y = B⁻¹ b, b = −Pg
        gn = f64(0.0)
        for i in range(n):
            gi = f64(g[c, i])
            buf[c, 0, i] = -gi
            gn += gi * gi
        info[c, I_GNORM] = wp.sqrt(gn)
        if ok == 0:
            for i in range(n):
                d[c, i] = dtype(buf[c, 0, i] / scale)
            info[c, I_DPHI0] = -gn / scale
            conv[c] = 0
            return
        # Woodbury with the (shifted) band B̃: (B̃ + USUᵀ)⁻¹r = B̃⁻¹r − Z S (I + M S)⁻¹ Uᵀ B̃⁻¹r
        for k in range(NW):
            for i in range(n):
                buf[c, 1 + k, i] = U[c, k, i]
            if S[c, k] != f64(0.0):
                band_solve(fact, c, n, buf, 1 + k)
        M = wp.mat44d()
        for k in range(NW):
            for l in range(NW):
                acc = f64(0.0)
                for i in range(n):
                    acc += U[c, k, i] * buf[c, 1 + l, i]
                M[k, l] = acc
        A = wp.identity(n=4, dtype=f64)
        for k in range(NW):
            for l in range(NW):
                A[k, l] = A[k, l] + M[k, l] * S[c, l]
        Ainv = wp.inverse(A)
        # coarse space: the rigid translation (z) and rotation (ψ), true H (no shift)
        for m in range(2):
            for i in range(n):
                buf[c, 1 + NW + m, i] = f64(0.0)
                if i % 4 == 1 + m:
                    buf[c, 1 + NW + m, i] = f64(1.0)
            hv(band, c, n, f64(0.0), U, S, buf, 1 + NW + m, buf, 3 + NW + m)
        a00 = f64(0.0)
        a01 = f64(0.0)
        a11 = f64(0.0)
        for i in range(n):
            if i % 4 == 1:
                a00 += buf[c, 3 + NW, i]
                a01 += buf[c, 4 + NW, i]
            if i % 4 == 2:
                a11 += buf[c, 4 + NW, i]
        det = a00 * a11 - a01 * a01
        # two sweeps of: fine solve of the residual (B̃ + USUᵀ), then exact coarse solve, with
        # residuals of the true H — the shift only preconditions, the rigid modes are exact
        for i in range(n):
            buf[c, 0, i] = f64(0.0)
            buf[c, 5 + NW, i] = -f64(g[c, i])
        for sweep in range(2):
            band_solve(fact, c, n, buf, 5 + NW)
            w = wp.vec4d()
            for k in range(NW):
                for i in range(n):
                    w[k] = w[k] + U[c, k, i] * buf[c, 5 + NW, i]
            tt = Ainv @ w
            for i in range(n):
                acc = buf[c, 5 + NW, i]
                for l in range(NW):
                    acc -= buf[c, 1 + l, i] * S[c, l] * tt[l]
                buf[c, 0, i] = buf[c, 0, i] + acc
            for pass_ in range(2):
                hv(band, c, n, f64(0.0), U, S, buf, 0, buf, 5 + NW)
                for i in range(n):
                    buf[c, 5 + NW, i] = -f64(g[c, i]) - buf[c, 5 + NW, i]
                if pass_ == 0 and det > f64(0.0):
                    r0 = f64(0.0)
                    r1 = f64(0.0)
                    for i in range(n):
                        if i % 4 == 1:
                            r0 += buf[c, 5 + NW, i]
                        if i % 4 == 2:
                            r1 += buf[c, 5 + NW, i]
                    cz = (a11 * r0 - a01 * r1) / det
                    cp = (a00 * r1 - a01 * r0) / det
                    for i in range(n):
                        if i % 4 == 1:
                            buf[c, 0, i] = buf[c, 0, i] + cz
                        if i % 4 == 2:
                            buf[c, 0, i] = buf[c, 0, i] + cp
        project_vec(buf, c, 0, nc)
        dtr = f64(0.0)
        dpr = f64(0.0)
        st = f64(0.0)
        sp = f64(0.0)
        dphi = f64(0.0)
        for i in range(n):
            di = buf[c, 0, i]
            dphi += f64(g[c, i]) * di
            if i % 4 == 1:
                dtr += di
                st += f64(x[c, i] - xold[c, i])
            if i % 4 == 2:
                dpr += di
                sp += f64(x[c, i] - xold[c, i])
        dtr = dtr / f64(nc)
        dpr = dpr / f64(nc)
        st = st / f64(nc) + dtr
        sp = sp / f64(nc) + dpr
        # the deformation part of the correction: d without its two rigid components
        dmax = f64(0.0)
        for i in range(n):
            di = buf[c, 0, i]
            if i % 4 == 1:
                di = di - dtr
            if i % 4 == 2:
                di = di - dpr
            dmax = wp.max(dmax, wp.abs(di))
        if not (dphi < f64(0.0)):
            # not a descent direction (should not happen with a positive definite H): fall back
            for i in range(n):
                buf[c, 0, i] = -f64(g[c, i]) / scale
            dphi = -gn / scale
        for i in range(n):
            d[c, i] = dtype(buf[c, 0, i])
        info[c, I_DMAX] = dmax
        info[c, I_DTRANS] = dtr
        info[c, I_DPHI0] = dphi
        info[c, I_STEPTRANS] = st
        # [D6] the rigid translation and rotation are tested relative to the step's own, with a
        # floor of rtol times the motor-limited motion of one step (rigid_scale = v_max·Δt)
        # Below the rounding floor of the gradient a rigid mode cannot be resolved at all: its
        # correction is noise of size ~ε·|H|·L / (its stiffness a00, a11).
        ts = rigid_scale[c]
        tz = rtol * wp.max(wp.abs(st), ts[0])
        tp = rtol * wp.max(wp.abs(sp), ts[1])
        if det > f64(0.0):
            tz = wp.max(tz, f64(10.0) * eps * scale * ts[0] / (ts[1] * a00))
            tp = wp.max(tp, f64(10.0) * eps * scale / a11)
        info[c, I_RIGIDTOL] = tz
        cv = int(0)
        if dmax <= xtol and wp.abs(dtr) <= tz and wp.abs(dpr) <= tp:
            cv = 1
        conv[c] = cv

    return dict(k_newton_dir=k_newton_dir)
