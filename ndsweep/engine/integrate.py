"""Integration of one design with event-based switching of the floor contact
(docs/model.md, "Regimes and events").

A run is a sequence of diffrax solves ("segments"). Each segment integrates one regime
(floor contact on or off) and stops at the first of: the floor event delta = 0 (lift-off or
landing, located by `diffrax.Event` root-finding), the top event theta = pi/2 (climbed), or
the horizon. After a floor event the run restarts in the other regime, as many times as the
motion needs. The segments are driven by a `lax.while_loop`, so a whole run is one jitted,
vmappable function (`simulate`); `trajectory` drives the same segment step from Python to
keep the time series.

Restart guard: each regime's floor event is one-sided, the crossing that leaves the regime
(delta falls through 0 in contact, -delta falls through 0 in flight), so the round-off
residue of delta at the restart instant cannot re-trigger it. Short bounces inside one step
are caught by capping the step at a fraction of the shortest natural period.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from ..model.equilibrium import equilibrium
from ..model.geometry import floor_penetration
from ..model.groups import Groups
from ..model.inputs import applied_torque
from ..model.physics import accelerations, corner_forces, vector_field
from ..types import Scalar, State
from .energy_stop import EnergyStop, cannot_climb, energy_stop_setup
from .settings import SolverSettings
from .status import Status


class Args(NamedTuple):
    """The `args` of the vector field and the events: the design, its torque input, and
    whether the floor contact is on in the current regime."""

    groups: Groups
    torque_input: Callable
    contact: jax.Array


class RunResult(eqx.Module):
    """Outcome of one run (all non-dimensional; times over sqrt(b/g)).

    `t_liftoff` is the first loss of floor contact, `liftoff_torque` the applied torque at
    the last loss of floor contact (the ramp threshold when `climbed`), NaN if none.
    `max_switch_delta` is the largest |delta| at a switch (a check on the event location).
    `energy_stop` says the run ended before the horizon because it provably could not climb
    (`SolverSettings.energy_stop`).
    """

    climbed: jax.Array
    status: jax.Array
    t_end: jax.Array
    t_liftoff: jax.Array
    t_top: jax.Array
    n_switches: jax.Array
    max_compression: jax.Array
    max_mu_c: jax.Array
    min_F_N: jax.Array
    steps: jax.Array
    liftoff_torque: jax.Array
    max_switch_delta: jax.Array
    energy_stop: jax.Array


class Extremes(eqx.Module):
    """Running extremes of a run at its accepted steps (non-dimensional)."""

    max_compression: jax.Array  # largest radial compression c
    max_mu_c: jax.Array  # largest friction factor needed at the corner, where F_N > 0
    min_F_N: jax.Array  # smallest corner normal force F_N

    def merge(self, other: Extremes) -> Extremes:
        """The extremes over both."""
        return Extremes(
            max_compression=jnp.maximum(self.max_compression, other.max_compression),
            max_mu_c=jnp.maximum(self.max_mu_c, other.max_mu_c),
            min_F_N=jnp.minimum(self.min_F_N, other.min_F_N),
        )

    @staticmethod
    def none() -> Extremes:
        """The extremes of no step at all (the identity of `merge`)."""
        return Extremes(jnp.array(-jnp.inf), jnp.array(-jnp.inf), jnp.array(jnp.inf))


def empty_result() -> RunResult:
    """A placeholder RunResult (zeros) with the right structure, for loop carries."""
    i, f = jnp.array(0, jnp.int32), jnp.array(0.0)
    return RunResult(
        climbed=jnp.array(False),
        status=i,
        t_end=f,
        t_liftoff=f,
        t_top=f,
        n_switches=i,
        max_compression=f,
        max_mu_c=f,
        min_F_N=f,
        steps=i,
        liftoff_torque=f,
        max_switch_delta=f,
        energy_stop=jnp.array(False),
    )


# ----------------------------------------------------------------------------- solver
def _diagnostics(t: Scalar, y: State, args: Args) -> Extremes:
    p, torque_input = args.groups, args.torque_input
    torque = applied_torque(p, torque_input, t)
    # the wheel's angular acceleration enters F_T only through J_w (0 for the paper's wheel)
    theta_ddot = jnp.where(p.Jw_mb2 > 0, accelerations(t, y, p, torque, args.contact)[0], 0.0)
    fn, _, mu = corner_forces(y, torque, p, theta_ddot)
    return Extremes(max_compression=y[1], max_mu_c=jnp.where(fn > 0, mu, -jnp.inf), min_F_N=fn)


class _Track(eqx.Module):
    """What the tracking solver remembers of the last accepted step."""

    dt: jax.Array
    t: jax.Array
    y: jax.Array
    extremes: Extremes


def _track(solver_state: tuple) -> _Track:
    """The `_Track` in a `_TrackingSolver`'s state (inner solver's state, track)."""
    return solver_state[1]


class _TrackingSolver(dfx.AbstractAdaptiveSolver, dfx.AbstractWrappedSolver):
    """Wraps a solver and keeps, in its state, the last accepted step (see `_Track`) and the
    running extremes of the compression, the friction factor and the corner normal force
    at the accepted steps."""

    solver: dfx.AbstractAdaptiveSolver  # type: ignore[misc]  # as in diffrax's HalfSolver

    @property
    def term_structure(self):
        return self.solver.term_structure

    @property
    def interpolation_cls(self):  # pyright: ignore
        return self.solver.interpolation_cls

    @property
    def term_compatible_contr_kwargs(self):
        return self.solver.term_compatible_contr_kwargs

    @property
    def scan_kind(self):
        # diffrax's ForwardMode looks through wrapped Runge-Kutta solvers for this.
        return self.solver.scan_kind

    def order(self, terms):
        return self.solver.order(terms)

    def error_order(self, terms):
        return self.solver.error_order(terms)

    def init(self, terms, t0, t1, y0, args):
        track = _Track(
            dt=jnp.asarray(t1 - t0), t=jnp.asarray(t0), y=y0, extremes=_diagnostics(t0, y0, args)
        )
        return self.solver.init(terms, t0, t1, y0, args), track

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        inner, track = solver_state
        y1, err, dense, inner, result = self.solver.step(terms, t0, t1, y0, args, inner, made_jump)
        # diffrax keeps the new solver state only when the step is accepted, so `track`
        # holds the last accepted step: its size, end point and the running extremes.
        track = _Track(
            dt=t1 - t0,
            t=jnp.asarray(t1),
            y=y1,
            extremes=track.extremes.merge(_diagnostics(t1, y1, args)),
        )
        return y1, err, dense, (inner, track), result

    def func(self, terms, t0, y0, args):
        return self.solver.func(terms, t0, y0, args)


def _floor_value(y, p, contact):
    """Positive inside the current regime; falls through 0 when the regime is left."""
    delta = floor_penetration(y[:2], p)
    return jnp.where(contact, delta, -delta)


def _top_value(y):
    return y[0] - jnp.pi / 2


def _event_value(y, p, contact, hysteresis):
    # One scalar for both events (bisection needs a scalar): it falls through zero when the
    # floor regime is left or when theta reaches pi/2; which one it was is read off the end
    # state. Both parts are positive inside a regime. The floor part switches at
    # delta = -h (lift-off) and +h (landing): after a switch the new regime's value starts at
    # +2h, well clear of the round-off in delta, so a one-sided event can neither re-fire at
    # once nor miss the next crossing because delta restarted on the wrong side of zero.
    return jnp.minimum(_floor_value(y, p, contact) + hysteresis, _top_value(y))


def _controller(p: Groups, settings: SolverSettings) -> dfx.PIDController:
    dtmax = settings.dtmax_fraction * 2 * jnp.pi / jnp.sqrt(jnp.maximum(p.K, p.K_v))
    return dfx.PIDController(rtol=settings.rtol, atol=settings.atol, dtmax=dtmax)


_SOLVER = _TrackingSolver(dfx.Tsit5(scan_kind="lax"))
_TERM = dfx.ODETerm(vector_field)
_DT_FIRST = 1e-3  # first trial step (non-dimensional); the controller adapts it at once


def _fresh_controller_state(p, settings, t0, y0, args):
    _, cs = _controller(p, settings).init(
        _TERM, t0, t0 + _DT_FIRST, y0, _DT_FIRST, args, _SOLVER.func, _SOLVER.order(_TERM)
    )
    return jax.tree.map(jnp.asarray, cs)


class _Segment(eqx.Module):
    """How one chunk ended: its end (the event time or the last accepted step), which event
    ended it, diffrax's result code, the carried solver state, and (when saving) its steps."""

    t: jax.Array
    y: jax.Array
    floor_hit: jax.Array
    top_hit: jax.Array
    result: dfx.RESULTS
    solver_state: tuple
    controller_state: tuple
    steps: jax.Array
    traj: tuple | None


