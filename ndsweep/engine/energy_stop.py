"""The energy stop (docs/model.md, "Energy stop"): under a constant torque the energy
never grows, so a run whose energy is below the lowest potential on a line theta = const
still ahead of it can never climb; under a lagged torque rising to its level, a bound on
the energy takes its place."""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..model.energy import energy, potential, radial_spring_energy
from ..model.groups import Groups
from ..model.inputs import TorqueInput, lagged
from ..types import Contact, Coords, Scalar, State

# (numpy, not a jax array: a jax array made at import is a constant that a traced program
# takes as a hoisted argument, which a stored program cannot)
_BACKTRACK = 0.5 ** np.arange(6.0)


def barrier(
    p: Groups, torque: Scalar, q_start: Coords, n_theta: int = 16, newton_steps: int = 4
) -> tuple[Array, Array]:
    """The lowest potential on lines theta = const between the top and the start.

    Returns (thetas, walls): walls[i] = min over c of `potential` at theta = thetas[i], for
    thetas spaced from pi/2 (excluded) to the start angle. Every path from theta > thetas[i]
    to the top crosses that line, so a run whose energy (non-increasing under a constant
    torque) is below walls[i] while theta > thetas[i] can never climb.

    The minimum over c is followed from the start state q_start down the lines by Newton
    steps on dV/dc with backtracking, each kept only where it lowers V. V is convex in c
    for a physical tire (the radial spring dominates its c-curvature, the floor term is
    convex), so this is the minimum; tests check it against a dense grid in c.
    """
    theta0, c0 = q_start[0], q_start[1]
    thetas = jnp.pi / 2 + (theta0 - jnp.pi / 2) * jnp.arange(1.0, n_theta + 1) / n_theta

    def line(c, theta):
        # `potential` on the line, with its first two c-derivatives in closed form
        # (sin alpha = sa, cos alpha = ca; tests check V against `potential`).
        s = jnp.sin(theta)

        def f(c):
            sa = (p.r - c) * s - p.e
            ca = jnp.sqrt(1.0 - sa * sa)
            delta = -sa
            v = (
                radial_spring_energy(c, p)
                + 0.5 * p.K_v * jnp.maximum(delta, 0.0) ** 2
                + (p.r - c) * s
                - p.cx_b * sa
                + p.cy_b * ca
                + torque * (theta - jnp.arctan2(sa, ca))
            )
            stiff = p.stiffening * jnp.maximum(c, 0.0) / p.r
            g = p.K * c * (1.0 + stiff) + p.K_v * jnp.maximum(delta, 0.0) * s - s + p.cx_b * s
            g = g + (p.cy_b * sa + torque) * s / ca
            h = p.K * (1.0 + 2.0 * stiff) + jnp.where(delta > 0, p.K_v * s * s, 0.0)
            h = h - (p.cy_b + torque * sa) * s * s / ca**3
            return v, g, h

        def newton(_, cv):
            c, v = cv
            _, g, h = f(c)
            step = jnp.clip(jnp.where(h > 0, g / h, g / p.K), -0.1 * p.r, 0.1 * p.r)
            # Backtracking: the floor term's curvature jumps at delta = 0, where a full
            # Newton step can overshoot; the best of the halved steps always lowers V.
            trial = c - step * _BACKTRACK
            v_trial, _, _ = jax.vmap(f)(trial)
            k = jnp.argmin(v_trial)
            better = v_trial[k] < v
            return jnp.where(better, trial[k], c), jnp.where(better, v_trial[k], v)

        v, _, _ = f(c)
        return jax.lax.fori_loop(0, newton_steps, newton, (c, v))

    _, walls = jax.lax.scan(line, c0, thetas[::-1])
    return thetas, walls[::-1]


class EnergyStop(eqx.Module):
    """What the energy-stop test of one run needs: from time `const_from` the command is
    constant, and the torque on the wheel is `const_torque` less the lag's gap, `gap` at
    `const_from` decaying as exp(-(t - const_from)/tau) (none without lag); a run with
    theta > walls_theta[i] and its energy bound below walls[i] (and, with a lag, below
    `back_wall`) cannot climb (docs/model.md, "Energy stop")."""

    const_from: jax.Array
    const_torque: jax.Array
    walls_theta: jax.Array
    walls: jax.Array
    gap: jax.Array
    back_wall: jax.Array


