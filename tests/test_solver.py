"""The batched Newton stepper: descent, agreement with the reference, locomotion, isolation."""
import numpy as np
import pytest

from warp_metaboly.batch import make_batch
from warp_metaboly.kernels import assemble as A
from warp_metaboly.params import Activation, Cell

NOCOMP = Activation(compensate=False)
from warp_metaboly.solver import CONVERGED, StepSolver

from helpers import numerics, pair, step_args

ACT = Activation(period=12.0, width=0.2, compensate=False)


def confined_cells():
    return [Cell(rest_shear=0.0, confinement=0.95, activation=ACT),
            Cell(rest_shear=0.0, confinement=0.97, mu_bar=1e-4, zeta=5e-4, activation=ACT)]


def run_steps(s, first, n):
    """Advance n steps from step index ``first``; returns per-step states, R and iterations."""
    xs, Rs, R0s, its = [], [], [], []
    for k in range(first, first + n):
        b = s.b
        xold = b.state()
        b.set_state(xold, "xold")
        s.prepare(k)               # R at X = Xⁿ is E(Xⁿ): the value the step must not exceed
        s.evaluate()
        R0s.append(b["red"].numpy()[:, A.R_VAL].copy())
        s.step(k)
        assert np.all(s.status.numpy() == CONVERGED), s.status.numpy()
        xs.append((xold, b.state()))
        Rs.append(b["red"].numpy()[:, A.R_VAL].copy())
        its.append(s.iters.numpy().copy())
    return xs, np.array(Rs), np.array(R0s), np.array(its)


def test_converged_step_never_raises_the_step_functional():
    b, s, _ = pair(confined_cells() + [Cell(rest_shear=0.0, activation=ACT)], numerics(n_el=8))
    _, R, R0, _ = run_steps(s, 0, 12)
    assert np.all(R <= R0 + 1e-12 * np.abs(R0))
    assert np.any(R < R0 - 1e-6 * np.abs(R0))           # the steps do something


def _centroid_step(ref, xo, xn):
    return ref.observables(xn, xo, 1.0, 0.0)["centroid_z"] - ref.observables(xo, xo, 1.0, 0.0)["centroid_z"]


def test_step_matches_tight_reference_and_resolves_locomotion():
    """Each step from the same Xⁿ: the kernels' X^{n+1} agrees with the reference driven to a
    1e-10 relative gradient, and the centroid displacement of every step within 1e-3."""
    cells = confined_cells()
    num = numerics(n_el=12)
    b, s, refs = pair(cells, num)
    # get into contact and motion first
    run_steps(s, 0, 15)
    pairs, _, _, its = run_steps(s, 15, 8)
    worst_x, worst_v = 0.0, 0.0
    for k, (xold, xnew) in enumerate(pairs):
        for c, (cell, ref) in enumerate(zip(cells, refs)):
            t_new, dt = step_args(cell, num, 15 + k)
            xo = xold[c].reshape(-1, 4)
            xr, info = ref.solve_step(xo, t_new, dt, gtol=1e-10)
            assert info["status"] == "converged"
            xk = xnew[c].reshape(-1, 4)
            worst_x = max(worst_x, np.abs(xk - xr).max())
            dz_k, dz_r = _centroid_step(ref, xo, xk), _centroid_step(ref, xo, xr)
            assert abs(dz_r) > 1e-6                            # the cell moves
            worst_v = max(worst_v, abs(dz_k - dz_r) / abs(dz_r))
    assert worst_x < 1e-7, worst_x
    assert worst_v < 1e-3, worst_v
    print(f"iterations per step: median {np.median(its):.0f}, max {its.max()}; "
          f"max |x - x_ref| {worst_x:.1e}; max rel. centroid-step error {worst_v:.1e}")


