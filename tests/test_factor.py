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
