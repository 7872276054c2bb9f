"""The time loop: preparation [D9], backward-Euler steps, observables at output times, store.

``simulate`` is the one entry point used by the CLI, the demo and sweeps. With the graph
loop and check mode "segment" (the CUDA default, ``solver.check_mode``) the host reads back
only at output times; otherwise the status once per step (the host loop: once per Newton
iteration too).
"""
from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import warp as wp

from . import __version__, accuracy, error_estimate, geometry
from .activation import pattern_digests
from .batch import SQUEEZE_CLEARANCE, Batch, make_batch, prep_steps, run_steps
from .budget_terms import BudgetAccumulator, write_budget
from .errors import ResumeError
from .integrity import (RUN_END_ARRAYS, RUN_PREP_ARRAYS, StoreIntegrityError, damage_message,
                        require_intact, verify_store)
from .kernels import assemble as A
from .params import Cell, Numerics, to_dict
from .solver import StepSolver, STATUS_NAMES, CONVERGED
from .store_layout import ERROR_SUMMARIES
from .store import (CELL_COORDS, FRAME_VARIABLES, StoreWriter, cell_coords, check_replaceable,
                    json_safe, open_store, refuse_resume_overwrite, store_lock, writable)
from .warpinit import device_lock

#: [D10] the rest-shape relaxation takes steps of T / REST_STEPS_PER_CYCLE, whatever the run's Δt
REST_STEPS_PER_CYCLE = 100
#: [D10] … and that many of them
REST_STEPS = 20
#: [D10] the step index they are taken at (long before the ramp: activation off) and their cap
REST_STEP = -10**6
REST_MAX_ITER = 400

OBS_NAMES = ("energy", "volume", "area", "centroid_z", "contact_length", "flow_rate",
             "friction_force", "hydraulic_force")


@dataclass
class Frames:
    """In-memory result: per (cell, time) observables and per (cell, time, node) fields."""
    t: np.ndarray
    obs: dict
    fields: dict
    status: np.ndarray
    iterations: np.ndarray
    u: np.ndarray
    wall_time: float = 0.0
    attrs: dict = field(default_factory=dict)
    budget: dict | None = None      # simulate(budget=True): budget.BUDGET_META per (cell, cycle)
    error: dict | None = None       # error_estimate.summarize: speed, speed_coarse, speed_error_estimate, settled
    numerics: list | None = None    # each cell's Numerics (accuracy.choose under speed_rtol)

    def __getitem__(self, name):
        if name in self.obs:
            return self.obs[name]
        if name in self.fields:
            return self.fields[name]
        return {"t": self.t, "status": self.status, "iterations": self.iterations}[name]


def prep_protocol(numerics: Numerics) -> dict:
    """[D9] The preparation, as recorded in the store."""
    return {"rest_shape": "the compatible image of Gamma under rest_shear*sin(pi sigma)^rest_shear_envelope, 20 Newton steps of dt = T/100 (whatever the run's dt) with "
                          "K = 0, no wall, no activation; its volume is the target [D10]",
            "squeeze_cycles": numerics.squeeze_cycles, "ramp_cycles": numerics.ramp_cycles,
            "squeeze": "wall radius from max(r, 1.02 max rest radius) to r by smoothstep, "
                       "activation off",
            "ramp": "activation multiplied by smoothstep 0 -> 1",
            "prep_steps": prep_steps(numerics), "clock": "t = 0 at the end of the ramp"}


