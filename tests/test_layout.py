"""Per-cell work arrays in cell-fastest layout (batch.per_cell_zeros, the CUDA default) give
bit-identical results to the row layout: only the addresses move, never the arithmetic; and
the band assemblies (k_band_cells, k_band_fields, k_band_block) and the gathers by row or by
cell are bit-identical to one another, and so are the block kernels on 32 lanes."""
import numpy as np
import pytest
import warp as wp

from warp_metaboly.batch import cell_minor, per_cell_zeros
from warp_metaboly.params import Cell, Numerics
from warp_metaboly.simulate import simulate


def _run(monkeypatch, layout, solver, band="k_band_cells", gather_cells=True):
    """A 3-cell run on the CPU with the given layout, band assembly and gathers (the
    device defaults are chosen in solver.band_kernel and solver.gather_by_cell: replaced
    here so that the CUDA choices run on the CPU)."""
    import warp_metaboly.solver as S
    monkeypatch.setenv("WARP_METABOLY_LAYOUT", layout)
    monkeypatch.setattr(S, "band_kernel", lambda device="cpu": band)
    monkeypatch.setattr(S, "gather_by_cell", lambda device="cpu": gather_cells)
    num = Numerics(n_el=8, steps_per_cycle=40, cycles=0.25, output_every=5, solver=solver)
    fr = simulate([Cell(confinement=0.875), Cell(confinement=1.0), Cell()], num, device="cpu")
    return np.stack([fr["centroid_z"], fr["area"], fr["max_radius"]])


@pytest.mark.parametrize("solver", ["newton", "lbfgs"])
def test_cell_fastest_layout_is_bit_identical(monkeypatch, solver):
    """The CPU default (row layout, k_band_cells, per-cell gathers) against the cell-fastest
    layout and the CUDA defaults (k_band_fields, per-row gathers) on the CPU."""
    row = _run(monkeypatch, "row", solver)
    assert np.isfinite(row).all()
    np.testing.assert_array_equal(_run(monkeypatch, "cell", solver), row)
    np.testing.assert_array_equal(_run(monkeypatch, "row", solver, band="k_band_fields"), row)
    np.testing.assert_array_equal(_run(monkeypatch, "cell", solver, band="k_band_fields",
                                       gather_cells=False), row)


def test_layout_view_and_override(monkeypatch):
    monkeypatch.setenv("WARP_METABOLY_LAYOUT", "cell")
    assert cell_minor("cpu")
    a = per_cell_zeros((3, 4, 5), wp.float64, "cpu")
    assert a.shape == (3, 4, 5) and a.strides == (8, 5 * 3 * 8, 3 * 8)
    monkeypatch.setenv("WARP_METABOLY_LAYOUT", "row")
    assert not cell_minor("cpu") and per_cell_zeros((3, 4, 5), wp.float64, "cpu").is_contiguous
    monkeypatch.setenv("WARP_METABOLY_LAYOUT", "columns")
    with pytest.raises(ValueError, match="WARP_METABOLY_LAYOUT"):
        cell_minor("cpu")
    from warp_metaboly.solver import band_kernel, gather_by_cell
    monkeypatch.delenv("WARP_METABOLY_BAND", raising=False)
    assert band_kernel("cpu") == "k_band_cells"  # the fastest assembly on each device by default
    assert gather_by_cell("cpu")                  # per cell on the CPU
    monkeypatch.setenv("WARP_METABOLY_BAND", "block")
    assert band_kernel("cpu") == "k_band_block"
    monkeypatch.setenv("WARP_METABOLY_BAND", "dense")
    with pytest.raises(ValueError, match="WARP_METABOLY_BAND"):
        band_kernel()


@pytest.mark.parametrize("name", ["WARP_METABOLY_BAND", "WARP_METABOLY_LAYOUT",
                                  "WARP_METABOLY_LOOP", "WARP_METABOLY_CHECK",
                                  "WARP_METABOLY_FACTOR", "WARP_METABOLY_HESS"])
def test_switches_read_alike(monkeypatch, name):
    """Every switch: empty is unset (the default), an unknown value names the variable and
    the allowed values."""
    from warp_metaboly.envopts import SWITCHES, env_choice
    monkeypatch.setenv(name, "")
    assert env_choice(name) is None
    monkeypatch.setenv(name, SWITCHES[name][-1])
    assert env_choice(name) == SWITCHES[name][-1]
    monkeypatch.setenv(name, "bogus")
    with pytest.raises(ValueError, match=f"{name}='bogus': allowed .*'{SWITCHES[name][0]}'"):
        env_choice(name)


