"""One implicit step (Eq. 49) for a whole batch: batched projected Newton on R_Δt.

Per cell: its own Hessian (banded + rank-one, factorized in float64), its own line search,
its own convergence test and status code; a cell that has converged or failed stops costing
work (every kernel returns early on a masked cell).

Why Newton and not plain L-BFGS (docs/solver.md): a NumPy prototype measured L-BFGS-B stalling near a 1e-6
relative gradient on this functional and leaving the per-step rigid translation — the
locomotion — unresolved (condition ~1e9, the two rigid modes held only by wall friction).
Here (a) the preconditioner is the full banded Hessian, (b) the rigid modes get an exact 2×2
coarse correction (kernels/linalg.py), (c) the line search accepts on the directional
derivative when function values are below their rounding (c), and (d) a cell converges when
its Newton correction — the error estimate of the current iterate — is below ``xtol`` for
every control point and below ``translation_rtol`` of the step's rigid translation.

A step that fails is redone: a float64 cell from Xⁿ as 2, 4, 8 sub-steps
(``numerics.substeps``); a float32 cell as the same step in float64 at once (which
sub-steps in turn if it must). Float32 failures are stalls at the gradient's rounding noise,
which float32 sub-steps do not cure; taking them anyway changed those steps' time
discretization and moved a contact run 0.6 µm off the float64 one (tests/test_solver.py).
"""

import collections
import functools
import math

import numpy as np
import warp as wp

from .batch import Batch, per_cell_zeros
from .envopts import env_choice
from .kernels import assemble as A
from .kernels import linalg as L
from .kernels.terms import wall_profile_offset
from .status import (ST_CONVERGED, ST_LINESEARCH_FAILED, ST_MAX_ITER, ST_NONFINITE,
                     ST_PENETRATED, ST_RUNNING, STATUS_NAMES, Status)

def band_kernel(device="cpu") -> str:
    """Which band assembly runs (bit-identical; kernels/assemble.py says why each exists):
    ``k_band_fields`` (a thread per (cell, row), the 3 × 3 field-offset gather) on CUDA,
    ``k_band_cells`` (one thread per cell scattering each element's block) on the CPU, each
    the fastest where it runs: on a 2-core CPU (64 cells) a launch of k_band_cells takes
    ≈ 0.44× that of the gather masked by field and ≈ 0.2× k_band_fields's.
    ``WARP_METABOLY_BAND=block`` runs ``k_band_block`` (a block per cell) instead, to measure
    it against the default on a GPU."""
    if env_choice("WARP_METABOLY_BAND") == "block":
        return "k_band_block"
    return "k_band_fields" if wp.get_device(device).is_cuda else "k_band_cells"


def gather_by_cell(device="cpu") -> bool:
    """Whether the gradient and the ∇V, ∇Q gathers run one thread per cell
    (``k_gather_grad_cells``, ``k_gather_cells``: each point scattered onto its element's
    control points, on the CPU, where one thread walks the whole launch anyway) or one per
    (cell, row) (``k_gather_grad``, ``k_gather``: on CUDA, which needs the threads).
    Bit-identical (tests/test_layout.py runs both on the CPU)."""
    return not wp.get_device(device).is_cuda


def factor_block() -> bool:
    """Whether the Cholesky runs on a block of lanes per cell (``WARP_METABOLY_FACTOR=block``,
    ``k_factor_block``, bit-identical) instead of one thread per cell (``k_factor``, the
    default): kernels/linalg.py says why both exist."""
    return env_choice("WARP_METABOLY_FACTOR") == "block"


def hess_block() -> bool:
    """Whether the point Hessian runs one lane per (point, direction)
    (``WARP_METABOLY_HESS=block``, ``k_point_hess_block``, bit-identical) instead of one thread
    per point (``k_point_hess``, the default), to measure the two on a GPU."""
    return env_choice("WARP_METABOLY_HESS") == "block"


RUNNING, CONVERGED, MAX_ITER, LINESEARCH_FAILED, NONFINITE, RECOVERED, FAILED, PENETRATED = (
    Status.RUNNING, Status.CONVERGED, Status.MAX_ITER, Status.LINESEARCH_FAILED,
    Status.NONFINITE, Status.RECOVERED, Status.FAILED, Status.PENETRATED)
# A converged step whose cell crosses the wall by more than max(PENETRATION_DELTAS·δ,
# PENETRATION_REL·r) is a failed step (PENETRATED) and is retried like the others. Checked
# on the control points: a B-spline lies in the convex hull of its controls, so the curve's
# penetration is at most theirs (conservative). Normal contact stays within ~1 δ (demo:
# max ρ ≤ 1.016 r, 0.07 µm at δ = 0.1 µm).
PENETRATION_DELTAS = 10.0
PENETRATION_REL = 0.1
# Recovery of a cell whose step fails: the step is redone from Xⁿ as 2, 4, … sub-steps
# (``Numerics.substeps`` levels); a cell that fails them all is frozen at its last good
# state with status FAILED and costs no more work. The other cells are untouched.
_STEP_ARRAYS = ("x", "xold", "xhist", "stepv", "red", "oldq", "kappa", "v0q", "g")
#: BDF2 with a constant step [D11]: (3Xⁿ⁺¹ − 4Xⁿ + Xⁿ⁻¹)/(2Δt) = (Xⁿ⁺¹ − X̂)/Δt_w with
#: X̂ = Xⁿ + BDF2_C·(Xⁿ − Xⁿ⁻¹) and Δt_w = BDF2_DTW·Δt
BDF2_C, BDF2_DTW = 1.0 / 3.0, 2.0 / 3.0
MAX_LINESEARCH = 40
ARMIJO_C1 = 1e-4
f64 = wp.float64


def default_loop(device) -> str:
    """The iteration loop a solver uses on ``device``: "graph" on the CPU and on CUDA with
    conditional graph nodes (CUDA ≥ 12.4), "host" otherwise; the environment variable
    WARP_METABOLY_LOOP (host, device, graph) overrides it."""
    env = env_choice("WARP_METABOLY_LOOP")
    if env:
        return env
    dev = wp.get_device(device)
    if dev.is_cpu:
        return "graph"
    return "graph" if wp.is_conditional_graph_supported() else "host"


def check_mode(device) -> str:
    """When the host reads a step's status: "segment" (the default on CUDA) — the steps
    between output times run as graph replays with no host read, their worst status and
    iteration count kept on the device, and a segment in which any cell did not converge is
    re-run from its start with a read after every step (the sub-step recovery, as before),
    so the numbers are the same bit for bit (tests/test_solver.py); "step" (the default on
    the CPU, where a read stalls no device queue and the segment's copies would only cost) —
    a read after every step. The environment variable WARP_METABOLY_CHECK overrides it.
    Only the graph loop defers (the others read back every iteration anyway)."""
    v = env_choice("WARP_METABOLY_CHECK")
    if v:
        return v
    return "step" if wp.get_device(device).is_cpu else "segment"


