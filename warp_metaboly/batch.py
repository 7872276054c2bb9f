"""Many cells → structure-of-arrays Warp arrays, and the feature set that picks the kernels.

A batch shares one resolution (knot vector, quadrature) and one precision; every physical
parameter, the wall, the activation and the time step are per cell. A cell's numbers do not
depend on the other cells of its batch: every kernel reads and writes only its own rows.
"""
from __future__ import annotations

import dataclasses

import math
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from . import geometry
from .params import Cell, Numerics
from .envopts import env_choice
from .warpinit import init_warp
from .kernels import assemble as A
from .kernels.assemble import Features

SQUEEZE_CLEARANCE = 1.02   # [D9] the squeeze starts 2 % outside the reference radius


def cell_minor(device) -> bool:
    """Whether per-cell work arrays put the cell index fastest in memory (see
    :func:`per_cell_zeros`): on CUDA by default, never on the CPU, where one thread walks one
    cell's row and wants it contiguous. ``WARP_METABOLY_LAYOUT=cell|row`` overrides it (for
    measuring the two side by side; results are bit-identical, only addresses move)."""
    forced = env_choice("WARP_METABOLY_LAYOUT")
    if forced:
        return forced == "cell"
    return wp.get_device(device).is_cuda


def per_cell_zeros(shape: tuple, dtype, device) -> wp.array:
    """A zero array indexed [cell, …] for kernels that run one thread per cell over the whole
    row (factorization, triangular solves, L-BFGS history). With :func:`cell_minor` the
    storage is [… , cell] and the returned view transposes it back, so the kernels are
    unchanged but the 32 threads of a warp read 32 neighbouring words (one or two cache
    lines) instead of 32 rows kilobytes apart."""
    if not cell_minor(device) or len(shape) < 2:
        return wp.zeros(shape, dtype=dtype, device=device)
    store = wp.zeros(tuple(shape[1:]) + (shape[0],), dtype=dtype, device=device)
    k = len(shape)
    return store.transpose((k - 1,) + tuple(range(k - 1)))   # the view keeps ``store`` alive


def features_for(cells: list[Cell]) -> Features:
    """The smallest feature set that serves every cell of the batch."""
    wall = any(c.has_wall for c in cells)
    return Features(
        wall=wall,
        friction=wall and any(c.has_wall and c.mu_bar > 0 for c in cells),
        plug=wall and any(c.has_wall and c.zeta > 0 for c in cells),
        activity=any(c.activation.kind != "none" and c.activation.shear > 0 for c in cells),
        profile=any(c.wall_profile is not None for c in cells),
    )


def dtype_of(precision: str):
    return wp.float64 if precision == "f64" else wp.float32


def np_dtype_of(precision: str):
    return np.float64 if precision == "f64" else np.float32


def cell_time_step(cell: Cell, numerics: Numerics) -> float:
    return cell.activation.period / numerics.steps_per_cycle


def prep_steps(numerics: Numerics) -> int:
    """[D9] Steps of preparation (squeeze, then ramp) before t = 0."""
    return int(round((numerics.squeeze_cycles + numerics.ramp_cycles) * numerics.steps_per_cycle))


def run_steps(numerics: Numerics) -> int:
    return int(round(numerics.cycles * numerics.steps_per_cycle))


def rest_shear_controls(quad: geometry.Quadrature, ref: geometry.Reference, cell: Cell) -> np.ndarray:
    """[D10] γ controls of the resting shear γ₀·e(σ): least squares at the quadrature points
    (γ₀ exactly, by partition of unity, for the uniform p = 0)."""
    from .activation import rest_shear_profile
    if cell.rest_shear_envelope == 0.0:
        return np.full(quad.n_ctrl, cell.rest_shear)
    N = quad.dense()[0]
    target = rest_shear_profile(ref.sigma, cell.rest_shear, cell.rest_shear_envelope)
    return np.linalg.lstsq(N, target, rcond=None)[0]


