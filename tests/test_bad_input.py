"""Bad input is refused before any compute: ConfigError names the field, the value, the range.

Every case gives a config (TOML for ``load_config``, or a dataclass to ``validate``), the
dotted path of the field that must be named, the offending value and a piece of the
allowed range that the message must state. The CLI cases check that ``warp-metaboly run``
exits 2, names the field on stderr and writes nothing — neither a new store nor a change to
an existing complete one.
"""
from __future__ import annotations

import hashlib
import math
import os

import pytest

from warp_metaboly.cli import main
from warp_metaboly.config import load_config
from warp_metaboly.params import (MAX_PLUG_LENGTH, Activation, Cell, ConfigError, Numerics,
                                  WallProfile)

NAN, INF = math.nan, math.inf

# (TOML text, field, value, a piece of the allowed range the message must contain)
TOML_CASES = [
    # NaN / inf in float fields
    ("[[cell]]\nY = nan\n", "cell[0].Y", NAN, "finite and > 0"),
    ("[[cell]]\nY = inf\n", "cell[0].Y", INF, "finite and > 0"),
    ("[[cell]]\ntau_stall = nan\n", "cell[0].tau_stall", NAN, "finite and > 0"),
    ("[[cell]]\nv_max = -inf\n", "cell[0].v_max", -INF, "finite and > 0"),
    ("[[cell]]\nzeta = nan\n", "cell[0].zeta", NAN, "finite and >= 0"),
    ("[[cell]]\nconfinement = nan\n", "cell[0].confinement", NAN, "finite and >= 0.3 and <= 10"),
    ("[numerics]\nxtol = nan\n[[cell]]\n", "numerics.xtol", NAN, "finite and > 0 and <= 1"),
    ("[numerics]\nsqueeze_cycles = inf\n[[cell]]\n", "numerics.squeeze_cycles", INF,
     "finite and >= 0 and <= 100"),
    ("[numerics]\ncycles = nan\n[[cell]]\n", "numerics.cycles", NAN, "> 0 and <= 10000"),
    # negative or zero moduli and lengths
    ("[[cell]]\nY = -400.0\n", "cell[0].Y", -400.0, "> 0"),
    ("[[cell]]\nD = 0.0\n", "cell[0].D", 0.0, "> 0"),
    ("[[cell]]\nK = -1\n", "cell[0].K", -1.0, "> 0"),
    ("[[cell]]\nk_contact = 0.0\n", "cell[0].k_contact", 0.0, "> 0"),
    ("[[cell]]\ndelta = -0.1\n", "cell[0].delta", -0.1, "> 0"),
    ("[[cell]]\na = 0.0\n", "cell[0].a", 0.0, "> 0"),
    ("[[cell]]\nb = -4.5\n", "cell[0].b", -4.5, "> 0 and <= 30"),
    ("[[cell]]\nb = \"35 um\"\n", "cell[0].b", 35.0, "> 0 and <= 30"),
    ("[[cell]]\nstrip_width = 0.0\n", "cell[0].strip_width", 0.0, "> 0"),
    ("[[cell]]\nmu_bar = -1e-5\n", "cell[0].mu_bar", -1e-5, ">= 0"),
    ("[[cell]]\ngauge_drag = 0.0\n", "cell[0].gauge_drag", 0.0, "> 0"),
    ("[[cell]]\nmotor_v_eps = 1.0\n", "cell[0].motor_v_eps", 1.0, "> 0 and <= 0.5"),
    ("[[cell]]\nrest_shear = 3.5\n", "cell[0].rest_shear", 3.5, ">= 0 and <= 3"),
    ("[[cell]]\nrest_shear_envelope = -1.0\n", "cell[0].rest_shear_envelope", -1.0,
     ">= 0 and <= 8"),
    # the capillary: too narrow for the cell's volume, too wide, contact too thick, taper
    ("[[cell]]\nconfinement = 0.5\n", "cell[0].confinement", 0.5, ">= 0.5883 and <= 10"),
    ("[[cell]]\nconfinement = 0.57\na = 10.0\nb = 3.0\n", "cell[0].confinement", 0.57,
     ">= 0.5883 and <= 10"),
    ("[[cell]]\nconfinement = 0.44\nrest_shear_envelope = 1.0\n", "cell[0].confinement", 0.44,
     ">= 0.4498 and <= 10"),
    ("[[cell]]\nconfinement = 0.2\n", "cell[0].confinement", 0.2, ">= 0.3 and <= 10"),
    ("[[cell]]\nconfinement = 20.0\n", "cell[0].confinement", 20.0, ">= 0.3 and <= 10"),
    ("[[cell]]\nconfinement = 1.0\ndelta = 2.5\n", "cell[0].delta", 2.5,
     "< half the capillary radius (2.25 µm)"),
    ("[[cell]]\ntaper = 0.01\n", "cell[0].taper", 0.01, "must be 0 without a wall"),
    ("[[cell]]\nconfinement = 1.0\ntaper = 0.05\n", "cell[0].taper", 0.05,
     "must be > -0.0358 and < 0.0358"),
    ("[[cell]]\nconfinement = 1.0\ntaper = 0.5\n", "cell[0].taper", 0.5, ">= -0.2 and <= 0.2"),
    ("[defaults]\ntaper = 0.01\n[grid]\nconfinement = [1.0, \"none\"]\n", "defaults.taper",
     0.01, "must be 0 without a wall"),
    # a wall profile r(z) [D8]: samples, their order and values, the wall it makes, exclusivity
    ("[[cell]]\n[cell.wall_profile]\nz = [0.0]\nr = [4.5]\n", "cell[0].wall_profile.z",
     "1 samples", "at least 2 and at most 4096 samples"),
    ("[[cell]]\n[cell.wall_profile]\nz = [" + ", ".join(f"{i}.0" for i in range(4097))
     + "]\nr = [" + ", ".join(["4.5"] * 4097) + "]\n",
     "cell[0].wall_profile.z", "4097 samples", "at most 4096 samples"),
    ("[[cell]]\n[cell.wall_profile]\nz = [0.0, 1.0, 2.0]\nr = [4.5, 4.5]\n",
     "cell[0].wall_profile.r", "2 samples", "as many samples as z (3)"),
    ("[[cell]]\n[cell.wall_profile]\nz = [0.0, 5.0, 5.0]\nr = [4.5, 4.5, 4.5]\n",
     "cell[0].wall_profile.z[2]", 5.0, "must be > z[1] = 5 µm (z strictly increasing)"),
    ("[[cell]]\n[cell.wall_profile]\nz = [0.0, nan]\nr = [4.5, 4.5]\n",
     "cell[0].wall_profile.z[1]", NAN, "finite"),
    ("[[cell]]\n[cell.wall_profile]\nz = [-50.0, 50.0]\nr = [4.5, -4.5]\n",
     "cell[0].wall_profile.r[1]", -4.5, "> 0 and <= 10000"),
    ("[[cell]]\n[cell.wall_profile]\nz = [-50.0, 50.0]\nr = [4.5, inf]\n",
     "cell[0].wall_profile.r[1]", INF, "finite"),
    ("[[cell]]\n[cell.wall_profile]\nz = [-50.0, 50.0]\nr = [4.5, \"a\"]\n",
     "cell[0].wall_profile.r[1]", "a", "must be a number"),
    ("[[cell]]\n[cell.wall_profile]\nz = [0.0, 1.0]\nr = [4.5, 5.0]\n",
     "cell[0].wall_profile.r", "|dr/dz| = 0.5 at z = 0 µm", "must be <= 0.2 everywhere"),
    ("[[cell]]\n[cell.wall_profile]\nz = [-100.0, 0.0, 100.0]\nr = [0.15, 4.5, 4.5]\n",
     "cell[0].wall_profile.r", "r(-120) = 0.15 µm", "must stay > 2·delta = 0.2 µm"),
    ("[[cell]]\n[cell.wall_profile]\nz = [-10.0, 10.0]\nr = [2.0, 2.0]\n",
     "cell[0].wall_profile.r", "r(0) = 2 µm", "must be >= 2.648 µm and <= 45 µm"),
    ("[[cell]]\nconfinement = 1.0\n[cell.wall_profile]\nz = [-10.0, 10.0]\nr = [4.5, 4.5]\n",
     "cell[0].confinement", 1.0, "must be none with a wall_profile"),
    ("[[cell]]\ntaper = 0.01\n[cell.wall_profile]\nz = [-10.0, 10.0]\nr = [4.5, 4.5]\n",
     "cell[0].taper", 0.01, "must be 0 with a wall_profile"),
    ("[[cell]]\ndelta = 2.5\n[cell.wall_profile]\nz = [-10.0, 10.0]\nr = [4.5, 4.5]\n",
     "cell[0].delta", 2.5, "< half the capillary radius (2.25 µm)"),
    ("[[cell]]\n[cell.wall_profile]\nz = [-10.0, 10.0]\nradius = [4.5, 4.5]\n",
     "cell[0].wall_profile.radius", [4.5, 4.5], "unknown key; allowed keys: z, r, file"),
    ("[[cell]]\n[cell.wall_profile]\nz = [-10.0, 10.0]\n", "cell[0].wall_profile.r", None,
     "missing"),
    ("[[cell]]\n[cell.wall_profile]\nfile = \"no-such-wall.npz\"\n",
     "cell[0].wall_profile.file", "no-such-wall.npz", "must be an existing .npz, .npy"),
    ("[[cell]]\n[cell.wall_profile]\nz = [-10.0, 10.0]\nr = [4.5, 4.5]\nunit = \"s\"\n",
     "cell[0].wall_profile.unit", "s", "length"),
    ("[defaults.wall_profile]\nz = [0.0, -1.0]\nr = [4.5, 4.5]\n[[cell]]\n",
     "defaults.wall_profile.z[1]", -1.0, "must be > z[0]"),
    ("[grid]\nwall_profile = [{z = [0.0, 1.0], r = [4.5, 4.5]}, {z = [0.0, 1.0], r = [0.0, 4.5]}]\n",
     "grid.wall_profile[1].r[0]", 0.0, "> 0"),
    # activation: non-periodic (T <= 0, non-finite), out of range, not smooth, not compensable
    ("[[cell]]\n[cell.activation]\nperiod = 0.0\n", "cell[0].activation.period", 0.0,
     ">= 0.001 and <= 100000"),
    ("[[cell]]\n[cell.activation]\nperiod = -16.7\n", "cell[0].activation.period", -16.7,
     ">= 0.001 and <= 100000"),
    ("[[cell]]\n[cell.activation]\nperiod = inf\n", "cell[0].activation.period", INF,
     "finite and >= 0.001 and <= 100000"),
    ("[[cell]]\n[cell.activation]\nperiod = nan\n", "cell[0].activation.period", NAN,
     "finite and >= 0.001 and <= 100000"),
    ("[[cell]]\n[cell.activation]\nperiod = \"-3 min\"\n", "cell[0].activation.period", -180.0,
     ">= 0.001"),
    ("[grid.activation]\nperiod = [16.7, -1.0]\n", "grid.activation.period[1]", -1.0,
     ">= 0.001"),
    ("[[cell]]\n[cell.activation]\nshear = -1.0\n", "cell[0].activation.shear", -1.0,
     ">= 0 and <= 10"),
    ("[[cell]]\n[cell.activation]\nwidth = 0.5\n", "cell[0].activation.width", 0.5,
     "<= wavelength/3 = 0.3333"),
    ("[[cell]]\n[cell.activation]\nwidth = 0.8\nwavelength = 2.0\n", "cell[0].activation.width",
     0.8, "<= wavelength/3 = 0.6667"),
    ("[[cell]]\n[cell.activation]\nwavelength = 0.5\n", "cell[0].activation.wavelength", 0.5,
     ">= 1 and <= 10"),
    ("[[cell]]\n[cell.activation]\ndirection = 0\n", "cell[0].activation.direction", 0,
     "+1 or -1"),
    ("[[cell]]\n[cell.activation]\nphase = 1.5\n", "cell[0].activation.phase", 1.5,
     ">= 0 and <= 1"),
    ("[[cell]]\n[cell.activation]\nkind = \"wave\"\n", "cell[0].activation.kind", "wave",
     "one of ('euglena', 'peranema', 'distigma', 'table', 'none')"),
    ("[[cell]]\nrest_shear = 0.0\n", "cell[0].activation.shear", 4.0,
     "allowed: rest_shear > 0, or compensate = false"),
    ("[[cell]]\nrest_shear = 0.3\n", "cell[0].activation.shear", 4.0,
     "must be >= 0 and <= 0.8"),
    # numerics: incompatible options and ranges
    ("[numerics]\ncycles = 0.123\n[[cell]]\n", "numerics.cycles", 0.123,
     "multiple of 1/steps_per_cycle = 0.01"),
    ("[numerics]\ncycles = 0.0\n[[cell]]\n", "numerics.cycles", 0.0, "> 0 and <= 10000"),
    ("[numerics]\noutput_every = 3\n[[cell]]\n", "numerics.output_every", 3,
     "allowed: 1, 2, 4, 5, 10, 20, 25, 50, 100"),
    ("[numerics]\nsteps_per_cycle = 20\ncycles = 0.5\noutput_every = 4\n[[cell]]\n",
     "numerics.output_every", 4, "allowed: 1, 2, 5, 10"),
    ("[numerics]\nsteps_per_cycle = 10\ncycles = 0.2\n[[cell]]\n", "numerics.output_every", 5,
     "allowed: 1, 2"),
    ("[numerics]\noutput_every = 0\n[[cell]]\n", "numerics.output_every", 0,
     "integer in [1, 1000000]"),
    ("[numerics]\nsteps_per_cycle = 2\n[[cell]]\n", "numerics.steps_per_cycle", 2,
     "integer in [4, 1000000]"),
    ("[numerics]\nn_el = 0\n[[cell]]\n", "numerics.n_el", 0, "integer in [4, 2048]"),
    ("[numerics]\nxtol = 0.0\n[[cell]]\n", "numerics.xtol", 0.0, "> 0 and <= 1"),
    ("[numerics]\ntranslation_rtol = 2.0\n[[cell]]\n", "numerics.translation_rtol", 2.0,
     "> 0 and <= 1"),
    ("[numerics]\nsolver = \"cg\"\n[[cell]]\n", "numerics.solver", "cg",
     "one of ('newton', 'lbfgs')"),
    ("[numerics]\nprecision = \"f16\"\n[[cell]]\n", "numerics.precision", "f16",
     "one of ('f64', 'f32')"),
    ("[numerics]\npole_grading = -0.1\n[[cell]]\n", "numerics.pole_grading", -0.1,
     ">= 0 and <= 1"),
    ("[numerics]\nlbfgs_history = 0\n[[cell]]\n", "numerics.lbfgs_history", 0,
     "integer in [1, 64]"),
]


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=1e-12)
    return a == b and type(a) is type(b)