def test_force_balance_at_converged_steps():
    """[D5] friction + hydraulic (+ the gauge drag) vanish at every converged step."""
    cells = [confined_cells()[1]]
    num = numerics(n_el=10)
    b, s, refs = pair(cells, num)
    pairs, _, _, _ = run_steps(s, 0, 12)
    ref = refs[0]
    checked = 0
    for k, (xold, xnew) in enumerate(pairs):
        t_new, dt = step_args(cells[0], num, k)
        terms = ref.step_terms(xnew[0].reshape(-1, 4), xold[0].reshape(-1, 4), t_new, dt)
        ff, fh = terms["friction_force"], terms["hydraulic_force"]
        if terms["Q"] == 0.0:
            continue                  # no contact at Xⁿ: no plug this step
        mz = (xnew[0] - xold[0])[1::4].mean()
        fg = cells[0].gauge_drag * mz / dt
        assert abs(ff + fh + fg) <= 1e-6 * max(abs(ff), abs(fh)), (k, ff, fh, fg)
        assert abs(fg) <= 1e-4 * max(abs(ff), abs(fh))
        checked += 1
    assert checked >= 8


def test_cell_alone_equals_cell_in_a_mixed_batch():
    """A cell's trajectory does not depend on its batch (bit-identical on CPU)."""
    target = Cell(rest_shear=0.3, confinement=1.0, mu_bar=2e-5, activation=ACT)
    others = [Cell(rest_shear=0.0, confinement=0.9, D=2.0, activation=Activation(period=9.0, compensate=False)),
              Cell(activation=Activation(kind="none"))]
    num = numerics(n_el=8)
    alone = StepSolver(make_batch([target], num, device="cpu"))
    mixed = StepSolver(make_batch([others[0], target, others[1]], num, device="cpu"))
    for k in range(10):
        alone.step(k)
        mixed.step(k)
    assert np.array_equal(alone.b.state()[0], mixed.b.state()[1])


def test_float32_tracks_float64():
    cells = [Cell(rest_shear=0.0, confinement=0.97, activation=ACT), Cell(rest_shear=0.0, activation=ACT)]
    res = {}
    for prec in ("f64", "f32"):
        b, s, _ = pair(cells, numerics(n_el=8, precision=prec))
        for k in range(10):
            s.step(k)
            assert np.all(s.status.numpy() == CONVERGED), (prec, k, s.status.numpy())
        res[prec] = b.state()
    # float32 rounding of a 25 µm body over 10 implicit steps: ~1e-3 relative
    assert np.abs(res["f32"] - res["f64"]).max() < 2e-2


def test_a_failing_cell_is_isolated_and_frozen():
    """A cell whose step goes non-finite is retried, then frozen with status FAILED; the other
    cell of its batch follows bit for bit the trajectory it has alone. No NaN in the state."""
    from warp_metaboly.kernels.assemble import P_Y
    from warp_metaboly.params import Numerics
    from warp_metaboly.simulate import Simulation
    from warp_metaboly.solver import FAILED
    num = Numerics(n_el=6, steps_per_cycle=20, cycles=0.5, squeeze_cycles=0.1, ramp_cycles=0.1)
    a, bad = Cell(confinement=1.0), Cell(confinement=0.9)
    alone, mixed = Simulation([a], num, device="cpu"), Simulation([a, bad], num, device="cpu")
    for sim in (alone, mixed):
        sim.relax_rest_shape()
    total = alone.n_prep + alone.n_run
    for k in range(total):
        if k == 5:                                  # the bad cell's physics blows up
            cp = mixed.batch["cellp"].numpy().copy()
            cp[1, P_Y] = np.nan
            mixed.batch["cellp"].assign(cp)
        alone.solver.step(k)
        mixed.solver.step(k)
        assert np.array_equal(alone.batch.state()[0], mixed.batch.state()[0]), k
        st = mixed.solver.status.numpy()
        assert st[0] == CONVERGED
        if k >= 5:
            assert st[1] == FAILED
        assert np.isfinite(mixed.batch.state()).all()
    # why and when: the first attempt at step 5 went non-finite (or stopped at once)
    from warp_metaboly.solver import LINESEARCH_FAILED, MAX_ITER, NONFINITE
    assert mixed.solver.fail_step.tolist() == [-1, 5]
    assert mixed.solver.fail_reason[0] == 0
    assert mixed.solver.fail_reason[1] in (NONFINITE, LINESEARCH_FAILED, MAX_ITER)


