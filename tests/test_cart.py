"""Cart files, validation and the non-dimensional groups."""

import math

import pytest

import ndsweep
from ndsweep import Cart, UserError

from .helpers import GOOD, toml


def write(tmp_path, text):
    f = tmp_path / "cart.toml"
    f.write_text(text)
    return f


def test_paper_cart_has_table_i_values(cart):
    assert cart.mass == 20.64 and cart.wheelbase == 0.477 and cart.wheel_radius == 0.0738
    p = ndsweep.to_groups(cart, 0.016)
    assert float(p.K) == pytest.approx(146, rel=1e-5)
    assert float(p.D) == pytest.approx(200 * math.sqrt(0.477 / 9.81) / 20.64, rel=1e-12)
    assert cart.preload == 0.73


@pytest.mark.parametrize(
    "key, value",
    [
        ("mass", 0.0),
        ("mass", -1.0),
        ("k_radial", 0.0),
        ("k_vertical", -5.0),
        ("pitch_inertia", 0.0),
        ("wheelbase", 0.1),
        ("damping", -1.0),
        ("cm_behind", 0.6),
        ("gravity", 0.0),
    ],
)
def test_impossible_cart_names_the_key(tmp_path, key, value):
    with pytest.raises(UserError, match=f"'{key}'"):
        ndsweep.load_cart(write(tmp_path, toml({**GOOD, key: value})))


def test_unknown_and_missing_keys(tmp_path):
    with pytest.raises(UserError, match="unknown cart key 'masss'"):
        ndsweep.load_cart(write(tmp_path, toml({**GOOD, "masss": 3.0})))
    d = dict(GOOD)
    del d["damping"]
    with pytest.raises(UserError, match="missing cart key 'damping'"):
        ndsweep.load_cart(write(tmp_path, toml(d)))
    with pytest.raises(UserError, match="not valid TOML"):
        ndsweep.load_cart(write(tmp_path, "mass = = 3"))
    with pytest.raises(UserError, match=r"cart key 'mass' = 'heavy': expected a number > 0 \[kg\]"):
        ndsweep.load_cart(write(tmp_path, toml({**GOOD, "mass": "heavy"})))


@pytest.mark.parametrize("h", [0.0, -0.01, 0.0738, 0.1])
def test_impossible_step(h):
    with pytest.raises(UserError, match="step_height"):
        ndsweep.to_groups(Cart(**GOOD), h)


def test_groups_round_trip():
    cart = Cart(**GOOD)
    p = ndsweep.to_groups(cart, 0.016)
    back, h = ndsweep.from_groups(p, mass=cart.mass, wheelbase=cart.wheelbase)
    assert h == pytest.approx(0.016, rel=1e-12)
    for k in ndsweep.CART_KEYS:
        assert getattr(back, k) == pytest.approx(getattr(cart, k), rel=1e-12), k
    # A different mass and size with the same groups.
    other, h2 = ndsweep.from_groups(p, mass=3.0, wheelbase=0.2, gravity=1.62)
    q = ndsweep.to_groups(other, h2)
    for n in ndsweep.GROUP_NAMES:
        assert float(getattr(q, n)) == pytest.approx(float(getattr(p, n)), rel=1e-12), n