def _check(e: ConfigError, field: str, value, allowed: str) -> None:
    assert e.field == field, str(e)
    assert _same(e.value, value), (e.value, value)
    msg = str(e)
    assert msg.startswith(f"{field} = "), msg
    assert repr(e.value) in msg, msg                  # names the value
    assert allowed in e.allowed, (allowed, e.allowed)  # and the allowed range


@pytest.mark.parametrize("text, field, value, allowed", TOML_CASES,
                         ids=[f"{i}-{c[1]}" for i, c in enumerate(TOML_CASES)])
def test_bad_toml(text, field, value, allowed):
    with pytest.raises(ConfigError) as ei:
        load_config(text)
    _check(ei.value, field, value, allowed)


# (a dataclass, what it validates as, field, value, allowed): the same checks without TOML
DATACLASS_CASES = [
    (Cell(D=NAN), "cell.D", NAN, "finite and > 0"),
    (Cell(a=-25.0), "cell.a", -25.0, "> 0"),
    (Cell(confinement=0.55), "cell.confinement", 0.55, ">= 0.5883"),
    (Cell(taper=-0.01), "cell.taper", -0.01, "must be 0 without a wall"),
    (Cell(wall_profile=WallProfile((0.0, 1.0), (4.5, 4.5)), confinement=1.0),
     "cell.confinement", 1.0, "must be none with a wall_profile"),
    (Cell(wall_profile=WallProfile((1.0, 0.0), (4.5, 4.5))), "cell.wall_profile.z[1]", 0.0,
     "strictly increasing"),
    (Cell(wall_profile=WallProfile((0.0, 1.0), (4.5, math.nan))), "cell.wall_profile.r[1]",
     NAN, "finite and > 0"),
    (Cell(wall_profile="profile.npz"), "cell.wall_profile", "profile.npz",
     "must be a WallProfile"),
    (WallProfile((0.0, 1.0, 2.0), (4.5, 4.5)), "wall_profile.r", "2 samples",
     "as many samples as z"),
    (Cell(activation=Activation(period=INF)), "cell.activation.period", INF, "finite"),
    (Cell(activation=Activation(width=0.34)), "cell.activation.width", 0.34,
     "<= wavelength/3"),
    (Activation(period=-1.0), "activation.period", -1.0, ">= 0.001"),
    (Activation(direction=True), "activation.direction", True, "+1 or -1"),
    (Numerics(output_every=7), "numerics.output_every", 7, "allowed: 1, 2, 4, 5"),
    (Numerics(cycles=1.005), "numerics.cycles", 1.005, "multiple of 1/steps_per_cycle"),
    (Numerics(n_gauss=1), "numerics.n_gauss", 1, "integer in [2, 32]"),
]


