"""The parameters a fit can free: cart keys and effects, in fit coordinates."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..errors import UserError
from ..model.cart import CART_KEYS, Cart
from ..model.effects import EFFECT_BY_KEY

#: Cart keys a fit can free (g is a constant of nature, not of the cart).
FIT_KEYS = frozenset(k for k in CART_KEYS if k != "gravity")


# ----------------------------------------------------------------------------- parameters
@dataclasses.dataclass(frozen=True)
class Param:
    """A fitted cart key, in fit coordinates u: log(value/start) for cart parameters,
    the value itself for an effect."""

    key: str
    start: float
    lo: float
    hi: float
    log: bool
    grid: tuple[float, ...]  # in u
    step: float  # forward-difference step in u
    inverse: bool = False  # u = 1/value (an effect whose neutral value is inf)

    def value(self, u: float) -> float:
        """The cart key's value at fit coordinate u."""
        if self.inverse:
            # (a fit keeps u a hair inside its bounds: below 1e-6, mu > 1e6 is no slip)
            return math.inf if u < 1e-6 else 1.0 / float(u)
        return self.start * math.exp(u) if self.log else float(u)

    def sigma(self, u: float, su: float) -> float:
        """The value's 1-sigma uncertainty, from u's uncertainty su."""
        if self.inverse:
            return math.inf if u < 1e-6 else float(su / (u * u))
        return float(self.value(u) * su if self.log else su)

    @property
    def effect(self) -> bool:
        """Whether this is an effect's key (else a cart parameter)."""
        return self.key in EFFECT_BY_KEY

    @property
    def neutral_u(self) -> float:
        """The fit coordinate of the starting value: the cart's value, or the effect's
        neutral value."""
        return 0.0 if self.log or self.inverse else self.start

    @property
    def unit(self) -> str:
        """The cart key's SI unit."""
        return CART_KEYS[self.key][0]


def make_param(cart: Cart, key: str) -> Param:
    """The fit parameter of cart key `key`, starting at the cart's value (an effect: at its
    neutral value, within its registry bounds). UserError for a key that cannot be fitted."""
    if key in EFFECT_BY_KEY:
        e = EFFECT_BY_KEY[key]
        if e.inverse:  # fit coordinate 1/value: the neutral inf is 0
            lo, hi = sorted(1.0 / b for b in e.bounds)
            grid = tuple(1.0 / g for g in e.grid)
            return Param(key, 0.0, lo, hi, False, grid, 0.02 * (hi - lo), inverse=True)
        span = e.bounds[1] - e.bounds[0]
        return Param(key, e.neutral, *e.bounds, False, e.grid, 0.02 * span)
    if key not in FIT_KEYS:
        raise UserError(f"--free: '{key}' is not a cart key (known: {', '.join(sorted(FIT_KEYS))})")
    v0 = float(getattr(cart, key))
    if not v0 > 0:
        raise UserError(f"--free: '{key}' is {v0} in the cart; only positive keys can be fitted")
    g = tuple(np.log(np.geomspace(0.4, 2.5, 5)))
    # a wide difference step: k_v moves thresholds little, and bisection quantises them
    return Param(key, v0, math.log(0.2), math.log(5.0), True, g, 0.25)