def _chunk(
    s: _State,
    t1: Scalar,
    p: Groups,
    torque_input: Callable,
    settings: SolverSettings,
    save_steps: bool,
) -> _Segment:
    """Integrate the current regime for at most `settings.chunk_steps` steps.

    The solver's and the step-size controller's states and the step size are carried from
    one chunk to the next, so chunking does not change the steps taken; it only bounds how
    long the lanes of a vmapped batch wait for each other (a batch resynchronises at every
    chunk, not at every lane's floor-contact switch).
    """
    args = Args(p, torque_input, s.contact)
    event = dfx.Event(
        lambda t, y, args, **_: _event_value(
            y, args.groups, args.contact, settings.contact_hysteresis
        ),
        # Bisection on the step's bracket, not Newton: at a grazing touch-down Newton can
        # wander off the bracket and fail; the bracket always holds the sign change. The
        # crossing is always downward (flip=True), which also spares optimistix's bracket
        # check, that fails on the lanes of a batch that had no event.
        root_finder=optx.Bisection(  # type: ignore[call-arg]  # norm has a default
            rtol=settings.event_tol, atol=settings.event_tol, flip=True
        ),
        direction=False,
    )
    if save_steps:
        subs = [dfx.SubSaveAt(t0=True, steps=True), dfx.SubSaveAt(t1=True)]
        saveat = dfx.SaveAt(subs=subs, solver_state=True, controller_state=True)
    else:
        saveat = dfx.SaveAt(t1=True, solver_state=True, controller_state=True)
    # After a floor-contact switch the vector field jumps: restart the controller, and
    # `made_jump` makes the solver re-evaluate its first stage.
    controller_state = jax.tree.map(
        lambda a, b: jnp.where(s.restart, a, b),
        _fresh_controller_state(p, settings, s.t, s.y, args),
        s.controller_state,
    )
    sol = dfx.diffeqsolve(
        _TERM,
        _SOLVER,
        s.t,
        t1,
        s.dt,
        s.y,
        args,
        saveat=saveat,
        stepsize_controller=_controller(p, settings),
        event=event,
        max_steps=settings.chunk_steps,
        throw=False,
        adjoint=dfx.ForwardMode(),
        solver_state=s.solver_state,
        controller_state=controller_state,
        made_jump=s.restart,
    )
    if save_steps:
        ts_end, ys_end = sol.ts[1], sol.ys[1]
        traj = ((sol.ts[0], sol.ys[0]), (ts_end, ys_end))
    else:
        ts_end, ys_end = sol.ts, sol.ys
        traj = None
    hit = sol.result == dfx.RESULTS.event_occurred
    track = _track(sol.solver_state)
    # A lane without an event ends at its last accepted step. (diffeqsolve's own final
    # value is not that under vmap: when another lane of the batch had an event, every
    # lane goes through the event root-find, and a lane that stopped at max_steps is
    # extrapolated to the end of the step it would have tried next.)
    t_end = jnp.where(hit, ts_end[-1], track.t)
    y_end = jnp.where(hit, ys_end[-1], track.y)
    top_first = jnp.abs(_top_value(y_end)) <= jnp.abs(_floor_value(y_end, p, s.contact))
    return _Segment(
        t=t_end,
        y=y_end,
        floor_hit=hit & ~top_first,
        top_hit=hit & top_first,
        result=sol.result,
        solver_state=sol.solver_state,
        controller_state=sol.controller_state,
        steps=sol.stats["num_steps"],
        traj=traj,
    )


