"""Per-cell banded linear algebra of the Newton step, in float64 whatever the state's dtype.

The Hessian of R_Δt is banded (cubic B-spline support, DOFs interleaved) apart from rank-one
couplings: the volume penalty K∇V∇Vᵀ, the hydraulic plug (ζΔt/π)∇Q∇Qᵀ and the two gauge
drags [D6]. One thread per cell: project the band onto the BC subspace, factorize it
(Cholesky, with a Levenberg shift where it is not positive definite), add the rank-one terms
by Woodbury, then correct the two rigid modes (axial translation, rotation in ψ) by an
exact 2×2 coarse solve on the residual — those modes have eigenvalues ~1e-9 of the largest
(docs/solver.md) and carry the locomotion, so they get their own solve instead of inheriting
the factorization's round-off.
"""

import functools

import warp as wp

from .assemble import BAND, NBAND, block_sync, tri_split

f64 = wp.float64
NW = wp.constant(4)  # rank-one columns: ∇V, ∇Q, gauge z, gauge ψ
# Warp unrolls a constant-bound loop only up to the module's max_unroll (default 16); the band
# loops below run over 0…BAND (19) and 0…NBAND (20), so their modules raise it to NBAND
# (bit-identical; 1.15× on the CPU, no change on an H200, whose NVRTC unrolled them anyway;
# tests/test_layout.py checks Warp's output)
UNROLL = {"max_unroll": int(NBAND)}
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


class vecband(wp.types.vector(length=BAND, dtype=wp.float64)):
    pass


# The band loops run over the fixed offsets 0…BAND, unrolled (wp.static), with the ends of the
# matrix masked by a test on the row: every load of one row is then independent of the others
# and issues at once. On a GPU one thread walks a whole cell, and with runtime-bounded loops
# each load waited on the one before (one L1/L2 latency per multiply-add, ~4 ms per Newton
# iteration at any batch size); on the CPU the unrolled loops vectorize. Band storage slots
# with k > i (columns before the first) are zero, so they may be read freely.


@wp.func
def band_dmax(L: wp.array3d(dtype=f64), c: int, n: int):
    """The largest |diagonal entry|: the scale of the pivot test."""
    dmax = f64(0.0)
    for j in range(n):
        dmax = wp.max(dmax, wp.abs(L[c, j, 0]))
    return dmax


@wp.func
def pivot_sum(L: wp.array3d(dtype=f64), c: int, j: int):
    """Row j's pivot before its square root, the left-looking dot product (descending
    column): B̃_jj − Σ_k L_{j,j−k}²."""
    s = L[c, j, 0]
    for k in range(1, wp.static(NBAND)):
        s -= L[c, j, k] * L[c, j, k]
    return s


@wp.func
def column_pivot(L: wp.array3d(dtype=f64), c: int, j: int, dmax: f64):
    """L_jj, or 0 where the pivot is not positive relative to ``dmax`` (the one acceptance
    rule of both factorizations, so their ``ok`` cannot drift apart)."""
    s = pivot_sum(L, c, j)
    if not (s > f64(1e-14) * dmax):
        return f64(0.0)
    return wp.sqrt(s)     # > 0: s is positive here


@wp.func
def shifted_copy(band: wp.array3d(dtype=f64), fact: wp.array3d(dtype=f64), c: int, n: int,
                 mu: f64, first: int, stride: int):
    """fact ← band + µI on rows first, first + stride, … (a lane's share; 0, 1: all rows)."""
    for i in range(first, n, stride):
        for k in range(NBAND):
            fact[c, i, k] = band[c, i, k]
        fact[c, i, 0] = fact[c, i, 0] + mu


@wp.func
def band_cholesky(L: wp.array3d(dtype=f64), c: int, n: int):
    """In-place L Lᵀ of the lower band; returns 0 where a pivot is not positive.

    Off the diagonal right-looking: column j is scaled, then its outer product leaves the
    strict (BAND × BAND) triangle below it, 171 independent updates per column instead of a
    chain of dependent dot products; each entry receives them in the left-looking form's order
    (ascending column). The pivot is the left-looking dot product (descending column), so the
    factorization is bit-identical to the left-looking form and the committed stores
    reproduce; the rest relaxation (D10) propagates rounding differences linearly from its
    compatible-image start (docs/model.md, D10)."""
    ok = int(1)
    dmax = band_dmax(L, c, n)
    for j in range(n):
        if ok == 1:
            ljj = column_pivot(L, c, j, dmax)
            if ljj == f64(0.0):
                ok = 0
            else:
                L[c, j, 0] = ljj
                col = vecband()
                for d in range(wp.static(BAND)):
                    if j + d + 1 < n:
                        col[d] = L[c, j + d + 1, d + 1] / ljj
                        L[c, j + d + 1, d + 1] = col[d]
                for a in range(wp.static(BAND)):
                    if j + a + 1 < n:
                        for b in range(wp.static(BAND)):
                            if b < a:
                                L[c, j + a + 1, a - b] = L[c, j + a + 1, a - b] - col[a] * col[b]
    return ok


