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
from typing import Any, NamedTuple

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jax.typing import ArrayLike

from ..model import contact as fm
from ..model.energy import radial_spring_energy
from ..model.equilibrium import equilibrium
from ..model.geometry import floor_penetration
from ..model.groups import Groups
from ..model.inputs import applied_torque
from ..model.physics import (
    corner_forces,
    kinematics,
    radial_spring,
    vector_field,
)
from ..types import Scalar, State
from .energy_stop import cannot_climb, energy_stop_setup
from .results import FRICTION_FIELDS, Extremes, RunResult
from .run_state import _State, _Track
from .settings import SolverSettings
from .status import Status


class Args(NamedTuple):
    """The `args` of the vector field and the events: the design, its torque input,
    whether the floor contact is on in the current regime, and (friction model) the modes
    of the corner and the floor (`ndsweep.model.contact`)."""

    groups: Groups
    torque_input: Callable
    contact: jax.Array
    corner: jax.Array = jnp.array(0, jnp.int32)
    floor_mode: jax.Array = jnp.array(0, jnp.int32)
    event_mask: jax.Array = jnp.ones(3, bool)  # the friction model's contact events in play
    drive_friction: bool = True  # static: the friction model evaluates the drive's friction


def _friction(y: jax.Array) -> bool:
    """Whether a state is the friction model's (its length says so; static)."""
    return y.shape[-1] == fm.FRICTION_STATE


def _field(t: ArrayLike, y: State, args: Args) -> State:
    """dy/dt of either model."""
    if not _friction(y):
        return vector_field(t, y, args)
    p = args.groups
    torque = applied_torque(p, args.torque_input, jnp.asarray(t))
    return fm.friction_rates(
        y, p, torque, args.contact, args.corner, args.floor_mode, args.drive_friction
    )[0]


# ----------------------------------------------------------------------------- solver
def _diagnostics(t: Scalar, y: State, args: Args, rates: State | None = None) -> Extremes:
    """The extremes' values at (t, y). `rates`, where given, is dy/dt there (a step's last
    stage), which the rolling model's corner force then reads its theta_ddot from (the
    friction model's extremes come from its contact dynamics and do not use it)."""
    p, torque_input = args.groups, args.torque_input
    torque = applied_torque(p, torque_input, t)
    if _friction(y):
        dyn = fm.contact_dynamics(
            y, p, torque, args.contact, args.corner, args.floor_mode, args.drive_friction
        )
        on = args.corner != fm.CORNER_OFF
        slip_c = on & (args.corner != fm.CORNER_STICK)
        slip_f = args.contact & (p.mu_floor > 0) & (args.floor_mode != fm.FLOOR_STICK)
        speed = jnp.maximum(
            jnp.where(slip_c, jnp.abs(dyn.v_c), 0.0), jnp.where(slip_f, jnp.abs(dyn.v_f), 0.0)
        )
        return Extremes(
            max_compression=y[1],
            max_mu_c=jnp.where(on & (dyn.F_N > 0), jnp.abs(dyn.F_T) / dyn.F_N, -jnp.inf),
            min_F_N=jnp.where(on, dyn.F_N, jnp.inf),
            max_slip_speed=speed,
        )
    # the wheel's angular acceleration enters F_T only through J_w (0 for the paper's wheel)
    if rates is None:
        rates = _field(t, y, args)
    theta_ddot = jnp.where(p.Jw_mb2 > 0, rates[2], 0.0)
    fn, _, mu = corner_forces(y, torque, p, theta_ddot)
    return Extremes(
        max_compression=y[1],
        max_mu_c=jnp.where(fn > 0, mu, -jnp.inf),
        min_F_N=fn,
        max_slip_speed=jnp.array(0.0),
    )


def _track(solver_state: tuple) -> _Track:
    """The `_Track` in a `_TrackingSolver`'s state (inner solver's state, track)."""
    return solver_state[1]