@pytest.mark.parametrize("obj, field, value, allowed", DATACLASS_CASES,
                         ids=[c[1] for c in DATACLASS_CASES])
def test_bad_dataclass(obj, field, value, allowed):
    with pytest.raises(ConfigError) as ei:
        obj.validate()
    _check(ei.value, field, value, allowed)


def test_case_count():
    assert len(TOML_CASES) + len(DATACLASS_CASES) >= 30
    assert len({c[0] for c in TOML_CASES}) == len(TOML_CASES)          # distinct inputs


def test_bounds_are_what_the_docstrings_say():
    """The plug rule and the bulge-width rule at and just inside their bounds."""
    c = Cell()
    n = c.shape_exponent          # the superellipse meridian [D10]: V = 2π a b² n/(n+1)
    assert c.rest_volume == pytest.approx(2.0 * math.pi * 30.0 * 4.5 ** 2 * n / (n + 1.0),
                                          rel=1e-14)
    assert c.min_confinement == pytest.approx(math.sqrt(n / (2.0 * (n + 1.0))), rel=1e-14)
    assert Cell(shape_exponent=2.0).rest_volume == pytest.approx(
        4.0 / 3.0 * math.pi * 30.0 * 4.5 ** 2, rel=1e-14)           # the prolate spheroid
    for cell in (Cell(), Cell(rest_shear_envelope=0.5), Cell(a=10.0, b=3.0, rest_shear=0.0)):
        d = cell.min_confinement
        r = d * cell.b
        assert cell.rest_volume / (math.pi * r * r) == pytest.approx(
            MAX_PLUG_LENGTH * 2.0 * cell.a, rel=1e-12)
        Cell(**{**_kw(cell), "confinement": d * (1 + 1e-9)}).validate()
        with pytest.raises(ConfigError):
            Cell(**{**_kw(cell), "confinement": d * (1 - 1e-9)}).validate()
    # the envelope's thin tips hold less volume (the prolate a = 25 µm: measured relaxed
    # 1517 µm³, docs D10)
    assert Cell(rest_shear_envelope=0.5, a=25.0, shape_exponent=2.0).rest_volume == \
        pytest.approx(1517.0, rel=0.02)
    Activation(width=1.0 / 3.0).validate()
    Activation(kind="peranema", width=1.0).validate()      # no images: any width in range
    Numerics(steps_per_cycle=10, cycles=0.2, output_every=2).validate()
    Numerics(steps_per_cycle=30, cycles=0.1, output_every=3).validate()  # 3.0000000000000004