def test_failed_steps_recover_by_substepping():
    """With an iteration cap too small for the full step, the cells recover by sub-steps
    (status RECOVERED), and with sub-stepping off they report the failure instead."""
    from warp_metaboly.params import Numerics
    from warp_metaboly.simulate import Simulation
    from warp_metaboly.solver import MAX_ITER, RECOVERED
    seen = {}
    for substeps in (3, 0):
        num = Numerics(n_el=8, steps_per_cycle=20, cycles=0.5, squeeze_cycles=0.1,
                       ramp_cycles=0.1, max_iter=6, substeps=substeps)
        sim = Simulation([Cell(confinement=0.7)], num, device="cpu")
        sim.relax_rest_shape()
        codes = []
        for k in range(sim.n_prep + sim.n_run):
            sim.solver.step(k)
            codes.append(int(sim.solver.status.numpy()[0]))
        seen[substeps] = set(codes)
        assert np.isfinite(sim.batch.state()).all()
    assert RECOVERED in seen[3] and seen[3] <= {CONVERGED, RECOVERED}
    assert MAX_ITER in seen[0] and RECOVERED not in seen[0]


def test_a_cell_through_the_wall_is_retried_then_failed_with_the_reason():
    """A step that converges with the cell beyond the wall by more than the bound
    (solver.PENETRATION_*) is a failed step: retried with sub-steps, then frozen with
    fail_reason PENETRATED. A normal contact never trips it (the demo's stays within 2 %)."""
    from warp_metaboly.params import Numerics
    from warp_metaboly.simulate import Simulation
    from warp_metaboly.solver import FAILED, PENETRATED, STATUS_NAMES
    num = Numerics(n_el=6, steps_per_cycle=20, cycles=0.25, output_every=1,
                   squeeze_cycles=0.25, ramp_cycles=0.0)
    soft = Cell(confinement=0.7, k_contact=1e-6)      # a wall that hardly pushes back
    normal = Cell(confinement=0.875)
    sim = Simulation([normal, soft], num, device="cpu")
    sim.relax_rest_shape()
    for k in range(sim.n_prep + sim.n_run):
        sim.solver.step(k)
    st = sim.solver.status.numpy()
    assert st[0] == CONVERGED and not sim.solver.failed[0]
    assert st[1] == FAILED and sim.solver.fail_reason[1] == PENETRATED
    assert STATUS_NAMES[PENETRATED] == "penetrated"
    assert not sim.solver.penetration_exceeded()[0]



def test_gauge_drag_is_tiny_only_on_a_mode_something_holds():
    """[D6] c_g = gauge_drag on a rigid mode something else holds while the cell touches the
    wall — friction (µ̄ > 0) both modes, the plug (ζ > 0) the translation — and
    gauge_drag_free on a mode nothing holds (which it pins without bias), in the kernels and
    in the reference; a frictionless confined cell then runs in float32 (with the tiny drag
    on a free mode its rigid modes were rounding noise)."""
    from warp_metaboly.kernels.assemble import S_CG, S_CGPSI
    from warp_metaboly.params import Numerics
    from warp_metaboly.reference import ReferenceModel
    from warp_metaboly.simulate import Simulation
    num = Numerics(n_el=8, steps_per_cycle=50, cycles=0.2, output_every=5,
                   squeeze_cycles=0.2, ramp_cycles=0.2, precision="f32")
    cells = [Cell(confinement=0.875, mu_bar=0.0, zeta=0.0), Cell(confinement=0.875),
             Cell(confinement=0.875, mu_bar=0.0)]
    sim = Simulation(cells, num, device="cpu")
    sim.relax_rest_shape()
    for k in range(sim.n_prep + sim.n_run):
        sim.solver.step(k)
        assert set(sim.solver.status.numpy().tolist()) <= {CONVERGED, 5}, k
    sv = sim.batch["stepv"].numpy()
    tiny, free = cells[0].gauge_drag, cells[0].gauge_drag_free
    expect = [(free, free), (tiny, tiny), (tiny, free)]       # (translation, rotation)
    for c, (ez, ep) in enumerate(expect):
        assert np.isclose(sv[c, S_CG], ez) and np.isclose(sv[c, S_CGPSI], ep), c
    x = sim.batch.state()
    r = float(sv[1, 1])
    for c, cell in enumerate(cells):
        ref = ReferenceModel(cell, num)
        ctx = ref._ctx(r, x_old=x[c].reshape(-1, 4), t_new=1.0, dt=0.3)
        assert (ctx.cg, ctx.cg_psi) == expect[c], c