def rest_state_controls(quad: geometry.Quadrature, ref: geometry.Reference, cell: Cell) -> np.ndarray:
    """[D10] X⁰, the start of the rest-shape relaxation, as (n_ctrl, 4) controls.

    Γ mapped to its compatible sheared image, the shape with C = C̄(γ) wherever it exists:
    ρ = ρ₀√(1+γ²), ρψ′ = γa₀ρ₀/ρ, z′ = √(max(0, a₀²/(1+γ²) − ρ′²)), fitted by least squares
    (BCs built in) on 40·n_el+1 samples; γ from ``rest_shear_controls``. For the uniform
    γ₀ (p = 0) the image does not exist at the poles (z′ clipped to 0 there), which the
    relaxation then creeps out. Why not Γ itself, (ρ₀, z₀, 0, γ₀), as X⁰: that
    start stores E ≈ 1e6 nN·µm everywhere (radius √(1+γ₀²) too small, no twist), its first
    Newton step ends at max_iter and where it lands depends on rounding — a relative
    perturbation of 1e-8 of X⁰ moved V̄ from 2626.6 to 3422 µm³ (a cell from which no
    step converges), and n_el = 24 landed at 2556 µm³ (the work-precision outlier). From
    the image every step converges in ≈ 4 iterations, V̄ = 2628.3–2628.5 µm³ for n_el 12–40
    and a perturbation moves it in proportion (``tests/test_rest_state.py``).
    """
    x = np.array(ref.ctrl, dtype=float, copy=True)
    x[:, geometry.GAMMA] = rest_shear_controls(quad, ref, cell)
    if cell.rest_shear == 0.0:
        return x
    us = np.linspace(0.0, 1.0, 40 * quad.n_el + 1)
    B0, B1, _ = geometry.basis_matrices(quad.knots, us)
    rho0 = B0 @ ref.ctrl[:, geometry.RHO]
    a0 = np.hypot(B1 @ ref.ctrl[:, geometry.RHO], B1 @ ref.ctrl[:, geometry.Z])
    gam = B0 @ x[:, geometry.GAMMA]
    f = np.sqrt(1.0 + gam * gam)
    rho = rho0 * f
    drho = np.gradient(rho, us, edge_order=2)
    dz = np.sqrt(np.maximum(a0 * a0 / (f * f) - drho * drho, 0.0))
    du = np.diff(us)
    z = np.concatenate([[0.0], np.cumsum(0.5 * (dz[1:] + dz[:-1]) * du)])
    z -= 0.5 * z[-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        dpsi = np.where(rho > 0, gam * a0 * rho0 / (rho * rho), 0.0)
    dpsi[0], dpsi[-1] = dpsi[1], dpsi[-2]
    psi = np.concatenate([[0.0], np.cumsum(0.5 * (dpsi[1:] + dpsi[:-1]) * du)])
    psi -= psi.mean()
    fit = geometry.fit_meridian(quad, us, rho, z)
    x[:, geometry.RHO] = fit[:, geometry.RHO]
    x[:, geometry.Z] = fit[:, geometry.Z]
    x[:, geometry.PSI] = np.linalg.lstsq(B0, psi, rcond=None)[0]
    return x


def cell_parameter_row(cell: Cell, numerics: Numerics, ref: geometry.Reference) -> np.ndarray:
    row = np.zeros(A.NP)
    act = cell.activation
    dt = cell_time_step(cell, numerics)
    r = cell.capillary_radius
    rmax0 = float(np.max(ref.ctrl[:, geometry.RHO]))
    row[A.P_Y], row[A.P_D], row[A.P_K] = cell.Y, cell.D, cell.K
    row[A.P_KC], row[A.P_DELTA] = cell.k_contact, cell.delta
    row[A.P_MU] = cell.mu_bar if cell.has_wall else 0.0
    row[A.P_ZETA] = cell.zeta if cell.has_wall else 0.0
    row[A.P_TAU], row[A.P_W], row[A.P_VEPS] = cell.tau_stall, cell.strip_width, cell.v_eps
    row[A.P_CG], row[A.P_DT], row[A.P_R] = cell.gauge_drag, dt, r
    row[A.P_DTW], row[A.P_BDF] = dt, 0.0      # backward Euler; BDF2 from its second step on
    row[A.P_VBAR] = ref.volume
    active = act.kind != "none"
    row[A.P_SHEAR] = act.shear if active else 0.0
    row[A.P_VMAX], row[A.P_G0] = cell.v_max, cell.rest_shear
    row[A.P_COMP] = 1.0 if (active and act.compensate) else 0.0
    row[A.P_PERIOD], row[A.P_WIDTH], row[A.P_WAVE] = act.period, act.width, act.wavelength
    row[A.P_DIR], row[A.P_PHASE] = float(act.direction), act.phase
    row[A.P_RSTART] = max(r, SQUEEZE_CLEARANCE * rmax0) if math.isfinite(r) else r
    row[A.P_TSQ] = numerics.squeeze_cycles * act.period
    row[A.P_TRAMP] = numerics.ramp_cycles * act.period
    row[A.P_CGFREE] = cell.gauge_drag_free
    row[A.P_TAPER] = cell.taper if cell.confinement is not None else 0.0
    row[A.P_WN] = cell.wall_profile.n if cell.wall_profile is not None else 0
    row[A.P_KIND] = {"euglena": 1.0, "peranema": 2.0, "distigma": 3.0,
                     "table": 4.0}.get(act.kind, 0.0)
    if act.kind == "table":
        from .activation import load_pattern
        row[A.P_TABNT] = load_pattern(act.table).shape[0]
    row[A.P_ENV] = cell.rest_shear_envelope
    return row


@dataclass
class Batch:
    """Device arrays of one batch; ``x``/``xold`` hold the state as (cells, 4·n_ctrl):
    ``x`` the iterate, ``xold`` the state the step's increments are taken from (Xⁿ for
    backward Euler, the BDF2 extrapolation X̂ otherwise), ``xhist`` Xⁿ itself."""
    cells: list[Cell]
    numerics: Numerics
    device: str
    features: Features
    quad: geometry.Quadrature
    refs: list[geometry.Reference]
    arrays: dict = field(default_factory=dict)

    @property
    def n_cells(self) -> int:
        return len(self.cells)

    @property
    def n_ctrl(self) -> int:
        return self.quad.n_ctrl

    @property
    def n_dof(self) -> int:
        return geometry.N_FIELDS * self.quad.n_ctrl

    @property
    def nq(self) -> int:
        return self.quad.nq

    @property
    def dtype(self):
        return dtype_of(self.numerics.precision)

    @property
    def np_dtype(self):
        return np_dtype_of(self.numerics.precision)

    def __getitem__(self, name):
        return self.arrays[name]

    def initial_state(self) -> np.ndarray:
        """X⁰: each cell's start of the rest-shape relaxation [D10] (``rest_state_controls``),
        computed once per distinct (reference shape, rest shear, envelope)."""
        rep = _representatives([_host_key(c.rest_shear, c.rest_shear_envelope, r)
                                for c, r in zip(self.cells, self.refs)])
        first = {i: rest_state_controls(self.quad, self.refs[i], self.cells[i])
                 for i in sorted(set(rep))}
        x = np.stack([first[i] for i in rep])
        return x.reshape(len(self.cells), -1).astype(self.np_dtype)

    def set_state(self, x: np.ndarray, name: str = "x") -> None:
        self.arrays[name].assign(np.ascontiguousarray(x, dtype=self.np_dtype))

    def state(self, name: str = "x") -> np.ndarray:
        return self.arrays[name].numpy().astype(np.float64)


def _host_key(*parts):
    """A dict key for per-cell host work that depends only on ``parts``; references
    (``geometry.reference`` is cached, so equal arguments give the same object) count by
    identity. None when a part is unhashable (then the work is done per cell)."""
    key = tuple(("ref", id(p)) if isinstance(p, geometry.Reference) else p for p in parts)
    try:
        hash(key)
    except TypeError:
        return None
    return key


def _representatives(keys) -> list[int]:
    """For each position, the first position with an equal key (itself for the first of
    its kind and for a None key): per-cell host work is then done at ``set(result)`` only,
    in cell order, so an error names the first cell that has it."""
    first: dict = {}
    return [i if k is None else first.setdefault(k, i) for i, k in enumerate(keys)]


def pattern_table(cells: list[Cell], refs) -> np.ndarray:
    """[D7] (C, nq, n_t) user patterns (kind "table") sampled in σ at each cell's quadrature
    points (mirrored for direction = −1), so the kernels interpolate only in t; zeros (and
    n_t = 1) for the other kinds."""
    from .activation import load_pattern, table_in_sigma
    rows = []
    for c, r in zip(cells, refs):
        if c.activation.kind == "table":
            s = r.sigma if c.activation.direction > 0 else 1.0 - r.sigma
            rows.append(table_in_sigma(load_pattern(c.activation.table), s).T)   # (nq, n_t)
        else:
            rows.append(np.zeros((len(r.sigma), 1)))
    nt = max(x.shape[1] for x in rows)
    out = np.zeros((len(cells), rows[0].shape[0], nt))
    for i, x in enumerate(rows):
        out[i, :, :x.shape[1]] = x
    return out


def wall_table(cells: list[Cell]) -> np.ndarray:
    """[D8] (C, n_max, 3) float64 wall profiles for the kernels: row i of cell c is (z_i,
    r_i − r(0), m_i) — the samples, their offsets from the radius at z = 0 (the squeeze
    moves r(0), D9) and the PCHIP node slopes (``interp.pchip_slopes``); zeros for cells
    without a profile (their ``CellParams.wall_n`` is 0). n_max ≥ 1, so the array is never empty."""
    n = max([c.wall_profile.n for c in cells if c.wall_profile is not None] + [1])
    out = np.zeros((len(cells), n, 3))
    for i, c in enumerate(cells):
        p = c.wall_profile
        if p is not None:
            out[i, :p.n, 0] = np.asarray(p.z, float)
            out[i, :p.n, 1] = p.offsets()
            out[i, :p.n, 2] = p.slopes
    return out


def make_batch(cells: list[Cell], numerics: Numerics, device: str | None = None,
               features: Features | None = None) -> Batch:
    """Validate the cells and lay out their arrays on ``device`` (default: Warp's default)."""
    if not cells:
        raise ValueError("a batch needs at least one cell")
    # equal cells validate alike: each distinct one once, the first of them named
    for i, r in enumerate(_representatives([_host_key(c) for c in cells])):
        if r == i:
            cells[i].validate(f"cell[{i}]")
    numerics.validate()
    init_warp(quiet=False)          # the driver warning filtered; the caller's log level kept
    device = str(wp.get_device(device))
    features = features or features_for(cells)
    motor_panels = numerics.motor_panels
    features = dataclasses.replace(features, motor_split=motor_panels > 0)
    quad = geometry.quadrature(numerics.n_el, numerics.n_gauss, numerics.pole_grading,
                               motor_panels)
    refs = [geometry.reference(numerics.n_el, numerics.n_gauss, numerics.pole_grading,
                               *c.reference_shape, motor_panels=motor_panels) for c in cells]
    from .activation import check_compensable
    # a sweep's cells mostly share one pattern and rest shape: check each distinct one once
    # (per cell, ≈ 75 ms each before the check was vectorized, 1e4 cells spent ≈ 12 min of
    # host time before their first step)
    rep = _representatives([_host_key(c.activation, c.rest_shear, c.rest_shear_envelope, r)
                            for c, r in zip(cells, refs)])
    for i, (c, r) in enumerate(zip(cells, refs)):
        if rep[i] == i:
            check_compensable(c.activation, r.sigma, r.volume_weight, c.rest_shear,
                              prefix=f"cell[{i}].activation", envelope_p=c.rest_shear_envelope)
    b = Batch(cells, numerics, device, features, quad, refs)
    C, nq, n = len(cells), quad.nq, b.n_dof
    dt, npdt = b.dtype, b.np_dtype
    K = A.build(dt, features)
    vecR, vec4, vec9 = K["vecR"], K["vec4"], K["vec9"]
    arr = b.arrays

    def put(name, value, dtype):
        arr[name] = wp.array(value, dtype=dtype, device=device)

    def zeros(name, shape, dtype):
        arr[name] = wp.zeros(shape, dtype=dtype, device=device)

    put("cellp", np.stack([cell_parameter_row(c, numerics, r) for c, r in zip(cells, refs)]).astype(npdt), dt)
    refq = np.stack([np.stack([r.rho0, r.a0, r.dS0, quad.weight, r.sigma, r.volume_weight,
                               r.dS0_motor], axis=1) for r in refs])
    put("refq", refq.astype(npdt), vecR)
    put("tab", pattern_table(cells, refs), wp.float64)
    put("wall", wall_table(cells), wp.float64)
    put("first", quad.first.astype(np.int32), wp.int32)
    put("Nb", quad.N.astype(npdt), dt)
    for name in ("x", "xold", "xhist", "xtrial", "g", "gtrial", "d"):
        zeros(name, (C, n), dt)
    zeros("stepv", (C, A.NS), dt)
    for name in ("red", "redtrial"):
        zeros(name, (C, A.NR), wp.float64)
    # the surface's points carry the per-point work; the motor's nodes [D12] only their v⁰
    # and, after the surface's, one energy and γ-partial slot per span
    ns, slots = quad.n_surface, quad.n_slots
    zeros("oldq", (C, ns), vec4)
    zeros("v0q", (C, nq), dt)
    for name, m in (("kappa", ns), ("e_loc", slots), ("e_vol", ns), ("e_flow", ns)):
        zeros(name, (C, m), dt)
    for name, m in (("d_loc", slots), ("d_vol", ns), ("d_flow", ns)):
        zeros(name, (C, m), vec9)
    zeros("hxi", (C, ns, A.NH), wp.float64)
    # [D12] the motor's moments per span (prepared each step); a placeholder without its rule
    zeros("motm", (C, numerics.n_el if features.motor_split else 1), A.vecM)
    for name, shape in (("band", (C, n, A.NBAND)), ("fact", (C, n, A.NBAND)), ("U", (C, 4, n))):
        arr[name] = per_cell_zeros(shape, wp.float64, device)
    zeros("S", (C, 4), wp.float64)
    zeros("gradV", (C, n), wp.float64)
    zeros("gradQ", (C, n), wp.float64)
    b.set_state(b.initial_state(), "x")
    b.set_state(b.initial_state(), "xold")
    b.set_state(b.initial_state(), "xhist")
    return b