# ----------------------------------------------------------------------------- run state
class _State(eqx.Module):
    t: jax.Array
    y: jax.Array
    contact: jax.Array
    done: jax.Array
    climbed: jax.Array
    status: jax.Array
    n_switches: jax.Array
    t_liftoff: jax.Array
    t_top: jax.Array
    extremes: Extremes
    steps: jax.Array
    liftoff_torque: jax.Array
    max_switch_delta: jax.Array
    energy_stop: jax.Array
    stop_test: EnergyStop
    # integrator carry between chunks
    dt: jax.Array
    restart: jax.Array
    regime_steps: jax.Array
    solver_state: tuple
    controller_state: tuple


def _cannot_climb(s: _State, p: Groups, settings: SolverSettings) -> jax.Array:
    """True where the run provably cannot climb any more (see SolverSettings.energy_stop)."""
    if not settings.energy_stop:
        return jnp.array(False)
    return cannot_climb(s.stop_test, s.t, s.y, s.contact, p, settings.energy_margin)


def _with_energy_stop(s: _State, p: Groups, settings: SolverSettings) -> _State:
    """`s`, ended as not climbed if it is running and provably cannot climb."""
    stop = ~s.done & _cannot_climb(s, p, settings)
    return dataclasses.replace(s, done=s.done | stop, energy_stop=stop)


