"""Cart files (TOML, SI units), their validation, and conversion to non-dimensional groups
(docs/model.md, "Non-dimensional form")."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

from ..errors import UserError
from .effects import EFFECT_BY_KEY
from .groups import OPTIONAL_GROUPS, Groups
from .units import Units

#: Cart keys, their SI units and a one-line meaning (used for validation and messages).
CART_KEYS = {
    "mass": ("kg", "cart mass m"),
    "wheelbase": ("m", "wheelbase b (front to rear wheel centre)"),
    "wheel_radius": ("m", "undeformed wheel radius r"),
    "cm_behind": ("m", "centre of mass behind the front wheel centre, c_x"),
    "cm_above": ("m", "centre of mass above the front wheel centre, c_y"),
    "pitch_inertia": ("kg m^2", "pitch inertia about the centre of mass, I"),
    "k_radial": ("N/m", "radial tire stiffness at the corner, k_c"),
    "k_vertical": ("N/m", "vertical tire stiffness on the floor, k_v"),
    "damping": ("N s/m", "damping of both tire dampers, k_d"),
    "preload": ("N m", "preload torque T_pre before the input starts"),
    "gravity": ("m/s^2", "gravitational acceleration g"),
    "wheel_inertia": ("kg m^2", "spin inertia of the driven wheel about its axle, J_w"),
    # the contact model (docs/model.md, "Contacts with friction")
    "corner_friction": (
        "-",
        "friction coefficient of tire on step corner, mu_corner (inf: no slip)",
    ),
    "floor_friction": ("-", "friction coefficient of tire on the lower floor, mu_floor"),
    "approach_speed": ("m/s", "speed v0 at which the wheel rolls into the corner"),
    # optional effects (ndsweep.effects); the defaults are neutral: the paper's model
    "friction_torque": ("N m", "Coulomb friction torque of the drive T_c (drivetrain_friction)"),
    "drive_efficiency": ("-", "drivetrain efficiency eta, 0 < eta <= 1 (drivetrain_efficiency)"),
    "motor_lag": ("s", "first-order lag tau of the applied torque (motor_lag)"),
    "tire_stiffening": ("-", "tire stiffening beta: k_c c (1 + beta c/r) (tire_stiffening)"),
}
STANDARD_GRAVITY = 9.81
#: Keys that may be left out, with their defaults (an effect's is its neutral value).
OPTIONAL_DEFAULTS = {
    "gravity": STANDARD_GRAVITY,
    "wheel_inertia": OPTIONAL_GROUPS["Jw_mb2"],  # the paper's massless wheel (0 scales to 0)
    "corner_friction": OPTIONAL_GROUPS["mu_corner"],  # no slip (dimensionless)
    "floor_friction": OPTIONAL_GROUPS["mu_floor"],  # frictionless floor (dimensionless)
    "approach_speed": OPTIONAL_GROUPS["v0_gb"],  # standing start (0 scales to 0)
    **{k: e.neutral for k, e in EFFECT_BY_KEY.items()},
}
_OPTIONAL_TEXT_KEYS = ("name",)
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
        for key in CART_KEYS:
            v = getattr(self, key)
            bad_type = isinstance(v, bool) or not isinstance(v, (int, float))
            if bad_type or not (math.isfinite(v) or (key == "corner_friction" and v == math.inf)):
                what = (
                    "a number > 0 (inf: no slip)" if key == "corner_friction" else "a finite number"
                )
                raise UserError(f"cart key '{key}' must be {what}, got {v!r}")
            object.__setattr__(self, key, float(v))
        for key in (
            "mass",
            "wheelbase",
            "wheel_radius",
            "pitch_inertia",
            "k_radial",
            "k_vertical",
            "gravity",
        ):
            if getattr(self, key) <= 0:
                raise UserError(f"cart key '{key}' must be positive, got {getattr(self, key)}")
        for key in ("damping", "preload", "wheel_inertia", "floor_friction", "approach_speed"):
            if getattr(self, key) < 0:
                raise UserError(f"cart key '{key}' must be >= 0, got {getattr(self, key)}")
        if self.corner_friction <= 0:
            raise UserError(
                f"cart key 'corner_friction' must be > 0 (inf: no slip), got {self.corner_friction}"
            )
        for key, effect in EFFECT_BY_KEY.items():
            if not effect.is_valid(getattr(self, key)):
                raise UserError(f"cart key '{key}' {effect.valid_text}, got {getattr(self, key)}")
        if self.wheelbase <= 2 * self.wheel_radius:
            raise UserError(
                f"cart key 'wheelbase' ({self.wheelbase} m) is too short for the geometry: "
                f"it must exceed two wheel radii ({2 * self.wheel_radius} m)"
            )
        if not (self.cm_behind < self.wheelbase):
            raise UserError(
                f"cart key 'cm_behind' ({self.cm_behind} m) must be less than the wheelbase "
                f"({self.wheelbase} m): the centre of mass would lie behind the rear wheel"
            )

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


def to_groups(cart: Cart, step_height: float, clamp_floor: bool = False) -> Groups:
    """The non-dimensional groups of a cart on a step of height `step_height` [m]."""
    check_step_height(cart, step_height)
    u = cart.units
    return Groups(
        h_r=step_height / cart.wheel_radius,
        b_r=cart.wheelbase / cart.wheel_radius,
        **{g: u.to_nd(getattr(cart, key), kind) for key, (g, kind) in CART_GROUPS.items()},
        clamp_floor=1.0 if clamp_floor else 0.0,
    )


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
    """Build a Cart from a dict of TOML keys, naming any unknown or missing key."""
    for key in data:
        if key not in CART_KEYS and key not in _OPTIONAL_TEXT_KEYS:
            raise UserError(f"{source}: unknown cart key '{key}' (known: {', '.join(CART_KEYS)})")
    missing = [k for k in CART_KEYS if k not in data and k not in OPTIONAL_DEFAULTS]
    if missing:
        raise UserError(f"{source}: missing cart key '{missing[0]}'")
    try:
        return Cart(**data)
    except UserError as err:
        raise UserError(f"{source}: {err}") from None


def load_cart(path: str | Path, overrides: dict | None = None) -> Cart:
    """Read and validate a TOML cart file; `overrides` (key -> value) replace file values."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"cart file not found: {path}") from None
    except tomllib.TOMLDecodeError as err:
        raise UserError(f"{path}: not valid TOML ({err})") from None
    data.update(overrides or {})
    return parse_cart_dict(data, source=str(path))