# The block kernels (``k_factor_block``, ``k_newton_dir_block``) run one thread block per
# cell: on a GPU one thread walking a cell's whole factorization leaves a batch of 10⁴ cells
# at ~2.4 warps per SM, latency-bound on chains of global-memory updates.
NPAIR = wp.constant(BAND * (BAND - 1) // 2)   # the strict triangle updated per column
# lanes per cell of the block kernels on CUDA: one warp (Warp runs one lane per CPU block
# unless wp.config.enable_cpu_blocks is on, which the tests use to run 32 lanes on the CPU)
BLOCK_LANES = 32


@wp.func
def pair_of(p: int):
    """The p-th (a, b), b < a < BAND, of the column update, p = a(a − 1)/2 + b."""
    rs = tri_split(p)
    return wp.vec2i(rs[0] + 1, rs[1])


@wp.func
def band_solve(L: wp.array3d(dtype=f64), c: int, n: int, b: wp.array3d(dtype=f64), s: int):
    """Solve L Lᵀ x = b in place (slot s of b)."""
    for i in range(n):
        t = b[c, s, i]
        for q in range(wp.static(BAND)):
            m = i - BAND + q
            if m >= 0:
                t -= L[c, i, BAND - q] * b[c, s, m]
        b[c, s, i] = t / L[c, i, 0]
    for ii in range(n):
        i = n - 1 - ii
        t = b[c, s, i]
        for q in range(wp.static(BAND)):
            m = i + 1 + q
            if m < n:
                t -= L[c, m, 1 + q] * b[c, s, m]
        b[c, s, i] = t / L[c, i, 0]


@wp.func
def band_solve_window(L: wp.array3d(dtype=f64), c: int, n: int, b: wp.array3d(dtype=f64),
                      s: int):
    """:func:`band_solve`, bit for bit, with the solution's last BAND entries held in
    registers (a window shifted by static indices): each row's dot product waits on no
    global-memory round trip of the entry solved just before it."""
    w = vecband()
    for i in range(n):
        t = b[c, s, i]
        for q in range(wp.static(BAND)):
            m = i - BAND + q
            if m >= 0:
                t -= L[c, i, BAND - q] * w[q]
        x = t / L[c, i, 0]
        b[c, s, i] = x
        for q in range(wp.static(BAND - 1)):
            w[q] = w[q + 1]
        w[BAND - 1] = x
    w = vecband()
    for ii in range(n):
        i = n - 1 - ii
        t = b[c, s, i]
        for q in range(wp.static(BAND)):
            m = i + 1 + q
            if m < n:
                t -= L[c, m, 1 + q] * w[q]
        x = t / L[c, i, 0]
        b[c, s, i] = x
        for qq in range(wp.static(BAND - 1)):
            q = BAND - 1 - qq
            w[q] = w[q - 1]
        w[0] = x


@wp.func
def band_matvec(A: wp.array3d(dtype=f64), c: int, n: int, shift: f64,
                     v: wp.array3d(dtype=f64), vs: int, out: wp.array3d(dtype=f64), os: int,
                     lane: int, nb: int):
    """out = (A + shift·I) v on the rows lane, lane + nb, … (one thread: lane 0, nb 1), each
    row's sum in its order."""
    for i in range(lane, n, nb):
        acc = shift * v[c, vs, i]
        for k in range(wp.static(NBAND)):
            j = i - k
            if j >= 0:
                acc += A[c, i, k] * v[c, vs, j]
            if k > 0 and i + k < n:
                acc += A[c, i + k, k] * v[c, vs, i + k]
        out[c, os, i] = acc


@wp.func
def band_solve4(L: wp.array3d(dtype=f64), c: int, n: int, b: wp.array3d(dtype=f64)):
    """:func:`band_solve` of slots 0–3 of b at once (the Woodbury columns): four independent
    chains per row, each column's arithmetic that of band_solve."""
    for i in range(n):
        t = wp.vec4d(b[c, 0, i], b[c, 1, i], b[c, 2, i], b[c, 3, i])
        for q in range(wp.static(BAND)):
            m = i - BAND + q
            if m >= 0:
                l = L[c, i, BAND - q]
                t = t - wp.vec4d(l * b[c, 0, m], l * b[c, 1, m], l * b[c, 2, m], l * b[c, 3, m])
        d = L[c, i, 0]
        for k in range(4):
            b[c, k, i] = t[k] / d
    for ii in range(n):
        i = n - 1 - ii
        t = wp.vec4d(b[c, 0, i], b[c, 1, i], b[c, 2, i], b[c, 3, i])
        for q in range(wp.static(BAND)):
            m = i + 1 + q
            if m < n:
                l = L[c, m, 1 + q]
                t = t - wp.vec4d(l * b[c, 0, m], l * b[c, 1, m], l * b[c, 2, m], l * b[c, 3, m])
        d = L[c, i, 0]
        for k in range(4):
            b[c, k, i] = t[k] / d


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


# per-cell factorization record (pre[c, *]): shift, band scale, coarse matrix, ok flag
F_MU, F_SCALE, F_A00, F_A01, F_A11, F_DET, F_OK = range(7)
NF = 7
# work slots: 0 the result, 1 the residual, 2 the right-hand side, 3–4 rigid modes, 5–6 H·T
NWORK = 7


@functools.cache
def build(dtype):
    @wp.func
    def hv(A: wp.array3d(dtype=f64), c: int, n: int, shift: f64,
                U: wp.array3d(dtype=f64), S: wp.array2d(dtype=f64), v: wp.array3d(dtype=f64),
                vs: int, out: wp.array3d(dtype=f64), os: int, lane: int, nb: int):
        """out = (A + shift·I + Σ_k s_k u_k u_kᵀ) v on the rows lane, lane + nb, … (one
        thread: lane 0, nb 1; each row's sum in its order). The four dot products Uᵀv are
        formed in one pass (independent chains) by every lane alike (the same value, no
        broadcast needed), then the updates in the order k = 0…3: each column's arithmetic
        is that of one column at a time."""
        band_matvec(A, c, n, shift, v, vs, out, os, lane, nb)
        dot = wp.vec4d()
        for i in range(n):
            vi = v[c, vs, i]
            dot = dot + wp.vec4d(U[c, 0, i] * vi, U[c, 1, i] * vi, U[c, 2, i] * vi,
                                 U[c, 3, i] * vi)
        sk = wp.vec4d(S[c, 0], S[c, 1], S[c, 2], S[c, 3])
        sd = wp.cw_mul(sk, dot)
        for i in range(lane, n, nb):
            o = out[c, os, i]
            for k in range(NW):
                if sk[k] != f64(0.0):
                    o = o + sd[k] * U[c, k, i]
            out[c, os, i] = o

    @wp.func
    def woodbury_couplings(c: int, n: int, band: wp.array3d(dtype=f64),
                           U: wp.array3d(dtype=f64), S: wp.array2d(dtype=f64),
                           Z: wp.array3d(dtype=f64), Ainv: wp.array(dtype=wp.mat44d),
                           work: wp.array3d(dtype=f64), pre: wp.array2d(dtype=f64)):
        """:func:`factor_tail` after Z = B̃⁻¹U: (I + UᵀZ S)⁻¹ and the rigid modes' 2×2."""
        # the 16 dot products UᵀZ in one pass over i (independent chains, each in the order
        # of its own loop before)
        G = wp.mat44d()
        for i in range(n):
            u = wp.vec4d(U[c, 0, i], U[c, 1, i], U[c, 2, i], U[c, 3, i])
            z = wp.vec4d(Z[c, 0, i], Z[c, 1, i], Z[c, 2, i], Z[c, 3, i])
            G = G + wp.outer(u, z)
        A = wp.identity(n=4, dtype=f64)
        for k in range(NW):
            for l in range(NW):
                A[k, l] = A[k, l] + G[k, l] * S[c, l]
        Ainv[c] = wp.inverse(A)
        for m in range(2):
            for i in range(n):
                work[c, 3 + m, i] = f64(0.0)
                if i % 4 == 1 + m:
                    work[c, 3 + m, i] = f64(1.0)
            hv(band, c, n, f64(0.0), U, S, work, 3 + m, work, 5 + m, 0, 1)
        a00 = f64(0.0)
        a01 = f64(0.0)
        a11 = f64(0.0)
        for i in range(n):
            if i % 4 == 1:
                a00 += work[c, 5, i]
                a01 += work[c, 6, i]
            if i % 4 == 2:
                a11 += work[c, 6, i]
        pre[c, F_A00] = a00
        pre[c, F_A01] = a01
        pre[c, F_A11] = a11
        pre[c, F_DET] = a00 * a11 - a01 * a01

    @wp.func
    def record_factor(c: int, mu: f64, scale: f64, ok: int, pre: wp.array2d(dtype=f64)):
        """The factorization's record: its shift, the band scale and whether it succeeded."""
        pre[c, F_MU] = mu
        pre[c, F_SCALE] = scale
        pre[c, F_OK] = f64(ok)

    @wp.func
    def factor_tail(c: int, n: int, mu: f64, scale: f64, ok: int,
                    band: wp.array3d(dtype=f64), fact: wp.array3d(dtype=f64),
                    U: wp.array3d(dtype=f64), S: wp.array2d(dtype=f64), Z: wp.array3d(dtype=f64),
                    Ainv: wp.array(dtype=wp.mat44d), work: wp.array3d(dtype=f64),
                    pre: wp.array2d(dtype=f64)):
        """After the factorization: record it, Z = B̃⁻¹U and (I + UᵀZ S)⁻¹ for Woodbury, and
        the 2×2 matrix of H on the rigid modes (translation in z, rotation in ψ)."""
        record_factor(c, mu, scale, ok, pre)
        if ok == 0:
            return
        # all four columns in one pass (a column whose S is 0 is never used unscaled)
        for k in range(NW):
            for i in range(n):
                Z[c, k, i] = U[c, k, i]
        band_solve4(fact, c, n, Z)
        woodbury_couplings(c, n, band, U, S, Z, Ainv, work, pre)

    @wp.kernel(enable_backward=False, module="unique", module_options=UNROLL)
    def k_factor(mask: wp.array(dtype=wp.int32), n: int, nc: int,
                 band: wp.array3d(dtype=f64), fact: wp.array3d(dtype=f64),
                 U: wp.array3d(dtype=f64), S: wp.array2d(dtype=f64), Z: wp.array3d(dtype=f64),
                 Ainv: wp.array(dtype=wp.mat44d), work: wp.array3d(dtype=f64),
                 pre: wp.array2d(dtype=f64)):
        """Project the band on the BC subspace, factorize B̃ = B + µI (Cholesky; µ grows where
        B is not positive definite), then :func:`factor_tail`."""
        c = wp.tid()
        if mask[c] == 0:
            return
        for k in range(NW):
            project_vec(U, c, k, nc)
        scale = project_band(band, c, n, nc)
        # a tiny shift always: B alone is singular along the rigid modes off the wall (only
        # the rank-one gauge holds them); the sweeps of ``precondition`` use the unshifted H
        mu = f64(1e-9) * scale
        ok = int(0)
        # a while loop, not range(14): Warp unrolls constant ranges up to max_unroll (16), and
        # 14 inlined copies of the factorization made k_factor a 521 KB cubin (the same
        # attempts and arithmetic; only the code is rolled)
        attempt = int(0)
        while ok == 0 and attempt < 14:
            shifted_copy(band, fact, c, n, mu, 0, 1)
            ok = band_cholesky(fact, c, n)
            if ok == 0:
                mu = mu * f64(10.0)
            attempt += 1
        factor_tail(c, n, mu, scale, ok, band, fact, U, S, Z, Ainv, work, pre)

    # the module is compiled for its launch's block (the precompiled cache holds that one)
    @wp.kernel(enable_backward=False, module="unique",
               module_options={"block_dim": BLOCK_LANES, "max_unroll": int(NBAND)})
    def k_factor_block(mask: wp.array(dtype=wp.int32), n: int, nc: int,
                       band: wp.array3d(dtype=f64), fact: wp.array3d(dtype=f64),
                       U: wp.array3d(dtype=f64), S: wp.array2d(dtype=f64),
                       Z: wp.array3d(dtype=f64), Ainv: wp.array(dtype=wp.mat44d),
                       work: wp.array3d(dtype=f64), pre: wp.array2d(dtype=f64)):
        """:func:`k_factor` by one block per cell (``wp.launch_tiled``), bit for bit.

        The right-looking Cholesky at column j touches rows j…j + BAND only, so those NBAND
        rows live in a shared-memory window (row r in slot r mod NBAND, 3.2 KB a cell
        whatever n): every update is a shared-memory read-modify-write instead of a global
        one. Per column every lane computes the pivot itself (the same reads in the same
        order: the same value, so ``ok`` and the control flow are uniform over the block);
        row j, final once its pivot is known, goes to ``fact``; lanes scale column j's BAND
        entries, then share its 171 outer-product updates (each entry receives them in
        k_factor's order, ascending column); row j + NBAND then takes row j's slot. The
        four Woodbury solves run on lanes 0–3, the couplings on lane 0."""
        c, lane = wp.tid()
        if mask[c] == 0:
            return                     # the whole block: c is the block's
        nb = wp.block_dim()
        W = wp.tile_zeros(shape=(NBAND, NBAND), dtype=f64, storage="shared")
        if lane == 0:
            for k in range(NW):
                project_vec(U, c, k, nc)
            pre[c, F_SCALE] = project_band(band, c, n, nc)   # read by every lane below
        block_sync()
        scale = pre[c, F_SCALE]
        mu = f64(1e-9) * scale
        ok = int(0)
        attempt = int(0)
        rounds_w = (NBAND * NBAND + nb - 1) // nb
        rounds_r = (NBAND + nb - 1) // nb
        rounds_s = (BAND + nb - 1) // nb
        rounds_u = (NPAIR + nb - 1) // nb
        while ok == 0 and attempt < 14:
            block_sync()               # every lane is done with the last attempt's window
            # the pivot test's scale: max |B̃_jj| (the max is exact in any order)
            dmax = f64(0.0)
            for j in range(n):
                dmax = wp.max(dmax, wp.abs(band[c, j, 0] + mu))
            # rows 0…BAND of B̃ = B + µI into the window (a tile op: every lane takes part)
            for r in range(rounds_w):
                e = r * nb + lane
                row = e // NBAND
                k = e - row * NBAND
                has = e < NBAND * NBAND and row < n
                v = f64(0.0)
                if has:
                    v = band[c, row, k]
                    if k == 0:
                        v = v + mu
                wp.tile_scatter_masked(W, row, k, v, has)
            ok = int(1)
            for j in range(n):
                if ok == 1:
                    sj = j % NBAND
                    s = W[sj, 0]
                    for k in range(1, wp.static(NBAND)):
                        s -= W[sj, k] * W[sj, k]
                    if not (s > f64(1e-14) * dmax):
                        ok = 0
                    else:
                        ljj = wp.sqrt(s)
                        # row j is final: its pivot, and columns j − k scaled before
                        for r in range(rounds_r):
                            k = r * nb + lane
                            if k < NBAND:
                                if k == 0:
                                    fact[c, j, 0] = ljj
                                else:
                                    fact[c, j, k] = W[sj, k]
                        for r in range(rounds_s):
                            d = r * nb + lane
                            has = d < BAND and j + d + 1 < n
                            v = f64(0.0)
                            sr = (j + d + 1) % NBAND
                            if has:
                                v = W[sr, d + 1] / ljj
                            wp.tile_scatter_masked(W, sr, d + 1, v, has)
                        for r in range(rounds_u):
                            p = r * nb + lane
                            ab = pair_of(wp.min(p, NPAIR - 1))
                            a = ab[0]
                            b = ab[1]
                            has = p < NPAIR and j + a + 1 < n
                            ra = (j + a + 1) % NBAND
                            v = f64(0.0)
                            if has:
                                v = W[ra, a - b] - W[ra, a + 1] * W[(j + b + 1) % NBAND, b + 1]
                            wp.tile_scatter_masked(W, ra, a - b, v, has)
                        # row j + NBAND into row j's slot (row j is read no more)
                        for r in range(rounds_r):
                            k = r * nb + lane
                            has = k < NBAND and j + NBAND < n
                            v = f64(0.0)
                            if has:
                                v = band[c, j + NBAND, k]
                                if k == 0:
                                    v = v + mu
                            wp.tile_scatter_masked(W, sj, k, v, has)
            if ok == 0:
                mu = mu * f64(10.0)
            attempt += 1
        if lane == 0:
            record_factor(c, mu, scale, ok, pre)
        block_sync()                   # every row of fact written
        if ok != 0:                    # uniform over the block
            # factor_tail's four solves Z = B̃⁻¹U on four lanes, one column each: a column's
            # arithmetic in band_solve4 is band_solve's, so the numbers are the same
            for k in range(lane, NW, nb):      # nb = 1 (the CPU's default block): all four
                for i in range(n):
                    Z[c, k, i] = U[c, k, i]
                band_solve(fact, c, n, Z, k)
            block_sync()
            if lane == 0:
                woodbury_couplings(c, n, band, U, S, Z, Ainv, work, pre)

    @wp.func
    def precondition(c: int, n: int, band: wp.array3d(dtype=f64), fact: wp.array3d(dtype=f64),
                     U: wp.array3d(dtype=f64), S: wp.array2d(dtype=f64),
                     Z: wp.array3d(dtype=f64), Ainv: wp.array(dtype=wp.mat44d),
                     pre: wp.array2d(dtype=f64), work: wp.array3d(dtype=f64)):
        """work[0] ≈ H⁻¹ work[2]: two sweeps of (fine solve of the residual with B̃ + USUᵀ by
        Woodbury, then an exact coarse solve of the rigid modes), residuals with the true H."""
        a00 = pre[c, F_A00]
        a01 = pre[c, F_A01]
        a11 = pre[c, F_A11]
        det = pre[c, F_DET]
        Ai = Ainv[c]
        for i in range(n):
            work[c, 0, i] = f64(0.0)
            work[c, 1, i] = work[c, 2, i]
        for sweep in range(2):
            band_solve(fact, c, n, work, 1)
            w = wp.vec4d()
            for i in range(n):
                r = work[c, 1, i]
                w = w + wp.vec4d(U[c, 0, i] * r, U[c, 1, i] * r, U[c, 2, i] * r, U[c, 3, i] * r)
            tt = Ai @ w
            for i in range(n):
                acc = work[c, 1, i]
                for l in range(NW):
                    acc -= Z[c, l, i] * S[c, l] * tt[l]
                work[c, 0, i] = work[c, 0, i] + acc
            for pass_ in range(2):
                hv(band, c, n, f64(0.0), U, S, work, 0, work, 1, 0, 1)
                for i in range(n):
                    work[c, 1, i] = work[c, 2, i] - work[c, 1, i]
                if pass_ == 0 and det > f64(0.0):
                    r0 = f64(0.0)
                    r1 = f64(0.0)
                    for i in range(n):
                        if i % 4 == 1:
                            r0 += work[c, 1, i]
                        if i % 4 == 2:
                            r1 += work[c, 1, i]
                    cz = (a11 * r0 - a01 * r1) / det
                    cp = (a00 * r1 - a01 * r0) / det
                    for i in range(n):
                        if i % 4 == 1:
                            work[c, 0, i] = work[c, 0, i] + cz
                        if i % 4 == 2:
                            work[c, 0, i] = work[c, 0, i] + cp

    @wp.func
    def finish(c: int, n: int, nc: int, g: wp.array2d(dtype=dtype), x: wp.array2d(dtype=dtype),
               xold: wp.array2d(dtype=dtype), d: wp.array2d(dtype=dtype),
               info: wp.array2d(dtype=f64), conv: wp.array(dtype=wp.int32),
               rigid_scale: wp.array(dtype=wp.vec2d), pre: wp.array2d(dtype=f64),
               work: wp.array3d(dtype=f64), xtol: f64, rtol: f64, eps: f64):
        """Write d = work[0] (projected), its descent slope and the convergence flag [D6]."""
        project_vec(work, c, 0, nc)
        scale = pre[c, F_SCALE]
        gn = f64(0.0)
        dtr = f64(0.0)
        dpr = f64(0.0)
        st = f64(0.0)
        sp = f64(0.0)
        dphi = f64(0.0)
        for i in range(n):
            di = work[c, 0, i]
            gi = f64(g[c, i])
            gn += gi * gi
            dphi += gi * di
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
            di = work[c, 0, i]
            if i % 4 == 1:
                di = di - dtr
            if i % 4 == 2:
                di = di - dpr
            dmax = wp.max(dmax, wp.abs(di))
        if not (dphi < f64(0.0)):
            # not a descent direction (a failed factorization): scaled steepest descent
            for i in range(n):
                work[c, 0, i] = -f64(g[c, i]) / scale
            dphi = -gn / scale
            dmax = wp.max(dmax, f64(1e30))
        for i in range(n):
            d[c, i] = dtype(work[c, 0, i])
        info[c, I_DMAX] = dmax
        info[c, I_DTRANS] = dtr
        info[c, I_DPHI0] = dphi
        info[c, I_STEPTRANS] = st
        info[c, I_GNORM] = wp.sqrt(gn)
        info[c, I_MU] = pre[c, F_MU]
        # The rigid translation and rotation are tested relative to the step's own, with a
        # floor of rtol times the motor-limited motion of one step (rigid_scale = v_max·Δt);
        # below the rounding floor of the gradient a rigid mode cannot be resolved at all: its
        # correction is noise of size ~ε·|H|·L / (its stiffness a00, a11).
        ts = rigid_scale[c]
        tz = rtol * wp.max(wp.abs(st), ts[0])
        tp = rtol * wp.max(wp.abs(sp), ts[1])
        if pre[c, F_DET] > f64(0.0):
            tz = wp.max(tz, f64(10.0) * eps * scale * ts[0] / (ts[1] * pre[c, F_A00]))
            tp = wp.max(tp, f64(10.0) * eps * scale / pre[c, F_A11])
        info[c, I_RIGIDTOL] = tz
        cv = int(0)
        if dmax <= xtol and wp.abs(dtr) <= tz and wp.abs(dpr) <= tp:
            cv = 1
        conv[c] = cv

    @wp.kernel(enable_backward=False, module="unique", module_options=UNROLL)
    def k_newton_dir(mask: wp.array(dtype=wp.int32), n: int, nc: int,
                     band: wp.array3d(dtype=f64), fact: wp.array3d(dtype=f64),
                     U: wp.array3d(dtype=f64), S: wp.array2d(dtype=f64),
                     Z: wp.array3d(dtype=f64), Ainv: wp.array(dtype=wp.mat44d),
                     pre: wp.array2d(dtype=f64), work: wp.array3d(dtype=f64),
                     g: wp.array2d(dtype=dtype), x: wp.array2d(dtype=dtype),
                     xold: wp.array2d(dtype=dtype), d: wp.array2d(dtype=dtype),
                     info: wp.array2d(dtype=f64), conv: wp.array(dtype=wp.int32),
                     rigid_scale: wp.array(dtype=wp.vec2d), xtol: f64, rtol: f64, eps: f64):
        """Newton direction d = −H⁻¹Pg (after k_factor at the same x)."""
        c = wp.tid()
        if mask[c] == 0:
            return
        for i in range(n):
            work[c, 0, i] = f64(0.0)
            work[c, 2, i] = -f64(g[c, i])
        if pre[c, F_OK] != f64(0.0):
            precondition(c, n, band, fact, U, S, Z, Ainv, pre, work)
        finish(c, n, nc, g, x, xold, d, info, conv, rigid_scale, pre, work, xtol, rtol, eps)

    @wp.func
    def precondition_rows(c: int, n: int, band: wp.array3d(dtype=f64),
                          fact: wp.array3d(dtype=f64), U: wp.array3d(dtype=f64),
                          S: wp.array2d(dtype=f64), Z: wp.array3d(dtype=f64),
                          Ainv: wp.array(dtype=wp.mat44d), pre: wp.array2d(dtype=f64),
                          work: wp.array3d(dtype=f64), lane: int, nb: int):
        """:func:`precondition` shared by the lanes of a block, bit for bit: the triangular
        solves on lane 0 (:func:`band_solve_window`), every row-wise stage on all lanes,
        the dot products formed by every lane alike; a barrier between stages that read
        rows other lanes wrote."""
        a00 = pre[c, F_A00]
        a01 = pre[c, F_A01]
        a11 = pre[c, F_A11]
        det = pre[c, F_DET]
        Ai = Ainv[c]
        for i in range(lane, n, nb):
            work[c, 0, i] = f64(0.0)
            work[c, 1, i] = work[c, 2, i]
        block_sync()
        for sweep in range(2):
            if lane == 0:
                band_solve_window(fact, c, n, work, 1)
            block_sync()
            w = wp.vec4d()
            for i in range(n):
                r = work[c, 1, i]
                w = w + wp.vec4d(U[c, 0, i] * r, U[c, 1, i] * r, U[c, 2, i] * r, U[c, 3, i] * r)
            tt = Ai @ w
            for i in range(lane, n, nb):
                acc = work[c, 1, i]
                for l in range(NW):
                    acc -= Z[c, l, i] * S[c, l] * tt[l]
                work[c, 0, i] = work[c, 0, i] + acc
            block_sync()
            for pass_ in range(2):
                hv(band, c, n, f64(0.0), U, S, work, 0, work, 1, lane, nb)
                for i in range(lane, n, nb):
                    work[c, 1, i] = work[c, 2, i] - work[c, 1, i]
                block_sync()
                if pass_ == 0 and det > f64(0.0):
                    r0 = f64(0.0)
                    r1 = f64(0.0)
                    for i in range(n):
                        if i % 4 == 1:
                            r0 += work[c, 1, i]
                        if i % 4 == 2:
                            r1 += work[c, 1, i]
                    cz = (a11 * r0 - a01 * r1) / det
                    cp = (a00 * r1 - a01 * r0) / det
                    for i in range(lane, n, nb):
                        if i % 4 == 1:
                            work[c, 0, i] = work[c, 0, i] + cz
                        if i % 4 == 2:
                            work[c, 0, i] = work[c, 0, i] + cp
                    block_sync()

    @wp.kernel(enable_backward=False, module="unique",
               module_options={"block_dim": BLOCK_LANES, "max_unroll": int(NBAND)})
    def k_newton_dir_block(mask: wp.array(dtype=wp.int32), n: int, nc: int,
                           band: wp.array3d(dtype=f64), fact: wp.array3d(dtype=f64),
                           U: wp.array3d(dtype=f64), S: wp.array2d(dtype=f64),
                           Z: wp.array3d(dtype=f64), Ainv: wp.array(dtype=wp.mat44d),
                           pre: wp.array2d(dtype=f64), work: wp.array3d(dtype=f64),
                           g: wp.array2d(dtype=dtype), x: wp.array2d(dtype=dtype),
                           xold: wp.array2d(dtype=dtype), d: wp.array2d(dtype=dtype),
                           info: wp.array2d(dtype=f64), conv: wp.array(dtype=wp.int32),
                           rigid_scale: wp.array(dtype=wp.vec2d), xtol: f64, rtol: f64,
                           eps: f64):
        """:func:`k_newton_dir` by one block per cell (``wp.launch_tiled``), bit for bit."""
        c, lane = wp.tid()
        if mask[c] == 0:
            return                     # the whole block: c is the block's
        nb = wp.block_dim()
        for i in range(lane, n, nb):
            work[c, 0, i] = f64(0.0)
            work[c, 2, i] = -f64(g[c, i])
        block_sync()
        if pre[c, F_OK] != f64(0.0):
            precondition_rows(c, n, band, fact, U, S, Z, Ainv, pre, work, lane, nb)
        if lane == 0:
            finish(c, n, nc, g, x, xold, d, info, conv, rigid_scale, pre, work, xtol, rtol,
                   eps)

    @wp.kernel(enable_backward=False, module="unique", module_options=UNROLL)
    def k_lbfgs_dir(mask: wp.array(dtype=wp.int32), n: int, nc: int, m: int,
                    band: wp.array3d(dtype=f64), fact: wp.array3d(dtype=f64),
                    U: wp.array3d(dtype=f64), S: wp.array2d(dtype=f64),
                    Z: wp.array3d(dtype=f64), Ainv: wp.array(dtype=wp.mat44d),
                    pre: wp.array2d(dtype=f64), work: wp.array3d(dtype=f64),
                    hs: wp.array3d(dtype=f64), hy: wp.array3d(dtype=f64),
                    hrho: wp.array2d(dtype=f64), hcount: wp.array(dtype=wp.int32),
                    halpha: wp.array2d(dtype=f64),
                    g: wp.array2d(dtype=dtype), x: wp.array2d(dtype=dtype),
                    xold: wp.array2d(dtype=dtype), d: wp.array2d(dtype=dtype),
                    info: wp.array2d(dtype=f64), conv: wp.array(dtype=wp.int32),
                    rigid_scale: wp.array(dtype=wp.vec2d), xtol: f64, rtol: f64, eps: f64):
        """L-BFGS two-loop recursion per cell, its own history of m pairs, with H₀ the
        Hessian factorized at the start of the step (``precondition``)."""
        c = wp.tid()
        if mask[c] == 0:
            return
        k = hcount[c]
        used = wp.min(k, m)
        for i in range(n):
            work[c, 2, i] = -f64(g[c, i])
        for jj in range(used):
            j = (k - 1 - jj) % m
            a = f64(0.0)
            for i in range(n):
                a += hs[c, j, i] * work[c, 2, i]
            a = a * hrho[c, j]
            halpha[c, j] = a
            for i in range(n):
                work[c, 2, i] = work[c, 2, i] - a * hy[c, j, i]
        for i in range(n):
            work[c, 0, i] = f64(0.0)
        if pre[c, F_OK] != f64(0.0):
            precondition(c, n, band, fact, U, S, Z, Ainv, pre, work)
        for jj in range(used):
            j = (k - used + jj) % m
            bta = f64(0.0)
            for i in range(n):
                bta += hy[c, j, i] * work[c, 0, i]
            bta = bta * hrho[c, j]
            for i in range(n):
                work[c, 0, i] = work[c, 0, i] + (halpha[c, j] - bta) * hs[c, j, i]
        finish(c, n, nc, g, x, xold, d, info, conv, rigid_scale, pre, work, xtol, rtol, eps)

    @wp.kernel(enable_backward=False, module="unique")
    def k_lbfgs_update(mask: wp.array(dtype=wp.int32), n: int, m: int,
                       x: wp.array2d(dtype=dtype), xprev: wp.array2d(dtype=f64),
                       g: wp.array2d(dtype=dtype), gprev: wp.array2d(dtype=f64),
                       hs: wp.array3d(dtype=f64), hy: wp.array3d(dtype=f64),
                       hrho: wp.array2d(dtype=f64), hcount: wp.array(dtype=wp.int32)):
        """Store (s, y) = (Δx, Δg) of the accepted step when sᵀy > 0 (curvature); keep x, g."""
        c = wp.tid()
        if mask[c] == 0:
            return
        k = hcount[c]
        j = k % m
        sy = f64(0.0)
        ss = f64(0.0)
        for i in range(n):
            si = f64(x[c, i]) - xprev[c, i]
            yi = f64(g[c, i]) - gprev[c, i]
            sy += si * yi
            ss += si * si
        # slot j holds the oldest pair in use: overwrite it only with an accepted pair
        if sy > f64(1e-14) * ss and ss > f64(0.0):
            for i in range(n):
                hs[c, j, i] = f64(x[c, i]) - xprev[c, i]
                hy[c, j, i] = f64(g[c, i]) - gprev[c, i]
            hrho[c, j] = f64(1.0) / sy
            hcount[c] = k + 1
        for i in range(n):
            xprev[c, i] = f64(x[c, i])
            gprev[c, i] = f64(g[c, i])

    @wp.kernel(enable_backward=False, module="unique")
    def k_lbfgs_reset(mask: wp.array(dtype=wp.int32), n: int, x: wp.array2d(dtype=dtype),
                      xprev: wp.array2d(dtype=f64), g: wp.array2d(dtype=dtype),
                      gprev: wp.array2d(dtype=f64), hcount: wp.array(dtype=wp.int32)):
        c = wp.tid()
        if mask[c] == 0:
            return
        hcount[c] = 0
        for i in range(n):
            xprev[c, i] = f64(x[c, i])
            gprev[c, i] = f64(g[c, i])

    return dict(k_factor=k_factor, k_factor_block=k_factor_block, k_newton_dir=k_newton_dir,
                k_newton_dir_block=k_newton_dir_block,
                k_lbfgs_dir=k_lbfgs_dir, k_lbfgs_update=k_lbfgs_update,
                k_lbfgs_reset=k_lbfgs_reset)
