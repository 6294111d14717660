"""The state a run carries between its chunks (`ndsweep.engine.integrate`), in a module of
its own that imports neither diffrax nor the integrator: a stored program whose arguments or
results hold it (a time series' start and segments, `ndsweep.engine.trajectory`) is loaded
by unpickling their structure, which imports the module of each type in it, and a warm
`ndsweep simulate` would otherwise import diffrax (0.5 to 0.7 s) for nothing."""

from __future__ import annotations

import equinox as eqx
import jax

from .energy_stop import EnergyStop
from .results import Extremes


class _Track(eqx.Module):
    """What the tracking solver remembers of the last accepted step."""

    dt: jax.Array
    t: jax.Array
    y: jax.Array
    extremes: Extremes
    before: Extremes  # the extremes before the last step (an event may end the chunk in it)


class _State(eqx.Module):
    """A run between two chunks: where it is, what it has counted, and the integrator's carry."""

    t: jax.Array
    y: jax.Array
    contact: jax.Array
    corner: jax.Array  # friction model: the corner's mode (`ndsweep.model.contact`)
    floor_mode: jax.Array  # friction model: the floor's stick/slip mode
    event_mask: jax.Array  # friction model: its contact events that are in play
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
    slip_time: jax.Array  # (corner, floor)
    n_slip_switches: jax.Array
    n_separations: jax.Array
    n_contact_events: jax.Array  # friction model: every corner or friction event
    n_masked_events: jax.Array  # friction model: restarts with a contact event out of play
    lost: jax.Array  # energy lost at separations (spring energy released) and impacts
    energy0: jax.Array  # the energy at the start
    stop_test: EnergyStop
    # integrator carry between chunks
    dt: jax.Array
    restart: jax.Array
    regime_steps: jax.Array
    solver_state: tuple
    controller_state: tuple
