"""Torque inputs T_f(t), non-dimensional (torque over m g b, time over sqrt(b/g)), and the
torque the drive applies to the wheel (docs/model.md, "Torque inputs", "Effects").

The run starts at t = 0 in equilibrium under the preload. Step and ramp inputs are one
family, T_f(t) = min(start + rate t, cap), so that a batch can mix them in one compiled
call. Any other profile is an `eqx.Module` (or plain function) `f(t) -> torque`.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp

from ..types import Scalar, ScalarArray
from .groups import Groups, as_f64


class TorqueInput(eqx.Module):
    """T_f(t) = min(start + rate * t, cap) for t >= 0."""

    start: jax.Array
    rate: jax.Array
    cap: jax.Array

    def __init__(self, start, rate=0.0, cap=jnp.inf):
        # (host numbers stay numpy: a JAX operation each would cost a lone run's call
        # about 0.2 ms)
        self.start = as_f64(start)
        self.rate = as_f64(rate)
        self.cap = as_f64(cap)

    def __call__(self, t):
        return jnp.minimum(self.start + self.rate * t, self.cap)


def step_input(level: Scalar) -> TorqueInput:
    """A step from the preload to `level` at t = 0."""
    return TorqueInput(level, 0.0, jnp.inf)


def ramp_input(preload: Scalar, rate: Scalar) -> TorqueInput:
    """A ramp T_pre + rate t from t = 0."""
    return TorqueInput(preload, rate, jnp.inf)


def lagged(torque_input: TorqueInput, tau: Scalar, initial: Scalar, t: Scalar) -> ScalarArray:
    """The commanded T(t) = min(start + rate t, cap) through a first-order lag tau
    (tau u' = T - u, u(0) = initial), in closed form; exactly T(t) for tau = 0."""
    ti = torque_input
    ts = jnp.where(tau > 0, tau, 1.0)
    capped = (ti.rate > 0) & jnp.isfinite(ti.cap)
    t_cap = jnp.where(
        capped, jnp.maximum((ti.cap - ti.start) / jnp.where(capped, ti.rate, 1.0), 0.0), jnp.inf
    )
    at_cap = ti.start >= ti.cap  # the command is the cap from t = 0
    lin_start = jnp.where(at_cap, ti.cap, ti.start)
    lin_rate = jnp.where(at_cap, 0.0, ti.rate)

    def ramp_part(t):  # the response to start + rate t from u(0) = initial
        return (
            lin_start
            + lin_rate * (t - ts)
            + (initial - lin_start + lin_rate * ts) * jnp.exp(-t / ts)
        )

    t_c = jnp.where(at_cap, jnp.inf, t_cap)
    t_c_safe = jnp.where(jnp.isfinite(t_c), t_c, 0.0)
    after = ti.cap + (ramp_part(t_c_safe) - ti.cap) * jnp.exp(-(t - t_c_safe) / ts)
    u = jnp.where(t < t_c, ramp_part(t), after)
    return jnp.where(tau > 0, u, ti(t))


def applied_torque(p: Groups, torque_input: Callable, t: Scalar) -> ScalarArray:
    """The torque the drive applies to the wheel: efficiency times the commanded torque,
    through the motor lag (which starts from the commanded preload, or from 0 for a cart
    rolling into the step, v0 > 0)."""
    if isinstance(torque_input, TorqueInput):
        # the lag starts from the preload; a cart rolling into the step held no torque
        start = jnp.where(p.v0_gb > 0, 0.0, p.preload_mgb)
        command = lagged(torque_input, p.lag, start, t)
    else:  # any other profile: no lag
        command = torque_input(t)
    return p.efficiency * command