def _kw(cell: Cell) -> dict:
    return {f: getattr(cell, f) for f in ("a", "b", "rest_shear", "rest_shear_envelope")}


def test_wide_bulge_rate_really_jumps():
    """Why width <= wavelength/3: the 4-image sum's rate jumps once a period beyond it."""
    import numpy as np
    from warp_metaboly.activation import bulge
    jumps = {}
    for w in (1.0 / 3.0, 0.5):
        act = Activation(width=w)
        s = np.array([0.5])                   # x mod Λ wraps at t = T/2 for σ = 1/2
        T = act.period
        tt = np.linspace(0.0, T, 4001)
        peak = max(abs(bulge(s, t, act)[1][0]) for t in tt)
        _, a = bulge(s, 0.5 * T * (1 - 1e-12), act)
        _, b = bulge(s, 0.5 * T * (1 + 1e-12), act)
        jumps[w] = abs(a[0] - b[0]) / peak
    assert jumps[1.0 / 3.0] < 1e-6 and jumps[0.5] > 1e-2, jumps


def test_simulate_refuses_bad_numerics_before_writing(tmp_path):
    from warp_metaboly.simulate import simulate
    store = tmp_path / "x.zarr"
    with pytest.raises(ConfigError) as ei:
        simulate([Cell()], Numerics(output_every=3), store=str(store), device="cpu")
    assert ei.value.field == "numerics.output_every"
    assert not store.exists()


