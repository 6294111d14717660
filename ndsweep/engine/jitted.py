"""The jitted entry points of one design: `simulate_jit`, `min_climb_torque_jit` and
`ramp_threshold_jit`.

Each is a `StoredJit` (`ndsweep.engine.stored`): traced once per machine and key, then
loaded. This module is light: the integrator (diffrax) is imported only when an entry
point must be traced, so a warm `ndsweep torque` never imports it.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from ..model.groups import Groups, as_f64
from ..types import Scalar
from .results import RunResult, Threshold
from .settings import SolverSettings, ThresholdSettings
from .stored import StoredJit


def _simulate(
    p: Groups, torque_input: Callable, horizon: jax.Array, settings: SolverSettings
) -> RunResult:
    from .integrate import simulate

    return simulate(p, torque_input, horizon, settings)


def _min_climb_torque(
    p: Groups, horizon: jax.Array, settings: SolverSettings, thresholds: ThresholdSettings
) -> Threshold:
    from .thresholds import min_climb_torque

    return min_climb_torque(p, settings, thresholds, horizon)


def _ramp_threshold(
    p: Groups,
    rate: jax.Array,
    horizon: jax.Array,
    settings: SolverSettings,
    thresholds: ThresholdSettings,
) -> Threshold:
    from .thresholds import ramp_threshold

    return ramp_threshold(p, rate, settings, thresholds, horizon)


def _threshold_and_run(
    p: Groups,
    horizon: jax.Array,
    margin: jax.Array,
    settings: SolverSettings,
    thresholds: ThresholdSettings,
) -> tuple[Threshold, RunResult]:
    from ..model.inputs import step_input
    from .integrate import simulate
    from .results import empty_result
    from .thresholds import StepSearch, pick

    # One loop of runs, one traced integrator: the search's runs, then the run at the
    # threshold plus the margin (a program half the size loads faster).
    search = StepSearch(settings, thresholds)

    def next_run(carry):
        s, extra, _ = carry
        done = search.done(s)
        level = jnp.where(done, search.result(s).torque + margin, search.level(s))
        r = simulate(p, step_input(level), horizon, settings)
        return pick(done, s, search.update(s, r)), pick(done, r, extra), done

    start = (search.start(p), empty_result(), jnp.array(False))
    s, extra, _ = jax.lax.while_loop(lambda c: ~c[2], next_run, start)
    return search.result(s), extra


#: What the entry points import when they are traced.
_NEEDS = ("ndsweep.engine.integrate", "ndsweep.engine.thresholds")

_STORED = {
    "simulate": StoredJit("simulate", _simulate, needs=_NEEDS),
    "min_climb_torque": StoredJit("min_climb_torque", _min_climb_torque, needs=_NEEDS),
    "ramp_threshold": StoredJit("ramp_threshold", _ramp_threshold, needs=_NEEDS),
    "threshold_and_run": StoredJit("threshold_and_run", _threshold_and_run, needs=_NEEDS),
}


def simulate_program() -> StoredJit:
    """The stored entry point of `simulate_jit` (`ndsweep.engine.batch.run_batch` runs a
    few designs through it)."""
    return _STORED["simulate"]


def simulate_jit(
    p: Groups,
    torque_input: Callable,
    horizon: Scalar,
    settings: SolverSettings = SolverSettings(),
) -> RunResult:
    """`ndsweep.engine.integrate.simulate`, jitted. The horizon goes in as a float64
    array, so a Python float and an array share one compile."""
    return _STORED["simulate"](p, torque_input, as_f64(horizon), settings=settings)


def min_climb_torque_jit(
    p: Groups,
    settings: SolverSettings = SolverSettings(),
    thresholds: ThresholdSettings = ThresholdSettings(),
    horizon: Scalar | None = None,
) -> Threshold:
    """`ndsweep.engine.thresholds.min_climb_torque`, jitted. The horizon (by default the
    rule of `thresholds`) goes in as data, so one compile serves every horizon and every
    design."""
    if horizon is None:
        horizon = thresholds.step_horizon_for(p)
    search = thresholds.search()
    return _STORED["min_climb_torque"](p, as_f64(horizon), settings=settings, thresholds=search)


def ramp_threshold_jit(
    p: Groups,
    rate: Scalar,
    settings: SolverSettings = SolverSettings(),
    thresholds: ThresholdSettings = ThresholdSettings(),
    horizon: Scalar | None = None,
) -> Threshold:
    """`ndsweep.engine.thresholds.ramp_threshold`, jitted; the horizon goes in as data
    (see `min_climb_torque_jit`)."""
    if horizon is None:
        horizon = thresholds.ramp_horizon_for(p, rate)
    search = thresholds.search()
    return _STORED["ramp_threshold"](
        p, as_f64(rate), as_f64(horizon), settings=settings, thresholds=search
    )


def threshold_and_run(
    p: Groups,
    margin: Scalar,
    settings: SolverSettings = SolverSettings(),
    thresholds: ThresholdSettings = ThresholdSettings(),
    horizon: Scalar | None = None,
) -> tuple[Threshold, RunResult]:
    """The minimum step torque of `p` and the run at that torque plus `margin` (over m g b;
    NaN if none climbs), as one program: what `ndsweep torque` reports, with one stored
    program to load instead of two."""
    if horizon is None:
        horizon = thresholds.step_horizon_for(p)
    search = thresholds.search()
    return _STORED["threshold_and_run"](
        p,
        as_f64(horizon),
        as_f64(margin),
        settings=settings,
        thresholds=search,
    )
