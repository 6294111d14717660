"""Climbing thresholds: the minimum torque of a step input (bisection) and the threshold of
a ramp input (the torque at the last loss of floor contact before the top, MODEL.md).

Both are pure functions of the groups; jit them (the `*_jit` versions) or vmap them.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp

from ._groups import Groups
from ._inputs import ramp_input, step_input
from ._integrate import RunResult, SolverSettings, Status, empty_result, simulate
from ._static import static_torque


class Threshold(eqx.Module):
    """Result of a threshold search (non-dimensional torques over m g b).

    Attributes:
        torque: the threshold (NaN if none found); for a step input the smallest level
            found to climb, within `tol` of the largest level found not to.
        lower: the largest level that did not climb (step input; equals torque for a ramp).
        status: a `Status` code (NO_CLIMB_IN_BRACKET if the bracket's top did not climb,
            else the status of the climbing run at `torque`).
        run: the climbing run at `torque`.
    """

    torque: jax.Array
    lower: jax.Array
    status: jax.Array
    run: RunResult


def bisection_iterations(bracket_width: float, tol: float) -> int:
    """Halvings needed to shrink a bracket of relative width `bracket_width` to `tol`."""
    return max(1, math.ceil(math.log2(bracket_width / tol)))


def min_climb_torque(
    p: Groups,
    horizon,
    settings: SolverSettings = SolverSettings(),
    rel_tol: float = 1e-4,
    bracket: float = 1.5,
):
    """Minimum step torque that climbs, by bisection between the preload (assumed not to
    climb) and `bracket` times the rigid static torque, to `rel_tol` of the static torque.

    The number of bisection steps is fixed by (bracket, rel_tol), so the search is a
    `fori_loop` that vmaps without divergence.
    """
    t_static = static_torque(p.h_r, p.b_r, p.cx_b)
    lo = p.preload_mgb
    hi = bracket * t_static
    n_iter = bisection_iterations(bracket, rel_tol)

    def run(level):
        return simulate(p, step_input(level), horizon, settings)

    # One loop, one traced simulation: pass 0 tries the bracket's top, then the halvings.
    def halve(i, carry):
        lo, hi, best, top_climbed = carry
        mid = jnp.where(i == 0, hi, 0.5 * (lo + hi))
        r = run(mid)
        up = r.climbed
        top_climbed = jnp.where(i == 0, up, top_climbed)
        lo = jnp.where(up | (i == 0), lo, mid)
        hi = jnp.where(up, mid, hi)
        best = jax.tree.map(lambda a, b: jnp.where(up | (i == 0), a, b), r, best)
        return lo, hi, best, top_climbed

    lo, hi, best, found = jax.lax.fori_loop(
        0, n_iter + 1, halve, (lo, hi, empty_result(), jnp.array(False))
    )
    # Not found: say why (e.g. no equilibrium), or that the bracket's top did not climb.
    # (When the top did not climb, `best` is still that first run.)
    why = jnp.where(best.status == Status.OK, Status.NO_CLIMB_IN_BRACKET, best.status)
    status = jnp.where(found, best.status, why).astype(jnp.int32)
    return Threshold(
        torque=jnp.where(found, hi, jnp.nan),
        lower=jnp.where(found, lo, jnp.nan),
        status=status,
        run=best,
    )


def ramp_threshold(p: Groups, rate, horizon, settings: SolverSettings = SolverSettings()):
    """Threshold of a ramp T_pre + rate t: the applied torque at the last loss of floor
    contact before the wheel reaches theta = pi/2 (NaN if it does not climb in time)."""
    r = simulate(p, ramp_input(p.preload_mgb, rate), horizon, settings)
    torque = jnp.where(r.climbed, r.liftoff_torque, jnp.nan)
    status = jnp.where(r.climbed, r.status, Status.NO_CLIMB_IN_BRACKET).astype(jnp.int32)
    return Threshold(torque=torque, lower=torque, status=status, run=r)


def ramp_horizon(p: Groups, rate, overshoot: float = 1.5, settle: float = 10.0):
    """A horizon long enough for a ramp to pass `overshoot` times the static torque."""
    t_static = static_torque(p.h_r, p.b_r, p.cx_b)
    return (overshoot * t_static - p.preload_mgb) / rate + settle


min_climb_torque_jit = jax.jit(min_climb_torque, static_argnames=("settings", "rel_tol", "bracket"))
ramp_threshold_jit = jax.jit(ramp_threshold, static_argnames="settings")
