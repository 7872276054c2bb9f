"""The JAX baseline of ``bench throughput``: the same step functional (Eq. 49) in jax.numpy,
differentiated by JAX, vmapped over cells and minimized by JAX's L-BFGS — what a user with
JAX would write. Optional (the ``bench`` extra); float64.

The functional is the reference's (``reference.ReferenceModel``) term by term: stretching
against C̄(γ), bending, volume penalty, contact (p = 3), friction with 𝒱' at the new ρ,
the motor potential, the plug and the gauge, in the reference's free coordinates (x = T·y,
the boundary conditions built in). Per-step data (v⁰ at the quadrature points, the frozen
contact weights κ, the gauge drag) come from the reference's ``_ctx`` for the same step.
JAX's L-BFGS has no preconditioner and no treatment of the rigid modes (docs/solver.md: plain
L-BFGS leaves the per-step rigid translation unresolved on this functional), so the bench reports how close it gets to the kernels'
converged step, not only how fast.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .params import Cell, Numerics

__all__ = ["available", "JaxStep"]


def available() -> bool:
    try:
        import jax  # noqa: F401
        return True
    except ImportError:
        return False


class JaxStep:
    """Vmapped step functional and L-BFGS solve for cells of one resolution."""

    def __init__(self, cells: Sequence[Cell], numerics: Numerics):
        import jax
        jax.config.update("jax_enable_x64", True)
        import jax.numpy as jnp
        from .reference import ReferenceModel
        if numerics.motor_panels:
            raise ValueError("numerics.motor_panels: the JAX baseline evaluates every term on "
                             "one rule; allowed: 0")
        self.cells = list(cells)
        self.refs = [ReferenceModel(c, numerics) for c in self.cells]
        r0 = self.refs[0]
        self.T = jnp.asarray(r0.T)
        self.N = [jnp.asarray(m) for m in (r0.N0, r0.N1, r0.N2)]
        self.n_ctrl = r0.n_ctrl
        st = lambda f: jnp.asarray(np.stack([f(r) for r in self.refs]))  # noqa: E731
        self.geo = {"rho0": st(lambda r: r.rho0), "a0": st(lambda r: r.a0),
                    "dS0": st(lambda r: r.dS0), "w": st(lambda r: r.w)}
        keys = ("Y", "D", "K", "k_contact", "delta", "mu_bar", "zeta", "tau_stall",
                "strip_width", "v_eps")
        self.par = {k: jnp.asarray([float(getattr(c, k)) for c in self.cells]) for k in keys}
        self._solve = None

    # -- the functional of one cell ----------------------------------------------------------
    def _R(self, y, xold, v0, kappa, r, dt, cg, vbar, geo, par):
        import jax.numpy as jnp
        X = (self.T @ y).reshape(self.n_ctrl, 4)
        F0, F1, F2 = (N @ X for N in self.N)
        rho, drho, ddrho = F0[:, 0], F1[:, 0], F2[:, 0]
        dz, ddz = F1[:, 1], F2[:, 1]
        dpsi, gam = F1[:, 2], F0[:, 3]
        rho0, a0, dS0, w = geo["rho0"], geo["a0"], geo["dS0"], geo["w"]
        rr = rho * rho
        A = (drho * drho + dz * dz + rr * dpsi * dpsi) / (a0 * a0) - 1.0
        Bs = rr * dpsi / (rho0 * a0) - gam
        Cc = (rho / rho0) ** 2 - 1.0 - gam * gam
        E = 0.5 * par["Y"] * jnp.sum((A * A + 2.0 * Bs * Bs + Cc * Cc) * dS0)
        s2 = drho * drho + dz * dz
        s = jnp.sqrt(s2)
        H = (drho * ddz - dz * ddrho) / (s2 * s) + dz / (rho * s)
        E += 0.5 * par["D"] * jnp.sum(H * H * dS0)
        V = jnp.sum(jnp.pi * rr * dz * w)
        E += 0.5 * par["K"] * (V - vbar) ** 2
        d = jnp.maximum(rho - r, 0.0) / par["delta"]
        E += jnp.sum(par["k_contact"] / 3.0 * d ** 3 * dS0)
        Vc1 = par["k_contact"] / par["delta"] * d * d
        DX = X - xold
        D0 = self.N[0] @ DX
        d_rho, d_z, d_psi, d_gam = D0[:, 0], D0[:, 1], D0[:, 2], D0[:, 3]
        E += jnp.sum(par["mu_bar"] * Vc1 / (2.0 * dt) * (d_z * d_z + (rho * d_psi) ** 2) * dS0)
        v = par["strip_width"] * d_gam / dt
        cm = par["tau_stall"] / jnp.sqrt(v0 * v0 + par["v_eps"] ** 2)
        E += jnp.sum(dt / par["strip_width"] * 0.5 * cm * (v * v - 2.0 * v * v0) * dS0)
        cq = kappa * 2.0 * jnp.pi * w / dt
        Q = jnp.sum(cq * rho * (d_rho * dz - drho * d_z))
        E += dt * par["zeta"] / (2.0 * jnp.pi) * Q * Q
        mz, mp = jnp.mean(DX[:, 1]), jnp.mean(DX[:, 2])
        return E + (cg[0] * mz * mz + cg[1] * mp * mp) / (2.0 * dt)   # cg: (z, ψ) drags [D6]

    def step_data(self, x_old: np.ndarray, t_new, r_wall, ramp, dt, vbar):
        """Per-cell arrays of the step from the reference's context."""
        rows = []
        for c, ref in enumerate(self.refs):
            ref.V_bar = float(vbar[c])
            ctx = ref._ctx(float(r_wall[c]), x_old[c].reshape(-1, 4), float(t_new[c]),
                           float(dt[c]), float(ramp[c]))
            rows.append((ctx.v0, ctx.kappa, ctx.r, ctx.dt, np.array([ctx.cg, ctx.cg_psi])))
        return rows

    def functional(self, y, data, xold, vbar):
        """R at reduced states y (cells, n_free): for the tests."""
        import jax
        import jax.numpy as jnp
        v0, kap, r, dt, cg = (jnp.asarray(np.array([row[i] for row in data])) for i in range(5))
        f = jax.vmap(self._R)
        return f(jnp.asarray(y), jnp.asarray(xold), v0, kap, r, dt, cg, jnp.asarray(vbar),
                 self.geo, self.par)

    def solve(self, x_old: np.ndarray, data, vbar, gtol: float = 1e-8, maxiter: int = 500):
        """X^{n+1} by JAX's L-BFGS from Xⁿ for every cell (vmapped); (cells, n_ctrl, 4)."""
        import jax
        import jax.numpy as jnp
        from jax.scipy.optimize import minimize
        if self._solve is None:
            def one(y0, xold, v0, kap, r, dt, cg, vb, geo, par):
                fun = lambda y: self._R(y, xold, v0, kap, r, dt, cg, vb, geo, par)  # noqa: E731
                return minimize(fun, y0, method="l-bfgs-experimental-do-not-rely-on-this",
                                options={"maxiter": maxiter, "gtol": gtol}).x
            self._solve = jax.jit(jax.vmap(one))
        y0 = np.stack([ref.to_reduced(x_old[c].reshape(-1, 4)) for c, ref in enumerate(self.refs)])
        v0, kap, r, dt, cg = (jnp.asarray(np.array([row[i] for row in data])) for i in range(5))
        xold = jnp.asarray(x_old.reshape(len(self.refs), -1, 4))
        y = self._solve(jnp.asarray(y0), xold, v0, kap, r, dt, cg, jnp.asarray(vbar),
                        self.geo, self.par)
        y = np.asarray(jax.block_until_ready(y))
        return np.stack([ref.from_reduced(y[c]) for c, ref in enumerate(self.refs)])