def test_band_loops_of_the_linear_algebra_are_unrolled():
    """The band loops (0…BAND, 0…NBAND) exceed Warp's default max_unroll (16); their kernels
    raise it (kernels/linalg.UNROLL). Warp emits a runtime loop as ``if (var >= N) goto``: none
    may remain with N = BAND or NBAND, the loops that a row of the band runs over."""
    import re
    from pathlib import Path
    from warp_metaboly.kernels import linalg as L
    from warp_metaboly.kernels.assemble import BAND, NBAND
    K = L.build(wp.float64)
    bounds = {int(BAND), int(NBAND)}
    for name in ("k_factor", "k_newton_dir", "k_lbfgs_dir"):
        m = K[name].module
        wp.compile_aot_module(m, device="cpu")
        d = Path(wp.config.kernel_cache_dir) / m.get_module_identifier()
        src = next(d.glob("*.cpp")).read_text()
        runtime = [int(n) for n in re.findall(r">= (\d+)\) goto", src)]
        assert not bounds & set(runtime), (name, sorted(set(runtime)))


@pytest.mark.parametrize("solver", ["newton", "lbfgs"])
def test_block_kernels_on_32_lanes_are_bit_identical(monkeypatch, solver):
    """The block kernels (k_point_hess_block, k_band_block, k_factor_block,
    k_newton_dir_block) on 32
    lanes per cell — run as CPU fibers (wp.config.enable_cpu_blocks), so every barrier is
    exercised — in the cell-fastest layout give the CPU default's frames bit for bit
    (contact, the free cell, the factorization's retries on the way)."""
    ref = _run(monkeypatch, "row", solver)
    monkeypatch.setenv("WARP_METABOLY_FACTOR", "block")
    monkeypatch.setenv("WARP_METABOLY_HESS", "block")
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    np.testing.assert_array_equal(_run(monkeypatch, "cell", solver, band="k_band_block",
                                       gather_cells=False), ref)


def _recover_and_fail(monkeypatch, block: bool):
    """A batch with a cell that recovers by sub-steps (iteration cap 6 at d = 0.7), one that
    converges, and one whose physics blows up at step 5 (FAILED, frozen): states and status
    codes of every step."""
    from warp_metaboly.kernels.assemble import P_Y
    from warp_metaboly.simulate import Simulation
    import warp_metaboly.solver as S
    for name in ("WARP_METABOLY_FACTOR", "WARP_METABOLY_HESS"):
        monkeypatch.setenv(name, "block" if block else "")
    monkeypatch.setattr(S, "band_kernel", lambda device="cpu": "k_band_block" if block
                        else "k_band_cells")
    monkeypatch.setattr(S, "gather_by_cell", lambda device="cpu": not block)
    monkeypatch.setenv("WARP_METABOLY_LAYOUT", "cell" if block else "row")
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", block)
    num = Numerics(n_el=8, steps_per_cycle=20, cycles=0.5, squeeze_cycles=0.1,
                   ramp_cycles=0.1, max_iter=6)
    sim = Simulation([Cell(confinement=0.7), Cell(confinement=1.0), Cell(confinement=0.9)],
                     num, device="cpu")
    sim.relax_rest_shape()
    states, codes = [], []
    for k in range(sim.n_prep + sim.n_run):
        if k == 5:
            cp = sim.batch["cellp"].numpy().copy()
            cp[2, P_Y] = np.nan
            sim.batch["cellp"].assign(cp)
        sim.solver.step(k)
        states.append(sim.batch.state().copy())
        codes.append(sim.solver.status.numpy().copy())
    return np.array(states), np.array(codes)


def test_block_kernels_recover_and_fail_cells_bit_identically(monkeypatch):
    """The CUDA layout of the block kernels (32 CPU fibers per cell, cell-fastest arrays,
    per-row gathers) through sub-step recoveries and a failing cell: every state and every
    status code equal the CPU default's."""
    from warp_metaboly.solver import FAILED, RECOVERED
    ref_x, ref_st = _recover_and_fail(monkeypatch, block=False)
    assert RECOVERED in ref_st[:, 0] and FAILED in ref_st[:, 2]      # both paths exercised
    x, st = _recover_and_fail(monkeypatch, block=True)
    np.testing.assert_array_equal(st, ref_st)
    np.testing.assert_array_equal(x, ref_x)