def initial_state(p: Groups, torque_input: Callable, settings: SolverSettings) -> _State:
    """The run state at t = 0: at rest in floor contact under the applied preload (a run
    without such an equilibrium is done at once, status NO_EQUILIBRIUM)."""
    q0, residual = equilibrium(p, p.efficiency * p.preload_mgb)
    y0 = jnp.concatenate([q0, jnp.zeros(2)])
    delta0 = floor_penetration(q0, p)
    ok = (
        (residual < 1e-9)
        & (delta0 > 0)
        & (q0[0] > jnp.pi / 2)
        & (q0[0] < jnp.pi)
        & (q0[1] > -1e-9)
        & jnp.all(jnp.isfinite(q0))
    )
    nan = jnp.array(jnp.nan)
    t0 = jnp.array(0.0)
    args = Args(p, torque_input, jnp.array(True))
    solver_state = jax.tree.map(jnp.asarray, _SOLVER.init(_TERM, t0, t0 + _DT_FIRST, y0, args))
    s = _State(
        t=t0,
        y=y0,
        contact=jnp.array(True),
        done=~ok,
        climbed=jnp.array(False),
        status=jnp.where(ok, Status.OK, Status.NO_EQUILIBRIUM).astype(jnp.int32),
        n_switches=jnp.array(0, jnp.int32),
        t_liftoff=nan,
        t_top=nan,
        extremes=Extremes.none(),
        steps=jnp.array(0, jnp.int32),
        liftoff_torque=nan,
        max_switch_delta=jnp.array(0.0),
        energy_stop=jnp.array(False),
        stop_test=energy_stop_setup(p, torque_input, q0, settings.energy_stop),
        dt=jnp.array(_DT_FIRST),
        restart=jnp.array(True),
        regime_steps=jnp.array(0, jnp.int32),
        solver_state=solver_state,
        controller_state=_fresh_controller_state(p, settings, t0, y0, args),
    )
    return _with_energy_stop(s, p, settings)


def _status(seg: _Segment, regime_steps: jax.Array, settings: SolverSettings) -> jax.Array:
    """The status after a chunk (before the switch count is checked)."""
    R = dfx.RESULTS
    finite = jnp.all(jnp.isfinite(seg.y))
    chunk_full = seg.result == R.max_steps_reached
    solved = (seg.result == R.successful) | (seg.result == R.event_occurred) | chunk_full
    return jnp.select(
        [~finite, regime_steps > settings.max_steps, ~solved],
        [Status.NONFINITE, Status.STEP_LIMIT, Status.SOLVER_FAILURE],
        Status.OK,
    ).astype(jnp.int32)


