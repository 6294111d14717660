"""Static equilibrium in floor contact (docs/model.md, "Initial state")."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..types import Coords, Scalar, ScalarArray, Vec2
from .groups import Groups
from .physics import radial_spring


def static_forces(q: Coords, p: Groups, torque: Scalar) -> Vec2:
    """`generalized_forces` at rest (q_dot = 0) in floor contact, unclamped, in closed form
    (the terms of `accelerations` without velocities; cheaper to trace and differentiate)."""
    th, c = q[0], q[1]
    rho = p.r - c
    s, co = jnp.sin(th), jnp.cos(th)
    sa = rho * s - p.e
    ca = jnp.sqrt(1.0 - sa * sa)
    jf10, jf11 = rho * co, -s
    ja0, ja1 = jf10 / ca, jf11 / ca
    up1 = -p.cx_b * ca - p.cy_b * sa
    jb10, jb11 = jf10 + up1 * ja0, jf11 + up1 * ja1
    n = p.K_v * (p.e - rho * s)
    q0 = -jb10 + n * jf10 + torque * (ja0 - 1.0)
    q1 = -jb11 - radial_spring(c, p) + n * jf11 + torque * ja1
    return jnp.stack([q0, q1])


def equilibrium(p: Groups, torque: Scalar, iterations: int = 60) -> tuple[Coords, ScalarArray]:
    """Static equilibrium in floor contact under a constant torque, by damped Newton from
    the unloaded rest state.

    Returns:
        (q, residual_norm): q = (theta, c) at rest, and |Q(q)| there.
    """
    # At rest in contact the floor force is K_v delta > 0, so clamping is irrelevant there;
    # solving unclamped keeps Newton off the kink of max(., 0) at the rigid start (delta = 0).
    p = p.replace(clamp_floor=0.0)

    def residual(q):
        return static_forces(q, p, torque)

    def newton(_, q):
        jac = jax.jacfwd(residual)(q)
        step = jnp.linalg.solve(jac, residual(q))
        # Damped: at most 0.05 rad and 5 % of r per iteration, to stay in the physical basin.
        scale = jnp.maximum(1.0, jnp.max(jnp.abs(step) / jnp.stack([0.05, 0.05 * p.r])))
        return q - step / scale

    # Start from the unloaded rest state: no torque, so no horizontal force and F_N = 0:
    # c = 0, the wheel touching the corner and sunk into the floor under the front axle's
    # share of the weight, (1 - c_x/b) m g.
    sink = (1.0 - p.cx_b) / p.K_v
    q0 = jnp.stack(
        [jnp.pi - jnp.arcsin(jnp.clip((p.e - sink) / p.r, -1.0, 1.0)), jnp.zeros_like(p.h_r)]
    )

    # Until converged (a handful of steps as a rule; `iterations` at most).
    def more(carry):
        i, _, r = carry
        return (i < iterations) & (r > 1e-13)

    def step(carry):
        i, q, _ = carry
        q = newton(i, q)
        return i + 1, q, jnp.linalg.norm(residual(q))

    _, q, _ = jax.lax.while_loop(more, step, (0, q0, jnp.linalg.norm(residual(q0))))
    # Two more steps settle q on the floating-point fixed point, so that a run's start does
    # not depend on the round-off of the step where it crossed the tolerance.
    q = jax.lax.fori_loop(0, 2, newton, q)
    return q, jnp.linalg.norm(residual(q))
