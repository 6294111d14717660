"""The library of named physical effects that `ndsweep discover` can add to the model.

Each effect is one optional cart key (SI units) with a neutral value, at which the model is
exactly the paper's, and bounds for fitting. In the non-dimensional model each is a group
(`Groups.friction_mgb`, `efficiency`, `lag`, `stiffening`), so every study, threshold and
trajectory can use it too.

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

`corner_slip` (corner friction limited to mu F_N) is not in the library: the model's
corner is a pin joint (rolling without slip), and letting it slip needs a third degree of
freedom (the tangential position of the contact), not a change of a force law.
"""

from __future__ import annotations

import dataclasses

from ._errors import UserError


@dataclasses.dataclass(frozen=True)
class Effect:
    """One named effect: its cart key, unit, neutral value, bounds and what it means."""

    name: str
    key: str
    unit: str
    neutral: float
    bounds: tuple[float, float]
    typical: tuple[float, float]  # a realistic range (the synthetic campaigns draw from it)
    grid: tuple[float, ...]  # the coarse grid a fit starts from (neutral first)
    meaning: str


EFFECTS: dict[str, Effect] = {
    e.name: e
    for e in (
        Effect(
            "drivetrain_friction",
            "friction_torque",
            "N m",
            0.0,
            (0.0, 3.0),
            (0.2, 0.5),
            (0.0, 0.25, 0.5, 1.0, 2.0),
            "Coulomb friction torque in the drive opposing the wheel's rotation on the "
            "platform, sticking at rest",
        ),
        Effect(
            "drivetrain_efficiency",
            "drive_efficiency",
            "-",
            1.0,
            (0.3, 1.0),
            (0.75, 0.88),
            (1.0, 0.9, 0.8, 0.65, 0.5),
            "the wheel receives eta times the commanded torque",
        ),
        Effect(
            "motor_lag",
            "motor_lag",
            "s",
            0.0,
            (0.0, 0.5),
            (0.06, 0.15),
            (0.0, 0.05, 0.1, 0.2, 0.35),
            "the applied torque follows the command through a first-order lag tau",
        ),
        Effect(
            "tire_stiffening",
            "tire_stiffening",
            "-",
            0.0,
            (0.0, 200.0),
            (40.0, 80.0),
            (0.0, 25.0, 50.0, 100.0, 180.0),
            "progressive tire: radial force k_c c (1 + beta c/r)",
        ),
    )
}


def get_effect(name: str) -> Effect:
    if name not in EFFECTS:
        raise UserError(f"unknown effect '{name}' (known: {', '.join(EFFECTS)})")
    return EFFECTS[name]
