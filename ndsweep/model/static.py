"""Static rigid-wheel model (paper II.A; docs/model.md, "Static rigid model").

Rigid tire, no dynamics: the front wheel is a rigid link C->F pinned at the corner, the rear
wheel a slider on the lower floor. All functions are non-dimensional (torque over m g b) and
work on scalars or arrays, inside or outside jit.
"""

from __future__ import annotations

from types import ModuleType

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike


def array_module(*xs: object) -> ModuleType:
    """numpy where no argument is being traced, jax.numpy where one is: a function of the
    groups that host code calls (a study's columns, a horizon) then runs as plain numpy,
    instead of compiling each JAX operation on its first use in a process (about 30 ms
    each: a warm `ndsweep torque` paid 0.2 s for them). Both give the same floats: these
    functions use only IEEE operations (+, -, *, /, sqrt), in the same order."""
    return jnp if any(isinstance(x, jax.core.Tracer) for x in xs) else np


def start_angle(h_r: ArrayLike) -> Array:
    """Contact angle theta_0 at the base of the step, in (pi/2, pi).

    cos theta_0 = -sqrt(h/r (2 - h/r)), i.e. sin theta_0 = 1 - h/r.
    """
    return jnp.pi - jnp.arcsin(1.0 - h_r)


def static_torque(h_r: ArrayLike, b_r: ArrayLike, cx_b: ArrayLike) -> Array | np.ndarray:
    """Static torque at the base of the step, T_static/(m g b).

    T_static = m g r s (b - c_x)/(b + r s) with s = |cos theta_0| = sqrt(h (2r - h))/r, so
    T_static/(m g b) = (r/b) s (1 - c_x/b) / (1 + (r/b) s).
    """
    xp = array_module(h_r, b_r, cx_b)
    h_r, b_r, cx_b = (xp.asarray(x, dtype=xp.float64) for x in (h_r, b_r, cx_b))
    with np.errstate(divide="ignore", invalid="ignore"):  # NaN out of range, as in jnp
        s = xp.sqrt(h_r * (2.0 - h_r))
        rb = 1.0 / b_r
        return xp.asarray(rb * s * (1.0 - cx_b) / (1.0 + rb * s))


def static_torque_along_climb(
    theta: ArrayLike, h_r: ArrayLike, b_r: ArrayLike, cx_b: ArrayLike, cy_b: ArrayLike
) -> Array:
    """Static torque needed to hold the rigid cart at contact angle theta, T/(m g b).

    From virtual work with the wheel off the floor: T (d alpha - d theta) = m g d y_B, so
    T = -(d y_B/d theta)/(1 - d alpha/d theta). At theta_0 it equals `static_torque` when c_y
    is irrelevant (the platform is level there); it falls to zero as theta -> pi/2 only
    approximately, because the platform tilts as it climbs.
    """
    r = 1.0 / b_r
    e = r * (1.0 - h_r)
    sa = r * jnp.sin(theta) - e
    ca = jnp.sqrt(1.0 - sa**2)
    dalpha = r * jnp.cos(theta) / ca
    # y_B = r sin(theta) - c_x sin(alpha) + c_y cos(alpha)
    dyb = r * jnp.cos(theta) + (-(cx_b * ca) - cy_b * sa) * dalpha
    return jnp.asarray(-jnp.asarray(dyb) / (1.0 - dalpha))


def rigid_min_friction(h_r: ArrayLike) -> Array | np.ndarray:
    """Least corner friction factor F_T/F_N a rigid wheel needs to climb quasi-statically
    (docs/model.md, "Static rigid model").

    No other contact takes horizontal force (the rear wheel and the floor are frictionless),
    so at rest the corner's resultant on the wheel is vertical, and its tangential and
    normal parts stand in the ratio |cot theta|. That ratio is largest at the base of the
    step: mu_min = |cot theta_0| = sqrt(h/r (2 - h/r)) / (1 - h/r), whatever the cart's mass
    distribution or torque.
    """
    xp = array_module(h_r)
    h_r = xp.asarray(h_r, dtype=xp.float64)
    with np.errstate(divide="ignore", invalid="ignore"):  # NaN out of range, as in jnp
        return xp.sqrt(h_r * (2.0 - h_r)) / (1.0 - h_r)
