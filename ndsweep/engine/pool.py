"""The lane pool: a batch of runs, or of threshold searches, on a fixed number of vmapped
lanes, each lane taking the next queued run (or the next run of its search, or the next
design) as soon as its own run has ended."""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ..model.groups import Groups
from ..model.inputs import TorqueInput, step_input
from ..types import Batch
from .integrate import advance, final_result, initial_state
from .results import RunResult, empty_result
from .settings import SolverSettings


def _take(tree: Any, idx: jax.Array) -> Any:
    """The entries `idx` of every leaf of a batched pytree."""
    return jax.tree.map(lambda x: x[idx], tree)


def _put(tree: Any, idx: jax.Array, values: Any) -> Any:
    """`tree` with its entries `idx` set to `values` (an index past the end is dropped)."""
    return jax.tree.map(lambda a, b: a.at[idx].set(b, mode="drop"), tree, values)


def _where(mask: jax.Array, a: Any, b: Any) -> Any:
    """Per lane (the leading axis), `a` where `mask`, else `b`."""
    return jax.tree.map(
        lambda x, y: jnp.where(mask.reshape((-1,) + (1,) * (x.ndim - 1)), x, y), a, b
    )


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
    n_valid: jax.Array | int | None = None,
) -> RunResult:
    """`simulate` for a batch of N runs (every leaf of p, torque_input and horizon has a
    leading axis N) on a pool of `lanes` vmapped lanes: a lane whose run has ended takes
    the next run of the queue at once, so the batch waits for its slowest run only at the
    end of the queue, not at every run. Results are those of `simulate`, run by run; with
    `n_valid`, only the first `n_valid` runs are made (the rest, padding, keep placeholder
    results).
    """
    n = jax.tree.leaves(p)[0].shape[0]
    n_valid = n if n_valid is None else n_valid
    lanes = min(lanes, n)
    init = jax.vmap(lambda p, ti: initial_state(p, ti, settings))(p, torque_input)
    results = jax.vmap(lambda _: empty_result())(jnp.arange(n))

    advance_all = jax.vmap(lambda s, p, ti, h: advance(s, p, ti, h, settings, False)[0])
    first = jnp.arange(lanes)

    def more(carry: _Pool) -> jax.Array:
        return jnp.any(carry.active)

    def round_(carry: _Pool) -> _Pool:
        state, task, active, results, queued = carry
        state = advance_all(state, _take(p, task), _take(torque_input, task), horizon[task])
        finished = active & state.done
        results = _put(
            results, jnp.where(finished, task, n), jax.vmap(final_result)(state, _take(p, task))
        )
        # Each finished lane takes the next queued run, in lane order.
        new_task = queued + jnp.cumsum(finished) - 1
        refill = finished & (new_task < n_valid)
        task = jnp.where(refill, new_task, task)
        state = _where(refill, _take(init, jnp.minimum(new_task, n - 1)), state)
        active = jnp.where(finished, refill, active)
        return _Pool(state, task, active, results, queued + jnp.sum(finished))

    active = first < n_valid
    state0 = _take(init, first)
    state0 = dataclasses.replace(state0, done=state0.done | ~active)  # padding never runs
    carry = _Pool(state0, first, active, results, jnp.minimum(lanes, n_valid))
    return jax.lax.while_loop(more, round_, carry).results


class _SearchPool(NamedTuple):
    """The search pool's loop carry."""

    run: Any  # the lanes' run states
    search: Any  # the lanes' search states
    task: jax.Array  # the design each lane is on
    active: jax.Array  # whether each lane still has a design
    pending: jax.Array  # whether each lane waits for its next run to start
    results: Any  # every design's result, filled in as searches end
    queued: jax.Array  # the next design of the queue


