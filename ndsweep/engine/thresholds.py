"""Climbing thresholds (docs/model.md, "Thresholds"): the minimum torque of a step input
(bisection) and the threshold of a ramp input (the torque at the last loss of floor contact
before the top).

Both are pure functions of the groups; jit them (the `*_jit` versions) or vmap them. The
horizon of every run follows `ThresholdSettings`.
"""

from __future__ import annotations

import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp

from ..model.groups import Groups
from ..model.inputs import ramp_input, step_input
from ..model.static import static_torque
from ..types import Scalar
from .integrate import simulate
from .results import RunResult, Threshold, empty_result
from .settings import SolverSettings, ThresholdSettings
from .status import Status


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

    The search is a `StepSearch` driven run by run; the lane pool
    (`ndsweep.engine.pool.search_pool`) drives the same search for a batch of designs.

    Example:
        >>> th = min_climb_torque_jit(ndsweep.to_groups(cart, 0.016))
        >>> float(th.torque) * cart.units.torque  # N m
    """
    if horizon is None:
        horizon = thresholds.step_horizon_for(p)
    search = StepSearch(settings, thresholds)

    def next_run(s: SearchState) -> SearchState:
        return search.update(s, simulate(p, step_input(search.level(s)), horizon, settings))

    s = jax.lax.while_loop(lambda s: ~search.done(s), next_run, search.start(p))
    return search.result(s)


def pick(cond: jax.Array, a: Any, b: Any) -> Any:
    """`a` where the (scalar) `cond`, else `b`, leaf by leaf of two equal pytrees."""
    return jax.tree.map(lambda x, y: jnp.where(cond, x, y), a, b)


class SearchState(eqx.Module):
    """Where one design's step-torque search stands (see `StepSearch`).

    Attributes:
        k: the runs done so far (the friction model's scan jumps to its halvings, k = scan
            levels, at its first climbing level).
        lo, hi: the bracket: the largest level known not to climb, the smallest known to.
        base, top: the search's range (preload, or 0, and bracket x static torque).
        found: whether a level climbed (rolling model: the bracket's top).
        first: friction model: the scan level that climbed first (-1: none yet).
        best: the climbing run at `hi` (rolling model: the top's run until one climbs).
        top_run: friction model: the run at the scan's top level.
    """

    k: jax.Array
    lo: jax.Array
    hi: jax.Array
    base: jax.Array
    top: jax.Array
    found: jax.Array
    first: jax.Array
    best: RunResult
    top_run: RunResult


class StepSearch:
    """The minimum step torque of one design as a state machine: `start`, then as long as
    not `done`, a run at `level` and `update` with its result; `result` at the end.

    Rolling model: the first run tries the bracket's top; if it climbs, bisection between
    the base and the top to `tol` of the static torque (`thresholds.iterations` halvings);
    if it does not, the search ends (NO_CLIMB_IN_BRACKET, or the top run's failure).

    Friction model: with slip, more torque can spin the wheel instead of lifting it, so the
    torques that climb may be a window below the bracket's top, not everything above a
    threshold. The search scans SCAN_LEVELS levels evenly up to the top, from the bottom,
    and at the first that climbs bisects between it and the level below it, to `tol` of the
    static torque; if none climbs, it ends with the top level's run.
    """

    def __init__(self, settings: SolverSettings, thresholds: ThresholdSettings):
        self.friction = settings.friction
        self.thresholds = thresholds
        if self.friction:
            # the scan's spacing is (bracket - preload share) / SCAN_LEVELS of the static
            # torque
            ratio = thresholds.bracket / SCAN_LEVELS / thresholds.tol
            self.halvings = max(1, math.ceil(math.log2(ratio)))
            self.runs = SCAN_LEVELS + self.halvings
        else:
            self.runs = thresholds.iterations + 1

    def start(self, p: Groups) -> SearchState:
        """The search of design `p` before its first run."""
        t_static = static_torque(p.h_r, p.b_r, p.cx_b)
        # A rolling approach holds no preload before the touch: its search starts from 0.
        base = jnp.where(p.v0_gb > 0, 0.0, p.preload_mgb) if self.friction else p.preload_mgb
        top = self.thresholds.bracket * t_static
        none = empty_result()
        return SearchState(
            k=jnp.array(0, jnp.int32),
            lo=jnp.asarray(base, jnp.float64),
            hi=jnp.asarray(top, jnp.float64),
            base=jnp.asarray(base, jnp.float64),
            top=jnp.asarray(top, jnp.float64),
            found=jnp.array(False),
            first=jnp.array(-1, jnp.int32),
            best=none,
            top_run=none,
        )

    def _scan_level(self, s: SearchState, j: jax.Array) -> jax.Array:
        return s.base + (s.top - s.base) * (j.astype(jnp.float64) + 1.0) / SCAN_LEVELS

    def level(self, s: SearchState) -> jax.Array:
        """The step level of the next run (over m g b)."""
        mid = 0.5 * (s.lo + s.hi)
        if self.friction:
            return jnp.where(s.k < SCAN_LEVELS, self._scan_level(s, s.k), mid)
        return jnp.where(s.k == 0, s.hi, mid)

    def update(self, s: SearchState, r: RunResult) -> SearchState:
        """The search after the run `r` at `level(s)`."""
        m = self.level(s)
        if not self.friction:
            first, up = s.k == 0, r.climbed
            return SearchState(
                k=s.k + 1,
                lo=jnp.where(up | first, s.lo, m),
                hi=jnp.where(up, m, s.hi),
                base=s.base,
                top=s.top,
                found=jnp.where(first, up, s.found),
                first=s.first,
                best=pick(up | first, r, s.best),
                top_run=s.top_run,
            )
        scanning = s.k < SCAN_LEVELS
        take = scanning & r.climbed  # the scan's first climb: it bisects from here
        up = ~scanning & r.climbed
        below = jnp.where(s.k > 0, self._scan_level(s, s.k - 1), s.base)
        return SearchState(
            k=jnp.where(take, SCAN_LEVELS, s.k + 1),
            lo=jnp.where(take, below, jnp.where(scanning | up, s.lo, m)),
            hi=jnp.where(take | up, m, s.hi),
            base=s.base,
            top=s.top,
            found=s.found | take,
            first=jnp.where(take, s.k, s.first),
            best=pick(take | up, r, s.best),
            top_run=pick(scanning & (s.k == SCAN_LEVELS - 1), r, s.top_run),
        )

    def done(self, s: SearchState) -> jax.Array:
        """Whether the search has ended: all its runs done, or no level climbed."""
        if self.friction:
            return (s.k >= self.runs) | ((s.k == SCAN_LEVELS) & ~s.found)
        return (s.k >= self.runs) | ((s.k == 1) & ~s.found)

    def result(self, s: SearchState) -> Threshold:
        """The search's `Threshold` (once `done`)."""
        if self.friction:
            status = jnp.where(s.found, s.best.status, _not_climbed_status(s.top_run))
            run = pick(s.found, s.best, s.top_run)
        else:
            # not found: say why (e.g. no equilibrium), or that the bracket's top did not
            # climb (`best` is then the top's run)
            why = jnp.where(s.best.status == Status.OK, Status.NO_CLIMB_IN_BRACKET, s.best.status)
            status = jnp.where(s.found, s.best.status, why)
            run = s.best
        return Threshold(
            torque=jnp.where(s.found, s.hi, jnp.nan),
            lower=jnp.where(s.found, s.lo, jnp.nan),
            status=status.astype(jnp.int32),
            run=run,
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
    return ramp_result(simulate(p, ramp_input(p.preload_mgb, rate), horizon, settings), settings)


def ramp_result(r: RunResult, settings: SolverSettings) -> Threshold:
    """The ramp threshold read off the ramp's run `r`."""
    torque = jnp.where(r.climbed, r.liftoff_torque, jnp.nan)
    why = _not_climbed_status(r) if settings.friction else Status.NO_CLIMB_IN_BRACKET
    status = jnp.where(r.climbed, r.status, why).astype(jnp.int32)
    return Threshold(torque=torque, lower=torque, status=status, run=r)


#: Levels the friction model's search scans before it bisects (see below).
SCAN_LEVELS = 8


def _not_climbed_status(r: RunResult) -> jax.Array:
    """Why a search found no climb: the run's own failure, SLIPS if the tire slipped on
    the corner, else NO_CLIMB_IN_BRACKET."""
    slipped = (r.slip_time_corner > 0) | (r.slip_time_floor > 0)
    why = jnp.where(slipped, Status.SLIPS, Status.NO_CLIMB_IN_BRACKET)
    return jnp.where(r.status == Status.OK, why, r.status).astype(jnp.int32)