@pytest.mark.parametrize("solver,scheme", [("newton", "euler"), ("lbfgs", "euler"),
                                           ("newton", "bdf2")])
def test_device_loop_equals_the_host_loop(solver, scheme):
    """The device-resident iteration loop (wp.capture_while over on-device conditions), run
    eagerly and as a captured graph replayed every step (Warp's CPU recorder here, a CUDA
    graph on a GPU), gives bit for bit the host loop's states, statuses and iteration
    counts — with contact, a recovering cell (tight iteration cap) and a failing one."""
    from warp_metaboly.kernels.assemble import P_Y
    from warp_metaboly.params import Numerics
    from warp_metaboly.simulate import Simulation
    num = Numerics(n_el=8, steps_per_cycle=20, cycles=0.5, squeeze_cycles=0.1, ramp_cycles=0.1,
                   solver=solver, max_iter=6 if solver == "newton" else 40)
    cells = [Cell(confinement=0.7), Cell(confinement=1.0), Cell(), Cell(confinement=0.9)]
    sims = {}
    for loop in ("host", "device", "graph"):
        sim = Simulation(cells, num, device="cpu")
        sim.solver.loop = loop
        sim.relax_rest_shape()
        sims[loop] = sim
    h = sims["host"]
    codes = set()
    for k in range(h.n_prep + h.n_run):
        if k == 1 and scheme == "bdf2":
            for sim in sims.values():
                sim.solver.set_bdf2(True)
        if k == 4:                                  # cell 3 blows up: retried, then frozen
            for sim in sims.values():
                cp = sim.batch["cellp"].numpy().copy()
                cp[3, P_Y] = np.nan
                sim.batch["cellp"].assign(cp)
        for sim in sims.values():
            sim.solver.step(k)
        for name in ("device", "graph"):
            d = sims[name]
            assert np.array_equal(h.batch.state(), d.batch.state()), (name, k)
            assert np.array_equal(h.solver.status.numpy(), d.solver.status.numpy()), (name, k)
            assert np.array_equal(h.solver.iters.numpy(), d.solver.iters.numpy()), (name, k)
        codes |= set(h.solver.status.numpy().tolist())
    # the graph path did replay captured graphs (the relaxation's and the run's)
    assert len(sims["graph"].solver._graphs) == 2
    assert {CONVERGED, 6} <= codes                     # converged and failed cells were seen
    if solver == "newton":
        assert 5 in codes                              # and recovered ones (iteration cap 6)


@pytest.mark.parametrize("rescue", [False, True])
def test_float32_cells_that_fail_get_the_step_in_float64(rescue):
    """A float32 cell that fails every sub-step level (stress scene f32 / d=1.375, in the
    run: the Newton corrections stall at the f32 gradient noise) is given that step in
    float64 and goes on (RECOVERED); without the rescue it is frozen (FAILED)."""
    from warp_metaboly.params import Numerics
    from warp_metaboly.simulate import Simulation
    from warp_metaboly.solver import FAILED, RECOVERED
    num = Numerics(n_el=12, steps_per_cycle=100, cycles=0.5, output_every=5, n_nodes=33,
                   squeeze_cycles=0.25, ramp_cycles=0.25, precision="f32")
    # the scene's cell as the stress matrix had it (before the D10 default of 2026-12-16):
    # the 50 µm prolate, shear 3.5, whose f32 steps stall in contact at this resolution
    from warp_metaboly.params import Activation
    old = Cell(confinement=1.375, mu_bar=1e-2, a=25.0, shape_exponent=2.0,
               activation=Activation(shear=3.5))
    sim = Simulation([old], num, device="cpu")
    sim.solver.rescue_f64 = rescue
    sim.relax_rest_shape()
    codes = set()
    for k in range(sim.n_prep + sim.n_run):
        sim.solver.step(k)
        codes.add(int(sim.solver.status.numpy()[0]))
    assert np.isfinite(sim.batch.state()).all()
    if rescue:
        assert FAILED not in codes and RECOVERED in codes, codes
    else:
        assert FAILED in codes, codes