# --------------------------------------------------------------------------- the CLI
CLI_BAD = [
    ("[[cell]]\nY = nan\n", "cell[0].Y"),
    ("[[cell]]\nconfinement = 0.5\n", "cell[0].confinement"),
    ("[[cell]]\ntaper = 0.02\n", "cell[0].taper"),
    ("[[cell]]\nrest_shear = 0.0\n", "cell[0].activation.shear"),     # was a traceback
    ("[numerics]\noutput_every = 3\n[[cell]]\n", "numerics.output_every"),
    ("[[cell]]\n[[cell]]\n[cell.activation]\nperiod = -1.0\n", "cell[1].activation.period"),
    ("[[cell]]\n[cell.wall_profile]\nz = [0.0, 0.0]\nr = [4.5, 4.5]\n",
     "cell[0].wall_profile.z[1]"),
]

GOOD = """
[numerics]
n_el = 6
steps_per_cycle = 10
cycles = 0.2
output_every = 2
squeeze_cycles = 0.0
ramp_cycles = 0.0

[[cell]]
name = "tube"
confinement = 1.0
"""


def _snapshot(root) -> dict:
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        rel = os.path.relpath(dirpath, root)
        out[("dir", rel)] = sorted(dirnames)
        for f in filenames:
            p = os.path.join(dirpath, f)
            with open(p, "rb") as fh:
                out[("file", os.path.join(rel, f))] = hashlib.sha256(fh.read()).hexdigest()
    return out