def search_pool(
    p: Groups,
    horizon: Batch,
    n_valid: jax.Array,
    search: Any,
    settings: SolverSettings = SolverSettings(),
    lanes: int = 16,
    starts: int = 4,
    hint: Batch | None = None,
) -> Any:
    """A threshold search (e.g. `ndsweep.engine.thresholds.StepSearch`) for each of N
    designs (every leaf of p and horizon has a leading axis N; only the first `n_valid`
    are searched, the rest are padding) on a pool of `lanes` vmapped lanes. `hint`, shape
    (N,), is each design's guess of its threshold for a hinted search (`search.start`'s).

    Each lane carries one design's search: when its run ends, the lane updates the search
    and starts the search's next run, or, when the search is done, writes its result and
    takes the next design of the queue. So no lane waits for another's run, at any level
    of any search. Starting a run (the equilibrium and the energy stop's barrier) is done
    for at most `starts` lanes per round of the pool, and only in rounds where a lane is
    waiting for one, so that it costs what the runs need, not a start per lane per round.

    The thresholds, brackets and statuses are those of `search` run by run
    (`ndsweep.engine.thresholds.min_climb_torque`), design by design, bit for bit; the runs
    agree to round-off (a lane of a vectorised program rounds differently from a lone
    design).
    """
    n = jax.tree.leaves(p)[0].shape[0]
    lanes = min(lanes, n)
    starts = min(starts, lanes)
    hint = jnp.full(n, jnp.nan) if hint is None else hint

    def start(i):  # the search of design i (an index array, one per lane)
        return jax.vmap(search.start)(_take(p, i), hint[i])

    def run_input(s):
        return step_input(search.level(s))

    def initial(p, s):
        return initial_state(p, run_input(s), settings)

    starts_of = jax.vmap(initial)
    advance_all = jax.vmap(lambda r, p, s, h: advance(r, p, run_input(s), h, settings, False)[0])
    first = jnp.arange(lanes)
    search0 = start(first)
    results = jax.vmap(lambda i: search.result(search.start(_take(p, i))))(jnp.arange(n))

    def start_runs(carry: _SearchPool) -> _SearchPool:
        # the first `starts` waiting lanes start their runs (the others wait a round)
        idx = jnp.nonzero(carry.pending, size=starts, fill_value=lanes)[0]
        safe = jnp.minimum(idx, lanes - 1)
        fresh = starts_of(_take(p, carry.task[safe]), _take(carry.search, safe))
        run = _put(carry.run, idx, fresh)
        return carry._replace(run=run, pending=carry.pending.at[idx].set(False, mode="drop"))

    def round_(carry: _SearchPool) -> _SearchPool:
        carry = jax.lax.cond(jnp.any(carry.pending), start_runs, lambda c: c, carry)
        run, s, task, active, pending, results, queued = carry
        pt = _take(p, task)
        run = advance_all(run, pt, s, horizon[task])
        ended = active & ~pending & run.done
        s = _where(ended, jax.vmap(search.update)(s, jax.vmap(final_result)(run, pt)), s)
        finished = ended & jax.vmap(search.done)(s)
        results = _put(results, jnp.where(finished, task, n), jax.vmap(search.result)(s))
        # Each finished lane takes the next queued design, in lane order.
        new_task = queued + jnp.cumsum(finished) - 1
        refill = finished & (new_task < n_valid)
        task = jnp.where(refill, new_task, task)
        s = _where(refill, start(jnp.minimum(task, n - 1)), s)
        active = jnp.where(finished, refill, active)
        pending = pending | (ended & ~finished) | refill  # (lanes still waiting wait on)
        return _SearchPool(run, s, task, active, pending, results, queued + jnp.sum(finished))

    # every lane starts waiting for its first run: a placeholder state until then
    shapes = jax.eval_shape(starts_of, _take(p, first), search0)
    run0 = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)
    run0 = dataclasses.replace(run0, done=jnp.ones(lanes, bool))
    active = first < n_valid
    carry = _SearchPool(run0, search0, first, active, active, results, jnp.minimum(lanes, n_valid))
    return jax.lax.while_loop(lambda c: jnp.any(c.active), round_, carry).results
