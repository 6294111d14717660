"""SI <-> non-dimensional conversion (docs/model.md, "Non-dimensional form").

The units of the non-dimensional form are the cart's mass m, wheelbase b and gravity g:
length b, time sqrt(b/g), torque and energy m g b, force m g. A `Units` (a cart's
`units`) converts any quantity of a named kind both ways; every SI <-> non-dimensional
conversion of a dimensional quantity in ndsweep goes through it. (h/r and b/r are ratios
of the cart's own lengths, not conversions.)
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

#: The kinds of quantity `Units` converts.
KINDS = (
    "none",
    "angle",
    "mass",
    "length",
    "time",
    "force",
    "torque",
    "energy",
    "torque_rate",
    "velocity",
    "angular_rate",
    "stiffness",
    "damping",
    "inertia",
)


@dataclasses.dataclass(frozen=True)
class Units:
    """The unit system of one cart.

    Attributes:
        mass: m [kg].
        length: the wheelbase b [m].
        gravity: g [m/s^2].
    """

    mass: float
    length: float
    gravity: float

    @property
    def time(self) -> float:
        """sqrt(b/g) [s]."""
        return math.sqrt(self.length / self.gravity)

    @property
    def force(self) -> float:
        """m g [N]."""
        return self.mass * self.gravity

    @property
    def torque(self) -> float:
        """m g b [N m] (also the energy unit, [J])."""
        return self.mass * self.gravity * self.length

    def _factors(self, kind: str) -> tuple[float, float]:
        """(a, d) with non-dimensional = SI * a / d."""
        m, b, t = self.mass, self.length, self.time
        factors = {
            "none": (1.0, 1.0),
            "angle": (1.0, 1.0),
            "mass": (1.0, m),
            "length": (1.0, b),
            "time": (1.0, t),
            "force": (1.0, self.force),
            "torque": (1.0, self.torque),
            "energy": (1.0, self.torque),
            "torque_rate": (t, self.torque),
            "velocity": (t, b),
            "angular_rate": (t, 1.0),
            "stiffness": (b, self.force),
            "damping": (t, m),
            "inertia": (1.0, m * b**2),
        }
        if kind not in factors:
            raise KeyError(f"unknown kind of quantity {kind!r} (known: {', '.join(KINDS)})")
        return factors[kind]

    def to_nd(self, value: Any, kind: str) -> Any:
        """`value` [SI] of the given kind, non-dimensional (floats or arrays)."""
        if kind in ("none", "angle"):
            return value
        a, d = self._factors(kind)
        return value * a / d

    def to_si(self, value: Any, kind: str) -> Any:
        """A non-dimensional `value` of the given kind, in SI units (floats or arrays)."""
        if kind in ("none", "angle"):
            return value
        a, d = self._factors(kind)
        return value * d / a
