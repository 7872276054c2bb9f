"""NumPy/SciPy float64 reference implementation of the discrete step functional, one cell.

This module evaluates exactly the functional of ``docs/model.md`` (SI Note 5) and is the
independent cross-check of the Warp kernels: it shares nothing with ``kernels/`` but
``warp_metaboly.params``, ``warp_metaboly.geometry`` (knots, quadrature, fitted reference) and
``warp_metaboly.activation`` (v⁰).

Everything is evaluated at the Gauss points from the dense B-spline matrices N, N', N'' of
``Quadrature.dense()``; every density has hand-derived partial derivatives with respect to the
local quantities (ρ, ρ', ρ'', z, z', z'', ψ, ψ', γ), chained to the control points with the
transposed basis matrices. The evaluator is vectorized over a leading batch axis so that the
dense finite-difference Hessian of :meth:`ReferenceModel.solve_step` costs one call.

Tags of the spec: [D1] H = κ₁ + κ₂; [D2] pole ratios evaluated as written; [D4] regularized
motor potential a_ε = τ_stall/(2|v⁰|_ε)(v² − 2vv⁰); [D5] frozen contact weights κ_q and the
plug flow rate Q; [D6] rigid modes and the gauge drag; [D8] contact potential with p = 3.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from . import geometry, motor_rule
from .activation import v0 as activation_v0
from .geometry import GAMMA, N_FIELDS, PSI, RHO, Z
from .params import Cell, Numerics

__all__ = ["ReferenceModel", "motor_potential", "contact_potential",
           "TERMS_ENERGY", "TERMS_STEP"]

TERMS_ENERGY = ("stretch", "bend", "volume", "contact")
TERMS_STEP = TERMS_ENERGY + ("friction", "motor", "fluid", "gauge")
CONTACT_P = 3


def motor_potential(v, v0, tau_stall: float, v_eps: float):
    """[D4] a_ε(v, v⁰) = τ_stall/(2 sqrt(v⁰² + v_ε²)) (v² − 2 v v⁰) and ∂a_ε/∂v.

    A power per unit strip length; the motor force is τ = −∂a/∂v (Eq. 48 as v_ε → 0).
    """
    v = np.asarray(v, dtype=float)
    v0 = np.asarray(v0, dtype=float)
    c = tau_stall / np.sqrt(v0 * v0 + v_eps * v_eps)
    return 0.5 * c * (v * v - 2.0 * v * v0), c * (v - v0)


def contact_potential(rho, r: float, k: float, delta: float):
    """[D8] 𝒱(ρ) = (k/3)((ρ − r)/δ)³ for ρ > r (else 0), with 𝒱' and 𝒱''. r = inf: no wall."""
    rho = np.asarray(rho, dtype=float)
    d = np.maximum(rho - r, 0.0) / delta   # r = inf → −inf → 0, no nan
    return (k / 3.0) * d ** 3, (k / delta) * d * d, (2.0 * k / delta ** 2) * d


def _kappa(cq: np.ndarray) -> np.ndarray:
    """[D5] κ_q of the contact weights c_q (zeros without contact)."""
    total = cq.sum()
    if not total > 0.0:
        return np.zeros_like(cq)
    return (np.cumsum(cq) - 0.5 * cq) / total - 0.5


@dataclass
class _Ctx:
    """What a step evaluation needs besides X: the frozen data of the step."""
    r: float
    step: bool = False
    x_old: np.ndarray | None = None      # (n, 4)
    dt: float = 1.0
    v0: np.ndarray | None = None         # (nq,)
    kappa: np.ndarray | None = None      # (nq,)
    cg: float = 0.0                      # gauge drag of the step on the mean Δz [D6]
    cg_psi: float = 0.0                  # and on the mean Δψ