@pytest.mark.parametrize("bad, field", CLI_BAD, ids=[c[1] for c in CLI_BAD])
def test_cli_bad_config_exits_2_and_writes_nothing(tmp_path, capsys, bad, field):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(bad, encoding="utf-8")
    store = tmp_path / "store.zarr"
    assert main(["run", str(cfg), "--out", str(store), "--device", "cpu"]) == 2
    err = capsys.readouterr().err
    assert field in err, err
    assert not store.exists()
    assert sorted(os.listdir(tmp_path)) == ["bad.toml"]


@pytest.fixture(scope="module")
def complete_store(tmp_path_factory):
    d = tmp_path_factory.mktemp("complete")
    cfg = d / "good.toml"
    cfg.write_text(GOOD, encoding="utf-8")
    store = d / "store.zarr"
    assert main(["run", str(cfg), "--out", str(store), "--device", "cpu"]) == 0
    from warp_metaboly.store import read_store
    assert read_store(str(store))["attrs"]["complete"] is True
    return store


@pytest.mark.parametrize("flags", [[], ["--overwrite"], ["--resume"]],
                         ids=["plain", "overwrite", "resume"])
@pytest.mark.parametrize("bad, field", CLI_BAD[:4], ids=[c[1] for c in CLI_BAD[:4]])
def test_cli_bad_config_leaves_existing_store_unchanged(complete_store, tmp_path, capsys,
                                                         flags, bad, field):
    before = _snapshot(complete_store)
    assert any(k[0] == "file" for k in before) and len(before) > 3
    cfg = tmp_path / "bad.toml"
    cfg.write_text(bad, encoding="utf-8")
    capsys.readouterr()
    assert main(["run", str(cfg), "--out", str(complete_store), "--device", "cpu"] + flags) == 2
    assert field in capsys.readouterr().err
    assert _snapshot(complete_store) == before


