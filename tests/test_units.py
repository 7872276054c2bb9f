"""warp_metaboly.units: the conversion layer into µm, s, nN."""
import math

import numpy as np
import pytest

from warp_metaboly import units
from warp_metaboly.params import ConfigError
from warp_metaboly.units import from_kernel, parse_quantity, to_kernel


def test_brief_checks():
    # docs: zeta 5e16 N·s/m^5 = 5e-5 nN·s/µm^5; exact thanks to the rational factors
    assert to_kernel(5e16, "N*s/m^5") == 5e-5
    assert to_kernel(1e4, "Pa*s/m") == 1e-5            # mu_wall
    assert to_kernel(1e5, "Pa*s/m") == 1e-4
    assert to_kernel(10, "MPa") * to_kernel(40, "nm") == pytest.approx(400.0, rel=1e-15)
    assert to_kernel(1e-3, "Pa*s") == 1e-6               # water


@pytest.mark.parametrize("unit, si_factor, kernel_per_si", [
    # independent derivation: 1 m = 1e6 um, 1 N = 1e9 nN, 1 s = 1 s
    ("m", 1.0, 1e6), ("N", 1.0, 1e9), ("Pa", 1.0, 1e9 / 1e12), ("N/m", 1.0, 1e9 / 1e6),
    ("J", 1.0, 1e9 * 1e6), ("Pa*s/m", 1.0, 1e9 / 1e12 / 1e6), ("N*s/m^5", 1.0, 1e9 / 1e30),
    ("N/m^5", 1.0, 1e9 / 1e30), ("Pa*s", 1.0, 1e9 / 1e12), ("s/m", 1.0, 1e-6),
    ("m/s", 1.0, 1e6), ("N*s/m", 1.0, 1e9 / 1e6), ("m^3/s", 1.0, 1e18), ("m^2", 1.0, 1e12),
    ("pN*nm", 1.0, 1e-3 * 1e-3), ("min", 1.0, 60.0), ("ms", 1.0, 1e-3), ("mm", 1.0, 1e3),
    ("pN", 1.0, 1e-3), ("nN*um", 1.0, 1.0), ("nN*s/um^3", 1.0, 1.0),
])
def test_factors_match_dimensional_analysis(unit, si_factor, kernel_per_si):
    assert to_kernel(si_factor, unit) == pytest.approx(kernel_per_si, rel=1e-14)


def test_kernel_units_have_factor_one_and_every_unit_round_trips():
    for q, ku in units.QUANTITIES.items():
        assert to_kernel(1.0, ku, q) == 1.0
    for u in units.known_units():
        x = 3.7e-2
        assert from_kernel(to_kernel(x, u), u) == pytest.approx(x, rel=1e-15)


def test_kT():
    assert to_kernel(1, "kT") == pytest.approx(4.141947e-6)      # 4.14 pN·nm
    assert to_kernel(1, "kT") == pytest.approx(to_kernel(4.141947, "pN*nm"))


@pytest.mark.parametrize("spelling", ["N*s/m^5", "N·s/m⁵", "N s/m^5", " N * s / m**5 ",
                                      "N×s/m⁵"])
def test_spellings(spelling):
    assert to_kernel(5e16, spelling) == 5e-5


def test_micro_sign_and_greek_mu():
    assert to_kernel(2.0, "µm") == to_kernel(2.0, "μm") == to_kernel(2.0, "um") == 2.0
    assert to_kernel(1.0, "nN·s/µm⁵") == 1.0


def test_arrays():
    out = to_kernel(np.array([1e16, 5e16]), "N*s/m^5")
    np.testing.assert_allclose(out, [1e-5, 5e-5], rtol=1e-15)


def test_parse_quantity_forms():
    assert parse_quantity(5e-5) == 5e-5
    assert parse_quantity(3) == 3.0 and isinstance(parse_quantity(3), float)
    assert parse_quantity({"value": 5e16, "unit": "N*s/m^5"}) == 5e-5
    assert parse_quantity("5e16 N*s/m^5") == 5e-5
    assert parse_quantity("5e16N*s/m^5") == 5e-5
    assert parse_quantity("10 s/m", "inverse_velocity") == pytest.approx(1e-5)
    assert parse_quantity("1.5 min", "time") == 90.0
    assert parse_quantity("-2 um") == -2.0
    assert math.isinf(parse_quantity("inf um"))


def test_unknown_unit_names_it_and_lists_known():
    with pytest.raises(ConfigError) as e:
        to_kernel(1.0, "furlong")
    assert "furlong" in str(e.value) and "'N*s/m^5'" in str(e.value)
    with pytest.raises(ConfigError) as e:
        parse_quantity("3 parsec", "length", field="cell[0].a")
    assert e.value.field == "cell[0].a" and "'nm'" in e.value.allowed
    assert "'Pa'" not in e.value.allowed          # only the length units are listed


def test_wrong_quantity_is_rejected():
    with pytest.raises(ConfigError, match="measures pressure"):
        parse_quantity("5e16 Pa", "hydraulic_resistance", field="zeta")


@pytest.mark.parametrize("bad", [True, None, [1, "m"], {"value": 1}, {"value": 1, "unit": "m",
                                 "x": 2}, {"value": "1", "unit": "m"}, "5e16", "abc m", ""])
def test_parse_quantity_rejects(bad):
    with pytest.raises(ConfigError):
        parse_quantity(bad, field="f")


def test_to_kernel_rejects_non_numbers():
    with pytest.raises(ConfigError):
        to_kernel("1", "m")
    with pytest.raises(ConfigError):
        to_kernel(True, "m")
