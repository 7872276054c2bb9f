"""warp_metaboly.config: TOML run configs → validated RunConfig."""
import dataclasses
import math
import tomllib

import pytest

from warp_metaboly.config import (RunConfig, config_from_dict, demo_config, dump_toml,
                                  load_config)
from warp_metaboly.params import Activation, Cell, ConfigError, Numerics


def test_demo_config():
    cfg = demo_config()
    assert isinstance(cfg, RunConfig)
    assert [c.confinement for c in cfg.cells] == [0.875, 1.0, 1.375, 1.8, None]
    assert cfg.cells == [Cell(confinement=d) for d in (0.875, 1.0, 1.375, 1.8, None)]
    assert all(c.activation == Activation() for c in cfg.cells)
    assert cfg.numerics == Numerics(n_el=20, steps_per_cycle=100, cycles=3.0)
    assert len(cfg.names) == 5 == len(set(cfg.names))
    assert cfg.device is None
    assert math.isinf(cfg.cells[-1].capillary_radius)


MINIMAL = """
[[cell]]
confinement = 1.0
"""


def test_minimal_and_defaults_filled_in_raw():
    cfg = load_config(MINIMAL)
    assert cfg.cells == [Cell(confinement=1.0)] and cfg.names == ["cell0"]
    assert cfg.numerics == Numerics()
    raw = cfg.raw
    assert raw["device"] == "auto"
    assert set(raw["numerics"]) == {f.name for f in dataclasses.fields(Numerics)}
    (c,) = raw["cell"]
    assert set(c) == {"name"} | {f.name for f in dataclasses.fields(Cell)}
    assert set(c["activation"]) == {f.name for f in dataclasses.fields(Activation)}
    assert c["motor_v_eps"] == "none"


def test_confinement_none_string_and_omitted():
    cfg = load_config('[[cell]]\nconfinement = "none"\n[[cell]]\nname = "x"\n')
    assert [c.confinement for c in cfg.cells] == [None, None]
    assert cfg.names == ["cell0", "x"]


def test_units_are_converted_before_validation():
    cfg = load_config("""
[defaults]
mu_bar = "10 s/m"
[[cell]]
zeta = {value = 5e16, unit = "N*s/m^5"}
a = "25e-6 m"
[cell.activation]
period = "0.25 min"
[[cell]]
zeta = "1e17 N·s/m⁵"
Y = {value = 0.4, unit = "N/m"}
""")
    c0, c1 = cfg.cells
    assert c0.zeta == 5e-5 and c1.zeta == 1e-4
    assert c0.mu_bar == c1.mu_bar == pytest.approx(1e-5)
    assert c0.a == pytest.approx(25.0) and c0.activation.period == 15.0
    assert c1.Y == pytest.approx(400.0)


def test_integers_for_float_fields_become_floats():
    cfg = load_config("[numerics]\ncycles = 3\n[[cell]]\nY = 400\n")
    assert type(cfg.numerics.cycles) is float and type(cfg.cells[0].Y) is float
    assert type(cfg.raw["cell"][0]["Y"]) is float


def test_grid_times_cells_order_and_labels():
    cfg = load_config("""
[defaults]
zeta = 1e-4
[[cell]]
name = "ref"
[[cell]]
mu_bar = 2e-5
[grid]
confinement = [0.875, "none"]
[grid.activation]
period = [10.0, 15.0]
""")
    assert cfg.n_cells == 8
    assert cfg.names[:4] == ["ref, confinement=0.875, activation.period=10",
                             "ref, confinement=0.875, activation.period=15",
                             "ref, confinement=none, activation.period=10",
                             "ref, confinement=none, activation.period=15"]
    assert cfg.names[4].startswith("cell1, confinement=0.875")
    assert [(c.confinement, c.activation.period) for c in cfg.cells[:4]] == \
        [(0.875, 10.0), (0.875, 15.0), (None, 10.0), (None, 15.0)]
    assert all(c.zeta == 1e-4 for c in cfg.cells)
    assert [c.mu_bar for c in cfg.cells] == [1e-5] * 4 + [2e-5] * 4


def test_grid_only_and_replicates():
    cfg = load_config("[grid]\nconfinement = [1.0, 1.8]\nmu_bar = [1e-5, 1e-4]\n")
    assert cfg.n_cells == 4
    assert cfg.names[1] == "confinement=1, mu_bar=0.0001"
    assert cfg.cells[1] == Cell(confinement=1.0, mu_bar=1e-4)
    cfg = load_config('[[cell]]\nname = "a"\nreplicates = 3\n[[cell]]\nname = "b"\n')
    assert cfg.names == ["a #0", "a #1", "a #2", "b"]
    assert cfg.cells[0] == cfg.cells[2] == Cell()


