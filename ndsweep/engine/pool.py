"""The lane pool: a batch of runs on a fixed number of vmapped lanes, each lane taking the
next queued run as soon as its own has ended."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ..model.groups import Groups
from ..model.inputs import TorqueInput
from ..types import Batch
from .integrate import RunResult, advance, empty_result, final_result, initial_state
from .settings import SolverSettings


class _Pool(NamedTuple):
    """The pool's loop carry."""

    state: Any  # the lanes' run states
    task: jax.Array  # the run each lane is on
    active: jax.Array  # whether each lane still has a run
    results: RunResult  # every run's result, filled in as runs end
    queued: jax.Array  # the next run of the queue


def simulate_pool(
    p: Groups,
    torque_input: TorqueInput,
    horizon: Batch,
    settings: SolverSettings = SolverSettings(),
    lanes: int = 64,
) -> RunResult:
    """`simulate` for a batch of N runs (every leaf of p, torque_input and horizon has a
    leading axis N) on a pool of `lanes` vmapped lanes: a lane whose run has ended takes
    the next run of the queue at once, so the batch waits for its slowest run only at the
    end of the queue, not at every run. Results are those of `simulate`, run by run.
    """
    n = jax.tree.leaves(p)[0].shape[0]
    lanes = min(lanes, n)
    init = jax.vmap(lambda p, ti: initial_state(p, ti, settings))(p, torque_input)
    results = jax.vmap(lambda _: empty_result())(jnp.arange(n))

    def take(tree, idx):
        return jax.tree.map(lambda x: x[idx], tree)

    advance_all = jax.vmap(lambda s, p, ti, h: advance(s, p, ti, h, settings, False)[0])
    first = jnp.arange(lanes)

    def more(carry: _Pool) -> jax.Array:
        return jnp.any(carry.active)

    def round_(carry: _Pool) -> _Pool:
        state, task, active, results, queued = carry
        state = advance_all(state, take(p, task), take(torque_input, task), horizon[task])
        finished = active & state.done
        results = jax.tree.map(
            lambda r, x: r.at[jnp.where(finished, task, n)].set(x, mode="drop"),
            results,
            jax.vmap(final_result)(state, take(p, task)),
        )
        # Each finished lane takes the next queued run, in lane order.
        new_task = queued + jnp.cumsum(finished) - 1
        refill = finished & (new_task < n)
        task = jnp.where(refill, new_task, task)
        fresh = take(init, jnp.minimum(new_task, n - 1))
        state = jax.tree.map(
            lambda a, b: jnp.where(refill.reshape((-1,) + (1,) * (a.ndim - 1)), a, b),
            fresh,
            state,
        )
        active = jnp.where(finished, refill, active)
        return _Pool(state, task, active, results, queued + jnp.sum(finished))

    carry = _Pool(take(init, first), first, jnp.ones(lanes, bool), results, jnp.array(lanes))
    return jax.lax.while_loop(more, round_, carry).results
