"""The library of named physical effects that `ndsweep discover` can add to the model
(docs/model.md, "Effects").

This registry is the one source of each effect's cart key, group, neutral value and
fitting bounds: `Cart`'s and `Groups`' defaults, the fits and the synthetic campaigns all
read them here. At the neutral values the model is exactly the paper's.

- `drivetrain_friction` (cart key `friction_torque`, T_c [N m]): Coulomb friction in the
  drive (gearbox, bearings), a torque -T_c sign(omega) opposing the rotation of the wheel
  relative to the platform, omega = alpha_dot - theta_dot; at rest it sticks, holding any
  torque up to T_c (Karnopp's model). Raises every threshold by about T_c, step and ramp
  alike, whatever the step height.
- `drivetrain_efficiency` (`drive_efficiency`, eta in (0, 1]): the wheel receives eta times
  the commanded torque (preload included). Every commanded threshold grows by 1/eta: the gap
  is proportional to the torque, so it grows with the step height.
- `motor_lag` (`motor_lag`, tau [s]): the applied torque follows the command through a
  first-order lag, tau u' = T - u (motor current loop, driver ramp limits). A step then
  arrives smoothed and loses part of its dynamic overshoot, so step thresholds rise most at
  small steps; a ramp's commanded torque at lift-off is higher by about rate * tau.
- `tire_stiffening` (`tire_stiffening`, beta >= 0): the radial tire force is progressive,
  k_c c (1 + beta c/r) in compression: a stiffer tire near the corner stores and returns
  less energy, which raises the step thresholds slightly (it needs large beta to show).

- `corner_slip` (`corner_friction`, mu_corner > 0): the tire may slip on the step corner,
  its tangential force limited to mu F_N (docs/model.md, "Contacts with friction"; the
  floor stays frictionless, as in the paper's model). Neutral: mu = inf, no slip. It is
  fitted in 1/mu (0 is no slip), and needs the cart's wheel spin inertia (wheel_inertia
  > 0): `discover` leaves it out, with a note, for a massless wheel.
"""

from __future__ import annotations

import dataclasses
import math

from ..errors import UserError
from ..schema import Range


@dataclasses.dataclass(frozen=True)
class Effect:
    """One named effect.

    Attributes:
        name: the effect's name (what `discover` reports).
        key: its cart key (SI units; the unit is in `ndsweep.model.cart.CART_KEYS`).
        group: its non-dimensional group (a field of `Groups`).
        neutral: the value at which the model is the paper's (the same in SI and
            non-dimensionally: 0, a dimensionless 1, or inf for a friction coefficient).
        bounds: the range a fit may explore, in SI units.
        typical: a realistic range, from which synthetic campaigns draw.
        grid: the coarse grid a fit starts from (neutral first).
        valid: the physical range (lowest, highest), the same for the key and the group.
        open_low: the lowest value itself is excluded (an efficiency of 0 is not a drive).
        inverse: fits work in 1/value (for a coefficient whose neutral value is inf).
    """

    name: str
    key: str
    group: str
    neutral: float
    bounds: tuple[float, float]
    typical: tuple[float, float]
    grid: tuple[float, ...]
    valid: tuple[float, float] = (0.0, math.inf)
    open_low: bool = False
    inverse: bool = False  # fitted in 1/value (a neutral value of inf is 0 there)

    @property
    def range(self) -> Range:
        """The physical range (of the key and the group alike); inf is a value where it
        is the neutral one (a corner that cannot slip)."""
        lo, hi = self.valid
        return Range(lo=lo, hi=hi, open_lo=self.open_low, inf=math.isinf(self.neutral))


EFFECTS: dict[str, Effect] = {
    e.name: e
    for e in (
        Effect(
            "drivetrain_friction",
            "friction_torque",
            "friction_mgb",
            0.0,
            (0.0, 3.0),
            (0.2, 0.5),
            (0.0, 0.25, 0.5, 1.0, 2.0),
        ),
        Effect(
            "drivetrain_efficiency",
            "drive_efficiency",
            "efficiency",
            1.0,
            (0.3, 1.0),
            (0.75, 0.88),
            (1.0, 0.9, 0.8, 0.65, 0.5),
            valid=(0.0, 1.0),
            open_low=True,
        ),
        Effect(
            "motor_lag",
            "motor_lag",
            "lag",
            0.0,
            (0.0, 0.5),
            (0.06, 0.15),
            (0.0, 0.05, 0.1, 0.2, 0.35),
        ),
        Effect(
            "tire_stiffening",
            "tire_stiffening",
            "stiffening",
            0.0,
            (0.0, 200.0),
            (40.0, 80.0),
            (0.0, 25.0, 50.0, 100.0, 180.0),
        ),
        Effect(
            "corner_slip",
            "corner_friction",
            "mu_corner",
            math.inf,
            (0.3, math.inf),
            (0.9, 1.5),
            (math.inf, 2.0, 1.2, 0.9, 0.7),
            open_low=True,
            inverse=True,
        ),
    )
}
#: The effects by cart key and by group name.
EFFECT_BY_KEY: dict[str, Effect] = {e.key: e for e in EFFECTS.values()}
EFFECT_BY_GROUP: dict[str, Effect] = {e.group: e for e in EFFECTS.values()}


def get_effect(name: str) -> Effect:
    """The effect called `name` (UserError naming the known ones if there is none)."""
    if name not in EFFECTS:
        raise UserError(f"unknown effect '{name}' (known: {', '.join(EFFECTS)})")
    return EFFECTS[name]
