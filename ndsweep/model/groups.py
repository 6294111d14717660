"""Non-dimensional groups of the elastic-wheel model (docs/model.md, "Non-dimensional form").

Length unit b (wheelbase), mass unit m, time unit sqrt(b/g). Everything the simulation
needs is a function of these groups, so two carts with equal groups behave identically.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..schema import ANY, NON_NEGATIVE, POSITIVE, REQUIRED, UNIT_INTERVAL, Key, Range
from .effects import EFFECT_BY_GROUP

#: Names of the groups, in a fixed order (this is also their column order in results).
GROUP_NAMES = (
    "h_r",
    "b_r",
    "cx_b",
    "cy_b",
    "K",
    "K_v",
    "D",
    "I_mb2",
    "preload_mgb",
    "friction_mgb",
    "stiffening",
    "efficiency",
    "lag",
    "Jw_mb2",
    "mu_corner",
    "mu_floor",
    "v0_gb",
)
#: The groups of the optional effects and their neutral values (from the effects registry).
EFFECT_NEUTRAL: dict[str, float] = {g: e.neutral for g, e in EFFECT_BY_GROUP.items()}
#: Groups that may be left out, with their defaults: the effects (neutral), the wheel's
#: spin inertia (0: the paper's massless wheel), and the contact model's friction
#: coefficients and approach speed (docs/model.md, "Contacts with friction"): a corner that
#: cannot slip (mu = inf), a frictionless floor (the paper's vertical floor force) and a
#: standing start against the corner. At these defaults the model is the rolling model.
OPTIONAL_GROUPS: dict[str, float] = {
    **EFFECT_NEUTRAL,
    "Jw_mb2": 0.0,
    "mu_corner": float("inf"),
    "mu_floor": 0.0,
    "v0_gb": 0.0,
}
#: The groups of the contact model: a design whose values differ from these defaults needs
#: the friction model (`needs_friction_model`).
CONTACT_DEFAULTS: dict[str, float] = {
    g: OPTIONAL_GROUPS[g] for g in ("mu_corner", "mu_floor", "v0_gb")
}


_GROUP_TEXT = (
    ("h_r", "step height over wheel radius, h/r (the model holds for 0 < h < r)", UNIT_INTERVAL),
    ("b_r", "wheelbase over wheel radius, b/r (two wheels fit: b > 2r)", Range(2, open_lo=True)),
    ("cx_b", "centre of mass behind the front wheel centre, c_x/b", Range(hi=1.0, open_hi=True)),
    ("cy_b", "centre of mass above the front wheel centre, c_y/b", ANY),
    ("K", "radial tire stiffness k_c b/(m g)", POSITIVE),
    ("K_v", "vertical tire stiffness k_v b/(m g)", POSITIVE),
    ("D", "damping k_d sqrt(b/g)/m", NON_NEGATIVE),
    ("I_mb2", "pitch inertia about the centre of mass, I/(m b^2)", POSITIVE),
    ("preload_mgb", "preload torque T_pre/(m g b)", NON_NEGATIVE),
    ("friction_mgb", "drive friction torque T_c/(m g b)", None),
    ("stiffening", "tire stiffening beta", None),
    ("efficiency", "drivetrain efficiency eta", None),
    ("lag", "motor lag tau/sqrt(b/g)", None),
    ("Jw_mb2", "the wheel's spin inertia J_w/(m b^2)", NON_NEGATIVE),
    ("mu_corner", "friction coefficient at the corner (inf: no slip)", None),
    ("mu_floor", "friction coefficient on the lower floor", NON_NEGATIVE),
    ("v0_gb", "approach speed v0/sqrt(g b)", NON_NEGATIVE),
)  # fmt: skip
#: Every group's meaning and valid range (`ndsweep.schema`; an effect's comes from the
#: effects registry): study files' [base.groups] and grid axes are checked against it.
GROUP_SCHEMA: dict[str, Key] = {
    name: Key(
        "number",
        meaning if rng is not None else f"{meaning} (effect {EFFECT_BY_GROUP[name].name})",
        "-",
        rng if rng is not None else EFFECT_BY_GROUP[name].range,
        OPTIONAL_GROUPS.get(name, REQUIRED),
    )
    for name, meaning, rng in _GROUP_TEXT
}


def as_f64(x: Any) -> jax.Array:
    """`x` as float64: a JAX array (a tracer too) as jnp.asarray converts it, a plain value
    as a numpy array, a copy (no JAX operation: jnp.asarray would compile a conversion on
    its first use in each process, about 30 ms of every command's start, and a transfer
    to the device would be fetched back to pack a program's arguments)."""
    if isinstance(x, jax.Array):
        return jnp.asarray(x, dtype=jnp.float64)
    return np.array(x, dtype=np.float64)  # type: ignore[return-value]


class Groups(eqx.Module):
    """The non-dimensional groups of one design (or, batched, of many).

    Attributes:
        h_r: step height over undeformed wheel radius, h/r (0 < h/r < 1).
        b_r: wheelbase over wheel radius, b/r.
        cx_b, cy_b: centre of mass behind / above the front wheel centre, over b.
        K: radial tire stiffness k_c b/(m g).
        K_v: vertical (floor) tire stiffness k_v b/(m g).
        D: damping of both dampers k_d sqrt(b/g)/m.
        I_mb2: pitch inertia about the CM, I/(m b^2).
        preload_mgb: preload torque T_pre/(m g b) (commanded).
        friction_mgb: Coulomb friction torque of the drive T_c/(m g b), with stiction.
        stiffening: tire stiffening beta: radial force k_c c (1 + beta c/r) for c > 0.
        efficiency: drivetrain efficiency eta: the wheel gets eta times the commanded torque.
        lag: first-order lag of the applied torque behind the commanded one, tau/sqrt(b/g).
        Jw_mb2: the wheel's spin inertia about its axle, J_w/(m b^2) (0: a massless wheel,
            the paper's model).
        mu_corner: Coulomb friction coefficient of tire on step corner (inf: no slip).
        mu_floor: Coulomb friction coefficient of tire on the lower floor (0: frictionless,
            the paper's vertical floor force).
        v0_gb: approach speed v0/sqrt(g b): the wheel rolls into the corner at v0 (0: it
            starts at rest against the corner).
        clamp_floor: 1.0 to clamp the floor spring-damper force at zero (it cannot pull),
            0.0 for the paper's unclamped spring-damper (the default).

    The optional groups default to `OPTIONAL_GROUPS`: the effects to their neutral values
    (`ndsweep.model.effects`), the wheel's spin inertia to 0.
    """

    h_r: jax.Array
    b_r: jax.Array
    cx_b: jax.Array
    cy_b: jax.Array
    K: jax.Array
    K_v: jax.Array
    D: jax.Array
    I_mb2: jax.Array
    preload_mgb: jax.Array
    friction_mgb: jax.Array
    stiffening: jax.Array
    efficiency: jax.Array
    lag: jax.Array
    Jw_mb2: jax.Array
    mu_corner: jax.Array
    mu_floor: jax.Array
    v0_gb: jax.Array
    clamp_floor: jax.Array

    def __init__(
        self,
        h_r,
        b_r,
        cx_b,
        cy_b,
        K,
        K_v,
        D,
        I_mb2,
        preload_mgb,
        friction_mgb=None,
        stiffening=None,
        efficiency=None,
        lag=None,
        clamp_floor=0.0,
        Jw_mb2=None,
        mu_corner=None,
        mu_floor=None,
        v0_gb=None,
    ):
        self.h_r, self.b_r, self.cx_b, self.cy_b = map(as_f64, (h_r, b_r, cx_b, cy_b))
        self.K, self.K_v, self.D, self.I_mb2 = map(as_f64, (K, K_v, D, I_mb2))
        self.preload_mgb = as_f64(preload_mgb)
        optional = dict(
            friction_mgb=friction_mgb,
            stiffening=stiffening,
            efficiency=efficiency,
            lag=lag,
            Jw_mb2=Jw_mb2,
            mu_corner=mu_corner,
            mu_floor=mu_floor,
            v0_gb=v0_gb,
        )
        for name, value in optional.items():
            setattr(self, name, as_f64(OPTIONAL_GROUPS[name] if value is None else value))
        self.clamp_floor = as_f64(clamp_floor)

    # Derived lengths, in units of b.
    @property
    def r(self) -> jax.Array:
        """Undeformed wheel radius r/b."""
        return 1.0 / self.b_r

    @property
    def h(self) -> jax.Array:
        """Step height h/b."""
        return self.h_r / self.b_r

    @property
    def e(self) -> jax.Array:
        """Height of the wheel centre above the step corner on the lower floor, (r - h)/b."""
        return self.r - self.h

    def as_dict(self) -> dict[str, float]:
        """The groups as plain floats (unbatched designs only)."""
        return {n: float(getattr(self, n)) for n in GROUP_NAMES}

    def replace(self, **changes: Any) -> Groups:
        """A copy with some groups changed."""
        d = {n: getattr(self, n) for n in (*GROUP_NAMES, "clamp_floor")}
        d.update(changes)
        return Groups(**d)


def needs_friction_model(groups: Any) -> bool:
    """Whether any design of `groups` (a `Groups`, batched or not, or a mapping of group
    names to values) has a contact group away from its default: a finite corner friction,
    floor friction, or an approach speed. Such designs run the friction model
    (`SolverSettings.contact`); the others the rolling model."""
    import numpy as np

    for name, default in CONTACT_DEFAULTS.items():
        value = getattr(groups, name, None) if not isinstance(groups, dict) else groups.get(name)
        if value is not None and np.any(np.asarray(value, dtype=float) != default):
            return True
    return False
