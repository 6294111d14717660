"""Climbing thresholds (docs/model.md, "Thresholds"): the minimum torque of a step input
(bisection) and the threshold of a ramp input (the torque at the last loss of floor contact
before the top).

Both are pure functions of the groups; jit them (the `*_jit` versions) or vmap them. The
horizon of every run follows `ThresholdSettings`.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp

from ..model.groups import Groups
from ..model.inputs import ramp_input, step_input
from ..model.static import static_torque
from ..types import Scalar
from .integrate import RunResult, empty_result, simulate
from .settings import SolverSettings, ThresholdSettings
from .status import Status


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


def min_climb_torque(
    p: Groups,
    settings: SolverSettings = SolverSettings(),
    thresholds: ThresholdSettings = ThresholdSettings(),
    horizon: Scalar | None = None,
) -> Threshold:
    """Minimum step torque that climbs, by bisection between the preload (assumed not to
    climb; 0 for a rolling approach, v0 > 0) and `thresholds.bracket` times the rigid static
    torque, to `thresholds.tol` of the static torque.

    **Arguments:**
        p: the groups of one design.
        settings: integrator settings.
        thresholds: tolerance, bracket and horizon rule.
        horizon: the simulated time of each run (non-dimensional); None for the rule of
            `thresholds`. (Passed as data, a horizon does not specialise the compile.)

    **Returns:** a `Threshold` (torques over m g b).

    The number of bisection steps is fixed by (bracket, tol), so the search is a
    `fori_loop` that vmaps without divergence.

    Example:
        >>> th = min_climb_torque_jit(ndsweep.to_groups(cart, 0.016))
        >>> float(th.torque) * cart.units.torque  # N m
    """
    t_static = static_torque(p.h_r, p.b_r, p.cx_b)
    # A rolling approach holds no preload before the touch: its search starts from 0.
    lo = jnp.where(p.v0_gb > 0, 0.0, p.preload_mgb) if settings.friction else p.preload_mgb
    hi = thresholds.bracket * t_static
    if horizon is None:
        horizon = thresholds.step_horizon_for(p)

    def run(level):
        return simulate(p, step_input(level), horizon, settings)

    if settings.friction:
        return _min_climb_torque_friction(run, lo, hi, thresholds)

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
        0, thresholds.iterations + 1, halve, (lo, hi, empty_result(), jnp.array(False))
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


def ramp_threshold(
    p: Groups,
    rate: Scalar,
    settings: SolverSettings = SolverSettings(),
    thresholds: ThresholdSettings = ThresholdSettings(),
    horizon: Scalar | None = None,
) -> Threshold:
    """Threshold of a ramp T_pre + rate t: the commanded torque at the last loss of floor
    contact before the wheel reaches theta = pi/2 (NaN if it does not climb in time).

    **Arguments:**
        p: the groups of one design.
        rate: the ramp rate, over m g b per time unit sqrt(b/g).
        settings, thresholds, horizon: as for `min_climb_torque` (only the horizon rule of
            `thresholds` is used).

    **Returns:** a `Threshold` whose `torque` and `lower` are the ramp threshold.
    """
    if horizon is None:
        horizon = thresholds.ramp_horizon_for(p, rate)
    r = simulate(p, ramp_input(p.preload_mgb, rate), horizon, settings)
    torque = jnp.where(r.climbed, r.liftoff_torque, jnp.nan)
    why = _not_climbed_status(r) if settings.friction else Status.NO_CLIMB_IN_BRACKET
    status = jnp.where(r.climbed, r.status, why).astype(jnp.int32)
    return Threshold(torque=torque, lower=torque, status=status, run=r)


_min_climb_torque = jax.jit(min_climb_torque, static_argnames=("settings", "thresholds"))
_ramp_threshold = jax.jit(ramp_threshold, static_argnames=("settings", "thresholds"))


def min_climb_torque_jit(
    p: Groups,
    settings: SolverSettings = SolverSettings(),
    thresholds: ThresholdSettings = ThresholdSettings(),
    horizon: Scalar | None = None,
) -> Threshold:
    """`min_climb_torque`, jitted. The horizon (by default the rule of `thresholds`) goes in
    as data, so one compile serves every horizon and every design."""
    if horizon is None:
        horizon = thresholds.step_horizon_for(p)
    return _min_climb_torque(p, settings, thresholds.search(), jnp.asarray(horizon))


def ramp_threshold_jit(
    p: Groups,
    rate: Scalar,
    settings: SolverSettings = SolverSettings(),
    thresholds: ThresholdSettings = ThresholdSettings(),
    horizon: Scalar | None = None,
) -> Threshold:
    """`ramp_threshold`, jitted; the horizon goes in as data (see `min_climb_torque_jit`)."""
    if horizon is None:
        horizon = thresholds.ramp_horizon_for(p, rate)
    return _ramp_threshold(p, rate, settings, thresholds.search(), jnp.asarray(horizon))


#: Levels the friction model's search scans before it bisects (see below).
SCAN_LEVELS = 8


def _not_climbed_status(r: RunResult) -> jax.Array:
    """Why a search found no climb: the run's own failure, SLIPS if the tire slipped on
    the corner, else NO_CLIMB_IN_BRACKET."""
    slipped = (r.slip_time_corner > 0) | (r.slip_time_floor > 0)
    why = jnp.where(slipped, Status.SLIPS, Status.NO_CLIMB_IN_BRACKET)
    return jnp.where(r.status == Status.OK, why, r.status).astype(jnp.int32)


def _min_climb_torque_friction(
    run: Callable[[jax.Array], RunResult],
    lo: jax.Array,
    hi: jax.Array,
    thresholds: ThresholdSettings,
) -> Threshold:
    """The friction model's minimum step torque. With slip, more torque can spin the wheel
    instead of lifting it: the torques that climb may be a window below the bracket's top,
    not everything above a threshold. So the search first scans SCAN_LEVELS levels evenly
    up to the top and takes the lowest that climbs, then bisects between it and the level
    below it, to `tol` of the static torque."""
    levels = lo + (hi - lo) * jnp.arange(1.0, SCAN_LEVELS + 1) / SCAN_LEVELS

    def scan(k, carry):
        first, best, top = carry
        r = run(levels[k])
        take = r.climbed & (first < 0)
        best = jax.tree.map(lambda a, b: jnp.where(take, a, b), r, best)
        first = jnp.where(take, k, first)
        top = jax.tree.map(lambda a, b: jnp.where(k == SCAN_LEVELS - 1, a, b), r, top)
        return first, best, top

    first, best, top = jax.lax.fori_loop(
        0, SCAN_LEVELS, scan, (jnp.array(-1), empty_result(), empty_result())
    )
    found = first >= 0
    hi = jnp.where(found, levels[jnp.maximum(first, 0)], hi)
    lo = jnp.where(first > 0, levels[jnp.maximum(first - 1, 0)], lo)
    # the scan's spacing is (bracket - preload share) / SCAN_LEVELS of the static torque
    halvings = max(1, math.ceil(math.log2(thresholds.bracket / SCAN_LEVELS / thresholds.tol)))

    def halve(_, carry):
        lo, hi, best = carry
        mid = 0.5 * (lo + hi)
        r = run(mid)
        up = r.climbed & found
        lo = jnp.where(up, lo, mid)
        hi = jnp.where(up, mid, hi)
        best = jax.tree.map(lambda a, b: jnp.where(up, a, b), r, best)
        return lo, hi, best

    lo, hi, best = jax.lax.fori_loop(0, halvings, halve, (lo, hi, best))
    status = jnp.where(found, best.status, _not_climbed_status(top)).astype(jnp.int32)
    return Threshold(
        torque=jnp.where(found, hi, jnp.nan),
        lower=jnp.where(found, lo, jnp.nan),
        status=status,
        run=jax.tree.map(lambda a, b: jnp.where(found, a, b), best, top),
    )