@functools.cache
def _track_kernel():
    @wp.kernel(enable_backward=False, module="unique")
    def k_track(status: wp.array(dtype=wp.int32), iters: wp.array(dtype=wp.int32),
                worst: wp.array(dtype=wp.int32), itmax: wp.array(dtype=wp.int32)):
        """A segment's worst status and largest iteration count per cell, on the device."""
        c = wp.tid()
        worst[c] = wp.max(worst[c], status[c])
        itmax[c] = wp.max(itmax[c], iters[c])
    return k_track


@functools.cache
def _step_kernels(dtype):
    cell_params = A.cell_param_types(dtype)[1]

    @wp.kernel(enable_backward=False, module="unique")
    def k_history(x: wp.array2d(dtype=dtype), xhist: wp.array2d(dtype=dtype),
                  xold: wp.array2d(dtype=dtype), cellp: wp.array2d(dtype=dtype)):
        """The start of a step: the state the increments are taken from, X̂ = Xⁿ + c(Xⁿ − Xⁿ⁻¹)
        (c = cellp's bdf: 0 backward Euler, exactly Xⁿ; 1/3 BDF2), and Xⁿ kept as the next
        step's Xⁿ⁻¹."""
        c, i = wp.tid()
        xn = x[c, i]
        cb = cell_params(cellp, c).bdf
        if cb != dtype(0.0):
            xold[c, i] = xn + cb * (xn - xhist[c, i])
        else:
            xold[c, i] = xn
        xhist[c, i] = xn

    @wp.kernel(enable_backward=False, module="unique")
    def k_trial(mask: wp.array(dtype=wp.int32), x: wp.array2d(dtype=dtype),
                d: wp.array2d(dtype=dtype), alpha: wp.array(dtype=f64),
                xt: wp.array2d(dtype=dtype)):
        c, i = wp.tid()
        if mask[c] == 0:
            return
        xt[c, i] = x[c, i] + dtype(alpha[c]) * d[c, i]

    @wp.kernel(enable_backward=False, module="unique")
    def k_ls_test(pending: wp.array(dtype=wp.int32), n: int, red: wp.array2d(dtype=f64),
                  redt: wp.array2d(dtype=f64), gt: wp.array2d(dtype=dtype),
                  d: wp.array2d(dtype=dtype), info: wp.array2d(dtype=f64),
                  alpha: wp.array(dtype=f64), accepted: wp.array(dtype=wp.int32),
                  status: wp.array(dtype=wp.int32), eps_f: f64, eps_floor: f64, xtol: f64):
        """Armijo on R, or — where the decrease is below the rounding of R — a decrease of
        the directional derivative (docs/solver.md: function differences near machine
        precision are invisible)."""
        c = wp.tid()
        if pending[c] == 0:
            return
        phi0 = red[c, A.R_VAL]
        phia = redt[c, A.R_VAL]
        dphi0 = info[c, L.I_DPHI0]
        a = alpha[c]
        dphia = f64(0.0)
        for i in range(n):
            dphia += f64(gt[c, i]) * f64(d[c, i])
        ok = int(0)
        if wp.isfinite(phia) and wp.isfinite(dphia):
            if phia - phi0 <= f64(1e-4) * a * dphi0:
                ok = 1
            elif wp.abs(phia - phi0) <= eps_f * wp.abs(phi0) and wp.abs(dphia) <= f64(0.9) * wp.abs(dphi0):
                ok = 1
        if ok == 1:
            accepted[c] = 1
            pending[c] = 0
        else:
            alpha[c] = a * f64(0.5)
            if a < f64(1e-10):
                pending[c] = 0
                # no decrease visible in R or in its slope: where the Newton model's decrease
                # |g·d| = dᵀHd is below the rounding of R (eps_floor times the magnitudes R
                # is summed from), the correction is invisible in the
                # energy norm and the state is a minimizer to R's precision — in float64
                # convergence whatever the correction's size (at n_el 1024 it stalls at
                # ~1e-7 µm on the pole's controls); float32's R is too coarse for that (its
                # plateaus sit ~1 µm off float64's state), so there the correction must be
                # below xtol too (else the float64 rescue takes the step); else failure
                floor = wp.abs(dphi0) <= eps_floor * wp.max(wp.abs(phi0), red[c, A.R_ABS])
                if wp.static(dtype != wp.float64):
                    floor = floor and info[c, L.I_DMAX] <= xtol
                if floor:
                    status[c] = ST_CONVERGED
                else:
                    status[c] = ST_LINESEARCH_FAILED

    @wp.kernel(enable_backward=False, module="unique")
    def k_take(accepted: wp.array(dtype=wp.int32), xt: wp.array2d(dtype=dtype),
               gt: wp.array2d(dtype=dtype), x: wp.array2d(dtype=dtype),
               g: wp.array2d(dtype=dtype)):
        c, i = wp.tid()
        if accepted[c] == 0:
            return
        x[c, i] = xt[c, i]
        g[c, i] = gt[c, i]

    @wp.kernel(enable_backward=False, module="unique")
    def k_take_red(accepted: wp.array(dtype=wp.int32), redt: wp.array2d(dtype=f64),
                   red: wp.array2d(dtype=f64), iters: wp.array(dtype=wp.int32)):
        c = wp.tid()
        if accepted[c] == 0:
            return
        for k in range(A.NR):
            red[c, k] = redt[c, k]
        accepted[c] = 0
        iters[c] = iters[c] + 1

    @wp.kernel(enable_backward=False, module="unique")
    def k_apply_conv(conv: wp.array(dtype=wp.int32), x: wp.array2d(dtype=dtype),
                     d: wp.array2d(dtype=dtype), iters: wp.array(dtype=wp.int32)):
        c, i = wp.tid()
        if conv[c] == 0:
            return
        x[c, i] = x[c, i] + d[c, i]
        if i == 0:
            iters[c] = iters[c] + 1

    @wp.kernel(enable_backward=False, module="unique")
    def k_masks(status: wp.array(dtype=wp.int32), conv: wp.array(dtype=wp.int32),
                red: wp.array2d(dtype=f64), mask: wp.array(dtype=wp.int32),
                pending: wp.array(dtype=wp.int32), alpha: wp.array(dtype=f64)):
        c = wp.tid()
        if conv[c] == 1 and status[c] == ST_RUNNING:
            status[c] = ST_CONVERGED
        conv[c] = 0
        if status[c] == ST_RUNNING and not wp.isfinite(red[c, A.R_VAL]):
            status[c] = ST_NONFINITE
        m = int(0)
        if status[c] == ST_RUNNING:
            m = 1
        mask[c] = m
        pending[c] = m
        alpha[c] = f64(1.0)

    @wp.kernel(enable_backward=False, module="unique")
    def k_flag(mask: wp.array(dtype=wp.int32), flag: wp.array(dtype=wp.int32)):
        # any(mask) into flag[0] (zeroed before): every set cell stores the same 1
        c = wp.tid()
        if mask[c] != 0:
            flag[0] = 1

    @wp.kernel(enable_backward=False, module="unique")
    def k_loop(flag: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32), cap: int,
               cond: wp.array(dtype=wp.int32)):
        # the loop goes on while some cell is active and the cap is not reached
        count[0] = count[0] + 1
        go = int(0)
        if flag[0] != 0 and count[0] < cap:
            go = 1
        cond[0] = go
        flag[0] = 0

    @wp.kernel(enable_backward=False, module="unique")
    def k_start(active: wp.array(dtype=wp.int32), status: wp.array(dtype=wp.int32)):
        c = wp.tid()
        st = int(ST_CONVERGED)
        if active[c] != 0:
            st = int(ST_RUNNING)
        status[c] = st

    @wp.kernel(enable_backward=False, module="unique")
    def k_finish(status: wp.array(dtype=wp.int32)):
        c = wp.tid()
        if status[c] == ST_RUNNING:
            status[c] = ST_MAX_ITER         # still running at the cap

    @wp.kernel(enable_backward=False, module="unique")
    def k_penetration(x: wp.array2d(dtype=dtype), stepv: wp.array2d(dtype=dtype),
                      cellp: wp.array2d(dtype=dtype), wall: wp.array3d(dtype=f64), nc: int,
                      deltas: f64, rel: f64, status: wp.array(dtype=wp.int32)):
        # a converged step with a control point beyond the wall r(z) by more than the bound
        # (r(z): r0 + taper·z, plus the profile's offset where the cell has one [D8])
        c = wp.tid()
        if status[c] != ST_CONVERGED:
            return
        r0 = f64(stepv[c, A.S_RWALL])
        if not wp.isfinite(r0):
            return
        cp = cell_params(cellp, c)
        taper = f64(cp.taper)
        nw = int(cp.wall_n)
        bound = wp.max(deltas * f64(cp.delta), rel * r0)
        for I in range(nc):
            zI = f64(x[c, 4 * I + 1])
            rw = r0 + taper * zI
            if nw > 0:
                rw = rw + wall_profile_offset(wall, c, nw, zI)[0]
            if f64(x[c, 4 * I]) - rw > bound:
                status[c] = ST_PENETRATED
                return

    @wp.kernel(enable_backward=False, module="unique")
    def k_fill_U(mask: wp.array(dtype=wp.int32), gv: wp.array2d(dtype=f64),
                 gq: wp.array2d(dtype=f64), U: wp.array3d(dtype=f64)):
        c, i = wp.tid()
        if mask[c] == 0:
            return
        U[c, 0, i] = gv[c, i]
        U[c, 1, i] = gq[c, i]

    return dict(k_history=k_history, k_trial=k_trial, k_ls_test=k_ls_test, k_take=k_take, k_take_red=k_take_red,
                k_apply_conv=k_apply_conv, k_masks=k_masks, k_fill_U=k_fill_U, k_flag=k_flag,
                k_loop=k_loop, k_start=k_start, k_finish=k_finish, k_penetration=k_penetration)


