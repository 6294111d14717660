"""Climbing thresholds (docs/model.md, "Thresholds"): the minimum torque of a step input
(bisection) and the threshold of a ramp input (the torque at the last loss of floor contact
before the top).

Both are pure functions of the groups; jit them (the `*_jit` versions) or vmap them. The
horizon of every run follows `ThresholdSettings`.
"""

from __future__ import annotations

import dataclasses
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
from .settings import SolverSettings, ThresholdSettings, halvings, power_of_two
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
        hint, known_lo, known_hi, probe, gallop, known_run: a hinted search only
            (`StepSearch(hinted=True)`, rolling model): the guessed threshold (NaN: none),
            the largest level known not to climb and the smallest known to (from the
            probes around the hint), the probing stage (0: above the hint, 1: below it, 2:
            done), the probe's widening so far, and the run at `known_hi`. Unhinted,
            they stay at their start.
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
    hint: jax.Array
    known_lo: jax.Array
    known_hi: jax.Array
    probe: jax.Array
    gallop: jax.Array
    known_run: RunResult


#: A hinted search's first probes lie this many of the finest bisection spacings above and
#: below its hint; each probe that misses widens the next by `HINT_GROWTH` (docs/model.md,
#: "Hinted searches"). From a forward-difference neighbour's threshold, a discovery fit's
#: searches then take about 7 runs instead of 15 (simulated on the spread of shifts measured
#: in a pair campaign: half within 3.5 spacings, 80 % within 27).
HINT_WINDOW = 2.0
HINT_GROWTH = 4.0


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

    Hinted (`hinted=True`, rolling model only; docs/model.md, "Hinted searches"): `start`
    takes a guess of the threshold (NaN: none). The search first probes bisection points
    just above and below the guess, widening geometrically until they bracket it, and
    then follows the plain bisection's path, running only the levels that the probes have
    not decided. Where climbing is monotone in the level (what bisection assumes), every
    result is the plain search's, bit for bit, with fewer runs when the guess is close.
    """

    def __init__(
        self, settings: SolverSettings, thresholds: ThresholdSettings, hinted: bool = False
    ):
        self.friction = settings.friction
        self.thresholds = thresholds
        self.hinted = hinted and not self.friction
        if self.friction:
            # the scan's spacing is (bracket - preload share) / SCAN_LEVELS of the static
            # torque
            self.halvings = halvings(thresholds.bracket / SCAN_LEVELS / thresholds.tol)
            self.runs = SCAN_LEVELS + self.halvings
        else:
            self.runs = thresholds.iterations + 1

    def start(self, p: Groups, hint: Scalar = math.nan) -> SearchState:
        """The search of design `p` before its first run; `hint`, a guess of its threshold
        (over m g b; NaN or infinite: none), is used by a hinted search only."""
        t_static = static_torque(p.h_r, p.b_r, p.cx_b)
        # A rolling approach holds no preload before the touch: its search starts from 0.
        base = jnp.where(p.v0_gb > 0, 0.0, p.preload_mgb) if self.friction else p.preload_mgb
        top = self.thresholds.bracket * t_static
        none = empty_result()
        hint = jnp.asarray(hint, jnp.float64) if self.hinted else jnp.array(jnp.nan)
        # a guess outside the bracket is taken at its end (the probes beyond it would all
        # be the same level); one that is not finite is none
        hint = jnp.where(jnp.isfinite(hint), jnp.clip(hint, base, top), jnp.nan)
        s = SearchState(
            k=jnp.array(0, jnp.int32),
            lo=jnp.asarray(base, jnp.float64),
            hi=jnp.asarray(top, jnp.float64),
            base=jnp.asarray(base, jnp.float64),
            top=jnp.asarray(top, jnp.float64),
            found=jnp.array(False),
            first=jnp.array(-1, jnp.int32),
            best=none,
            top_run=none,
            hint=hint,
            known_lo=jnp.array(-jnp.inf),
            known_hi=jnp.array(jnp.inf),
            probe=jnp.where(jnp.isnan(hint), 2, 0).astype(jnp.int32),
            gallop=jnp.array(0, jnp.int32),
            known_run=none,
        )
        return self._skip(s) if self.hinted else s

    # -- the hinted search (rolling model) --------------------------------------------------
    def _point(self, s: SearchState, x: jax.Array, upper: bool) -> jax.Array:
        """The bisection's own point nearest to x on one side (the smallest >= x if
        `upper`, else the largest <= x, or the base) among the levels the plain search can
        test, each
        computed as it computes them: the midpoints of the nested brackets that contain x,
        down to the last halving."""

        def halve(_, b):
            lo, hi = b
            m = 0.5 * (lo + hi)
            return jnp.where(x >= m, m, lo), jnp.where(x >= m, hi, m)

        lo, hi = jax.lax.fori_loop(0, self.thresholds.iterations, halve, (s.base, s.top))
        # (above, nothing beyond the top; below, the first level over the base at least:
        # the base itself is never tested)
        return jnp.where(x >= s.top, s.top, hi if upper else lo)

    def _probe_level(self, s: SearchState) -> jax.Array:
        """The level of the next probe (stage 0: above the hint, 1: below it)."""
        spacing = (s.top - s.base) / power_of_two(self.thresholds.iterations)
        width = HINT_WINDOW * HINT_GROWTH ** s.gallop.astype(jnp.float64) * spacing
        return jnp.where(
            s.probe == 0,
            self._point(s, s.hint + width, True),
            self._point(s, s.hint - width, False),
        )

    def _plain_level(self, s: SearchState) -> jax.Array:
        return jnp.where(s.k == 0, s.hi, 0.5 * (s.lo + s.hi))

    def _plain_update(self, s: SearchState, up: jax.Array, r: RunResult) -> SearchState:
        """The plain bisection's step at its level, which climbed (`up`) with run `r`."""
        m = self._plain_level(s)
        first = s.k == 0
        return dataclasses.replace(
            s,
            k=s.k + 1,
            lo=jnp.where(up | first, s.lo, m),
            hi=jnp.where(up, m, s.hi),
            found=jnp.where(first, up, s.found),
            best=pick(up | first, r, s.best),
        )

    def _decided(self, s: SearchState) -> jax.Array:
        """Whether the plain search's next level is decided by what the probes found."""
        m = self._plain_level(s)
        return (s.probe == 2) & ~self._plain_done(s) & ((m >= s.known_hi) | (m <= s.known_lo))

    def _skip(self, s: SearchState) -> SearchState:
        """Take the plain search's steps whose levels the probes have decided, until one
        needs a run: a level at or above a climbing probe climbs, one at or below a probe
        that did not climb does not (the climbing run at `known_hi` stands for every level
        it decides, and is the one kept where the result is `known_hi` itself)."""

        def step(s):
            up = self._plain_level(s) >= s.known_hi
            # (a top decided not to climb is the probe that missed there: its run is `best`)
            return self._plain_update(s, up, pick(up, s.known_run, s.best))

        return jax.lax.while_loop(self._decided, step, s)

    def _hinted_update(self, s: SearchState, r: RunResult) -> SearchState:
        probing = s.probe < 2
        m = self._probe_level(s)
        up = r.climbed
        # above the hint: a climb ends this stage, a miss widens it (a miss at the top ends
        # the probes: nothing climbs); below: a miss ends the probes, a climb widens them
        above = s.probe == 0
        known_lo = jnp.where(probing & ~up, m, s.known_lo)
        known_hi = jnp.where(probing & up, m, s.known_hi)
        ends = jnp.where(above, up | (m >= s.top), ~up)
        probe = jnp.where(ends, jnp.where(above & up, 1, 2), s.probe)
        probed = dataclasses.replace(
            s,
            known_lo=known_lo,
            known_hi=known_hi,
            known_run=pick(up, r, s.known_run),
            # (the top's own run, when it is the probe that missed: a search that ends
            # there reports it, as the plain one does)
            best=pick(~up & (m >= s.top), r, s.best),
            probe=probe.astype(jnp.int32),
            gallop=jnp.where(ends, 0, s.gallop + 1).astype(jnp.int32),
        )
        # the next probe below lies at or under a level known (or, the base, assumed) not to
        # climb: none is needed
        floor = jnp.maximum(probed.known_lo, s.base)
        below_known = (probed.probe == 1) & (self._probe_level(probed) <= floor)
        probed = dataclasses.replace(
            probed, probe=jnp.where(below_known, 2, probed.probe).astype(jnp.int32)
        )
        plain = self._plain_update(s, up, r)
        return self._skip(pick(probing, probed, plain))

    def _scan_level(self, s: SearchState, j: jax.Array) -> jax.Array:
        return s.base + (s.top - s.base) * (j.astype(jnp.float64) + 1.0) / SCAN_LEVELS

    def level(self, s: SearchState) -> jax.Array:
        """The step level of the next run (over m g b)."""
        if self.friction:
            return jnp.where(s.k < SCAN_LEVELS, self._scan_level(s, s.k), 0.5 * (s.lo + s.hi))
        if self.hinted:
            return jnp.where(s.probe < 2, self._probe_level(s), self._plain_level(s))
        return self._plain_level(s)

    def update(self, s: SearchState, r: RunResult) -> SearchState:
        """The search after the run `r` at `level(s)`."""
        if self.hinted:
            return self._hinted_update(s, r)
        if not self.friction:
            return self._plain_update(s, r.climbed, r)
        m = self.level(s)
        scanning = s.k < SCAN_LEVELS
        take = scanning & r.climbed  # the scan's first climb: it bisects from here
        up = ~scanning & r.climbed
        below = jnp.where(s.k > 0, self._scan_level(s, s.k - 1), s.base)
        return dataclasses.replace(
            s,
            k=jnp.where(take, SCAN_LEVELS, s.k + 1),
            lo=jnp.where(take, below, jnp.where(scanning | up, s.lo, m)),
            hi=jnp.where(take | up, m, s.hi),
            found=s.found | take,
            first=jnp.where(take, s.k, s.first),
            best=pick(take | up, r, s.best),
            top_run=pick(scanning & (s.k == SCAN_LEVELS - 1), r, s.top_run),
        )

    def _plain_done(self, s: SearchState) -> jax.Array:
        return (s.k >= self.runs) | ((s.k == 1) & ~s.found)

    def done(self, s: SearchState) -> jax.Array:
        """Whether the search has ended: all its runs done, or no level climbed."""
        if self.friction:
            return (s.k >= self.runs) | ((s.k == SCAN_LEVELS) & ~s.found)
        if self.hinted:
            return (s.probe == 2) & self._plain_done(s)
        return self._plain_done(s)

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
