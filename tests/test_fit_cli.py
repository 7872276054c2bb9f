"""``warp-metaboly fit``: a config and a CSV of measured speeds in, the fitted parameters and
every iteration out in a zarr store; bad data refused before compute, naming what is wrong,
and an existing store left alone."""
import os
import subprocess
import sys

import numpy as np
import pytest

from warp_metaboly.adjoint import gradients
from warp_metaboly.config import load_config

CONFIG = """
[numerics]
n_el = 16
steps_per_cycle = 20
cycles = 1.0
output_every = 20
squeeze_cycles = 0.25
ramp_cycles = 0.25
error_estimate = "none"

[[cell]]
name = "d=1.0"
confinement = 1.0
mu_bar = 2e-5

[[cell]]
name = "d=1.375"
confinement = 1.375
mu_bar = 2e-5
"""


def _cli(args, cwd):
    return subprocess.run([sys.executable, "-m", "warp_metaboly", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=600)


def write_speeds(d):
    """speeds.csv in ``d`` for cells.toml there: the speeds at the true µ̄ = 1e-5."""
    import dataclasses
    cfg = load_config(str(d / "cells.toml"))
    truth = [dataclasses.replace(c, mu_bar=1e-5) for c in cfg.cells]
    v = gradients(truth, cfg.numerics, wrt=(), device="cpu").value
    (d / "speeds.csv").write_text("name,speed\n" + "".join(
        f"{n},{float(s)!r}\n" for n, s in zip(cfg.names, v)))


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    """The config (µ̄ = 2e-5) and speeds generated at the true µ̄ = 1e-5."""
    d = tmp_path_factory.mktemp("fit")
    (d / "cells.toml").write_text(CONFIG)
    write_speeds(d)
    return d


def test_fit_recovers_the_friction_and_writes_the_store(case):
    import xarray as xr
    r = _cli(["fit", "cells.toml", "--data", "speeds.csv", "--free", "mu_bar", "--out",
              "fit.zarr", "--device", "cpu"], case)
    assert r.returncode == 0, r.stderr
    assert "iteration   1: misfit" in r.stdout and "store: fit.zarr" in r.stdout, r.stdout
    ds = xr.open_zarr(case / "fit.zarr")
    assert list(ds.parameter.values) == ["mu_bar"] and list(ds.cell.values) == ["d=1.0", "d=1.375"]
    np.testing.assert_allclose(ds.value.values[0, 0], 1e-5, rtol=1e-4)
    np.testing.assert_allclose(ds.start.values[0, 0], 2e-5)
    np.testing.assert_allclose(ds.objective.values, ds.target.values, rtol=1e-6)
    assert ds.misfit.sizes["iteration"] == ds.history.sizes["iteration"] >= 1
    assert ds.attrs["kind"] == "fit" and ds.attrs["free"] == ["mu_bar"] and ds.attrs["shared"]
    assert ds.value.attrs["units"] == "s/um" and "package_version" in ds.attrs
    # an existing store is refused without --overwrite, and left as it was
    before = sorted(os.listdir(case / "fit.zarr"))
    r2 = _cli(["fit", "cells.toml", "--data", "speeds.csv", "--free", "mu_bar", "--out",
               "fit.zarr", "--device", "cpu"], case)
    assert r2.returncode == 2 and "exists" in r2.stderr, r2.stderr
    assert sorted(os.listdir(case / "fit.zarr")) == before


@pytest.mark.parametrize("csv, free, message", [
    ("name,velocity\na,1\nb,2\n", "mu_bar", "column 'speed'"),
    ("name,speed\nd=1.0,0.5\n", "mu_bar", "one row per cell of the config: 2"),
    ("name,speed\nd=1.375,0.5\nd=1.0,1.2\n", "mu_bar", "the config's cell 0 is named 'd=1.0'"),
    ("speed\n0.5\nfast\n", "mu_bar", "row 2 speed"),
    ("speed\n0.5\n1.2\n", "gamma", "--free"),
])
def test_bad_data_is_refused_before_compute(case, tmp_path, csv, free, message):
    (tmp_path / "bad.csv").write_text(csv)
    r = _cli(["fit", str(case / "cells.toml"), "--data", "bad.csv", "--free", free, "--out",
              "f.zarr", "--device", "cpu"], tmp_path)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert message in r.stderr, r.stderr
    assert not (tmp_path / "f.zarr").exists()