class _TrackingSolver(dfx.AbstractAdaptiveSolver, dfx.AbstractWrappedSolver):
    """Wraps a solver and keeps, in its state, the last accepted step (see `_Track`) and the
    running extremes of the compression, the friction factor and the corner normal force
    at the accepted steps. The wrapped solver must be an explicit Runge-Kutta method whose
    last stage is its result and is carried as its state (first same as last), as Tsit5:
    the extremes read dy/dt at the step's end from that state."""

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
        first = _diagnostics(t0, y0, args)
        track = _Track(
            dt=jnp.asarray(t1 - t0), t=jnp.asarray(t0), y=y0, extremes=first, before=first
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
            # Tsit5's last stage is evaluated at the step's result (t1, y1) and carried
            # as the next step's first (FSAL): dy/dt at the end, in this step's regime
            extremes=track.extremes.merge(_diagnostics(t1, y1, args, rates=inner[1])),
            before=track.extremes,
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


def _event_parts(t: ArrayLike, y: State, args: Args, hysteresis: float) -> jax.Array:
    """Every event's value (each positive inside the regime): floor contact, top, and, in
    the friction model, the corner on/off, corner stick/slip and floor stick/slip."""
    p, contact = args.groups, args.contact
    parts = [_floor_value(y, p, contact) + hysteresis, _top_value(y)]
    if _friction(y):
        torque = applied_torque(p, args.torque_input, jnp.asarray(t))
        contact_parts = fm.event_parts(
            y, p, torque, contact, args.corner, args.floor_mode, hysteresis, args.drive_friction
        )
        contact_parts = jnp.where(args.event_mask, contact_parts, jnp.inf)
        return jnp.concatenate([jnp.stack(parts), contact_parts])
    return jnp.stack(parts)


def _event_value(y, p, contact, hysteresis):
    # One scalar for both events (bisection needs a scalar): it falls through zero when the
    # floor regime is left or when theta reaches pi/2; which one it was is read off the end
    # state. Both parts are positive inside a regime. The floor part switches at
    # delta = -h (lift-off) and +h (landing): after a switch the new regime's value starts at
    # +2h, well clear of the round-off in delta, so a one-sided event can neither re-fire at
    # once nor miss the next crossing because delta restarted on the wrong side of zero.
    return jnp.minimum(_floor_value(y, p, contact) + hysteresis, _top_value(y))


class _CarryingController(dfx.AbstractAdaptiveStepSizeController):
    """A PID controller whose state also holds the end of the step it proposes next, so
    that a run cut into chunks (one `diffeqsolve` each) goes on with the step the
    controller chose, not with the last accepted one: the steps do not depend on where the
    chunks end. (Restarting a chunk with the last accepted step size instead makes a
    different step sequence, and where that step is too long it is rejected again at every
    chunk of a few steps: the run never moves on.)"""

    pid: dfx.PIDController
    rtol: Any  # the PID's own (diffrax reads them off an adaptive controller)
    atol: Any
    norm: Callable

    def __init__(self, pid: dfx.PIDController):
        self.pid, self.rtol, self.atol, self.norm = pid, pid.rtol, pid.atol, pid.norm

    def wrap(self, direction):
        return _CarryingController(self.pid.wrap(direction))

    def init(self, terms, t0, t1, y0, dt0, args, func, error_order):
        t_next, state = self.pid.init(terms, t0, t1, y0, dt0, args, func, error_order)
        return t_next, (state, jnp.asarray(t_next))

    def adapt_step_size(self, t0, t1, y0, y1_candidate, args, y_error, error_order, state):
        keep, t_start, t_next, jump, inner, result = self.pid.adapt_step_size(
            t0, t1, y0, y1_candidate, args, y_error, error_order, state[0]
        )
        return keep, t_start, t_next, jump, (inner, jnp.asarray(t_next)), result


def _controller(p: Groups, settings: SolverSettings) -> _CarryingController:
    dtmax = settings.dtmax_fraction * 2 * jnp.pi / jnp.sqrt(jnp.maximum(p.K, p.K_v))
    return _CarryingController(
        dfx.PIDController(rtol=settings.rtol, atol=settings.atol, dtmax=dtmax)
    )


def _step_to(t: jax.Array, t_next: jax.Array) -> jax.Array:
    """A step size dt with t + dt == t_next in floating point (diffeqsolve starts its
    first step at t + dt0), where t_next - t alone may round to a neighbour."""
    dt = t_next - t
    up, down = jnp.nextafter(dt, jnp.inf), jnp.nextafter(dt, -jnp.inf)
    return jnp.where(t + dt == t_next, dt, jnp.where(t + up == t_next, up, down))


_SOLVER = _TrackingSolver(dfx.Tsit5(scan_kind="lax"))
_TERM = dfx.ODETerm(_field)
_DT_FIRST = 1e-3  # first trial step (non-dimensional); the controller adapts it at once


def _fresh_controller_state(p, settings, t0, y0, args):
    _, cs = _controller(p, settings).init(
        _TERM, t0, t0 + _DT_FIRST, y0, _DT_FIRST, args, _SOLVER.func, _SOLVER.order(_TERM)
    )
    return jax.tree.map(jnp.asarray, cs)


class _EventBisection(optx.Bisection):
    """optimistix's bisection, which also ends once no float lies strictly inside the
    bracket. Its own test asks for |f| < atol as well as a short bracket; where an event's
    function is steep (a stiff tire's corner force, dF/dt ~ K c_dot), |f| at the two floats
    around the root can stay above atol, the bisection runs to its step limit and the run
    failed (status solver_failure) at a perfectly regular event. It then returns one of
    the two floats around the root (the contact hysteresis absorbs which). Where the
    bracket still has room, the test and the steps are optimistix's, bit for bit."""

    def terminate(self, fn, y, args, options, state, tags):
        done, result = super().terminate(fn, y, args, options, state, tags)
        low, high = jnp.minimum(state.lower, state.upper), jnp.maximum(state.lower, state.upper)
        # (a NaN event function still fails, as with optimistix's own test)
        collapsed = (jnp.nextafter(low, high) >= high) & jnp.isfinite(state.error)
        return done | collapsed, result


class _Segment(eqx.Module):
    """How one chunk ended: its end (the event time or the last accepted step), which event
    ended it, diffrax's result code, the carried solver state, and (when saving) its steps."""

    t: jax.Array
    y: jax.Array
    floor_hit: jax.Array
    top_hit: jax.Array
    which: jax.Array  # the event that ended it (index into `_event_parts`), -1 for none
    extremes: Extremes  # the running extremes of its accepted steps (up to its end)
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

    The solver's and the step-size controller's states and the step the controller
    proposed are carried from one chunk to the next, so chunking does not change the steps
    taken (docs/model.md, "Chunked solves"); it only bounds how long the lanes of a vmapped
    batch wait for each other (a batch resynchronises at every chunk, not at every lane's
    floor-contact switch). The checks made between chunks (the energy stop, the step limit)
    act at chunk ends.
    """
    args = Args(
        p, torque_input, s.contact, s.corner, s.floor_mode, s.event_mask, settings.drive_friction
    )
    if settings.friction:

        def cond(t, y, args, **_):
            return jnp.min(_event_parts(t, y, args, settings.contact_hysteresis))
    else:

        def cond(t, y, args, **_):
            return _event_value(y, args.groups, args.contact, settings.contact_hysteresis)

    event = dfx.Event(
        cond,
        # Bisection on the step's bracket, not Newton: at a grazing touch-down Newton can
        # wander off the bracket and fail; the bracket always holds the sign change. The
        # crossing is always downward (flip=True), which also spares optimistix's bracket
        # check, that fails on the lanes of a batch that had no event.
        root_finder=_EventBisection(  # type: ignore[call-arg]  # norm has a default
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
    # A restart (a new regime) begins with the last accepted step size; a chunk that goes
    # on in the same regime, with the step its controller proposed.
    dt0 = jnp.where(s.restart, s.dt, _step_to(s.t, s.controller_state[1]))
    # The track starts at the chunk's start: after an event, the last accepted step it
    # holds ends past the event, in the old regime, and a chunk whose every step is
    # rejected must end where it began, not there.
    inner, track = s.solver_state
    solver_state = (inner, dataclasses.replace(track, t=s.t, y=s.y))
    sol = dfx.diffeqsolve(
        _TERM,
        _SOLVER,
        s.t,
        t1,
        dt0,
        s.y,
        args,
        saveat=saveat,
        stepsize_controller=_controller(p, settings),
        event=event,
        max_steps=settings.chunk_steps,
        throw=False,
        adjoint=dfx.ForwardMode(),
        solver_state=solver_state,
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
    if settings.friction:
        which = jnp.argmin(_event_parts(t_end, y_end, args, settings.contact_hysteresis))
        floor_hit, top_hit = hit & (which == 0), hit & (which == 1)
        which = jnp.where(hit, which, -1).astype(jnp.int32)
    else:
        top_first = jnp.abs(_top_value(y_end)) <= jnp.abs(_floor_value(y_end, p, s.contact))
        floor_hit, top_hit = hit & ~top_first, hit & top_first
        which = jnp.where(floor_hit, 0, jnp.where(top_hit, 1, -1)).astype(jnp.int32)
    extremes = track.extremes
    # The solver keeps its first-same-as-last stage only from an accepted step: after a
    # restart whose every step was rejected it still holds the one from before the
    # restart, so the next chunk must evaluate its first stage again.
    (first_step, f0), _ = sol.solver_state
    first_step = first_step | (s.restart & (sol.stats["num_accepted_steps"] == 0))
    if settings.friction:
        # The step that holds the event ends past it, in modes that no longer hold there:
        # its extremes are those before it and at the event.
        at_event = track.before.merge(_diagnostics(t_end, y_end, args))
        extremes = jax.tree.map(lambda a, b: jnp.where(hit, a, b), at_event, extremes)
        track = dataclasses.replace(track, extremes=extremes, before=extremes)
    solver_state = ((first_step, f0), track)
    return _Segment(
        t=t_end,
        y=y_end,
        extremes=extremes,
        floor_hit=floor_hit,
        top_hit=top_hit,
        which=which,
        result=sol.result,
        solver_state=solver_state,
        controller_state=sol.controller_state,
        steps=sol.stats["num_steps"],
        traj=traj,
    )


def _cannot_climb(s: _State, p: Groups, settings: SolverSettings) -> jax.Array:
    """True where the run provably cannot climb any more (see SolverSettings.energy_stop)."""
    if not settings.energy_stop or settings.friction:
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
    corner = floor_mode = jnp.array(0, jnp.int32)
    lost = energy0 = jnp.array(0.0)
    mask = jnp.ones(3, bool)
    if settings.friction:
        y0, ok, corner, floor_mode, mask, lost, energy0 = _friction_start(
            p, torque_input, y0, ok, settings
        )
    args = Args(p, torque_input, jnp.array(True), corner, floor_mode, mask, settings.drive_friction)
    solver_state = jax.tree.map(jnp.asarray, _SOLVER.init(_TERM, t0, t0 + _DT_FIRST, y0, args))
    s = _State(
        t=t0,
        y=y0,
        contact=jnp.array(True),
        corner=corner,
        floor_mode=floor_mode,
        event_mask=mask,
        done=~ok,
        climbed=jnp.array(False),
        status=_start_status(ok, p, settings),
        n_switches=jnp.array(0, jnp.int32),
        t_liftoff=nan,
        t_top=nan,
        extremes=Extremes.none(),
        steps=jnp.array(0, jnp.int32),
        liftoff_torque=nan,
        max_switch_delta=jnp.array(0.0),
        energy_stop=jnp.array(False),
        slip_time=jnp.zeros(2),
        n_slip_switches=jnp.array(0, jnp.int32),
        n_separations=jnp.array(0, jnp.int32),
        n_contact_events=jnp.array(0, jnp.int32),
        n_masked_events=(~jnp.all(mask)).astype(jnp.int32),
        lost=lost,
        energy0=energy0,
        stop_test=energy_stop_setup(
            p, torque_input, q0, settings.energy_stop and not settings.friction
        ),
        dt=jnp.array(_DT_FIRST),
        restart=jnp.array(True),
        regime_steps=jnp.array(0, jnp.int32),
        solver_state=solver_state,
        controller_state=_fresh_controller_state(p, settings, t0, y0, args),
    )
    return _with_energy_stop(s, p, settings)


def _start_status(ok: jax.Array, p: Groups, settings: SolverSettings) -> jax.Array:
    """OK, NO_EQUILIBRIUM, or (friction model) MASSLESS_WHEEL for J_w <= 0."""
    status = jnp.where(ok, Status.OK, Status.NO_EQUILIBRIUM)
    if settings.friction:
        status = jnp.where(p.Jw_mb2 > 0, status, Status.MASSLESS_WHEEL)
    return status.astype(jnp.int32)


def _friction_start(
    p: Groups,
    torque_input: Callable,
    y_rest: State,
    ok_rest: jax.Array,
    settings: SolverSettings,
) -> tuple[State, jax.Array, jax.Array, jax.Array, jax.Array, jax.Array, jax.Array]:
    """The friction model's start: at rest against the corner under the preload (v0 = 0,
    the rolling model's equilibrium, the floor carrying no tangential force), or rolling
    into the corner at v0 (`ndsweep.model.contact.approach_state`). Returns (y0, ok, corner
    mode, floor mode, event mask, energy lost in an impact at the touch, energy at the
    start)."""
    standing = jnp.concatenate([y_rest, jnp.zeros(fm.FRICTION_STATE - 4)])
    approach = fm.approach_state(p)
    moving = p.v0_gb > 0
    y0 = jnp.where(moving, approach, standing)
    delta = p.e - (p.r - y0[1]) * jnp.sin(y0[0])
    ok = jnp.where(moving, jnp.all(jnp.isfinite(approach)) & (delta > 0), ok_rest)
    ok = ok & (p.Jw_mb2 > 0)
    on = jnp.array(True)
    torque = applied_torque(p, torque_input, jnp.array(0.0))
    y0, corner, floor_mode, mask, lost = _settle(
        y0, p, torque, on, on, on, settings.contact_hysteresis, settings.drive_friction
    )
    energy0 = fm.contact_energy(y0, p, on, corner != fm.CORNER_OFF) + lost
    return y0, ok, corner, floor_mode, mask, lost, energy0


def _settle(
    y: State,
    p: Groups,
    torque: jax.Array,
    floor_on: jax.Array,
    corner_on: jax.Array,
    touches: jax.Array,
    hysteresis: float,
    drive_friction: bool = True,
) -> tuple[State, jax.Array, jax.Array, jax.Array, jax.Array]:
    """The state and modes after an event (or at the start): the impact of a wheel that
    touches the corner (`touches`) with mu_corner = inf, the corner let go at once if that
    impact leaves no compressive force, the modes chosen (`select_modes`), omega set to
    theta_dot where the corner sticks or starts to slip from rest, and the contact events
    in play (those positive now: a part that starts negative could never cross zero and
    would hide every other event). Returns (y, corner mode, floor mode, event mask, energy
    lost in the impact)."""
    y, lost = _touch(y, p, touches)
    fn_kv = radial_spring(y[1], p) + p.D * y[3]
    corner_on = corner_on & (fn_kv > 0)
    corner, floor_mode = fm.select_modes(y, p, torque, floor_on, corner_on, drive_friction)
    # Contacts at rest (sticking, or starting to slip from rest) get a slip speed of exactly
    # 0, so that their events start at +h_c and their drift does not build up.
    v_c, v_f = fm.slip_speeds(y, p, kinematics(y, p))
    corner_rest = (corner != fm.CORNER_OFF) & (jnp.abs(v_c) <= fm.V_TOL)
    floor_rest = floor_on & (p.mu_floor > 0) & (jnp.abs(v_f) <= fm.V_TOL)
    y = fm.project_to_rest(y, p, corner_rest, floor_rest)
    y = jnp.where(corner == fm.CORNER_STICK, y.at[4].set(y[2]), y)
    parts = fm.event_parts(y, p, torque, floor_on, corner, floor_mode, hysteresis, drive_friction)
    return y, corner, floor_mode, parts > 0, lost


def _touch(y: State, p: Groups, touches: jax.Array) -> tuple[State, jax.Array]:
    """y after the wheel touches the corner (where `touches`): with mu_corner = inf a
    slipping wheel is stopped by a plastic tangential impact; with finite friction it
    slips on. Returns the state and the kinetic energy the impact took."""
    v_c = (p.r - y[1]) * (y[2] - y[4])
    hit = touches & ~jnp.isfinite(p.mu_corner) & (jnp.abs(v_c) > fm.V_TOL)
    y_hit, loss = fm.corner_impact(y, p)
    return jnp.where(hit, y_hit, y), jnp.where(hit, loss, 0.0)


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
    horizon_reached = ~chunk_full & (seg.which < 0)
    track = _track(seg.solver_state)
    contact = jnp.where(switch, ~s.contact, s.contact)
    y, corner, floor_mode, event_mask = seg.y, s.corner, s.floor_mode, s.event_mask
    slip_time, n_slip, n_sep, lost = s.slip_time, s.n_slip_switches, s.n_separations, s.lost
    n_events, n_masked = s.n_contact_events, s.n_masked_events
    restart = switch
    if settings.friction:
        changed = ~top & ~failed & (seg.which >= 2)  # a corner or friction event
        corner_was_on = s.corner != fm.CORNER_OFF
        toggle_corner = changed & (seg.which == 2)
        corner_on = jnp.where(toggle_corner, ~corner_was_on, corner_was_on)
        separated = toggle_corner & corner_was_on
        released = radial_spring_energy(jnp.maximum(y[1], 0.0), p)
        restart = switch | changed
        torque = applied_torque(p, torque_input, seg.t)
        y_new, new_corner, new_floor, new_mask, impact = _settle(
            y, p, torque, contact, corner_on, toggle_corner & ~corner_was_on,
            settings.contact_hysteresis, settings.drive_friction,
        )  # fmt: skip
        corner = jnp.where(restart, new_corner, s.corner).astype(jnp.int32)
        floor_mode = jnp.where(restart, new_floor, s.floor_mode).astype(jnp.int32)
        event_mask = jnp.where(restart, new_mask, s.event_mask)
        y = jnp.where(restart, y_new, y)
        impact = jnp.where(restart, impact, 0.0)
        corner_on = corner != fm.CORNER_OFF
        # time in this chunk's modes; stick <-> slip changes of a contact that stays on
        dt = seg.t - s.t
        slip_c = corner_was_on & (s.corner != fm.CORNER_STICK)
        slip_f = s.contact & (p.mu_floor > 0) & (s.floor_mode != fm.FLOOR_STICK)
        slip_time = slip_time + jnp.stack([jnp.where(slip_c, dt, 0.0), jnp.where(slip_f, dt, 0.0)])
        flip_c = (
            corner_was_on
            & corner_on
            & ((s.corner == fm.CORNER_STICK) != (corner == fm.CORNER_STICK))
        )
        floor_friction = s.contact & contact & (p.mu_floor > 0)
        flip_f = floor_friction & (
            (s.floor_mode == fm.FLOOR_STICK) != (floor_mode == fm.FLOOR_STICK)
        )
        n_slip = (
            n_slip + (flip_c & restart).astype(jnp.int32) + (flip_f & restart).astype(jnp.int32)
        )
        n_sep = n_sep + separated.astype(jnp.int32)
        # touching again with c > 0 brings the tire's spring energy back (it left at the
        # separation): the balance books it as a negative loss
        touched = toggle_corner & ~corner_was_on & corner_on
        regained = radial_spring_energy(jnp.maximum(y[1], 0.0), p)
        lost = lost + jnp.where(separated, released, 0.0) - jnp.where(touched, regained, 0.0)
        lost = lost + impact
        n_events = n_events + changed.astype(jnp.int32)
        n_masked = n_masked + (restart & ~jnp.all(event_mask)).astype(jnp.int32)
        too_many = too_many | (n_events > settings.max_switches)
        status = jnp.where(too_many & ~failed, Status.TOO_MANY_SWITCHES, status).astype(jnp.int32)
    new = dataclasses.replace(
        s,
        t=seg.t,
        y=y,
        contact=contact,
        corner=corner,
        floor_mode=floor_mode,
        event_mask=event_mask,
        slip_time=slip_time,
        n_slip_switches=n_slip,
        n_separations=n_sep,
        n_contact_events=n_events,
        n_masked_events=n_masked,
        lost=lost,
        done=top | failed | too_many | horizon_reached,
        climbed=top,
        status=status,
        n_switches=n_switches,
        t_liftoff=jnp.where(liftoff & jnp.isnan(s.t_liftoff), seg.t, s.t_liftoff),
        t_top=jnp.where(top, seg.t, s.t_top),
        extremes=s.extremes.merge(seg.extremes),
        steps=s.steps + seg.steps.astype(jnp.int32),
        liftoff_torque=jnp.where(liftoff, torque_input(seg.t), s.liftoff_torque),
        max_switch_delta=jnp.where(
            switch, jnp.maximum(s.max_switch_delta, delta), s.max_switch_delta
        ),
        dt=track.dt,
        restart=restart,
        regime_steps=jnp.where(restart, 0, regime_steps).astype(jnp.int32),
        solver_state=seg.solver_state,
        controller_state=seg.controller_state,
    )
    new = _with_energy_stop(new, p, settings)
    # A lane that was already done keeps its state unchanged.
    new = jax.tree.map(lambda a, b: jnp.where(s.done, a, b), s, new)
    return new, seg.traj


def final_result(s: _State, p: Groups | None = None) -> RunResult:
    """The `RunResult` of a finished run state (rolling model: CORNER_SEPARATION if F_N
    went negative; the friction model's corner cannot pull, it separates). The friction
    model's energy balance needs the groups `p`."""
    friction = _friction(s.y)
    sep = (s.status == Status.OK) & (s.extremes.min_F_N < 0) & (not friction)
    status = jnp.where(sep, Status.CORNER_SEPARATION, s.status).astype(jnp.int32)
    nan = jnp.array(jnp.nan)
    if friction:
        assert p is not None, "the friction model's result needs the groups"
        y = s.y
        energy = fm.contact_energy(y, p, s.contact, s.corner != fm.CORNER_OFF)
        works = y[5] + y[6] + y[7] + y[8]
        out = dict(
            slip_time_corner=s.slip_time[0],
            slip_time_floor=s.slip_time[1],
            slip_distance_corner=y[9],
            slip_distance_floor=y[10],
            max_slip_speed=s.extremes.max_slip_speed,
            n_slip_switches=s.n_slip_switches,
            n_separations=s.n_separations,
            n_masked_events=s.n_masked_events,
            slip_work=-(y[7] + y[8]),
            energy_residual=energy + s.lost - s.energy0 - works,
        )
    else:
        zero, izero = jnp.array(0.0), jnp.array(0, jnp.int32)
        out = {k: (izero if k.startswith("n_") else zero) for k in FRICTION_FIELDS}
        out["energy_residual"] = nan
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
        **out,
    )


def simulate(
    p: Groups,
    torque_input: Callable,
    horizon: Scalar,
    settings: SolverSettings = SolverSettings(),
) -> RunResult:
    """Run one design from rest under the preload, with the torque input from t = 0,
    until it climbs (theta = pi/2) or the (non-dimensional) horizon.

    Pure and traceable: wrap in `jax.jit` / `jax.vmap` (see `ndsweep.engine.jitted.simulate_jit`).
    """
    return run_to_end(initial_state(p, torque_input, settings), p, torque_input, horizon, settings)


def run_to_end(
    s: _State,
    p: Groups,
    torque_input: Callable,
    horizon: Scalar,
    settings: SolverSettings = SolverSettings(),
) -> RunResult:
    """`simulate`'s loop from the run state `s` (e.g. one set up by hand from a given state):
    advance it until the run ends, and return its result. Pure and traceable."""
    s = jax.lax.while_loop(
        lambda s: ~s.done,
        lambda s: advance(s, p, torque_input, horizon, settings, False)[0],
        s,
    )
    return final_result(s, p)