def test_bench_work_precision_refuses_a_bad_confinement_before_compute(tmp_path, capsys):
    from warp_metaboly.cli import main
    out = tmp_path / "wp"
    assert main(["bench", "work-precision", "--confinement", "20", "--out", str(out),
                 "--device", "cpu"]) == 2
    err = capsys.readouterr().err
    assert "cell.confinement = 20.0" in err and "<= 10" in err
    assert not out.exists()


def test_bench_work_precision_refuses_a_reference_device_this_machine_lacks(tmp_path, capsys):
    from warp_metaboly.cli import main
    out = tmp_path / "wp"
    with pytest.raises(SystemExit) as stop:
        main(["bench", "work-precision", "--subset", "ci", "--out", str(out),
              "--device", "cpu", "--reference-device", "cuda:99"])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "--reference-device" in err and "'cuda:99'" in err and "allowed here: cpu" in err
    assert not out.exists()


@pytest.mark.parametrize("command", ["run", "sweep", "demo", "dry-run"])
@pytest.mark.parametrize("device", ["cuda:99", "gpu"])
def test_a_device_this_machine_lacks_is_refused_before_anything_is_written(
        command, device, tmp_path, capsys):
    from warp_metaboly.cli import main
    cfg = tmp_path / "c.toml"
    cfg.write_text("[[cell]]\nconfinement = 1.0\n")
    out = tmp_path / "out.zarr"
    argv = {"run": ["run", str(cfg), "--out", str(out)],
            "sweep": ["sweep", str(cfg), "--out", str(out)],
            "dry-run": ["sweep", str(cfg), "--out", str(out), "--dry-run"],
            "demo": ["demo", "--out", str(out)]}[command] + ["--device", device]
    try:
        rc = main(argv)
    except SystemExit as e:
        rc = e.code
    err = capsys.readouterr().err
    assert rc == 2 and f"device = {device!r}" in err and "allowed here: cpu" in err
    assert not out.exists()


@pytest.mark.parametrize("value", ["0", "-0.01", "0.6", "nan"])
def test_demo_speed_rtol_out_of_range_is_refused_before_anything_is_written(
        value, tmp_path, capsys):
    from warp_metaboly.cli import main
    out = tmp_path / "demo"
    rc = main(["demo", "--speed-rtol", value, "--out", str(out), "--device", "cpu"])
    err = capsys.readouterr().err
    assert rc == 2 and "demo --speed-rtol" in err and "> 0 and <= 0.5" in err, err
    assert not out.exists()