#: -min(alpha - theta) over every state before the top: alpha >= -pi/2 (the platform's
#: pitch, cos alpha > 0) and theta < pi (`back_wall` keeps a stopped run there).
PHI_DROP = 1.5 * np.pi


def _constant_torque(torque_input: Callable) -> tuple[jax.Array, jax.Array]:
    """(time from which the input is constant, that constant), or (inf, 0) if never."""
    if not isinstance(torque_input, TorqueInput):
        return jnp.array(jnp.inf), jnp.array(0.0)
    ti = torque_input
    capped = (ti.rate > 0) & jnp.isfinite(ti.cap)
    never = jnp.array(jnp.inf)
    t_from = jnp.where(
        ti.rate == 0, 0.0, jnp.where(capped, jnp.maximum((ti.cap - ti.start) / ti.rate, 0.0), never)
    )
    level = jnp.where(ti.rate == 0, jnp.minimum(ti.start, ti.cap), jnp.where(capped, ti.cap, 0.0))
    return t_from, level


def energy_stop_setup(p: Groups, torque_input: Callable, q0: Coords, enabled: bool) -> EnergyStop:
    """The energy-stop test of a run from rest at q0 (walls at -inf when not `enabled`)."""
    const_from, level = _constant_torque(torque_input)
    const_torque = p.efficiency * level  # what the wheel gets once the lag has settled
    if isinstance(torque_input, TorqueInput):
        # the lagged command where the input turns constant (as `applied_torque` has it)
        start = jnp.where(p.v0_gb > 0, 0.0, p.preload_mgb)
        t_c = jnp.where(jnp.isfinite(const_from), const_from, 0.0)
        gap = p.efficiency * (level - lagged(torque_input, p.lag, start, t_c))
        gap = jnp.where(p.lag > 0, gap, 0.0)
        # a lag that falls towards the level is not covered: no stop
        const_from = jnp.where((p.lag > 0) & (gap < 0), jnp.inf, const_from)
    else:
        gap = jnp.array(0.0)
    if enabled:
        walls_theta, walls = barrier(p, const_torque, q0)
        # the lowest potential on the line theta = pi (only the radial spring depends on c
        # there, least at c = 0): a run whose energy bound is below it never gets there
        back_wall = potential(jnp.stack([jnp.asarray(np.pi), jnp.asarray(0.0)]), p, const_torque)
    else:
        walls_theta = walls = jnp.full(1, -jnp.inf)
        back_wall = jnp.array(-jnp.inf)
    return EnergyStop(const_from, const_torque, walls_theta, walls, gap, back_wall)


def cannot_climb(
    stop: EnergyStop, t: Scalar, y: State, contact: Contact, p: Groups, margin: float
) -> jax.Array:
    """True where the run at (t, y) provably cannot climb any more.

    Without a lag the bound is the energy under the constant torque. With a lag the torque
    on the wheel is const_torque - g(t), g decaying from `gap`, and the bound is the energy
    under that torque plus PHI_DROP g(t): it never grows while alpha - theta > -PHI_DROP,
    and it bounds the energy under the constant torque (docs/model.md)."""
    lagged_run = p.lag > 0
    running = jnp.maximum(t - stop.const_from, 0.0) / jnp.where(lagged_run, p.lag, 1.0)
    g = jnp.where(lagged_run, stop.gap * jnp.exp(-running), 0.0)
    e = energy(y, p, stop.const_torque - g, contact) + PHI_DROP * g
    barrier_ahead = jnp.max(jnp.where(stop.walls_theta < y[0], stop.walls, -jnp.inf))
    # (theta < pi now, and the back wall keeps it so)
    behind = ~lagged_run | ((e < stop.back_wall - margin) & (y[0] < jnp.pi))
    return (t >= stop.const_from) & (e < barrier_ahead - margin) & behind