def advance(
    s: _State,
    p: Groups,
    torque_input: Callable,
    horizon: Scalar,
    settings: SolverSettings,
    save_steps: bool,
) -> tuple[_State, tuple | None]:
    """One chunk from the current state, and the bookkeeping of what ended it."""
    t1 = jnp.where(s.done, s.t, horizon)  # a finished lane of a batch does no work
    seg = _chunk(s, t1, p, torque_input, settings, save_steps)
    regime_steps = s.regime_steps + seg.steps.astype(jnp.int32)
    status = _status(seg, regime_steps, settings)
    failed = status != Status.OK
    top = seg.top_hit & ~failed
    switch = seg.floor_hit & ~top & ~failed
    liftoff = switch & s.contact
    n_switches = s.n_switches + switch.astype(jnp.int32)
    too_many = n_switches > settings.max_switches
    status = jnp.where(too_many & ~failed, Status.TOO_MANY_SWITCHES, status).astype(jnp.int32)
    delta = jnp.abs(floor_penetration(seg.y[:2], p))
    chunk_full = seg.result == dfx.RESULTS.max_steps_reached
    horizon_reached = ~chunk_full & ~seg.floor_hit & ~seg.top_hit
    track = _track(seg.solver_state)
    new = dataclasses.replace(
        s,
        t=seg.t,
        y=seg.y,
        contact=jnp.where(switch, ~s.contact, s.contact),
        done=top | failed | too_many | horizon_reached,
        climbed=top,
        status=status,
        n_switches=n_switches,
        t_liftoff=jnp.where(liftoff & jnp.isnan(s.t_liftoff), seg.t, s.t_liftoff),
        t_top=jnp.where(top, seg.t, s.t_top),
        extremes=s.extremes.merge(track.extremes),
        steps=s.steps + seg.steps.astype(jnp.int32),
        liftoff_torque=jnp.where(liftoff, torque_input(seg.t), s.liftoff_torque),
        max_switch_delta=jnp.where(
            switch, jnp.maximum(s.max_switch_delta, delta), s.max_switch_delta
        ),
        dt=track.dt,
        restart=switch,
        regime_steps=jnp.where(switch, 0, regime_steps).astype(jnp.int32),
        solver_state=seg.solver_state,
        controller_state=seg.controller_state,
    )
    new = _with_energy_stop(new, p, settings)
    # A lane that was already done keeps its state unchanged.
    new = jax.tree.map(lambda a, b: jnp.where(s.done, a, b), s, new)
    return new, seg.traj


def final_result(s: _State) -> RunResult:
    """The `RunResult` of a finished run state (CORNER_SEPARATION if F_N went negative)."""
    sep = (s.status == Status.OK) & (s.extremes.min_F_N < 0)
    status = jnp.where(sep, Status.CORNER_SEPARATION, s.status).astype(jnp.int32)
    return RunResult(
        climbed=s.climbed,
        status=status,
        t_end=s.t,
        t_liftoff=s.t_liftoff,
        t_top=s.t_top,
        n_switches=s.n_switches,
        max_compression=s.extremes.max_compression,
        max_mu_c=s.extremes.max_mu_c,
        min_F_N=s.extremes.min_F_N,
        steps=s.steps,
        liftoff_torque=s.liftoff_torque,
        max_switch_delta=s.max_switch_delta,
        energy_stop=s.energy_stop,
    )


def simulate(
    p: Groups,
    torque_input: Callable,
    horizon: Scalar,
    settings: SolverSettings = SolverSettings(),
) -> RunResult:
    """Run one design from rest under the preload, with the torque input from t = 0,
    until it climbs (theta = pi/2) or the (non-dimensional) horizon.

    Pure and traceable: wrap in `jax.jit` / `jax.vmap` (see `simulate_jit`).
    """
    s0 = initial_state(p, torque_input, settings)
    s = jax.lax.while_loop(
        lambda s: ~s.done,
        lambda s: advance(s, p, torque_input, horizon, settings, False)[0],
        s0,
    )
    return final_result(s)


_simulate = jax.jit(simulate, static_argnames="settings")


def simulate_jit(
    p: Groups,
    torque_input: Callable,
    horizon: Scalar,
    settings: SolverSettings = SolverSettings(),
) -> RunResult:
    """`simulate`, jitted. The horizon goes in as a float64 array, so a Python float and an
    array share one compile."""
    return _simulate(p, torque_input, jnp.asarray(horizon, dtype=jnp.float64), settings)
