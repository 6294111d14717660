"""Geometry of the elastic-wheel model (docs/model.md, "Geometry"), non-dimensional
(length b). Generalized coordinates q = (theta, c)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..types import Coords, ScalarArray, Vec2
from .groups import Groups


def wheel_centre(q: Coords, p: Groups) -> Vec2:
    """Front wheel centre F = (r - c)(cos theta, sin theta)."""
    theta, c = q[0], q[1]
    rho = p.r - c
    return jnp.stack([rho * jnp.cos(theta), rho * jnp.sin(theta)])


def platform_angle(q: Coords, p: Groups) -> ScalarArray:
    """Platform pitch alpha, from sin alpha = ((r - c) sin theta - e)/b with cos alpha > 0."""
    sa = wheel_centre(q, p)[1] - p.e
    return jnp.arctan2(sa, jnp.sqrt(1.0 - sa**2))


def centre_of_mass(q: Coords, p: Groups) -> Vec2:
    """B = F - c_x (cos alpha, sin alpha) + c_y (-sin alpha, cos alpha)."""
    f = wheel_centre(q, p)
    a = platform_angle(q, p)
    ca, sa = jnp.cos(a), jnp.sin(a)
    return f + jnp.stack([-p.cx_b * ca - p.cy_b * sa, -p.cx_b * sa + p.cy_b * ca])


def floor_penetration(q: Coords, p: Groups) -> ScalarArray:
    """delta = e - (r - c) sin theta: how far the undeformed tire would sink into the lower
    floor. The tire touches the floor iff delta > 0."""
    return p.e - wheel_centre(q, p)[1]


def _rate(fn, q, qd, p):
    """d fn(q)/dt = J q_dot."""
    return jax.jvp(lambda qq: fn(qq, p), (q,), (qd,))[1]


def _bias(fn, q, qd, p):
    """The velocity-squared part of d2 fn(q)/dt2: q_dot^T Hess(fn) q_dot."""
    return jax.jvp(lambda qq: _rate(fn, qq, qd, p), (q,), (qd,))[1]
