"""Cart files (TOML, SI units), their validation, and conversion to non-dimensional groups
(docs/model.md, "Non-dimensional form")."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import UserError
from ..schema import ANY, NON_NEGATIVE, POSITIVE, REQUIRED, Key, check, schema, validate
from .effects import EFFECT_BY_KEY
from .groups import OPTIONAL_GROUPS, Groups
from .units import Units

STANDARD_GRAVITY = 9.81


def _effect_key(key: str, unit: str, meaning: str) -> Key:
    """An effect's cart key: its range and neutral default from the effects registry."""
    e = EFFECT_BY_KEY[key]
    return Key("number", f"{meaning} (effect {e.name})", unit, e.range, e.neutral)


#: Every key of a cart file: type, SI unit, range, default and meaning (`ndsweep.schema`);
#: the README's cart reference is this table.
CART_SCHEMA: dict[str, Key] = {
    "mass": Key("number", "cart mass m", "kg", POSITIVE),
    "wheelbase": Key("number", "wheelbase b, front to rear wheel centre (> 2r)", "m", POSITIVE),
    "wheel_radius": Key("number", "undeformed wheel radius r", "m", POSITIVE),
    "cm_behind": Key("number", "centre of mass behind the front wheel centre, c_x (< b)", "m", ANY),
    "cm_above": Key("number", "centre of mass above the front wheel centre, c_y", "m", ANY),
    "pitch_inertia": Key("number", "pitch inertia about the centre of mass, I", "kg m^2", POSITIVE),
    "k_radial": Key("number", "radial tire stiffness at the corner, k_c", "N/m", POSITIVE),
    "k_vertical": Key("number", "vertical tire stiffness on the floor, k_v", "N/m", POSITIVE),
    "damping": Key("number", "damping of both tire dampers, k_d", "N s/m", NON_NEGATIVE),
    "preload": Key("number", "preload torque T_pre before the input starts", "N m", NON_NEGATIVE),
    "gravity": Key("number", "gravitational acceleration g", "m/s^2", POSITIVE, STANDARD_GRAVITY),
    "wheel_inertia": Key(
        "number",
        "spin inertia of the driven wheel about its axle, J_w (0: the paper's massless "
        "wheel; the paper's wheel has about 8e-4)",
        "kg m^2",
        NON_NEGATIVE,
        OPTIONAL_GROUPS["Jw_mb2"],  # 0 scales to 0
    ),
    # the contact model (docs/model.md, "Contacts with friction")
    "corner_friction": _effect_key(
        "corner_friction",
        "-",
        "friction coefficient of tire on step corner, mu_corner (inf: no slip)",
    ),
    "floor_friction": Key(
        "number",
        "friction coefficient of tire on the lower floor, mu_floor (0: the paper's "
        "frictionless floor)",
        "-",
        NON_NEGATIVE,
        OPTIONAL_GROUPS["mu_floor"],
    ),
    "approach_speed": Key(
        "number",
        "speed v0 at which the wheel rolls into the corner (0: at rest against it)",
        "m/s",
        NON_NEGATIVE,
        OPTIONAL_GROUPS["v0_gb"],  # 0 scales to 0
    ),
    # optional effects (ndsweep.effects); the defaults are neutral: the paper's model
    "friction_torque": _effect_key(
        "friction_torque", "N m", "Coulomb friction torque of the drive T_c"
    ),
    "drive_efficiency": _effect_key("drive_efficiency", "-", "drivetrain efficiency eta"),
    "motor_lag": _effect_key("motor_lag", "s", "first-order lag tau of the applied torque"),
    "tire_stiffening": _effect_key(
        "tire_stiffening", "-", "tire stiffening beta: radial force k_c c (1 + beta c/r)"
    ),
    "name": Key("text", "a label", default=""),
}
#: The numeric cart keys, their SI units and meaning.
CART_KEYS = {k: (key.unit, key.meaning) for k, key in CART_SCHEMA.items() if key.kind == "number"}
#: Keys that may be left out, with their defaults (an effect's is its neutral value).
OPTIONAL_DEFAULTS = {
    k: key.default
    for k, key in CART_SCHEMA.items()
    if key.kind == "number" and key.default is not REQUIRED
}


def _cart_rules(c: Any) -> None:
    """The rules between cart keys."""
    if c.wheelbase <= 2 * c.wheel_radius:
        raise ValueError(
            f"cart key 'wheelbase' ({c.wheelbase} m) is too short for the geometry: "
            f"it must exceed two wheel radii ({2 * c.wheel_radius} m)"
        )
    if not c.cm_behind < c.wheelbase:
        raise ValueError(
            f"cart key 'cm_behind' ({c.cm_behind} m) must be less than the wheelbase "
            f"({c.wheelbase} m): the centre of mass would lie behind the rear wheel"
        )


CART_MODEL = schema("CartFile", CART_SCHEMA, noun="cart key", check=_cart_rules)
#: The group each cart key becomes, and the kind of quantity it is (`Units`). The mass,
#: wheelbase and g are the units themselves; the wheel radius enters as b/r and h/r.
CART_GROUPS = {
    "cm_behind": ("cx_b", "length"),
    "cm_above": ("cy_b", "length"),
    "k_radial": ("K", "stiffness"),
    "k_vertical": ("K_v", "stiffness"),
    "damping": ("D", "damping"),
    "pitch_inertia": ("I_mb2", "inertia"),
    "wheel_inertia": ("Jw_mb2", "inertia"),
    "corner_friction": ("mu_corner", "none"),
    "floor_friction": ("mu_floor", "none"),
    "approach_speed": ("v0_gb", "velocity"),
    "preload": ("preload_mgb", "torque"),
    "friction_torque": ("friction_mgb", "torque"),
    "tire_stiffening": ("stiffening", "none"),
    "drive_efficiency": ("efficiency", "none"),
    "motor_lag": ("lag", "time"),
}