def _err(text_or_dict):
    with pytest.raises(ConfigError) as e:
        if isinstance(text_or_dict, str):
            load_config(text_or_dict)
        else:
            config_from_dict(text_or_dict)
    return e.value


@pytest.mark.parametrize("text, field, value", [
    ("foo = 1\n[[cell]]\n", "foo", 1),
    ("[numerics]\nn_el = 16.0\n[[cell]]\n", "numerics.n_el", 16.0),
    ("[numerics]\nn_eel = 16\n[[cell]]\n", "numerics.n_eel", 16),
    ("[numerics]\nsolver = \"bfgs\"\n[[cell]]\n", "numerics.solver", "bfgs"),
    ("[[cell]]\n[[cell]]\n[[cell]]\n[cell.activation]\nperiod = -1.0\n",
     "cell[2].activation.period", -1.0),
    ("[[cell]]\n[[cell]]\nY = nan\n", "cell[1].Y", None),
    ("[[cell]]\nzeta = inf\n", "cell[0].zeta", math.inf),
    ("[[cell]]\nY = \"big\"\n", "cell[0].Y", "big"),
    ("[[cell]]\nY = true\n", "cell[0].Y", True),
    ("[[cell]]\nzeta = \"5e16 Pa\"\n", "cell[0].zeta", "5e16 Pa"),
    ("[[cell]]\nzeta = {value = 1, unit = \"furlong\"}\n", "cell[0].zeta.unit", "furlong"),
    ("[[cell]]\nconfinement = 0.1\n", "cell[0].confinement", 0.1),
    ("[[cell]]\nconfinement = \"wide\"\n", "cell[0].confinement", "wide"),
    ("[[cell]]\nfoo = 1\n", "cell[0].foo", 1),
    ("[[cell]]\n[cell.activation]\nkind = \"wobble\"\n", "cell[0].activation.kind",
     "wobble"),
    ("[[cell]]\n[cell.activation]\nspeed = 1\n", "cell[0].activation.speed", 1),
    ("[[cell]]\nactivation = 3\n", "cell[0].activation", 3),
    ("[[cell]]\nreplicates = 0\n", "cell[0].replicates", 0),
    ("[[cell]]\nname = 7\n", "cell[0].name", 7),
    ("[defaults]\nzeta = -1.0\n[[cell]]\n", "defaults.zeta", -1.0),
    ("[defaults]\nname = \"x\"\n[[cell]]\n", "defaults.name", "x"),
    ("[grid]\nmu_bar = [1e-5, -1.0]\n", "grid.mu_bar[1]", -1.0),
    ("[grid]\nmu_bar = 1e-5\n", "grid.mu_bar", 1e-5),
    ("[grid]\nmu_bar = []\n", "grid.mu_bar", []),
    ("[grid]\nmu_bar = [1e-5, 1e-5]\n", "grid.mu_bar[1]", 1e-5),
    ("[grid]\nreplicates = [1]\n", "grid.replicates", [1]),
    ("[grid.activation]\nperiod = [10.0, 0.0]\n", "grid.activation.period[1]", 0.0),
    ("device = \"gpu\"\n[[cell]]\n", "device", "gpu"),
    ("[cell]\nY = 1.0\n", "cell", None),
    ("description = 1\n[[cell]]\n", "description", 1),
    ("", "cell", None),
    ("[numerics]\n", "cell", None),
    ("[[cell]\n", "(toml)", "<text>"),
])
def test_errors_name_the_dotted_path(text, field, value):
    e = _err(text)
    assert e.field == field, str(e)
    if value is not None and not (isinstance(value, float) and math.isnan(value)):
        assert e.value == value
    assert e.allowed


def test_error_message_has_range():
    e = _err("[[cell]]\n[[cell]]\n[[cell]]\n[cell.activation]\nperiod = 1e9\n")
    assert e.field == "cell[2].activation.period" and "<= 100000" in e.allowed
    assert "cell[2].activation.period = 1000000000.0" in str(e)


