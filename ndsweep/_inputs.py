"""Torque inputs T_f(t), non-dimensional (torque over m g b, time over sqrt(b/g)).

The run starts at t = 0 in equilibrium under the preload. Step and ramp inputs are one
family, T_f(t) = min(start + rate t, cap), so that a batch can mix them in one compiled
call. Any other profile is an `eqx.Module` (or plain function) `f(t) -> torque`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp


class TorqueInput(eqx.Module):
    """T_f(t) = min(start + rate * t, cap) for t >= 0."""

    start: jax.Array
    rate: jax.Array
    cap: jax.Array

    def __init__(self, start, rate=0.0, cap=jnp.inf):
        self.start = jnp.asarray(start, dtype=jnp.float64)
        self.rate = jnp.asarray(rate, dtype=jnp.float64)
        self.cap = jnp.asarray(cap, dtype=jnp.float64)

    def __call__(self, t):
        return jnp.minimum(self.start + self.rate * t, self.cap)


def step_input(level) -> TorqueInput:
    """A step from the preload to `level` at t = 0."""
    return TorqueInput(level, 0.0, jnp.inf)


def ramp_input(preload, rate) -> TorqueInput:
    """A ramp T_pre + rate t from t = 0."""
    return TorqueInput(preload, rate, jnp.inf)