@dataclasses.dataclass(frozen=True)
class Cart:
    """A dimensional cart (SI units). Construct with `Cart(...)` or `load_cart(path)`;
    the constructor validates every field."""

    mass: float
    wheelbase: float
    wheel_radius: float
    cm_behind: float
    cm_above: float
    pitch_inertia: float
    k_radial: float
    k_vertical: float
    damping: float
    preload: float
    gravity: float = OPTIONAL_DEFAULTS["gravity"]
    wheel_inertia: float = OPTIONAL_DEFAULTS["wheel_inertia"]
    corner_friction: float = OPTIONAL_DEFAULTS["corner_friction"]
    floor_friction: float = OPTIONAL_DEFAULTS["floor_friction"]
    approach_speed: float = OPTIONAL_DEFAULTS["approach_speed"]
    friction_torque: float = OPTIONAL_DEFAULTS["friction_torque"]
    drive_efficiency: float = OPTIONAL_DEFAULTS["drive_efficiency"]
    motor_lag: float = OPTIONAL_DEFAULTS["motor_lag"]
    tire_stiffening: float = OPTIONAL_DEFAULTS["tire_stiffening"]
    name: str = ""

    def __post_init__(self):
        valid = check(CART_MODEL, {**self.to_dict(), "name": self.name})
        for key in CART_KEYS:
            object.__setattr__(self, key, float(getattr(valid, key)))

    @property
    def units(self) -> Units:
        """The units of the non-dimensional form: mass m, length b, gravity g."""
        return Units(mass=self.mass, length=self.wheelbase, gravity=self.gravity)

    def replace(self, **changes: Any) -> Cart:
        """A copy with some keys changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, float]:
        """Every numeric cart key and its value."""
        return {k: getattr(self, k) for k in CART_KEYS}


def check_step_height(cart: Cart, step_height: float) -> None:
    """Raise UserError unless 0 < h < r."""
    if not math.isfinite(step_height) or step_height <= 0:
        raise UserError(f"step_height must be positive, got {step_height}")
    if step_height >= cart.wheel_radius:
        raise UserError(
            f"step_height ({step_height} m) must be less than wheel_radius "
            f"({cart.wheel_radius} m): the model only holds for h < r"
        )


def group_values(cart: Cart, step_height: float, clamp_floor: bool = False) -> dict[str, float]:
    """The non-dimensional groups of a cart on a step of height `step_height` [m], as
    plain numbers by group name (`to_groups` makes them a `Groups`)."""
    check_step_height(cart, step_height)
    u = cart.units
    return dict(
        h_r=step_height / cart.wheel_radius,
        b_r=cart.wheelbase / cart.wheel_radius,
        **{g: u.to_nd(getattr(cart, key), kind) for key, (g, kind) in CART_GROUPS.items()},
        clamp_floor=1.0 if clamp_floor else 0.0,
    )


def to_groups(cart: Cart, step_height: float, clamp_floor: bool = False) -> Groups:
    """The non-dimensional groups of a cart on a step of height `step_height` [m]."""
    return Groups(**group_values(cart, step_height, clamp_floor))


def batch_groups(values: Sequence[dict[str, float]]) -> Groups:
    """One batched `Groups` of many designs' `group_values`: the same numbers as stacking
    their `to_groups`, made with one array per group instead of one per design and group
    (a fit's round has hundreds of designs)."""
    return Groups(**{k: np.array([v[k] for v in values], dtype=np.float64) for k in values[0]})


def from_groups(
    groups: Groups, mass: float, wheelbase: float, gravity: float = STANDARD_GRAVITY
) -> tuple[Cart, float]:
    """A dimensional cart and step height [m] with the given groups, mass, wheelbase and g.

    Returns:
        (cart, step_height)
    """
    gd = groups.as_dict()
    u = Units(mass=mass, length=wheelbase, gravity=gravity)
    r = wheelbase / gd["b_r"]
    cart = Cart(
        mass=mass,
        wheelbase=wheelbase,
        wheel_radius=r,
        gravity=gravity,
        **{key: u.to_si(gd[g], kind) for key, (g, kind) in CART_GROUPS.items()},
    )
    return cart, gd["h_r"] * r


def parse_cart_dict(data: dict, source: str = "cart") -> Cart:
    """Build a Cart from a dict of TOML keys (validated by `CART_MODEL`: one line naming
    the file, the key, the value and what was expected)."""
    valid = validate(CART_MODEL, data, source)
    return Cart(**valid.model_dump())


def load_cart(path: str | Path, overrides: dict | None = None) -> Cart:
    """Read and validate a TOML cart file; `overrides` (key -> value) replace file values."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UserError(f"cart file not found: {path}") from None
    except UnicodeDecodeError as err:
        raise UserError(
            f"{path}: not a text file in UTF-8 ({err.reason} at byte {err.start})"
        ) from None
    except tomllib.TOMLDecodeError as err:
        raise UserError(f"{path}: not valid TOML ({err})") from None
    data.update(overrides or {})
    return parse_cart_dict(data, source=str(path))