class ReferenceModel:
    """The discrete functional of docs/model.md for one cell, in float64 NumPy.

    Control arrays have shape (n_ctrl, 4) with columns (ρ, z, ψ, γ) = geometry.(RHO, Z, PSI,
    GAMMA). All gradients are with respect to all control points, unprojected.
    """

    def __init__(self, cell: Cell, numerics: Numerics):
        if cell.taper != 0.0:
            raise ValueError("cell.taper: the reference implements uniform capillaries only; "
                             "tapered walls are in the kernels (checked by finite differences)")
        if cell.wall_profile is not None:
            raise ValueError("cell.wall_profile: the reference implements uniform capillaries "
                             "only; wall profiles are in the kernels (checked by finite "
                             "differences)")
        self.cell = cell
        self.numerics = numerics
        self.quad = geometry.quadrature(numerics.n_el, numerics.n_gauss, numerics.pole_grading,
                                        numerics.motor_panels)
        self.ref = geometry.reference(numerics.n_el, numerics.n_gauss, numerics.pole_grading,
                                      *cell.reference_shape, motor_panels=numerics.motor_panels)
        self.n_ctrl = self.quad.n_ctrl
        self.nq = self.quad.nq
        N0, N1, N2 = self.quad.dense()
        self.N0, self.N1, self.N2 = (np.ascontiguousarray(m) for m in (N0, N1, N2))
        self.N0T, self.N1T, self.N2T = (np.ascontiguousarray(m.T) for m in (N0, N1, N2))
        self.w = np.asarray(self.quad.weight, dtype=float)
        self.rho0 = np.asarray(self.ref.rho0, dtype=float)
        self.a0 = np.asarray(self.ref.a0, dtype=float)
        self.dS0 = np.asarray(self.ref.dS0, dtype=float)
        # the motor on its own rule [D12] (the other terms' weights vanish at its points)
        self.dS0m = np.asarray(self.ref.dS0_motor, dtype=float)
        self.sigma = np.asarray(self.ref.sigma, dtype=float)
        self.V_bar = float(self.ref.volume)
        self._build_reduced()
        self._node_N0 = geometry.basis_matrices(self.quad.knots,
                                                geometry.node_grid(numerics.n_nodes))[0]
        fine = np.linspace(0.0, 1.0, 40 * numerics.n_el + 1)
        self._fine_N0 = geometry.basis_matrices(self.quad.knots, fine)[0]

    # ------------------------------------------------------------------ reduced coordinates
    def _build_reduced(self):
        """x = T y: the free coordinates satisfy the BCs exactly (ρ ends 0, z end pairs tied)."""
        n = self.n_ctrl
        cols = []          # list of lists of flat DOFs 4I+f sharing one free coordinate
        kinds = []         # field of each free coordinate
        for I in range(n):
            for f in range(N_FIELDS):
                if f == RHO and I in (0, n - 1):
                    continue
                if f == Z and I in (0, n - 1):
                    continue            # tied to z_1 / z_{n-2}
                dofs = [N_FIELDS * I + f]
                if f == Z and I == 1:
                    dofs.append(Z)                      # z_0
                if f == Z and I == n - 2:
                    dofs.append(N_FIELDS * (n - 1) + Z)  # z_{n-1}
                cols.append(dofs)
                kinds.append(f)
        m = len(cols)
        T = np.zeros((N_FIELDS * n, m))
        sel = np.empty(m, dtype=int)
        for j, dofs in enumerate(cols):
            T[dofs, j] = 1.0
            sel[j] = dofs[0]
        self.T = T
        self._sel = sel
        self.n_free = m
        kinds = np.array(kinds)
        self._free_field = kinds
        t_z = (kinds == Z).astype(float)      # rigid axial translation in y
        t_psi = (kinds == PSI).astype(float)  # rigid rotation in y
        self._rigid = [(t_z, Z), (t_psi, PSI)]
        # coordinates replaced by the rigid modes in the Newton system: a middle z and ψ
        iz = np.flatnonzero(kinds == Z)
        ip = np.flatnonzero(kinds == PSI)
        self._pivots = np.array([iz[len(iz) // 2], ip[len(ip) // 2]])

    def to_reduced(self, x) -> np.ndarray:
        """Free coordinates of a state (the state is projected onto the BCs first)."""
        return geometry.project(x).reshape(-1)[self._sel].copy()

    def from_reduced(self, y) -> np.ndarray:
        y = np.asarray(y, dtype=float)
        return (y @ self.T.T).reshape(y.shape[:-1] + (self.n_ctrl, N_FIELDS))

    # ------------------------------------------------------------------ helpers
    def _r(self, r_wall) -> float:
        return float(self.cell.capillary_radius if r_wall is None else r_wall)

    def _eval_fields(self, X, Nm):
        """(B, n, 4) controls → (B, nq, 4) field values with one GEMM."""
        B = X.shape[0]
        Xf = X.transpose(1, 0, 2).reshape(self.n_ctrl, B * N_FIELDS)
        return (Nm @ Xf).reshape(Nm.shape[0], B, N_FIELDS).transpose(1, 0, 2)

    def _assemble(self, G0, G1, G2):
        """Local derivative arrays (B, nq, 4) → control-point gradient (B, n, 4)."""
        B = G0.shape[0]
        out = np.zeros((self.n_ctrl, B * N_FIELDS))
        for G, NT in ((G0, self.N0T), (G1, self.N1T), (G2, self.N2T)):
            if G is not None:
                out += NT @ G.transpose(1, 0, 2).reshape(self.nq, B * N_FIELDS)
        return out.reshape(self.n_ctrl, B, N_FIELDS).transpose(1, 0, 2)

    def _ctx(self, r_wall, x_old=None, t_new=None, dt=None, ramp=1.0, kappa=None) -> _Ctx:
        r = self._r(r_wall)
        if x_old is None:
            return _Ctx(r=r)
        x_old = np.asarray(x_old, dtype=float).reshape(self.n_ctrl, N_FIELDS)
        dt = float(dt)
        if not dt > 0.0:
            raise ValueError(f"dt = {dt!r}: must be > 0")
        c = self.cell
        v0 = np.asarray(activation_v0(self.sigma, float(t_new), c.activation,
                                      strip_width=c.strip_width, v_max=c.v_max,
                                      weights=self.ref.volume_weight, rest_shear=c.rest_shear,
                                      ramp=ramp, envelope_p=c.rest_shear_envelope), dtype=float)
        cq = self._contact_weights(x_old, r_wall)
        if kappa is None:
            kappa = _kappa(cq)
        kappa = np.asarray(kappa, dtype=float).reshape(self.nq)
        # [D6] the gauge drags of the step: tiny on a rigid mode something else holds (Xⁿ
        # touches the wall, and µ̄ > 0 for both modes or ζ > 0 for the translation),
        # c_g,free otherwise
        touching = cq.sum() > 0.0
        friction = touching and self.cell.mu_bar > 0.0
        plug = touching and self.cell.has_wall and self.cell.zeta > 0.0
        tiny, free = self.cell.gauge_drag, self.cell.gauge_drag_free
        return _Ctx(r=r, step=True, x_old=x_old, dt=dt, v0=v0, kappa=kappa,
                    cg=tiny if (friction or plug) else free, cg_psi=tiny if friction else free)

    # ------------------------------------------------------------------ the evaluator
    def _evaluate(self, X, ctx: _Ctx, grad: bool = True, per_term: bool = False):
        """Values (and gradients) of every term for a batch X of shape (B, n, 4).

        Returns (values, grad_total, grads_by_term, extras): values[name] is (B,), grad_total
        (B, n, 4) or None, grads_by_term[name] (B, n, 4) (only with per_term), extras holds Q,
        V, A_eff, friction_force, hydraulic_force as (B,) arrays (step only for the last three).
        """
        c = self.cell
        X = np.asarray(X, dtype=float)
        B = X.shape[0]
        F0 = self._eval_fields(X, self.N0)
        F1 = self._eval_fields(X, self.N1)
        F2 = self._eval_fields(X, self.N2)
        rho, drho, ddrho = F0[..., RHO], F1[..., RHO], F2[..., RHO]
        dz, ddz = F1[..., Z], F2[..., Z]
        dpsi = F1[..., PSI]
        gam = F0[..., GAMMA]
        rho0, a0, dS0, w = self.rho0, self.a0, self.dS0, self.w

        vals: dict[str, np.ndarray] = {}
        loc: dict[str, list] = {}      # term → [G0, G1, G2] local derivative arrays (or None)
        extras: dict[str, np.ndarray] = {}

        def new_local(name, orders=(0, 1, 2)):
            arrs = [np.zeros((B, self.nq, N_FIELDS)) if o in orders else None for o in (0, 1, 2)]
            loc[name] = arrs
            return arrs

        # --- stretching (Eqs. 46-47)
        inv_a02 = 1.0 / (a0 * a0)
        rr = rho * rho
        C11 = (drho * drho + dz * dz + rr * dpsi * dpsi) * inv_a02
        C12 = rr * dpsi / (rho0 * a0)
        C22 = (rho / rho0) ** 2
        A = C11 - 1.0
        Bs = C12 - gam
        Cc = C22 - 1.0 - gam * gam
        Y = c.Y
        vals["stretch"] = 0.5 * Y * ((A * A + 2.0 * Bs * Bs + Cc * Cc) * dS0).sum(-1)
        if grad:
            G0, G1, _ = new_local("stretch", (0, 1))
            G0[..., RHO] = Y * (A * 2.0 * rho * dpsi * dpsi * inv_a02
                                + 2.0 * Bs * 2.0 * rho * dpsi / (rho0 * a0)
                                + Cc * 2.0 * rho / (rho0 * rho0)) * dS0
            G0[..., GAMMA] = -Y * (2.0 * Bs + 2.0 * gam * Cc) * dS0
            G1[..., RHO] = Y * A * 2.0 * drho * inv_a02 * dS0
            G1[..., Z] = Y * A * 2.0 * dz * inv_a02 * dS0
            G1[..., PSI] = Y * (A * 2.0 * rr * dpsi * inv_a02
                                + 2.0 * Bs * rr / (rho0 * a0)) * dS0

        # --- bending [D1] H = κ1 + κ2, [D2] ratios as written
        s2 = drho * drho + dz * dz
        s = np.sqrt(s2)
        s3 = s2 * s
        num = drho * ddz - dz * ddrho
        k1 = num / s3
        k2 = dz / (rho * s)
        H = k1 + k2
        vals["bend"] = 0.5 * c.D * (H * H * dS0).sum(-1)
        if grad:
            G0, G1, G2 = new_local("bend")
            f = c.D * H * dS0
            G0[..., RHO] = f * (-k2 / rho)
            G1[..., RHO] = f * (ddz / s3 - (3.0 * k1 + k2) * drho / s2)
            G1[..., Z] = f * (-ddrho / s3 - (3.0 * k1 + k2) * dz / s2 + 1.0 / (rho * s))
            G2[..., RHO] = f * (-dz / s3)
            G2[..., Z] = f * (drho / s3)

        # --- volume
        V = (np.pi * rr * dz * w).sum(-1)
        extras["V"] = V
        dV = V - self.V_bar
        vals["volume"] = 0.5 * c.K * dV * dV
        if grad:
            G0, G1, _ = new_local("volume", (0, 1))
            kv = (c.K * dV)[:, None]
            G0[..., RHO] = kv * 2.0 * np.pi * rho * dz * w
            G1[..., Z] = kv * np.pi * rr * w

        # --- contact [D8]
        Vc, Vc1, Vc2 = contact_potential(rho, ctx.r, c.k_contact, c.delta)
        vals["contact"] = (Vc * dS0).sum(-1)
        if grad:
            G0, _, _ = new_local("contact", (0,))
            G0[..., RHO] = Vc1 * dS0

        if ctx.step:
            dt = ctx.dt
            DX = X - ctx.x_old[None]
            D0 = self._eval_fields(DX, self.N0)
            d_rho, d_z, d_psi, d_gam = (D0[..., f] for f in range(N_FIELDS))

            # --- wall friction, 𝒱' at the new ρ
            mcoef = c.mu_bar * Vc1 / (2.0 * dt)
            br = d_z * d_z + (rho * d_psi) ** 2
            vals["friction"] = (mcoef * br * dS0).sum(-1)
            extras["friction_force"] = (c.mu_bar * Vc1 * d_z / dt * dS0).sum(-1)
            extras["friction_torque"] = (c.mu_bar * Vc1 * rr * d_psi / dt * dS0).sum(-1)
            if grad:
                G0, _, _ = new_local("friction", (0,))
                G0[..., RHO] = (c.mu_bar * Vc2 / (2.0 * dt) * br
                                + mcoef * 2.0 * rho * d_psi * d_psi) * dS0
                G0[..., Z] = 2.0 * mcoef * d_z * dS0
                G0[..., PSI] = 2.0 * mcoef * rr * d_psi * dS0

            # --- motor [D4]
            sw = c.strip_width
            if self.quad.motor_panels:
                # [D12] the weights 1/|v⁰|_ε and v⁰/|v⁰|_ε of the motor's nodes in closed form
                ns, om, ka = self.quad.n_surface, np.zeros(self.nq), np.zeros(self.nq)
                om[ns:], ka[ns:] = motor_rule.node_weights(ctx.v0[ns:], c.v_eps,
                                                           self.quad.motor_panels)
                vals["motor"] = (c.tau_stall * (0.5 * sw * d_gam * d_gam / dt * om
                                                - d_gam * ka) * self.dS0m).sum(-1)
                if grad:
                    G0, _, _ = new_local("motor", (0,))
                    G0[..., GAMMA] = c.tau_stall * (sw * d_gam / dt * om - ka) * self.dS0m
            else:
                a_m, da_m = motor_potential(sw * d_gam / dt, ctx.v0[None], c.tau_stall,
                                            c.v_eps)
                vals["motor"] = (dt / sw * a_m * self.dS0m).sum(-1)
                if grad:
                    G0, _, _ = new_local("motor", (0,))
                    G0[..., GAMMA] = da_m * self.dS0m

            # --- fluid [D5]
            kap = ctx.kappa[None]
            cq = kap * 2.0 * np.pi * w / dt
            jflux = d_rho * dz - drho * d_z
            Q = (cq * rho * jflux).sum(-1)
            A_eff = -(kap * 2.0 * rho * drho * w).sum(-1)
            extras["Q"] = Q
            extras["A_eff"] = A_eff
            extras["hydraulic_force"] = c.zeta * A_eff * Q
            vals["fluid"] = dt * c.zeta / (2.0 * np.pi) * Q * Q
            if grad:
                G0, G1, _ = new_local("fluid", (0, 1))
                fq = (dt * c.zeta / np.pi * Q)[:, None] * cq
                G0[..., RHO] = fq * (jflux + rho * dz)
                G0[..., Z] = fq * (-rho * drho)
                G1[..., RHO] = fq * (-rho * d_z)
                G1[..., Z] = fq * (rho * d_rho)

            # --- gauge [D6], on the control-point means
            mz = DX[..., Z].mean(-1)
            mpsi = DX[..., PSI].mean(-1)
            cg, cgp = ctx.cg, ctx.cg_psi
            vals["gauge"] = (cg * mz * mz + cgp * mpsi * mpsi) / (2.0 * dt)
            extras["gauge_force"] = cg * mz / dt
            extras["gauge_torque"] = cgp * mpsi / dt

        g_total = None
        g_terms = None
        if grad:
            names = list(loc)
            if per_term:
                g_terms = {nm: self._assemble(*loc[nm]) for nm in names}
            S = [None, None, None]
            for nm in names:
                for o in range(3):
                    if loc[nm][o] is not None:
                        S[o] = loc[nm][o].copy() if S[o] is None else S[o] + loc[nm][o]
            g_total = self._assemble(*S)
            if ctx.step:
                gg = np.zeros((B, self.n_ctrl, N_FIELDS))
                gg[..., Z] = (cg / dt * mz / self.n_ctrl)[:, None]
                gg[..., PSI] = (cgp / dt * mpsi / self.n_ctrl)[:, None]
                g_total += gg
                if per_term:
                    g_terms["gauge"] = gg
        return vals, g_total, g_terms, extras

    def _single(self, x):
        x = np.asarray(x, dtype=float)
        if x.shape != (self.n_ctrl, N_FIELDS):
            raise ValueError(f"state has shape {x.shape}, expected {(self.n_ctrl, N_FIELDS)}")
        return x[None]

    # ------------------------------------------------------------------ public API
    def initial_state(self) -> np.ndarray:
        """X⁰: Γ's compatible image under γ₀·e(σ) (``batch.rest_state_controls``) [D10]."""
        from .batch import rest_state_controls
        return rest_state_controls(self.quad, self.ref, self.cell)

    def energy_terms(self, x, r_wall=None) -> dict:
        vals, *_ = self._evaluate(self._single(x), self._ctx(r_wall), grad=False)
        return {k: float(vals[k][0]) for k in TERMS_ENERGY}

    def energy(self, x, r_wall=None) -> float:
        """E(X) = stretch + bend + volume + contact."""
        t = self.energy_terms(x, r_wall)
        return float(sum(t[k] for k in TERMS_ENERGY))

    def energy_gradient(self, x, r_wall=None) -> np.ndarray:
        _, g, _, _ = self._evaluate(self._single(x), self._ctx(r_wall), grad=True)
        return g[0]

    def _contact_weights(self, x_old, r_wall=None) -> np.ndarray:
        """c_q = 𝒱'(ρⁿ_q) dS₀_q of the previous state [D5]."""
        x_old = np.asarray(x_old, dtype=float)
        rho_n = self.N0 @ x_old[:, RHO]
        _, Vc1, _ = contact_potential(rho_n, self._r(r_wall), self.cell.k_contact,
                                      self.cell.delta)
        return Vc1 * self.dS0

    def contact_kappa(self, x_old, r_wall=None) -> np.ndarray:
        """[D5] κ_q = (Σ_{q'<q} c_q' + c_q/2)/Σ c − 1/2, c_q = 𝒱'(ρⁿ_q) dS₀_q: the weight of
        the symmetric flux ½(Q_anterior − Q_posterior); zeros without contact."""
        return _kappa(self._contact_weights(x_old, r_wall))

    def step_terms(self, x, x_old, t_new, dt, r_wall=None, ramp=1.0, kappa=None) -> dict:
        ctx = self._ctx(r_wall, x_old, t_new, dt, ramp, kappa)
        vals, _, _, ex = self._evaluate(self._single(x), ctx, grad=False)
        out = {k: float(vals[k][0]) for k in TERMS_STEP}
        out["total"] = float(sum(out[k] for k in TERMS_STEP))
        out["Q"] = float(ex["Q"][0])
        out["volume_value"] = float(ex["V"][0])
        out["friction_force"] = float(ex["friction_force"][0])
        out["hydraulic_force"] = float(ex["hydraulic_force"][0])
        out["A_eff"] = float(ex["A_eff"][0])
        return out

    def step_functional(self, x, x_old, t_new, dt, r_wall=None, ramp=1.0, kappa=None) -> float:
        """R_Δt(X) = E(X) + Σ dS₀ (e_fric + e_motor) + W_fluid + W_gauge (Eq. 49)."""
        return self.step_terms(x, x_old, t_new, dt, r_wall, ramp, kappa)["total"]

    def step_gradient(self, x, x_old, t_new, dt, r_wall=None, ramp=1.0, kappa=None) -> np.ndarray:
        """∂R_Δt/∂X for all control points, (n_ctrl, 4), unprojected."""
        ctx = self._ctx(r_wall, x_old, t_new, dt, ramp, kappa)
        _, g, _, _ = self._evaluate(self._single(x), ctx, grad=True)
        return g[0]

    def step_term_gradients(self, x, x_old, t_new, dt, r_wall=None, ramp=1.0,
                            kappa=None) -> dict:
        """Gradient of every term of R_Δt separately: {name: (n_ctrl, 4)}."""
        ctx = self._ctx(r_wall, x_old, t_new, dt, ramp, kappa)
        _, _, gt, _ = self._evaluate(self._single(x), ctx, grad=True, per_term=True)
        return {k: gt[k][0] for k in TERMS_STEP}

    def energy_term_gradients(self, x, r_wall=None) -> dict:
        _, _, gt, _ = self._evaluate(self._single(x), self._ctx(r_wall), grad=True,
                                     per_term=True)
        return {k: gt[k][0] for k in TERMS_ENERGY}

    # ------------------------------------------------------------------ solver
    def _reduced_grad(self, Yb, ctx):
        """R, ∂R/∂y, a force scale and the exact rigid-mode forces for a batch (B, m) of y.

        The components of ∂R/∂y along the two rigid modes t_z, t_ψ (all z, resp. all ψ,
        controls moved by the same ε) are replaced by their closed forms
        F = F_fric + F_hyd + F_gauge and M = M_fric + M_gauge [D6]: E and W_motor are exactly
        invariant along them, so the rounding of the large elastic forces (which cancel in
        exact arithmetic) does not limit the accuracy of the rigid motion of the step.
        """
        X = self.from_reduced(Yb)
        vals, g, gt, ex = self._evaluate(X, ctx, grad=True, per_term=True)
        R = sum(vals[k] for k in vals)
        B = g.shape[0]
        gy_raw = g.reshape(B, -1) @ self.T
        scale = np.zeros(B)
        for k in gt:
            scale = np.maximum(scale, np.abs(gt[k].reshape(B, -1) @ self.T).max(-1))
        rigid = np.stack([ex["friction_force"] + ex["hydraulic_force"] + ex["gauge_force"],
                          ex["friction_torque"] + ex["gauge_torque"]], axis=-1)   # (B, 2)
        gy = gy_raw.copy()
        for j, (t, _) in enumerate(self._rigid):
            gy += np.outer(rigid[:, j] - gy_raw @ t, t) / (t @ t)
        return R, gy, gy_raw, scale, rigid

    def _newton_system(self, y, g_raw, rigid, ctx, h=1e-5):
        """Hessian and gradient in the coordinates ỹ, y = S ỹ, where S is the identity with
        one z and one ψ column replaced by the rigid modes t_z, t_ψ.

        The rest of the Hessian is the central difference of the analytic gradient; the rows
        and columns of the rigid modes are tᵀH = ∇(tᵀ∇R) = ∇F (E, W_motor invariant along t),
        differentiated from the closed-form rigid forces, so that the soft modes (held only by
        wall friction, or by the gauge drag alone for an unconfined cell) are resolved
        however small their curvature is. Returns S, H̃, g̃.
        """
        m = self.n_free
        E = np.eye(m) * h
        Yb = np.concatenate([y[None] + E, y[None] - E])
        _, _, G, _, F = self._reduced_grad(Yb, ctx)
        Hm = (G[:m] - G[m:]) / (2.0 * h)
        Hm = 0.5 * (Hm + Hm.T)
        Rrow = ((F[:m] - F[m:]) / (2.0 * h)).T          # (2, m): ∂F/∂y_j, ∂M/∂y_j
        S = np.eye(m)
        piv = self._pivots
        for j, (t, _) in enumerate(self._rigid):
            S[:, piv[j]] = t
        Ht = S.T @ Hm @ S
        gt_ = S.T @ g_raw
        for j in range(2):
            row = Rrow[j] @ S
            Ht[piv[j], :] = row
            Ht[:, piv[j]] = row
            gt_[piv[j]] = rigid[j]
        # the 2×2 rigid block, symmetrized
        blk = Ht[np.ix_(piv, piv)]
        Ht[np.ix_(piv, piv)] = 0.5 * (blk + blk.T)
        return S, Ht, gt_

    def solve_step(self, x_old, t_new, dt, r_wall=None, ramp=1.0, gtol=1e-10, max_iter=100,
                   xtol=None):
        """X^{n+1} = argmin R_Δt(X; Xⁿ, t^{n+1}) subject to the BCs (Eq. 49).

        Damped Newton in the free coordinates y (x = T y satisfies the BCs exactly), started
        from x_old, with a dense Hessian from central differences of the analytic gradient
        and the two rigid modes treated exactly (see ``_newton_system``), Jacobi-scaled
        Cholesky with a Levenberg shift when not positive definite, and an Armijo
        backtracking line search tolerant to the rounding noise of R. Stops when the relative
        reduced gradient ‖∂R/∂y‖∞ / max_term ‖∂R_term/∂y‖∞ is ≤ gtol and the last (full)
        Newton correction of every control point is ≤ xtol (default ``numerics.xtol``).
        The contact weights κ are frozen from x_old [D5].
        Returns the (n_ctrl, 4) state and info: iterations, grad_norm (relative), grad_abs,
        force_scale, last_step, status ('converged', 'max_iter', 'line_search_failed'), R.
        """
        xtol = self.numerics.xtol if xtol is None else float(xtol)
        ctx = self._ctx(r_wall, x_old, t_new, dt, ramp, None)
        y = self.to_reduced(x_old)
        eps = np.finfo(float).eps
        R, g, g_raw, scale, rigid = (a[0] for a in self._reduced_grad(y[None], ctx))
        status = "max_iter"
        it = 0
        step_inf = np.inf
        gnorm = np.abs(g).max()
        shifts = 0
        for it in range(1, max_iter + 1):
            S, Ht, gt_ = self._newton_system(y, g_raw, rigid, ctx)
            d = np.sqrt(np.maximum(np.abs(np.diag(Ht)), 1e-300))
            Hs = Ht / d[:, None] / d[None, :]
            mu = 0.0
            while True:
                try:
                    L = scipy.linalg.cho_factor(Hs + mu * np.eye(self.n_free), lower=True)
                    break
                except np.linalg.LinAlgError:
                    mu = 1e-10 if mu == 0.0 else mu * 10.0
                    if mu > 1e10:
                        raise RuntimeError("Newton: Hessian could not be shifted to PD")
            shifts += mu > 0.0
            p = S @ (-scipy.linalg.cho_solve(L, gt_ / d) / d)
            slope = g @ p
            alpha = 1.0
            noise = 1e3 * eps * max(abs(R), 1.0)
            accepted = False
            for _ in range(40):
                yt = y + alpha * p
                trial = [a[0] for a in self._reduced_grad(yt[None], ctx)]
                Rt = trial[0]
                if np.isfinite(Rt) and Rt <= R + 1e-4 * alpha * min(slope, 0.0) + noise:
                    accepted = True
                    break
                alpha *= 0.5
            if not accepted:
                status = "line_search_failed"
                break
            step_inf = np.abs(alpha * p).max()
            y = yt
            R, g, g_raw, scale, rigid = trial
            gnorm = np.abs(g).max()
            if alpha == 1.0 and mu == 0.0 and step_inf <= xtol and gnorm <= gtol * scale:
                status = "converged"
                break
        x = self.from_reduced(y)
        info = {"iterations": it, "grad_norm": float(gnorm / scale) if scale > 0 else 0.0,
                "grad_abs": float(gnorm), "force_scale": float(scale),
                "last_step": float(step_inf), "status": status, "R": float(R),
                "levenberg_shifts": int(shifts)}
        return x, info

    # ------------------------------------------------------------------ observables
    def observables(self, x, x_old, dt, t_new, r_wall=None, kappa=None) -> dict:
        """Per-output observables of docs/model.md for the step x_old → x."""
        x = np.asarray(x, dtype=float)
        r = self._r(r_wall)
        ctx = self._ctx(r_wall, x_old, t_new, dt, 1.0, kappa)
        vals, _, _, ex = self._evaluate(x[None], ctx, grad=False)
        rho = self.N0 @ x[:, RHO]
        z = self.N0 @ x[:, Z]
        drho = self.N1 @ x[:, RHO]
        dz = self.N1 @ x[:, Z]
        w = self.w
        V = float(ex["V"][0])
        in_contact = rho > r
        return {
            "centroid_z": float((np.pi * rho * rho * z * dz * w).sum() / V),
            "volume": V,
            "area": float((2.0 * np.pi * rho * np.sqrt(drho * drho + dz * dz) * w).sum()),
            "max_radius": float((self._node_N0 @ x[:, RHO]).max()),
            "max_radius_fine": float(max((self._fine_N0 @ x[:, RHO]).max(), rho.max())),
            "contact_length": float((dz * w)[in_contact].sum()),
            "flow_rate": float(ex["Q"][0]),
            "friction_force": float(ex["friction_force"][0]),
            "hydraulic_force": float(ex["hydraulic_force"][0]),
            "energy": float(sum(vals[k][0] for k in TERMS_ENERGY)),
        }
