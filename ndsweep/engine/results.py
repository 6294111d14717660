"""The results of the engine: a run's (`RunResult`, with its running `Extremes`) and a
threshold search's (`Threshold`). Light: JAX and equinox only, so that a process that only
loads stored executables (`ndsweep.engine.stored`) never imports the integrator."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp


class RunResult(eqx.Module):
    """Outcome of one run (all non-dimensional; times over sqrt(b/g)).

    `t_liftoff` is the first loss of floor contact, `liftoff_torque` the applied torque at
    the last loss of floor contact (the ramp threshold when `climbed`), NaN if none.
    `max_switch_delta` is the largest |delta| at a switch (a check on the event location).
    `energy_stop` says the run ended before the horizon because it provably could not climb
    (`SolverSettings.energy_stop`).

    Friction model only (zero, or NaN, in the rolling model): the time spent slipping at the
    corner and at the floor, the slip distances (over b), the peak slip speed (over
    sqrt(g b)), the number of stick/slip switches and of corner separations, the energy
    the slip dissipated (over m g b), `n_masked_events` (restarts at which a contact event
    started on the wrong side of zero and was left out of play until the next restart: a
    health check, 0 in every tested case), and `energy_residual`, the energy balance's error
    (energy now - at the start - drive work - damper work - slip work + the energy lost at
    separations and impacts).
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
    slip_time_corner: jax.Array
    slip_time_floor: jax.Array
    slip_distance_corner: jax.Array
    slip_distance_floor: jax.Array
    max_slip_speed: jax.Array
    n_slip_switches: jax.Array
    n_separations: jax.Array
    n_masked_events: jax.Array
    slip_work: jax.Array
    energy_residual: jax.Array


#: The friction model's outputs of a run (columns of a study that uses it).
FRICTION_FIELDS = (
    "slip_time_corner",
    "slip_time_floor",
    "slip_distance_corner",
    "slip_distance_floor",
    "max_slip_speed",
    "n_slip_switches",
    "n_separations",
    "n_masked_events",
    "slip_work",
    "energy_residual",
)


class Extremes(eqx.Module):
    """Running extremes of a run at its accepted steps (non-dimensional)."""

    max_compression: jax.Array  # largest radial compression c
    max_mu_c: jax.Array  # largest friction factor needed at the corner, where F_N > 0
    min_F_N: jax.Array  # smallest corner normal force F_N (friction model: while in contact)
    max_slip_speed: jax.Array  # largest slip speed at either contact (friction model)

    def merge(self, other: Extremes) -> Extremes:
        """The extremes over both."""
        return Extremes(
            max_compression=jnp.maximum(self.max_compression, other.max_compression),
            max_mu_c=jnp.maximum(self.max_mu_c, other.max_mu_c),
            min_F_N=jnp.minimum(self.min_F_N, other.min_F_N),
            max_slip_speed=jnp.maximum(self.max_slip_speed, other.max_slip_speed),
        )

    @staticmethod
    def none() -> Extremes:
        """The extremes of no step at all (the identity of `merge`)."""
        return Extremes(
            jnp.array(-jnp.inf), jnp.array(-jnp.inf), jnp.array(jnp.inf), jnp.array(0.0)
        )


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
        **{k: (i if k.startswith("n_") else f) for k in FRICTION_FIELDS},
    )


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
