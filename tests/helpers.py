"""Shared pieces of the kernel and solver tests: a batch, its solver and the reference."""
import numpy as np

from warp_metaboly import geometry
from warp_metaboly.batch import make_batch
from warp_metaboly.params import Numerics
from warp_metaboly.reference import ReferenceModel
from warp_metaboly.solver import StepSolver

STEP = 7    # step index used for comparisons: t_new = (STEP+1)·Δt (no preparation)

# The [numerics] table of the tests' tiny sweep specs: one short cycle at n_el 6.
TINY_SWEEP_NUMERICS = """[numerics]
n_el = 6
steps_per_cycle = 20
cycles = 1.0
output_every = 2
squeeze_cycles = 0.25
ramp_cycles = 0.25
"""


def numerics(**kw):
    base = dict(n_el=8, n_gauss=4, steps_per_cycle=50, squeeze_cycles=0.0, ramp_cycles=0.0)
    base.update(kw)
    return Numerics(**base)


def pair(cells, num, device="cpu"):
    b = make_batch(list(cells), num, device=device)
    return b, StepSolver(b), [ReferenceModel(c, num) for c in cells]


def perturb(x, rng, amp=1.0):
    """Random BC-respecting perturbation of (C, n_dof) or (n_ctrl, 4) states."""
    shape = x.shape
    y = np.array(x, dtype=float).reshape(-1, shape[-1] if len(shape) == 2 and shape[-1] == 4 else 4)
    n = y.shape[0]
    scale = np.array([0.1, 0.3, 0.3, 0.3]) * amp
    y = y + rng.uniform(-1, 1, (n, 4)) * scale
    return y.reshape(shape)


def projected(x, n_ctrl):
    C = x.shape[0]
    return geometry.project(x.reshape(C, n_ctrl, 4)).reshape(C, -1)


def step_args(cell, num, step=STEP):
    dt = cell.activation.period / num.steps_per_cycle
    return (step + 1) * dt, dt


def load_benchmark(name: str):
    """The module of the script ``benchmarks/<name>.py`` (scripts, not a package)."""
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class Killed(Exception):
    """What :func:`kill_at` raises: a run interrupted on purpose."""


def kill_at(step: int):
    """An ``on_progress`` callback that interrupts a run (raises :class:`Killed`) once it
    reports ``step`` steps done, as a kill would."""
    def on_progress(done, total):
        if done == step:
            raise Killed
    return on_progress


def kill_and_resume(tmp_path, cells, num, kill_step: int, compare: tuple[str, ...]):
    """Run ``cells`` whole into ``full.zarr``; run them again into ``cut.zarr``, killed at
    ``kill_step`` (:func:`kill_at`), and resume it; assert the two stores equal bit for bit in
    ``compare`` and that the cut was mid-run. Returns (whole result, resumed result, whole
    store, resumed store) as :func:`warp_metaboly.store.read_store` gives them."""
    import numpy as np
    import pytest
    from warp_metaboly.simulate import simulate
    from warp_metaboly.store import last_complete_frame, read_store
    full = simulate(cells, num, store=str(tmp_path / "full.zarr"), device="cpu")
    store = str(tmp_path / "cut.zarr")
    with pytest.raises(Killed):
        simulate(cells, num, store=store, device="cpu", on_progress=kill_at(kill_step))
    assert 0 <= last_complete_frame(store) < full.t.shape[1] - 1
    res = simulate(cells, num, store=store, device="cpu", resume=True)
    a, b = read_store(str(tmp_path / "full.zarr")), read_store(store)
    for name in compare:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    return full, res, a, b