#: float32 recovery order (tests compare both): True = float64 rescue at once
_F32_RESCUE_FIRST = True
#: first-attempt iteration cap of float32 Newton steps (then the float64 rescue; _first_cap)
F32_NEWTON_MAX_ITER = 20
#: most segments read per step after failed deferred ones (StepSolver.can_defer)
DEFER_BACKOFF_MAX = 16
#: float64 rescue batches kept per solver (by the set of cells rescued; least recent dropped)
RESCUE_CACHE = 16


class StepSolver:
    """Advances a :class:`Batch` by one step per call of :meth:`step`: backward Euler, or
    BDF2 once :meth:`set_bdf2` turned it on [D11]."""

    def __init__(self, batch: Batch):
        self.b = batch
        dt = batch.dtype
        self.K = A.build(dt, batch.features)
        self.band_name = band_kernel(batch.device)   # resolved (and checked) before any compute
        self.gather_cells = gather_by_cell(batch.device)
        self.factor_block = factor_block()
        self.hess_block = hess_block()
        self.LK = L.build(dt)
        self.SK = _step_kernels(dt)
        C, dev = batch.n_cells, batch.device
        z = lambda dtype: wp.zeros(C, dtype=dtype, device=dev)
        self.status = z(wp.int32)
        self.iters = z(wp.int32)
        self.conv = z(wp.int32)
        self.mask = z(wp.int32)
        self.pending = z(wp.int32)
        self.accepted = z(wp.int32)
        self.alpha = z(wp.float64)
        self.all = wp.ones(C, dtype=wp.int32, device=dev)
        # the iteration loop: "host" (tests read back each turn), "device" (tests on the
        # device, wp.capture_while, run eagerly) or "graph" (that, captured once and replayed
        # every step). All three give the same numbers bit for bit (tests/test_solver.py);
        # "graph" measured 14 % faster than "host" on this project's 2-core CPU (16 cells).
        self.loop = default_loop(dev)
        self.active = wp.ones(C, dtype=wp.int32, device=dev)
        self._flag = wp.zeros(1, dtype=wp.int32, device=dev)
        self._it = wp.zeros(1, dtype=wp.int32, device=dev)
        self._cond = wp.zeros(1, dtype=wp.int32, device=dev)
        self._lsflag = wp.zeros(1, dtype=wp.int32, device=dev)
        self._lsit = wp.zeros(1, dtype=wp.int32, device=dev)
        self._lscond = wp.zeros(1, dtype=wp.int32, device=dev)
        self._step = wp.zeros(1, dtype=wp.int32, device=dev)
        self._graphs: dict = {}
        self.check = check_mode(dev)             # resolved (and checked) before any compute
        self.seg_worst = z(wp.int32)
        self.seg_iters = z(wp.int32)
        self._snap: dict | None = None
        self._defer_skip = 0        # segments still to read per step (can_defer)
        self._defer_backoff = 1
        self.info = per_cell_zeros((C, L.NI), wp.float64, dev)
        n = batch.n_dof
        self.Z = per_cell_zeros((C, 4, n), wp.float64, dev)
        self.Ainv = wp.zeros(C, dtype=wp.mat44d, device=dev)
        self.pre = per_cell_zeros((C, L.NF), wp.float64, dev)
        self.work = per_cell_zeros((C, L.NWORK, n), wp.float64, dev)
        # the per-cell gradient gather's float64 sums (the per-row gather keeps them in a
        # register): only where it runs, the CPU by default
        self.gacc = wp.zeros((C, n), dtype=wp.float64, device=dev) if self.gather_cells else None
        self.lbfgs = batch.numerics.solver == "lbfgs"
        self.recover = batch.numerics.substeps > 0
        # a float32 cell whose step fails gets it in float64 (_recover, _rescue_first)
        self.rescue_f64 = True
        self._rescue_cache: collections.OrderedDict = collections.OrderedDict()
        self.failed = np.zeros(C, dtype=bool)
        # why and when a FAILED cell failed: the status of its first failed attempt at the
        # step (MAX_ITER, LINESEARCH_FAILED, NONFINITE) and the step index; 0 / -1 if never
        self._taper = np.array([c.taper for c in batch.cells], dtype=np.float64)
        self._profiles = [c.wall_profile for c in batch.cells]
        self._delta = np.array([c.delta for c in batch.cells], dtype=np.float64)
        self.fail_reason = np.zeros(C, dtype=np.int32)
        self.fail_step = np.full(C, -1, dtype=np.int64)
        if self.lbfgs:
            m = batch.numerics.lbfgs_history
            self.hs = per_cell_zeros((C, m, n), wp.float64, dev)
            self.hy = per_cell_zeros((C, m, n), wp.float64, dev)
            self.hrho = per_cell_zeros((C, m), wp.float64, dev)
            self.halpha = per_cell_zeros((C, m), wp.float64, dev)
            self.hcount = wp.zeros(C, dtype=wp.int32, device=dev)
            self.verify = wp.zeros(C, dtype=wp.int32, device=dev)
            self.xprev = wp.zeros((C, n), dtype=wp.float64, device=dev)
            self.gprev = wp.zeros((C, n), dtype=wp.float64, device=dev)
        eps = float(np.finfo(batch.np_dtype).eps)
        self.eps = eps
        self.eps_f = 50.0 * eps
        self.n_summed = batch.quad.n_slots
        # R's rounding at the convergence floor: the points' own (eps_f) plus the sum's over
        # those slots, which grows like √n (at n_el 1024 × 16 points it is ~30 ε|R|)
        self.eps_floor = (50.0 + math.sqrt(self.n_summed)) * eps
        num = batch.numerics
        scale = max(c.a for c in batch.cells)
        self.xtol = max(num.xtol, 10.0 * eps * scale)
        self.rtol = max(num.translation_rtol, 10.0 * eps)
        self._init_rank_one()
        rs = [(c.v_max * c.activation.period / num.steps_per_cycle,
               c.v_max * c.activation.period / num.steps_per_cycle / c.b) for c in batch.cells]
        self.rigid_scale = wp.array(np.array(rs), dtype=wp.vec2d, device=dev)

    # -- setup ---------------------------------------------------------------------------
    def _init_rank_one(self):
        b = self.b
        nc, n = b.n_ctrl, b.n_dof
        U = np.zeros((b.n_cells, 4, n))
        U[:, 2, 1::4] = 1.0 / nc
        U[:, 3, 2::4] = 1.0 / nc
        S = np.zeros((b.n_cells, 4))
        for i, c in enumerate(b.cells):
            dt = c.activation.period / b.numerics.steps_per_cycle
            S[i, 0] = c.K
            if b.features.plug and c.has_wall:
                S[i, 1] = c.zeta * dt / np.pi
        b["U"].assign(U)
        b["S"].assign(S)
        self._S1 = S[:, 1].copy()          # the backward-Euler ζΔt/π (set_bdf2 scales it)

    def set_bdf2(self, on: bool) -> None:
        """[D11] The steps from the next one on: BDF2 (``on``) or backward Euler. BDF2 takes
        the increments from X̂ = Xⁿ + (Xⁿ − Xⁿ⁻¹)/3 with the dissipation's Δt_w = 2Δt/3 (the
        clock keeps Δt); it needs Xⁿ⁻¹ one full step back in ``xhist``, so a run switches it
        on after its first step."""
        b = self.b
        cp = b["cellp"].numpy().copy()
        cp[:, A.P_BDF] = BDF2_C if on else 0.0
        cp[:, A.P_DTW] = cp[:, A.P_DT] * (BDF2_DTW if on else 1.0)
        b["cellp"].assign(cp)
        S = b["S"].numpy().copy()
        S[:, 1] = self._S1 * (BDF2_DTW if on else 1.0)
        b["S"].assign(S)

    def _launch(self, kernel, dim, inputs):
        wp.launch(kernel, dim=dim, inputs=inputs, device=self.b.device)

    # -- per step ------------------------------------------------------------------------
    def prepare(self, step, activity: bool = True) -> None:
        """Clock, wall and activation at t^{n+1}; previous state at the points; κ [D5].
        ``step``: an int, or a 1-element device array (what a captured graph replays).
        ``activity=False`` leaves the activation (β̇, v⁰ at the points) to the caller."""
        b, K = self.b, self.K
        C, nq = b.n_cells, b.nq
        ns = b.quad.n_surface    # contact, plug and β̇ need the surface's points alone [D12]
        if isinstance(step, wp.array):
            self._launch(K["k_set_time_arr"], C, [step, b["cellp"], b["stepv"]])
        else:
            self._launch(K["k_set_time"], C, [step, b["cellp"], b["stepv"]])
        self._launch(K["k_old_values"], (C, ns), [b["xold"], b["first"], b["Nb"], b["oldq"]])
        self._launch(K["k_gauge"], C, [ns, b["oldq"], b["refq"], b["cellp"], b["stepv"],
                                       b["wall"], b["S"]])
        if b.features.plug:
            self._launch(K["k_kappa"], C, [ns, b["oldq"], b["refq"], b["cellp"], b["stepv"],
                                           b["wall"], b["kappa"]])
        if b.features.activity and activity:
            self._launch(K["k_beta"], C, [ns, b["cellp"], b["stepv"], b["refq"], b["tab"]])
            self._launch(K["k_v0"], (C, nq), [b["cellp"], b["stepv"], b["refq"], b["v0q"],
                                              b["tab"]])
        if activity:
            self.motor_moments()

    def motor_moments(self) -> None:
        """[D12] The motor's moments per span from v⁰ at the points of its own rule (after
        ``prepare``, or after a caller that set v⁰ itself)."""
        b = self.b
        if b.features.motor_split:
            self._launch(self.K["k_motor_moments"], (b.n_cells, b.numerics.n_el),
                         [b.quad.n_surface, b.quad.motor_panels, b["cellp"], b["refq"],
                          b["v0q"], b["Nb"], b["motm"]])

    def observe(self, out, x: str = "x", red: str = "red") -> None:
        """The per-cell observables (``k_observe``) of the state ``x`` into ``out`` (C, 14)."""
        b = self.b
        self._launch(self.K["k_observe"], b.n_cells, [
            b.quad.n_surface, b[x], b["first"], b["Nb"], b["cellp"], b["stepv"], b[red],
            b["refq"], b["oldq"], b["kappa"], b["v0q"], b["wall"], b.numerics.n_el, b["xold"],
            b["motm"], out])

    def evaluate(self, x="x", g="g", red="red", mask=None) -> None:
        """R_Δt and its projected gradient for the masked cells."""
        b, K = self.b, self.K
        mask = self.all if mask is None else mask
        C, n = b.n_cells, b.n_dof
        ns = b.quad.n_surface
        self._launch(K["k_point"], (C, ns), [mask, b[x], b["first"], b["Nb"], b["cellp"],
                     b["stepv"], b[red], b["refq"], b["oldq"], b["kappa"], b["v0q"], b["wall"],
                     b["e_loc"], b["e_vol"], b["e_flow"], b["d_loc"], b["d_vol"], b["d_flow"]])
        split = b.features.motor_split     # the motor's own rule [D12]: a slot per span
        if split:
            self._launch(K["k_motor_span"], (C, b.numerics.n_el), [mask, ns, b[x], b["xold"],
                         b["cellp"], b["motm"], b["e_loc"], b["d_loc"]])
        self._launch(K["k_reduce"], C, [mask, ns, self.n_summed, b.n_ctrl, b[x], b["xold"], b["cellp"],
                     b["stepv"], b["e_loc"], b["e_vol"], b["e_flow"], b[red]])
        args = [mask, b.numerics.n_el, b.numerics.n_gauss, b["Nb"], b["d_loc"], b["d_vol"],
                b["d_flow"], b[red], b["cellp"], b["stepv"]]
        if self.gather_cells:
            self._launch(K["k_gather_grad_cells"], C, args + [self.gacc, b[g]])
        else:
            self._launch(K["k_gather_grad"], (C, n), args + [b[g]])
        if split:
            self._launch(K["k_gather_motor"], C, [mask, b.numerics.n_el, ns, b["d_loc"], b[g]])
        self._launch(K["k_project"], C, [mask, b.n_ctrl, b[g]])

    def hessian(self, mask=None, x="x", red="red") -> None:
        """Banded local Hessian and the rank-one vectors ∇V, ∇Q at ``x`` (λ's from ``red``)."""
        b, K = self.b, self.K
        mask = self.all if mask is None else mask
        C, n = b.n_cells, b.n_dof
        ns = b.quad.n_surface        # the motor's own nodes [D12] follow the surface's
        pargs = [b[x], b["first"], b["Nb"], b["cellp"], b["stepv"], b[red], b["refq"],
                 b["oldq"], b["kappa"], b["v0q"], b["wall"], b["hxi"], b["d_vol"], b["d_flow"]]
        if self.hess_block:
            # every entry of every masked cell's points is written: no zeroing needed
            wp.launch_tiled(K["k_point_hess_block"], dim=[C * ((ns + 2) // 3)],
                            inputs=[mask, ns] + pargs, block_dim=32, device=b.device)
        else:
            b["hxi"].zero_()
            self._launch(K["k_point_hess"], (C, ns), [mask] + pargs)
        ne, ng = b.numerics.n_el, b.numerics.n_gauss
        bargs = [mask, ne, ng, b["Nb"], b["hxi"], b["band"]]
        if self.band_name == "k_band_block":
            wp.launch_tiled(K["k_band_block"], dim=[C], inputs=bargs, block_dim=32,
                            device=b.device)
        else:
            dim = C if self.band_name == "k_band_cells" else (C, n)
            self._launch(K[self.band_name], dim, bargs)
        if b.features.motor_split:
            self._launch(K["k_band_motor"], C, [mask, ne, b["cellp"], b["motm"], b["band"]])
        gk, gdim = (K["k_gather_cells"], C) if self.gather_cells else (K["k_gather"], (C, n))
        self._launch(gk, gdim, [mask, ne, ng, b["Nb"], b["d_vol"], b["gradV"]])
        if b.features.plug:
            self._launch(gk, gdim, [mask, ne, ng, b["Nb"], b["d_flow"], b["gradQ"]])
        self._launch(self.SK["k_fill_U"], (C, n), [mask, b["gradV"], b["gradQ"], b["U"]])

    def factor(self, mask) -> None:
        b = self.b
        args = [mask, b.n_dof, b.n_ctrl, b["band"], b["fact"], b["U"], b["S"], self.Z,
                self.Ainv, self.work, self.pre]
        if self.factor_block:
            wp.launch_tiled(self.LK["k_factor_block"], dim=[b.n_cells], inputs=args,
                            block_dim=L.BLOCK_LANES, device=b.device)
        else:
            self._launch(self.LK["k_factor"], b.n_cells, args)

    def _direction(self, host_test: bool = True) -> None:
        b = self.b
        common = [b["band"], b["fact"], b["U"], b["S"], self.Z, self.Ainv, self.pre, self.work]
        tail = [b["g"], b["x"], b["xold"], b["d"], self.info, self.conv, self.rigid_scale,
                self.xtol, self.rtol, self.eps]
        if self.lbfgs:
            self._launch(self.LK["k_lbfgs_dir"], b.n_cells, [self.mask, b.n_dof, b.n_ctrl,
                         b.numerics.lbfgs_history] + common + [self.hs, self.hy, self.hrho,
                         self.hcount, self.halpha] + tail)
            # The quasi-Newton correction is an error estimate only as good as its Hessian:
            # a cell that looks converged is checked by a Newton direction at its iterate,
            # which also refreshes H₀ (and restarts the history) where the check fails.
            wp.copy(self.verify, self.conv)
            if not host_test or int(self.verify.numpy().sum()):   # masked: no-ops if none
                self.hessian(self.verify)
                self.factor(self.verify)
                self._newton_dir([self.verify, b.n_dof, b.n_ctrl] + common + tail)
                self._launch(self.LK["k_lbfgs_reset"], b.n_cells, [self.verify, b.n_dof, b["x"],
                             self.xprev, b["g"], self.gprev, self.hcount])
        else:
            self.hessian(self.mask)
            self.factor(self.mask)
            self._newton_dir([self.mask, b.n_dof, b.n_ctrl] + common + tail)

    def _newton_dir(self, args) -> None:
        b = self.b
        if self.factor_block:
            wp.launch_tiled(self.LK["k_newton_dir_block"], dim=[b.n_cells], inputs=args,
                            block_dim=L.BLOCK_LANES, device=b.device)
        else:
            self._launch(self.LK["k_newton_dir"], b.n_cells, args)

    # -- steps without a host read (check_mode "segment") ----------------------------------
    def can_defer(self) -> bool:
        """Whether the next segment runs as :meth:`step_deferred` (graph loop, no frozen
        cell, check mode "segment", and not backing off); call once per segment.

        Backing off: a deferred segment in which some cell fails is run again, step by step,
        so where failures are frequent (float32 in contact, a large batch near the wall: one
        failing cell in the batch is enough) deferring doubles the work. After a failed
        segment the next ``backoff`` segments read per step, ``backoff`` doubling on each
        failed deferred segment up to :data:`DEFER_BACKOFF_MAX` and back to 1 when one passes.
        Both ways give the same numbers (tests/test_solver.py)."""
        if not (self.loop == "graph" and self.check == "segment" and not self.failed.any()):
            return False
        if self._defer_skip > 0:
            self._defer_skip -= 1
            return False
        return True

    def begin_segment(self) -> None:
        """Keep the step state (the arrays the sub-step recovery restores) on the device, so
        that a segment with a failed step can be re-run from its start."""
        b = self.b
        if self._snap is None:
            self._snap = {k: wp.empty_like(b[k]) for k in _STEP_ARRAYS}
        for k, a in self._snap.items():
            wp.copy(a, b[k])
        self.seg_worst.zero_()
        self.seg_iters.zero_()

    def step_deferred(self, step: int) -> None:
        """:meth:`step` without its host read: one graph replay and the device-side tally."""
        self._solve_graph(step, self._first_cap(None))
        self._launch(_track_kernel(), self.b.n_cells, [self.status, self.iters,
                                                        self.seg_worst, self.seg_iters])

    def end_segment(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The segment's (worst status, max iterations) per cell — the one host read of the
        segment — or None, with the state put back to the segment's start, where a cell did
        not converge at some step and the recovery has to run (``recover``)."""
        worst = self.seg_worst.numpy()
        if self.recover and np.any(worst != CONVERGED):
            for k, a in self._snap.items():
                wp.copy(self.b[k], a)
            self._defer_skip = self._defer_backoff
            self._defer_backoff = min(2 * self._defer_backoff, DEFER_BACKOFF_MAX)
            return None
        self._defer_backoff = 1
        return worst, self.seg_iters.numpy()

    def step(self, step: int, max_iter: int | None = None) -> None:
        """Solve X^{n+1} = argmin R_Δt(X; Xⁿ) from X = Xⁿ; leaves ``status`` and ``iters``.

        Newton: Hessian and factorization at every iterate. L-BFGS: the Hessian factorized
        at Xⁿ is H₀ of a per-cell two-loop recursion (history ``lbfgs_history``). Cells whose
        step fails are retried with sub-steps (see RECOVERED, FAILED).
        """
        active = None if not self.failed.any() else ~self.failed
        self._solve(step, self._first_cap(max_iter), active)
        if self.recover:
            st = self.status.numpy()
            bad = (st != CONVERGED) & ~self.failed
            if bad.any():
                self._recover(step, bad, max_iter)
        if self.failed.any():
            st = self.status.numpy()
            st[self.failed] = FAILED
            self.status.assign(st)

    def _recover(self, step: int, bad: np.ndarray, max_iter) -> None:
        b = self.b
        snap = {k: b[k].numpy().copy() for k in _STEP_ARRAYS + ("cellp", "S")}
        first_status = self.status.numpy().copy()
        iters = self.iters.numpy().copy()
        xn = snap["xhist"]                         # Xⁿ (under BDF2 xold is X̂)
        remaining, recovered = bad.copy(), np.zeros_like(bad)
        # float32 cells go to the float64 rescue first: their failures are mostly stalls at
        # the gradient's rounding noise, which float32 sub-steps do not cure, and the rescue
        # has its own sub-step levels (measured, docs/status.md "float32 recoveries")
        for level in range(1, 0 if self._rescue_first else b.numerics.substeps + 1):
            m = 2 ** level
            x = b["x"].numpy().copy()
            x[remaining] = xn[remaining]
            b["x"].assign(x)
            cp = snap["cellp"].copy()
            cp[remaining, A.P_DT] /= m
            cp[remaining, A.P_DTW] = cp[remaining, A.P_DT]   # sub-steps are backward Euler
            cp[remaining, A.P_BDF] = 0.0
            b["cellp"].assign(cp)
            S = snap["S"].copy()
            S[remaining, 1] = self._S1[remaining] / m   # ζΔt/π of the plug's rank-one term
            b["S"].assign(S)
            ok = remaining.copy()
            for j in range(m):
                self._solve(step * m + j, max_iter, ok)   # τ = (step·m + j + 1)·Δt/m
                ok &= self.status.numpy() == CONVERGED
                iters[ok] += self.iters.numpy()[ok]
            recovered |= ok
            remaining &= ~ok
            if not remaining.any():
                break
        b["cellp"].assign(snap["cellp"])
        b["S"].assign(snap["S"])
        rescued_x = None
        if remaining.any() and b.dtype == wp.float32 and self.rescue_f64:
            rescued_x, ok64 = self._rescue_in_f64(step, remaining, xn, snap["cellp"], max_iter)
            recovered |= ok64
            remaining &= ~ok64
        keep = ~(recovered | remaining)            # cells that had converged: their numbers
        frozen = remaining                         # failed every level: back to Xⁿ
        x = b["x"].numpy().copy()
        x[keep] = snap["x"][keep]
        x[frozen] = xn[frozen]
        if rescued_x is not None:
            sel = np.isfinite(rescued_x[:, 0]) & recovered
            x[sel] = rescued_x[sel]
        b["x"].assign(x)
        b["xold"].assign(snap["xold"])
        b["xhist"].assign(xn)
        # The sub-steps left every cell's step data (clock, wall, activation, Xⁿ at the
        # points, κ; prepared for all cells, masked or not) at some sub-step: a cell recovered
        # at one level then carried a later level's clock (Δt undivided, τ = (step·m+j+1)·Δt,
        # frames periods ahead) and rates over the last sub-step only. Prepared again for the
        # whole step from Xⁿ and evaluated at X^{n+1}, a recovered step's observables are those
        # of a full step that converged there (tests/test_solver.py).
        self.prepare(step)
        self.evaluate()
        for k in _STEP_ARRAYS:
            if k in ("x", "xold", "xhist"):
                continue
            now = b[k].numpy().copy()
            now[keep] = snap[k][keep]
            b[k].assign(now)
        self.fail_reason[frozen] = first_status[frozen]
        self.fail_step[frozen] = step
        st = first_status
        st[recovered] = RECOVERED
        st[frozen] = FAILED
        self.status.assign(st)
        self.iters.assign(iters.astype(np.int32))
        self.failed |= frozen

    def _rescue_in_f64(self, step, cells_mask, xn, cellp, max_iter):
        """float32 cells whose step failed (at once, :attr:`_rescue_first`; else after every
        float32 sub-step level): the same step from Xⁿ in float64 (a batch of just those cells,
        kept by :meth:`_rescue_solver`, their parameters copied, its own sub-stepping). Returns (x (C, n) with NaN rows where not rescued,
        rescued mask). In float32 the Newton corrections in contact stall at the gradient's
        rounding noise (docs/status.md, stress matrix); float64 resolves the step."""
        b = self.b
        idx = np.flatnonzero(cells_mask)
        rb, rs = self._rescue_solver(tuple(int(i) for i in idx))
        cp = cellp[idx].astype(np.float64)
        cp[:, A.P_DTW] = cp[:, A.P_DT]          # the rescue is a backward-Euler step from Xⁿ
        cp[:, A.P_BDF] = 0.0
        rb["cellp"].assign(cp)
        x0 = xn[idx].astype(np.float64)
        rb.set_state(x0, "x")
        rb.set_state(x0, "xold")
        rs.step(step, max_iter)
        st = rs.status.numpy()
        ok_local = np.isin(st, (CONVERGED, RECOVERED)) & ~rs.failed
        out = np.full((b.n_cells, b.n_dof), np.nan)
        out[idx[ok_local]] = rb.state()[ok_local]
        ok = np.zeros(b.n_cells, dtype=bool)
        ok[idx[ok_local]] = True
        return out, ok

    @property
    def _rescue_first(self) -> bool:
        """Whether this batch's failed steps go to the float64 rescue at once (float32)."""
        return self.b.dtype == wp.float32 and self.rescue_f64 and _F32_RESCUE_FIRST

    def _first_cap(self, max_iter: int | None) -> int | None:
        """The iteration cap of a step's first attempt: ``max_iter``, except for a float32
        Newton batch whose failures go to the float64 rescue (:data:`F32_NEWTON_MAX_ITER`).
        Its converged steps take ≤ 12 iterations on the contact edge; a step that stalls at
        the float32 rounding noise ran to the cap (6 of 23 failures there) and held a whole
        batch's loop, on a GPU every cell's, for the 30 iterations more."""
        if self._rescue_first and not self.lbfgs and self.recover:
            return min(int(max_iter or self.b.numerics.max_iter), F32_NEWTON_MAX_ITER)
        return max_iter

    def _rescue_solver(self, key: tuple):
        """The float64 batch and solver of the cells ``key``, kept for reuse: in contact the
        same few cells need the rescue again and again, and building the batch was ~90 % of a
        rescue's cost (45 of 52 ms on the CPU). A kept one is as new once its cell
        parameters and state are set: every other array is derived in ``prepare`` or is
        fixed by the cells (bit-identical, tests/test_solver.py)."""
        entry = self._rescue_cache.get(key)
        if entry is not None:
            self._rescue_cache.move_to_end(key)
            rb, rs = entry
            rs.failed[:] = False
            rs.fail_reason[:] = 0
            rs.fail_step[:] = -1
            return rb, rs
        import dataclasses
        from .batch import make_batch
        b = self.b
        num64 = dataclasses.replace(b.numerics, precision="f64")
        rb = make_batch([b.cells[i] for i in key], num64, b.device)
        rs = StepSolver(rb)
        rs.loop = "host"
        rs.rescue_f64 = False
        self._rescue_cache[key] = (rb, rs)
        while len(self._rescue_cache) > RESCUE_CACHE:
            self._rescue_cache.popitem(last=False)
        return rb, rs

    def _solve(self, step: int, max_iter: int | None = None, active=None) -> None:
        """One step for the ``active`` cells (all by default)."""
        if self.loop == "graph" and active is None:
            self._solve_graph(step, max_iter)
            return
        if self.loop in ("device", "graph"):
            self._solve_device(step, max_iter, active)
            return
        b, SK = self.b, self.SK
        C, n = b.n_cells, b.n_dof
        masks = self._begin(step, active)
        if self.lbfgs:
            self._launch(SK["k_masks"], C, masks)
            self.hessian(self.mask)
            self.factor(self.mask)
            self._launch(self.LK["k_lbfgs_reset"], C, [self.mask, n, b["x"], self.xprev,
                                                      b["g"], self.gprev, self.hcount])
        for _ in range(max_iter or b.numerics.max_iter):
            self._launch(SK["k_masks"], C, masks)
            if int(self.mask.numpy().sum()) == 0:
                break
            self._direction()
            self._launch(SK["k_apply_conv"], (C, n), [self.conv, b["x"], b["d"], self.iters])
            self._launch(SK["k_masks"], C, masks)
            if int(self.mask.numpy().sum()) == 0:
                break
            for _ls in range(MAX_LINESEARCH):
                self._trial()
                if int(self.pending.numpy().sum()) == 0:
                    break
            if self.lbfgs:
                self._launch(self.LK["k_lbfgs_update"], C, [self.mask, n, b.numerics.lbfgs_history,
                             b["x"], self.xprev, b["g"], self.gprev, self.hs, self.hy,
                             self.hrho, self.hcount])
        st = self.status.numpy()
        st[st == RUNNING] = MAX_ITER
        self.status.assign(st)
        self._penetration()
        self.evaluate()

    def _begin(self, step, active) -> list:
        """The start of a step for both loops: Xⁿ kept and X̂ formed (k_history), the step's
        data, every ``active`` cell (all by default) RUNNING and the others CONVERGED, R and
        its gradient at Xⁿ; returns k_masks's inputs."""
        b = self.b
        self._launch(self.SK["k_history"], (b.n_cells, b.n_dof),
                     [b["x"], b["xhist"], b["xold"], b["cellp"]])
        self.prepare(step)
        if active is None:
            self.status.zero_()
        else:
            self.active.assign(np.asarray(active, dtype=np.int32))
            self._launch(self.SK["k_start"], b.n_cells, [self.active, self.status])
        self.iters.zero_()
        self.conv.zero_()
        self.evaluate()
        return [self.status, self.conv, b["red"], self.mask, self.pending, self.alpha]

    def _trial(self) -> None:
        """One line-search trial x + αd for the pending cells: evaluate, test, take."""
        b, SK = self.b, self.SK
        C, n = b.n_cells, b.n_dof
        self._launch(SK["k_trial"], (C, n), [self.pending, b["x"], b["d"], self.alpha, b["xtrial"]])
        self.evaluate("xtrial", "gtrial", "redtrial", mask=self.pending)
        self._launch(SK["k_ls_test"], C, [self.pending, n, b["red"], b["redtrial"],
                     b["gtrial"], b["d"], self.info, self.alpha, self.accepted,
                     self.status, self.eps_f, self.eps_floor, self.xtol])
        self._launch(SK["k_take"], (C, n), [self.accepted, b["xtrial"], b["gtrial"], b["x"], b["g"]])
        self._launch(SK["k_take_red"], C, [self.accepted, b["redtrial"], b["red"], self.iters])

    def _solve_device(self, step: int, max_iter: int | None = None, active=None) -> None:
        """The same iterations as the host loop of :meth:`_solve`, with every loop test on the
        device: ``wp.capture_while`` over a 1-element condition (any cell still iterating and
        the cap not reached; the line search likewise), so that under CUDA graph capture no
        iteration reads back to the host. Uncaptured — on the CPU, or on CUDA outside a
        capture — capture_while reads the condition each turn, as the host loop does. The
        kernels launched are the host loop's in the same order, and the ones the host loop
        skips by a host test run with all-zero masks (no-ops), so the numbers are the same
        bit for bit (tests/test_solver.py)."""
        self._device_core(step, max_iter, active)

    def _solve_graph(self, step: int, max_iter: int | None = None) -> None:
        """:meth:`_solve_device` as a captured graph (CUDA graph, or Warp's CPU recorder),
        one per (iteration cap, solver) and replayed every step with the step index set on
        the device: the host launches one graph a step and reads back only the status, for
        the sub-step recovery. The first step of each kind runs
        uncaptured (it loads every module, which a capture may not do) and is then captured
        for the next ones."""
        key = (int(max_iter or self.b.numerics.max_iter), self.lbfgs)
        graph = self._graphs.get(key)
        if graph is None:
            self._solve_device(step, max_iter, None)
            with wp.ScopedCapture(device=self.b.device) as cap:
                self._device_core(self._step, max_iter, None)
            self._graphs[key] = cap.graph
            return
        self._step.fill_(int(step))
        wp.capture_launch(graph)

    def _penetration(self) -> None:
        b = self.b
        if b.features.wall:
            self._launch(self.SK["k_penetration"], b.n_cells, [b["x"], b["stepv"], b["cellp"],
                         b["wall"], b.n_ctrl, PENETRATION_DELTAS, PENETRATION_REL, self.status])

    def _device_core(self, step, max_iter, active) -> None:
        b, SK = self.b, self.SK
        C, n = b.n_cells, b.n_dof
        cap = int(max_iter or b.numerics.max_iter)
        masks = self._begin(step, active)
        self._launch(SK["k_masks"], C, masks)
        if self.lbfgs:
            self.hessian(self.mask)
            self.factor(self.mask)
            self._launch(self.LK["k_lbfgs_reset"], C, [self.mask, n, b["x"], self.xprev,
                                                      b["g"], self.gprev, self.hcount])
            self._launch(SK["k_masks"], C, masks)

        def test(mask, flag, count, cond, limit):
            flag.zero_()
            self._launch(SK["k_flag"], C, [mask, flag])
            self._launch(SK["k_loop"], 1, [flag, count, limit, cond])

        def line_search():
            self._trial()
            test(self.pending, self._lsflag, self._lsit, self._lscond, MAX_LINESEARCH)

        def iteration():
            self._direction(host_test=False)
            self._launch(SK["k_apply_conv"], (C, n), [self.conv, b["x"], b["d"], self.iters])
            self._launch(SK["k_masks"], C, masks)
            self._lsit.fill_(-1)            # k_loop counts this first test as turn 0
            test(self.pending, self._lsflag, self._lsit, self._lscond, MAX_LINESEARCH)
            wp.capture_while(self._lscond, line_search)
            if self.lbfgs:
                self._launch(self.LK["k_lbfgs_update"], C, [self.mask, n, b.numerics.lbfgs_history,
                             b["x"], self.xprev, b["g"], self.gprev, self.hs, self.hy,
                             self.hrho, self.hcount])
            self._launch(SK["k_masks"], C, masks)
            test(self.mask, self._flag, self._it, self._cond, cap)

        self._it.fill_(-1)
        test(self.mask, self._flag, self._it, self._cond, cap)
        wp.capture_while(self._cond, iteration)
        self._launch(SK["k_finish"], C, [self.status])
        self._penetration()
        self.evaluate()

    def penetration_exceeded(self) -> np.ndarray:
        """(cells,) bool: a control point beyond the wall by more than the bound (above)."""
        b = self.b
        x = b["x"].numpy().reshape(b.n_cells, b.n_ctrl, 4)
        r0 = b["stepv"].numpy()[:, A.S_RWALL].astype(np.float64)
        taper = self._taper
        r = r0[:, None] + taper[:, None] * x[:, :, 1]
        for c, p in enumerate(self._profiles):       # r(z) = r0 + the profile's offset [D8]
            if p is not None:
                r[c] += p.offset(x[c, :, 1])
        bound = np.maximum(PENETRATION_DELTAS * self._delta, PENETRATION_REL * r0)
        with np.errstate(invalid="ignore"):
            pen = np.max(x[:, :, 0] - r, axis=1)
        return np.isfinite(r0) & (pen > bound)

    # -- inspection (tests, reference comparison) -------------------------------------------
    def value_and_grad(self, x: np.ndarray, xold: np.ndarray, step: int):
        """R_Δt and its projected gradient at ``x`` for the step ``step`` from ``xold``."""
        b = self.b
        b.set_state(xold, "xold")
        self.prepare(step)
        b.set_state(x, "x")
        self.evaluate()
        return b["red"].numpy()[:, A.R_VAL].copy(), b["g"].numpy().astype(np.float64)

    # -- sensitivities (warp_metaboly.adjoint) -----------------------------------------------
    def solve_with_hessian(self, rhs: np.ndarray, factor: bool = True) -> np.ndarray:
        """float64 y with P H P y = P rhs for every cell and right-hand side: ``rhs`` is
        (cells, n_dof) or (m, cells, n_dof), y the same shape. H is the Newton model of R_Δt
        (band + rank-one terms) at the current ``x`` of the step prepared last, with the
        multipliers of its last :meth:`evaluate`. ``factor``: assemble and factorize H first
        (False: reuse the last factorization, for more right-hand sides at the same x). The
        direction solve's refinement sweeps run against the unshifted H, so the
        factorization's diagonal shift does not enter y. ``g`` and ``d`` serve as scratch and
        ``g`` is put back; the step's state and observables are untouched."""
        b = self.b
        if factor:
            self.hessian(self.all)
            self.factor(self.all)
        rhs = np.asarray(rhs, dtype=np.float64)
        many = rhs.reshape((-1,) + rhs.shape[-2:])
        y = np.empty_like(many)
        g_keep = wp.clone(b["g"])
        common = [b["band"], b["fact"], b["U"], b["S"], self.Z, self.Ainv, self.pre, self.work]
        tail = [b["g"], b["x"], b["xold"], b["d"], self.info, self.conv, self.rigid_scale,
                self.xtol, self.rtol, self.eps]
        for k in range(many.shape[0]):
            b.set_state(many[k], "g")
            self._newton_dir([self.all, b.n_dof, b.n_ctrl] + common + tail)
            y[k] = -b["d"].numpy()
        wp.copy(b["g"], g_keep)
        self.conv.zero_()
        return y.reshape(rhs.shape)