@pytest.mark.parametrize("cap,scheme", [((12, 3), "euler"), ((8, 1), "euler"),
                                        ((12, 3), "bdf2")])
def test_deferred_status_reads_give_the_per_step_reads_numbers(cap, scheme):
    """check_mode "segment" (the CUDA default): the steps between output times run with no
    host read and a segment where a cell needed the recovery is re-run from its start with a
    read per step; frames, statuses and iteration counts equal the per-step reads' bit for
    bit. Iteration cap 12 with 3 sub-step levels: cells converge or recover, 3 of 5 segments pass
    and 2 re-run (measured); cap 8 with 1 level: cells 2 and 3 are frozen at steps 3 and 15,
    after which every step reads back."""
    from warp_metaboly.params import Numerics
    from warp_metaboly.simulate import Simulation
    from warp_metaboly.solver import FAILED, RECOVERED
    num = Numerics(n_el=8, steps_per_cycle=20, cycles=1.0, squeeze_cycles=0.1, ramp_cycles=0.1,
                   max_iter=cap[0], substeps=cap[1], output_every=5, time_scheme=scheme)
    cells = [Cell(confinement=0.7), Cell(confinement=1.0), Cell(), Cell(confinement=0.9, D=0.05)]
    out, calls = {}, {}
    for mode in ("step", "segment"):
        sim = Simulation(cells, num, device="cpu")
        sim.solver.check = mode
        seen = {"deferred": 0, "rerun": 0}
        end = sim.solver.end_segment

        def spy(end=end, seen=seen):
            r = end()
            seen["deferred"] += 1
            seen["rerun"] += r is None
            return r
        sim.solver.end_segment = spy
        frames = []
        sim.run(lambda j, obs, f, st, it: frames.append((f["rho"].copy(), st.copy(), it.copy())))
        out[mode], calls[mode] = frames, seen
    assert calls["step"]["deferred"] == 0
    assert calls["segment"]["rerun"] > 0, calls
    assert len(out["step"]) == len(out["segment"])
    for (ra, sa, ia), (rb, sb, ib) in zip(out["step"], out["segment"]):
        assert np.array_equal(ra, rb) and np.array_equal(sa, sb) and np.array_equal(ia, ib)
    codes = set(np.concatenate([s for _, s, _ in out["step"]]).tolist())
    if cap == (12, 3):
        assert calls["segment"]["deferred"] > calls["segment"]["rerun"], calls  # some passed
        assert RECOVERED in codes and FAILED not in codes
    else:
        assert FAILED in codes


def test_check_mode_is_validated(monkeypatch):
    from warp_metaboly.solver import check_mode
    monkeypatch.delenv("WARP_METABOLY_CHECK", raising=False)
    assert check_mode("cpu") == "step"
    monkeypatch.setenv("WARP_METABOLY_CHECK", "segment")
    assert check_mode("cpu") == "segment"
    monkeypatch.setenv("WARP_METABOLY_CHECK", "often")
    with pytest.raises(ValueError, match="WARP_METABOLY_CHECK"):
        check_mode("cpu")


