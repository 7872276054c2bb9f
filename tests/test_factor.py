"""k_factor's shifted Cholesky: B̃ = B + µI with µ = 1e-9·scale, grown ×10 per failed attempt
(at most 14) until every pivot is positive. The attempts run as a device while loop (a
constant range would be unrolled: 14 inlined factorizations, a 521 KB cubin); this checks the
retry path itself."""
import numpy as np

from warp_metaboly.kernels import assemble as A
from warp_metaboly.kernels.linalg import F_MU, F_OK, F_SCALE
from warp_metaboly.params import Cell

from helpers import numerics, pair


def _dense(band):
    """(n, NBAND) lower band, entry (i, i − k) in column k, to the symmetric dense matrix."""
    n, nb = band.shape
    M = np.zeros((n, n))
    for i in range(n):
        for k in range(min(nb, i + 1)):
            M[i, i - k] = M[i - k, i] = band[i, k]
    return M


def test_the_shift_grows_tenfold_until_the_factorization_succeeds():
    b, sv, _ = pair([Cell(confinement=1.0)] * 3, numerics(n_el=6))
    C = b.n_cells
    sv.mask.assign(np.ones(C, dtype=np.int32))
    sv.evaluate()
    sv.hessian(sv.mask)
    band = b["band"].numpy()
    dmax = np.abs(band[:, :, 0]).max()
    band[0, :, 0] += 10.0 * dmax         # diagonally dominant: the first attempt succeeds
    band[2, :, 0] -= 3.0 * dmax          # indefinite: more attempts fail than for cell 1
    b["band"].assign(band)
    sv.factor(sv.mask)
    pre, L, Bp = sv.pre.numpy(), b["fact"].numpy(), b["band"].numpy()
    tries = []
    for c in range(C):
        assert pre[c, F_OK] == 1.0, c
        mu, scale = pre[c, F_MU], pre[c, F_SCALE]
        k = np.log10(mu / (1e-9 * scale))
        assert abs(k - round(k)) < 1e-9, (c, k)        # 1e-9·scale·10^k exactly
        tries.append(round(k))
        Bt = _dense(Bp[c]) + mu * np.eye(b.n_dof)
        Ld = np.tril(_dense(L[c]))
        np.testing.assert_allclose(Ld @ Ld.T, Bt, rtol=0, atol=1e-10 * np.abs(Bt).max())
        if k >= 1:                                    # the attempt before did fail
            ev = np.linalg.eigvalsh(_dense(Bp[c]) + 0.1 * mu * np.eye(b.n_dof))
            assert ev.min() < 0, (c, ev.min())
    # cell 1 is the step Hessian as assembled: at this unrelaxed start it is indefinite too
    # (8 retries here), so the retry path is common, not a corner
    assert tries[0] == 0 and 1 <= tries[1] < tries[2] <= 13, tries   # here 0, 8, 10


def _factor_outputs(sv, b):
    return {k: a.numpy().copy() for k, a in
            dict(fact=b["fact"], band=b["band"], U=b["U"], pre=sv.pre, Z=sv.Z, Ainv=sv.Ainv,
                 work=sv.work).items()}


def test_lane_parallel_factorization_is_bit_identical(monkeypatch):
    """k_factor_block (WARP_METABOLY_FACTOR=block) on 32 lanes per cell — run as CPU fibers
    with wp.config.enable_cpu_blocks, so the barriers are exercised — and on one lane gives
    k_factor's numbers bit for bit, retries included (the three bands of the test above)."""
    import warp as wp
    outs = {}
    for variant, cpu_blocks in [("thread", False), ("block", True), ("block", False)]:
        monkeypatch.setenv("WARP_METABOLY_FACTOR", variant)
        monkeypatch.setattr(wp.config, "enable_cpu_blocks", cpu_blocks)
        b, sv, _ = pair([Cell(confinement=1.0)] * 3, numerics(n_el=6))
        assert sv.factor_block == (variant == "block")
        sv.mask.assign(np.ones(b.n_cells, dtype=np.int32))
        sv.evaluate()
        sv.hessian(sv.mask)
        band = b["band"].numpy()
        dmax = np.abs(band[:, :, 0]).max()
        band[0, :, 0] += 10.0 * dmax
        band[2, :, 0] -= 3.0 * dmax
        b["band"].assign(band)
        sv.factor(sv.mask)
        outs[variant, cpu_blocks] = _factor_outputs(sv, b)
    ref = outs["thread", False]
    assert ref["pre"][:, F_OK].tolist() == [1.0, 1.0, 1.0]
    for key in [("block", True), ("block", False)]:
        for name, a in ref.items():
            np.testing.assert_array_equal(outs[key][name], a, err_msg=f"{key} {name}")


def test_lane_parallel_factorization_runs_a_simulation_bit_identically(monkeypatch):
    """Whole steps (contact, the free cell, retries on the way) with the lanes' factorization
    on 32 CPU fibers per cell: the same frames bit for bit."""
    import warp as wp
    from warp_metaboly.params import Numerics
    from warp_metaboly.simulate import simulate
    num = Numerics(n_el=8, steps_per_cycle=40, cycles=0.25, output_every=5)
    cells = [Cell(confinement=0.875), Cell(confinement=1.0), Cell()]
    runs = []
    for variant, cpu_blocks in [("thread", False), ("block", True)]:
        monkeypatch.setenv("WARP_METABOLY_FACTOR", variant)
        monkeypatch.setattr(wp.config, "enable_cpu_blocks", cpu_blocks)
        fr = simulate(cells, num, device="cpu")
        runs.append(np.stack([fr["centroid_z"], fr["area"], fr["max_radius"]]))
    assert np.isfinite(runs[0]).all()
    np.testing.assert_array_equal(runs[1], runs[0])