def test_cross_field_errors_point_to_the_source():
    # motor_v_eps above the cell's own v_max (set in the cell): the cell entry is named
    e = _err("[defaults]\nmotor_v_eps = 0.4\n[[cell]]\nname = \"x\"\nv_max = 0.3\n")
    assert e.field.endswith("motor_v_eps") and "<= 0.3" in e.allowed
    e = _err("[defaults]\nb = 35.0\n[[cell]]\nname = \"x\"\n")
    assert e.field == "defaults.b" and "'x'" in e.allowed
    e = _err("[[cell]]\ndelta = 2.0\n[grid]\nconfinement = [0.875, \"none\"]\n")
    assert e.field == "cell[0].delta" and "cell 0" in e.allowed


def test_conflicts_and_duplicates():
    e = _err("[[cell]]\nmu_bar = 1e-5\n[grid]\nmu_bar = [1e-5, 1e-4]\n")
    assert e.field == "cell[0].mu_bar" and "grid.mu_bar" in e.allowed
    e = _err('[[cell]]\nname = "a"\n[[cell]]\nname = "a"\n')
    assert e.field == "cell[1].name"
    e = _err('[[cell]]\nname = "cell1"\n[[cell]]\n')
    assert e.field == "cell[1].name"


def test_config_from_dict_rejects_non_tables():
    assert _err({"numerics": 3, "cell": [{}]}).field == "numerics"
    assert _err({"cell": [3]}).field == "cell[0]"
    assert _err({"cell": 3}).field == "cell"
    assert _err([1]).field == "(config)"


def test_load_from_path(tmp_path):
    p = tmp_path / "run.toml"
    p.write_text('device = "cuda:1"\n' + MINIMAL, encoding="utf-8")
    assert load_config(p).device == "cuda:1"
    assert load_config(str(p)) == load_config(p)
    with pytest.raises(FileNotFoundError):
        load_config(str(tmp_path / "missing.toml"))


COMPLEX = """
description = "line one\\nline \\"two\\" — µ"
device = "cpu"
[numerics]
n_el = 8
cycles = 0.5
xtol = "1e-4 nm"
[defaults]
zeta = "5e16 N*s/m^5"
motor_v_eps = 1e-4
[defaults.activation]
direction = -1
[[cell]]
name = "quote\\" \\\\ tab\\t é"
replicates = 2
[[cell]]
confinement = 1.375
mu_bar = {value = 100, unit = "s/m"}
[cell.activation]
kind = "none"
[grid]
K = [1.0, 2.0]
"""


@pytest.mark.parametrize("cfg", [demo_config(), load_config(COMPLEX), load_config(MINIMAL)],
                         ids=["demo", "complex", "minimal"])
def test_round_trip(cfg):
    text = dump_toml(cfg.raw)
    again = load_config(text)
    assert again == cfg
    assert again.raw == cfg.raw and again.names == cfg.names and again.cells == cfg.cells
    assert dump_toml(again.raw) == text


def test_complex_values():
    cfg = load_config(COMPLEX)
    assert cfg.device == "cpu" and cfg.numerics.xtol == pytest.approx(1e-7)
    assert cfg.n_cells == 6
    assert cfg.names[0] == 'quote" \\ tab\t é, K=1 #0'
    assert cfg.cells[0].motor_v_eps == 1e-4 and cfg.cells[0].activation.direction == -1
    assert cfg.cells[-1].activation.kind == "none" and cfg.cells[-1].mu_bar == 1e-4
    assert cfg.raw["description"].startswith("line one\n")


def test_dump_toml_generic():
    d = {"a": 1, "b": -2.5e-300, "c": "x\x7f\x01\"", "inf": math.inf, "ninf": -math.inf,
         "t": True, "arr": [1, 2.0, "s", [3]], "empty": [], "inline": [{"x": 1}, 2],
         "tbl": {"k": 1, "sub": {"deep key": "v"}}, "aot": [{"p": 1, "q": {"r": 2}}, {"p": 3}],
         "weird.key": 0}
    back = tomllib.loads(dump_toml(d))
    assert back == d
    n = tomllib.loads(dump_toml({"n": math.nan}))["n"]
    assert math.isnan(n)
    with pytest.raises(TypeError):
        dump_toml({"x": None})


def test_every_float_field_has_a_quantity():
    from warp_metaboly import units
    from warp_metaboly.config import FIELD_QUANTITIES, _KINDS
    floats = {(c, f) for c, kinds in _KINDS.items() for f, (base, _) in kinds.items()
              if base == "float"}
    assert floats == set(FIELD_QUANTITIES)
    assert set(FIELD_QUANTITIES.values()) <= set(units.QUANTITIES)