def test_cells_recovered_at_different_levels_keep_the_steps_clock_and_rates():
    """Two cells fail one step; one recovers with 2 sub-steps, the other needs 4. The first
    must leave the step with the step's own clock and data (not the later level's, which
    prepared every cell: τ = (4n + 4)·Δt, a frame time periods ahead), and both recovered
    cells' observables must be those of the full step from Xⁿ to the state reached."""
    from warp_metaboly.kernels.assemble import P_DT, P_TRAMP, P_TSQ, S_T
    from warp_metaboly.params import Numerics
    from warp_metaboly.simulate import Simulation
    from warp_metaboly.solver import MAX_ITER, RECOVERED
    num = Numerics(n_el=8, steps_per_cycle=20, cycles=0.5, squeeze_cycles=0.1,
                   ramp_cycles=0.1, substeps=3)
    sim = Simulation([Cell(confinement=0.9), Cell(confinement=1.0)], num, device="cpu")
    sim.relax_rest_shape()
    s, b = sim.solver, sim.batch
    k0 = sim.n_prep + 2
    for k in range(k0):
        s.step(k)
    real, calls = s._solve, []

    def forced(step, max_iter=None, active=None):
        real(step, max_iter, active)
        calls.append(step)
        st = s.status.numpy()
        if len(calls) == 1:
            st[:] = MAX_ITER                 # the full step: both fail
        elif len(calls) <= 3:
            st[1] = MAX_ITER                 # 2 sub-steps: cell 1 fails again
        s.status.assign(st)
    s._solve = forced
    xn = b.state().copy()
    s.step(k0)
    s._solve = real
    assert list(s.status.numpy()) == [RECOVERED, RECOVERED]
    assert calls[:3] == [k0, 2 * k0, 2 * k0 + 1] and calls[3:] == [4 * k0 + j for j in range(4)]
    cp, sv = b["cellp"].numpy(), b["stepv"].numpy()
    t_step = (k0 + 1) * cp[:, P_DT] - cp[:, P_TSQ] - cp[:, P_TRAMP]
    np.testing.assert_allclose(sv[:, S_T], t_step, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(b["xold"].numpy(), xn)
    # the observables' inputs equal a fresh preparation of the full step at the final state
    got = {k: b[k].numpy().copy() for k in ("stepv", "oldq", "v0q", "red", "g")}
    s.prepare(k0)
    s.evaluate()
    for k, v in got.items():
        np.testing.assert_array_equal(v, b[k].numpy(), err_msg=k)


def test_float32_recoveries_go_to_float64_first_and_track_float64(monkeypatch):
    """In contact float32 steps stall at the gradient's rounding noise. Recovered through
    float32 sub-steps (the old order) they take another time discretization for those steps
    and drift from the float64 run (0.61 µm here, measured); given the float64 step at once,
    the run tracks float64 to float32 rounding (9e-4 µm) and costs less (1.05 s against
    1.64 s on the CPU)."""
    import warp_metaboly.solver as S
    from warp_metaboly.params import Numerics
    from warp_metaboly.simulate import simulate
    from warp_metaboly.solver import RECOVERED
    cells = [Cell(confinement=d, mu_bar=1e-5, zeta=5e-5) for d in (1.55, 1.6)]
    z = {}
    for name, prec, first in [("f64", "f64", True), ("first", "f32", True),
                              ("ladder", "f32", False)]:
        monkeypatch.setattr(S, "_F32_RESCUE_FIRST", first)
        fr = simulate(cells, Numerics(n_el=20, steps_per_cycle=100, cycles=0.5,
                                      precision=prec), device="cpu")
        z[name] = fr["centroid_z"]
        if prec == "f32":
            assert (fr.status == RECOVERED).any(), name     # the scene does need recoveries
    assert np.abs(z["first"] - z["f64"]).max() < 1e-2
    assert np.abs(z["ladder"] - z["f64"]).max() > 0.1


def test_kept_rescue_batches_give_the_numbers_of_fresh_ones(monkeypatch):
    """The float64 rescue keeps its batch per set of rescued cells (solver.RESCUE_CACHE);
    reused, it must give what a batch built anew gives, bit for bit."""
    import warp_metaboly.batch as B
    import warp_metaboly.solver as S
    from warp_metaboly.params import Numerics
    from warp_metaboly.simulate import simulate
    cells = [Cell(confinement=d, mu_bar=1e-5, zeta=5e-5) for d in (1.55, 1.6)]
    num = Numerics(n_el=20, steps_per_cycle=100, cycles=0.5, precision="f32")
    built = {"n": 0}
    make = B.make_batch

    def counting(cells_, numerics, *a, **k):
        built["n"] += numerics.precision == "f64" and len(cells_) < len(cells)
        return make(cells_, numerics, *a, **k)
    monkeypatch.setattr(B, "make_batch", counting)
    res = {}
    for keep in (0, 16):
        monkeypatch.setattr(S, "RESCUE_CACHE", keep)
        calls = {"n": 0}
        orig = S.StepSolver._rescue_in_f64

        def rescue(self, *a, _orig=orig, _calls=calls):
            _calls["n"] += 1
            return _orig(self, *a)
        monkeypatch.setattr(S.StepSolver, "_rescue_in_f64", rescue)
        built["n"] = 0
        fr = simulate(cells, num, device="cpu")
        monkeypatch.setattr(S.StepSolver, "_rescue_in_f64", orig)
        res[keep] = (fr["centroid_z"], fr.fields["rho"], fr.iterations, calls["n"], built["n"])
    assert res[0][3] == res[0][4] >= 2                     # fresh: one batch per rescue
    assert res[16][4] < res[16][3] == res[0][3]            # kept: fewer builds, same rescues
    for k in range(3):
        np.testing.assert_array_equal(res[0][k], res[16][k])


def test_float32_newton_first_attempts_are_capped_before_the_rescue(monkeypatch):
    """A float32 Newton step that stalls at the rounding noise goes to the float64 rescue
    after F32_NEWTON_MAX_ITER iterations, not numerics.max_iter; the rescue starts from Xⁿ,
    so where every converged step takes fewer iterations the numbers do not change."""
    import warp_metaboly.solver as S
    from warp_metaboly.params import Numerics
    from warp_metaboly.simulate import Simulation, simulate
    num32 = Numerics(n_el=8, steps_per_cycle=20, cycles=0.25, precision="f32")
    caps = {}
    for name, num in [("f32", num32),
                      ("f64", Numerics(n_el=8, steps_per_cycle=20, cycles=0.25)),
                      ("lbfgs", Numerics(n_el=8, steps_per_cycle=20, cycles=0.25,
                                         precision="f32", solver="lbfgs"))]:
        sim = Simulation([Cell(confinement=1.0)], num, device="cpu")
        caps[name] = sim.solver._first_cap(None)
        if name == "f32":
            sim.solver.rescue_f64 = False
            caps["f32, no rescue"] = sim.solver._first_cap(None)
    assert caps == {"f32": S.F32_NEWTON_MAX_ITER, "f64": None, "lbfgs": None,
                    "f32, no rescue": None}
    cells = [Cell(confinement=d, mu_bar=1e-5, zeta=5e-5) for d in (1.55, 1.6)]
    num = Numerics(n_el=20, steps_per_cycle=100, cycles=0.5, precision="f32")
    z = {}
    for cap in (50, S.F32_NEWTON_MAX_ITER):
        monkeypatch.setattr(S, "F32_NEWTON_MAX_ITER", cap)
        fr = simulate(cells, num, device="cpu")
        z[cap] = (fr["centroid_z"], fr.fields["rho"])
    for a, b in zip(*z.values()):
        np.testing.assert_array_equal(a, b)


def test_deferral_backs_off_after_failed_segments():
    """After a failed deferred segment the next 1, 2, 4 … segments read per step (up to
    DEFER_BACKOFF_MAX); a segment that passes resets the backoff."""
    from warp_metaboly.params import Numerics
    from warp_metaboly.simulate import Simulation
    from warp_metaboly.solver import CONVERGED, DEFER_BACKOFF_MAX, MAX_ITER
    sim = Simulation([Cell(confinement=1.0)], Numerics(n_el=8, steps_per_cycle=20), device="cpu")
    sv = sim.solver
    sv.loop, sv.check = "graph", "segment"

    def segment(status):
        assert sv.can_defer()
        sv.begin_segment()
        sv.seg_worst.assign(np.array([status], dtype=np.int32))
        return sv.end_segment()

    def skipped():
        n = 0
        while not sv.can_defer():
            n += 1
        return n
    runs = []
    for status in (MAX_ITER, MAX_ITER, MAX_ITER, CONVERGED, MAX_ITER):
        assert (segment(status) is None) == (status != CONVERGED)
        runs.append(skipped())
    assert runs == [1, 2, 4, 0, 1]
    for _ in range(8):
        segment(MAX_ITER)
        last = skipped()
    assert last == DEFER_BACKOFF_MAX