class Simulation:
    """A batch, its solver and the output sampling, advanced step by step.

    Not for use from several threads on one device at once (its solver captures graphs,
    which take in every launch on the device): :func:`simulate` serializes its runs."""

    def __init__(self, cells: Sequence[Cell], numerics: Numerics, device: str | None = None):
        self.cells = list(cells)
        self.numerics = numerics
        self.batch: Batch = make_batch(self.cells, numerics, device)
        self.solver = StepSolver(self.batch)
        self.n_prep = prep_steps(numerics)
        self.n_run = run_steps(numerics)
        self.n_times = self.n_run // numerics.output_every + 1
        self.u = geometry.node_grid(numerics.n_nodes)
        self._Bn = geometry.basis_matrices(self.batch.quad.knots, self.u)[0]
        b = self.batch
        self._obs = wp.zeros((b.n_cells, 14), dtype=wp.float64, device=b.device)
        self._bdf2_on = False

    def relax_rest_shape(self, n_steps: int = REST_STEPS,
                         step: Callable[[], None] | None = None) -> int:
        """[D10] Preparation stage 0: the resting cell.

        From X⁰ (Γ with the resting shear γ₀·e(σ), ``batch.rest_state_controls``): ``n_steps`` steps of
        Δt_rest = T / :data:`REST_STEPS_PER_CYCLE` (fixed, whatever the run's Δt) with the
        volume free (K = 0), no wall and no activation (the motors locked up to their creep),
        always by Newton whatever the run's solver; the volume reached is the target V̄ and
        the squeeze then starts 2 % outside the max radius reached. Each step converges;
        together they are a fixed stretch of creep (a uniform γ₀ is not embeddable at the
        poles, the motors there creep, and with the volume free there is no static limit), a
        deterministic protocol recorded in the store. K = 0 goes into the Newton model's
        rank-one volume term too (``S[:, 0]``): with the cell's K there, the model did not match
        the functional, no step converged and V̄ depended on K.
        ``step`` (float64 only) takes each step instead of ``solver.step(REST_STEP, 400)``,
        for a caller that follows the steps (``adjoint``: their sensitivities); afterwards
        ``rest_node`` is the node of each cell's max radius. Returns ``n_steps``.
        """
        b, s = self.batch, self.solver
        if self.numerics.precision == "f32":
            if step is not None:
                raise ValueError("relax_rest_shape: a step callback needs a float64 batch")
            return self._relax_in_f64(n_steps)
        cp0 = b["cellp"].numpy().copy()
        cp = cp0.copy()
        cp[:, A.P_K] = 0.0
        cp[:, A.P_R] = np.inf
        # a fixed Δt (T / REST_STEPS_PER_CYCLE), not the run's: the rest cell is then one
        # cell whatever steps_per_cycle a run uses (measured: 20 steps of T/20 drive γ at the
        # poles to -0.4 and leave a state Newton cannot step from at n_el = 12)
        dt_rest = np.array([c.activation.period / REST_STEPS_PER_CYCLE for c in self.cells])
        scale = dt_rest / cp0[:, A.P_DT]
        cp[:, A.P_DT] = dt_rest
        cp[:, A.P_DTW] = dt_rest                 # the rest protocol is backward Euler
        cp[:, A.P_BDF] = 0.0
        S0 = b["S"].numpy().copy()
        S = S0.copy()
        S[:, 0] = 0.0                            # the volume's rank-one K∇V∇Vᵀ: K = 0 here too
        S[:, 1] *= scale                         # ζΔt/π of the plug's rank-one term
        b["S"].assign(S)
        b["cellp"].assign(cp)
        # a protocol of unconverged steps by design: no L-BFGS, no sub-step recovery
        (lbfgs, recover), s.lbfgs, s.recover = (s.lbfgs, s.recover), False, False
        try:
            for _ in range(n_steps):
                if step is None:
                    s.step(REST_STEP, max_iter=REST_MAX_ITER)
                else:
                    step()
        finally:
            s.lbfgs, s.recover = lbfgs, recover
            b["S"].assign(S0)
        cp0[:, A.P_VBAR] = b["red"].numpy()[:, A.R_VOL]
        self.rest_node, rmax = geometry.max_radius(self._Bn, b.state())
        r = cp0[:, A.P_R]
        cp0[:, A.P_RSTART] = np.where(np.isfinite(r), np.maximum(r, SQUEEZE_CLEARANCE * rmax), r)
        b["cellp"].assign(cp0)
        self.rest_volume = cp0[:, A.P_VBAR].copy()
        self.rest_radius = rmax
        self.relax_steps = n_steps
        return n_steps

    def _relax_in_f64(self, n_steps: int) -> int:
        """[D10] The rest shape of a float32 batch is relaxed in float64 (the same protocol)
        and cast: the rest cell is one cell whatever the run's precision (measured: a float32
        relaxation with 10·D leaves a state from which no step converges, in either
        precision)."""
        twin = Simulation(self.cells, dataclasses.replace(self.numerics, precision="f64"),
                          self.batch.device)
        twin.relax_rest_shape(n_steps)
        b = self.batch
        cp = b["cellp"].numpy().copy()
        cp64 = twin.batch["cellp"].numpy()
        cp[:, A.P_VBAR] = cp64[:, A.P_VBAR]
        cp[:, A.P_RSTART] = cp64[:, A.P_RSTART]
        b["cellp"].assign(cp)
        b.set_state(twin.batch.state())
        b.set_state(twin.batch.state(), "xold")
        self.rest_volume = twin.rest_volume.copy()
        self.rest_radius = twin.rest_radius
        self.relax_steps = n_steps
        return n_steps

    @property
    def n_dof(self) -> int:
        return self.batch.n_dof

    def state(self, name: str = "x") -> np.ndarray:
        """(cells, n_dof) solver state (what a store keeps per frame to resume from);
        ``name="xhist"``: the state one step before it (BDF2's Xⁿ⁻¹ at the next step)."""
        return self.batch.state(name)

    def prep_outputs(self) -> tuple[np.ndarray, np.ndarray]:
        """The preparation's outputs per cell: the target volume V̄ and the squeeze's start
        radius (NaN: no wall)."""
        cp = self.batch["cellp"].numpy()
        r = cp[:, A.P_R]
        return (cp[:, A.P_VBAR].astype(np.float64),
                np.where(np.isfinite(r), cp[:, A.P_RSTART], np.nan).astype(np.float64))

    def observe(self) -> dict:
        """Observables of the current state (and of the step that produced it)."""
        b = self.batch
        self.solver.observe(self._obs)
        o = self._obs.numpy()
        x = b.state().reshape(b.n_cells, b.n_ctrl, geometry.N_FIELDS)
        fields = {name: np.einsum("nk,ck->cn", self._Bn, x[:, :, f])
                  for f, name in enumerate(("rho", "z", "psi", "gamma"))}
        out = {name: o[:, i] for i, name in enumerate(
            ("energy", "volume", "area", "centroid_z", "contact_length", "flow_rate",
             "friction_force", "hydraulic_force"))}
        out["max_radius"] = fields["rho"].max(axis=1)
        out["t"] = b["stepv"].numpy()[:, 0].astype(np.float64)
        return out, fields

    def initial_observation(self):
        """Frame of the initial state (no step taken: Δ = 0)."""
        b = self.batch
        wp.copy(b["xold"], b["x"])
        self.solver.prepare(-1)
        self.solver.evaluate()
        return self.observe()

    def restore(self, frame: int, state: np.ndarray, rest_volume: np.ndarray,
                squeeze_radius: np.ndarray, history: np.ndarray | None = None) -> None:
        """Continue from stored frame ``frame``: its solver state and the preparation's
        outputs (V̄ and the squeeze's start radius) — the run then repeats nothing.
        ``history``: the state one step before the frame (BDF2 needs it)."""
        b = self.batch
        if self.numerics.two_step:
            if history is None:
                raise ValueError("restore: a BDF2 run resumes from a frame's state and the "
                                 "state one step before it (history)")
            b.set_state(history, "xhist")
        cp = b["cellp"].numpy().copy()
        cp[:, A.P_VBAR] = rest_volume
        r = cp[:, A.P_R]
        cp[:, A.P_RSTART] = np.where(np.isfinite(r), squeeze_radius, r)
        b["cellp"].assign(cp)
        b.set_state(state)
        self.rest_volume = np.asarray(rest_volume, dtype=float)
        self.start_frame = frame

    def run(self, on_frame: Callable[[int, dict, dict, np.ndarray, np.ndarray], None],
            on_progress: Callable[[int, int], None] | None = None,
            on_prepared: Callable[["Simulation"], None] | None = None,
            on_step: Callable[[int, np.ndarray], None] | None = None,
            stop: Callable[[int], bool] | None = None) -> int:
        """Advance through preparation and the run; call ``on_frame`` at each output time
        (after :meth:`restore`, from the frame after the restored one). ``stop(j)``, asked
        after frame j (and, after a restore, of the restored frame), ends the run there.
        Returns the last frame's index."""
        start = getattr(self, "start_frame", None)
        if start is not None and stop is not None and stop(start):
            return start
        for j, obs, fields, status, iters in self.frames(on_progress, on_prepared, on_step):
            on_frame(j, obs, fields, status, iters)
            if stop is not None and stop(j):
                return j
        return self.n_times - 1

    @property
    def total_steps(self) -> int:
        return self.n_prep + self.n_run

    def frames(self, on_progress: Callable[[int, int], None] | None = None,
               on_prepared: Callable[["Simulation"], None] | None = None,
               on_step: Callable[[int, np.ndarray], None] | None = None):
        """The frames of :meth:`run` as a generator of (j, obs, fields, worst status,
        iterations): each ``next`` advances the batch to its next output time, so several
        batches can be stepped frame by frame side by side (:class:`Simulations`)."""
        total = self.total_steps
        C = self.batch.n_cells
        start = getattr(self, "start_frame", None)
        if start is None:
            self.relax_rest_shape()
            if on_prepared is not None:
                on_prepared(self)
            first = 0
        else:
            first = self.n_prep + start * self.numerics.output_every
        worst = np.zeros(C, dtype=np.int32)
        iters = np.zeros(C, dtype=np.int32)
        if self.n_prep == 0 and start is None:
            obs, fields = self.initial_observation()
            yield 0, obs, fields, np.full(C, CONVERGED, dtype=np.int32), iters.copy()
        oe = self.numerics.output_every
        bdf2 = self.numerics.two_step
        k = first
        while k < total:
            # [D11] BDF2 needs Xⁿ⁻¹ a full step back: the run's first step is backward Euler,
            # taken alone, and BDF2 is on from the second (or from a restored frame) to the end
            if bdf2 and k >= 1 and not self._bdf2_on:
                self.solver.set_bdf2(True)
                self._bdf2_on = True
            # a segment ends at the next output time (or, in the preparation, after oe steps
            # or at its end): its steps run without a host read where the solver allows it,
            # and again with one per step if any cell needs the recovery (solver.check_mode)
            end = (min(self.n_prep, k + oe) if k < self.n_prep
                   else min(total, self.n_prep + ((k - self.n_prep) // oe + 1) * oe))
            if bdf2 and k == 0:
                end = 1
            tally = None
            if on_step is None and end - k > 1 and self.solver.can_defer():
                self.solver.begin_segment()
                for j in range(k, end):
                    self.solver.step_deferred(j)
                tally = self.solver.end_segment()
            if tally is not None:
                np.maximum(worst, tally[0], out=worst)
                np.maximum(iters, tally[1], out=iters)
                if on_progress is not None:
                    for j in range(k + 1, end):
                        on_progress(j, total)
            else:
                for j in range(k, end):
                    xold = self.batch.state() if on_step is not None else None
                    self.solver.step(j)
                    if on_step is not None:
                        on_step(j, xold)
                    np.maximum(worst, self.solver.status.numpy(), out=worst)
                    np.maximum(iters, self.solver.iters.numpy(), out=iters)
                    if on_progress is not None and j + 1 < end:
                        on_progress(j + 1, total)
            done = end
            if done >= self.n_prep and (done - self.n_prep) % oe == 0:
                j = (done - self.n_prep) // oe
                if j < self.n_times:
                    obs, fields = self.observe()
                    yield j, obs, fields, worst.copy(), iters.copy()
                worst[:] = 0
                iters[:] = 0
            if on_progress is not None:
                on_progress(done, total)
            k = end


class Simulations:
    """Cells of different numerics (:func:`accuracy.groups`) as one run: a
    :class:`Simulation` per group, stepped side by side frame by frame (every group has the
    same frame times), their frames, states and preparation outputs put back in the cells'
    order. States are padded with NaN to the largest group's n_dof."""

    def __init__(self, cells: Sequence[Cell], groups: Sequence[tuple[Numerics, list[int]]],
                 device: str | None = None):
        self.cells = list(cells)
        self.groups = [(np.asarray(idx), Simulation([self.cells[i] for i in idx], num.resolved(),
                                                    device)) for num, idx in groups]
        times = {sim.n_times for _, sim in self.groups}
        if len(times) != 1:
            raise ValueError(f"groups with different frame counts {sorted(times)}")
        self.n_times = times.pop()
        self.u = self.groups[0][1].u
        self.n_dof = max(sim.n_dof for _, sim in self.groups)

    @property
    def n_cells(self) -> int:
        return len(self.cells)

    def state(self, name: str = "x") -> np.ndarray:
        out = np.full((self.n_cells, self.n_dof), np.nan)
        for idx, sim in self.groups:
            out[idx, :sim.n_dof] = sim.state(name)
        return out

    def prep_outputs(self) -> tuple[np.ndarray, np.ndarray]:
        vol, rad = np.full(self.n_cells, np.nan), np.full(self.n_cells, np.nan)
        for idx, sim in self.groups:
            vol[idx], rad[idx] = sim.prep_outputs()
        return vol, rad

    def restore(self, frame: int, state: np.ndarray, rest_volume: np.ndarray,
                squeeze_radius: np.ndarray, history: np.ndarray | None = None) -> None:
        for idx, sim in self.groups:
            sim.restore(frame, np.asarray(state)[idx, :sim.n_dof], np.asarray(rest_volume)[idx],
                        np.asarray(squeeze_radius)[idx],
                        None if history is None else np.asarray(history)[idx, :sim.n_dof])
        self.start_frame = frame

    def run(self, on_frame, on_progress=None, on_prepared=None, on_step=None,
            stop=None) -> int:
        """:meth:`Simulation.run` over every group (``on_step`` is not supported)."""
        if on_step is not None:
            raise ValueError("Simulations.run: on_step follows one batch's steps; run the "
                             "groups one by one for it")
        start = getattr(self, "start_frame", None)
        if start is not None and stop is not None and stop(start):
            return start
        done = [0] * len(self.groups)
        total = sum(sim.total_steps for _, sim in self.groups)

        def progress(g):
            def report(k, _total):
                done[g] = k
                on_progress(sum(done), total)
            return report

        gens = [sim.frames(progress(g) if on_progress is not None else None)
                for g, (_, sim) in enumerate(self.groups)]
        C = self.n_cells
        prepared = start is not None
        for items in zip(*gens):
            if not prepared:
                prepared = True
                if on_prepared is not None:
                    on_prepared(self)
            j = items[0][0]
            obs = {k: np.empty(C, dtype=np.asarray(v).dtype) for k, v in items[0][1].items()}
            fields = {k: np.empty((C,) + np.shape(v)[1:]) for k, v in items[0][2].items()}
            status, iters = np.empty(C, dtype=np.int32), np.empty(C, dtype=np.int32)
            for (idx, _), (jj, o, f, st, it) in zip(self.groups, items):
                if jj != j:
                    raise RuntimeError(f"groups out of step: frame {jj} against {j}")
                for k in obs:
                    obs[k][idx] = o[k]
                for k in fields:
                    fields[k][idx] = f[k]
                status[idx], iters[idx] = st, it
            on_frame(j, obs, fields, status, iters)
            if stop is not None and stop(j):
                return j
        return self.n_times - 1


def make_simulation(cells: Sequence[Cell], grouped: Sequence[tuple[Numerics, list[int]]],
                    device: str | None = None):
    """A :class:`Simulation` of the batch, or :class:`Simulations` where ``grouped``
    (:func:`accuracy.groups`) gives its cells different numerics."""
    if len(grouped) == 1:
        return Simulation(cells, grouped[0][0].resolved(), device)
    return Simulations(cells, grouped, device)


def _per_cell(grouped: Sequence[tuple[Numerics, list[int]]], n_cells: int) -> list[Numerics]:
    """Each cell's numerics from :func:`accuracy.groups`."""
    out = [None] * n_cells
    for num, idx in grouped:
        for i in idx:
            out[i] = num
    return out


def run_attrs(config_raw: dict | None, cells, numerics: Numerics, device: str) -> dict:
    tables = pattern_digests(cells)
    extra = {"pattern_sha256": tables} if tables else {}
    return {**extra, "config": config_raw if config_raw is not None else
            {"numerics": to_dict(numerics), "cell": [to_dict(c) for c in cells]},
            "package_version": __version__, "warp_version": wp.config.version,
            "device": device, "precision": numerics.precision,
            "preparation": prep_protocol(numerics),
            "error_estimate": error_estimate.protocol(numerics),
            **({"accuracy": accuracy.protocol(numerics)} if numerics.speed_rtol else {}),
            "status_codes": {str(k): v for k, v in STATUS_NAMES.items()}}


def simulate(cells: Sequence[Cell], numerics: Numerics, *, names: Sequence[str] | None = None,
             store: str | None = None, device: str | None = None, config_raw: dict | None = None,
             overwrite: bool = False, resume: bool = False, on_progress=None,
             budget: bool = False) -> Frames:
    """Simulate a batch of cells; returns the frames and, with ``store``, writes a zarr store.

    ``Frames.error`` (and the store's ``speed_coarse``, ``speed_error_estimate``, ``settled``)
    is each cell's error bar from an embedded coarser solve run after it
    (:mod:`warp_metaboly.error_estimate`; ``numerics.error_estimate = "none"`` skips it);
    ``numerics.cycles = "auto"`` stops after the first whole cycle at which every cell has
    settled (at most ``numerics.max_cycles``), and the frames and store end there.
    With ``budget`` the per-cycle power budget (:mod:`warp_metaboly.budget`, the terms
    evaluated by the reference at every step: slow, an analysis) goes into ``Frames.budget``
    and the store (``budget_<name>``, dims (cell, cycle)).
    Inputs are validated before anything is computed or written. With ``resume`` an
    unfinished store of the same configuration is completed from its last complete frame
    (each frame keeps the solver state), giving the numbers of an uninterrupted run; a store
    of another configuration or package version is refused and left untouched. A resume
    first verifies every chunk (:func:`warp_metaboly.integrity.verify_store`): it continues
    from the last frame before the first missing or bad one (recomputing the rest, from the
    preparation if frame 0 or its outputs are hit) and rewrites damaged coordinates; what it
    cannot recompute is refused with :class:`~warp_metaboly.integrity.StoreIntegrityError`.
    The store is marked complete only once every chunk verifies. ``overwrite`` replaces only
    a store this package wrote or an empty directory (``store.check_replaceable``);
    ``resume`` and ``overwrite`` together are refused.
    Calls from several threads of one process take turns per device
    (:func:`warp_metaboly.warpinit.device_lock`: Warp's graph capture is per device, not per
    thread); for parallel runs on a CPU use processes (``sweep --workers N``).
    """

    cells = [c.validate(f"cell[{i}]") for i, c in enumerate(cells)]
    numerics = numerics.validate()
    names = list(names) if names is not None else [f"cell{i}" for i in range(len(cells))]
    if len(names) != len(cells):
        raise ValueError(f"names: {len(names)} labels for {len(cells)} cells")
    if budget and resume:
        raise ValueError("budget: the power budget needs every step of the run; it cannot be "
                         "combined with resume")
    if budget and numerics.auto:
        raise ValueError('budget: the power budget needs a fixed number of cycles; it cannot '
                         'be combined with numerics.cycles = "auto"')
    if budget and numerics.speed_rtol:
        raise ValueError("budget: the power budget follows one batch's steps; it cannot be "
                         "combined with numerics.speed_rtol (set n_el and steps_per_cycle)")
    if budget and numerics.time_scheme != "euler":
        raise ValueError(f"budget: the power budget balances backward-Euler steps; it cannot "
                         f"be combined with numerics.time_scheme = {numerics.time_scheme!r} "
                         f"(use \"euler\")")
    refuse_resume_overwrite(resume, overwrite)
    for i, c in enumerate(cells):
        if budget and (c.taper != 0.0 or c.wall_profile is not None):
            raise ValueError(f"budget: cell[{i}] has a non-uniform wall (taper or "
                             f"wall_profile); the power budget is evaluated by the NumPy "
                             f"reference, which implements uniform capillaries only")
    if overwrite and store is not None and os.path.lexists(store):
        check_replaceable(store)          # refused before the lock file or any compute
    # one writer per store (a second one is refused, not mixed in), then one run at a time
    # per device (warpinit.device_lock)
    with store_lock(store) if store is not None else contextlib.nullcontext(), \
            device_lock(device):
        return _simulate(cells, numerics, names, store, device, config_raw, overwrite, resume,
                         on_progress, budget)


def _simulate(cells, numerics, names, store, device, config_raw, overwrite, resume,
              on_progress, budget=False) -> Frames:
    attrs = run_attrs(config_raw, cells, numerics, str(wp.get_device(device)))
    grouped = accuracy.groups(cells, numerics)
    per_cell = _per_cell(grouped, len(cells))
    existing = report = None
    history = numerics.two_step
    if resume and store is not None and os.path.exists(os.path.join(store, "zarr.json")):
        g = open_store(store)
        for key in ("config", "package_version", "precision"):
            if json_safe(attrs[key]) != g.attrs.get(key):
                raise ResumeError(f"store {store!r} was written with a different {key}; "
                                  f"refusing to resume it (nothing was changed)")
        report = _resumable(store)
        existing = g
    sim = make_simulation(cells, grouped, device)
    C, T, Nn = len(cells), sim.n_times, numerics.n_nodes
    frames = Frames(t=np.full((C, T), np.nan),
                    obs={k: np.full((C, T), np.nan) for k in OBS_NAMES + ("max_radius",)},
                    fields={k: np.full((C, T, Nn), np.nan) for k in ("rho", "z", "psi", "gamma")},
                    status=np.full((C, T), -1, dtype=np.int32),
                    iterations=np.full((C, T), -1, dtype=np.int32), u=sim.u, attrs=attrs,
                    numerics=per_cell)
    writer = None
    if existing is not None:
        j = report.resume_frame
        stored = existing["t"].shape[1]     # fewer than T: an "auto" run that settled
        if existing.attrs.get("complete") and report.ok and j == stored - 1:
            _fill_from_store(frames, existing, j)
            _truncate(frames, stored)
            frames.error = _error_bars_from_store(frames, cells, existing)
            return frames
        writer = StoreWriter.reopen(store)
        _rewrite_coords(writer, report, cell_coords(cells, names, per_cell), sim.u)
        if j >= 0 and np.all(np.isfinite(existing["rest_volume"][...])):
            _fill_from_store(frames, existing, j)
            sim.restore(j, existing["state"][:, j, :], existing["rest_volume"][...],
                        existing["squeeze_radius"][...],
                        existing["state_prev"][:, j, :] if history else None)
    elif store is not None:
        writer = StoreWriter(store, n_cells=C, n_times=T, n_nodes=Nn, u_nodes=sim.u,
                             cell_coords=cell_coords(cells, names, per_cell), attrs=attrs,
                             overwrite=overwrite, n_dof=sim.n_dof, history=history)

    accumulator = []

    def on_prepared(s):
        if budget:
            accumulator.append(BudgetAccumulator(s))
        if writer is not None:
            volume, radius = s.prep_outputs()
            writer.write_cell_summary("rest_volume", volume)
            writer.write_cell_summary("squeeze_radius", radius)

    def on_frame(j, obs, fields, status, iters):
        frames.t[:, j] = obs["t"]
        for k in frames.obs:
            frames.obs[k][:, j] = obs[k]
        for k in frames.fields:
            frames.fields[k][:, j] = fields[k]
        frames.status[:, j] = status
        frames.iterations[:, j] = iters
        if writer is not None:
            frame = {k: obs[k] for k in frames.obs}
            frame.update(fields)
            frame["t"] = obs["t"]
            frame["iterations"] = iters
            frame["state"] = sim.state()
            if history:
                frame["state_prev"] = sim.state("xhist")
            frame["status"] = status
            writer.write_frame(j, frame)

    t0 = time.perf_counter()
    try:
        on_step = (lambda k, xold: accumulator[0].step(k, xold)) if budget else None
        last = sim.run(on_frame, on_progress, on_prepared, on_step,
                       stop=_settled_stop(frames, numerics) if numerics.auto else None)
        if last < T - 1:
            _truncate(frames, last + 1)
            if writer is not None:
                writer.truncate_time(last + 1)
    except BaseException:
        if writer is not None:
            writer.close(complete=False)
        raise
    n_run = last * numerics.output_every
    frames.error = _error_bars(frames, cells, grouped, device,
                               cycles=n_run / numerics.steps_per_cycle)
    steps_done = np.array([last * num.output_every for num in per_cell], dtype=np.int64)
    frames.wall_time = time.perf_counter() - t0
    if accumulator:
        frames.budget = accumulator[0].result()
    if writer is not None:
        if accumulator:
            write_budget(writer, frames.budget)
        for name in ERROR_SUMMARIES:
            writer.write_cell_summary(name, frames.error[name])
        writer.write_cell_summary("final_status", frames.status[:, -1].astype(np.int8))
        writer.write_cell_summary("steps_done", steps_done)
        writer.write_cell_summary("wall_time", np.full(C, frames.wall_time))
        try:
            require_intact(store, expect_complete=True)
        except StoreIntegrityError:
            writer.close(complete=False)
            raise
        writer.close(complete=True)
    return frames


def _settled_stop(frames: Frames, numerics: Numerics) -> Callable[[int], bool]:
    """``stop`` of ``cycles = "auto"``: after a whole cycle, from the second on, whether every
    cell's displacement per cycle has settled (:func:`error_estimate.settled`)."""
    F = numerics.steps_per_cycle // numerics.output_every

    def stop(j: int) -> bool:
        if j % F or j // F < 2:
            return False
        disp = np.diff(frames.obs["centroid_z"][:, 0:j + 1:F], axis=1)
        return bool(np.all(error_estimate.settled(disp)))
    return stop


def _truncate(frames: Frames, n: int) -> None:
    """Keep the first ``n`` frames (a settled "auto" run)."""
    frames.t = frames.t[:, :n]
    frames.obs = {k: v[:, :n] for k, v in frames.obs.items()}
    frames.fields = {k: v[:, :n] for k, v in frames.fields.items()}
    frames.status = frames.status[:, :n]
    frames.iterations = frames.iterations[:, :n]


def coarse_run(cells, numerics: Numerics, device, cycles: float | None = None
               ) -> tuple[np.ndarray, np.ndarray] | None:
    """The embedded coarser solve of :func:`error_estimate.coarse_numerics` (over ``cycles``,
    default the run's): its frame times and centroids (cells, frames), or None when the run
    has no whole cycle."""
    num = error_estimate.coarse_numerics(numerics, cycles)
    if num is None:
        return None
    sim = Simulation(cells, num, device)
    t = np.full((len(cells), sim.n_times), np.nan)
    zc = np.full_like(t, np.nan)

    def on_frame(j, obs, fields, status, iters):
        t[:, j] = obs["t"]
        zc[:, j] = obs["centroid_z"]

    sim.run(on_frame)
    return t, zc


def _error_bars(frames: Frames, cells, grouped, device, cycles: float) -> dict:
    """[error_estimate] speed, the coarse twin's (one per group of ``grouped``,
    :func:`accuracy.groups`), the error estimate and the settled flag per cell, for a run of
    ``cycles``; NaN estimates with ``error_estimate = "none"`` or no
    whole cycle."""
    out = None
    for num, idx in grouped:
        sub = [cells[i] for i in idx]
        t, zc = frames.t[idx], frames.obs["centroid_z"][idx]
        periods = [c.activation.period for c in sub]
        ratio = error_estimate.coarse_ratio(num)
        coarse = (coarse_run(sub, num, device, cycles)
                  if num.error_estimate == "embedded" and np.isfinite(ratio) else None)
        if coarse is None:
            coarse = (np.full_like(t, np.nan), np.full_like(t, np.nan))
        part = error_estimate.summarize(t, zc, *coarse, periods, ratio)
        if out is None:
            out = {k: np.empty(len(cells), dtype=np.asarray(v).dtype) for k, v in part.items()}
        for k, v in part.items():
            out[k][idx] = v
    return out


def _error_bars_from_store(frames: Frames, cells, g) -> dict:
    """The error bars of a complete store (a store without them: NaN, not settled)."""
    C = len(cells)
    periods = [c.activation.period for c in cells]
    speed = error_estimate.last_cycle_speed(
        error_estimate.cell_speeds(frames.t, frames.obs["centroid_z"], periods))
    out = {"period": np.asarray(periods, dtype=float), "speed": speed}
    for name in ERROR_SUMMARIES:
        out[name] = (np.asarray(g[name][...]) if name in g else
                     np.zeros(C, dtype=bool) if name == "settled" else np.full(C, np.nan))
    return out


def _resumable(store: str):
    """The verification of a store to resume (:func:`integrity.verify_store`): refused
    with StoreIntegrityError when its metadata is lost or a damaged array is one a resume
    does not rewrite; a note on stderr when chunks will be recomputed."""
    rep = verify_store(store)
    rewritten = (set(CELL_COORDS) | {"u"} | set(RUN_PREP_ARRAYS) | set(RUN_END_ARRAYS)
                 | set(ERROR_SUMMARIES))
    other = sorted(a for a in rep.bad_arrays
                   if a not in rewritten and a not in FRAME_VARIABLES)
    if rep.metadata or other:
        raise StoreIntegrityError(damage_message(rep).split("\n")[0] + "\n" + (
            f"A resume cannot recompute {', '.join(other)}" if other else
            "A resume cannot rebuild lost metadata") + f"; nothing was changed. Run it again "
            f"with --overwrite (or another --out) to recompute the store.")
    if not rep.ok:
        n = len(rep.problems)
        start = ("from the preparation" if rep.resume_frame < 0
                 else f"from frame {rep.resume_frame}")
        print(f"warp-metaboly: store {store}: {n} chunk{'s' if n != 1 else ''} missing or "
              f"bad ({', '.join(str(p) for p in rep.problems[:3])}"
              f"{', ...' if n > 3 else ''}); resuming {start}", file=sys.stderr, flush=True)
    return rep


def _rewrite_coords(writer, report, coords: dict, u: np.ndarray) -> None:
    """Coordinates found damaged are written again (they follow from the cells)."""
    g = writer._group
    for name in sorted(report.bad_arrays):
        if name == "u":
            writable(g["u"])[...] = u
        elif name in coords:
            vals = coords[name]
            if name == "capillary_radius":
                vals = np.where(np.isinf(vals), np.nan, vals)
            writable(g[name])[...] = vals.astype(object) if vals.dtype.kind in "UO" else vals


def _fill_from_store(frames: Frames, g, j: int) -> None:
    """Frames 0..j from a store (the part a resumed run does not recompute)."""
    sl = slice(0, j + 1)
    frames.t[:, sl] = g["t"][:, sl]
    for k in frames.obs:
        frames.obs[k][:, sl] = g[k][:, sl]
    for k in frames.fields:
        frames.fields[k][:, sl] = g[k][:, sl, :]
    frames.status[:, sl] = g["status"][:, sl]
    frames.iterations[:, sl] = g["iterations"][:, sl]
