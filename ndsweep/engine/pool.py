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
    """The search pool's loop carry: its design slots (one search each), its lanes (one
    run each, for a node of a slot's tree of levels), and the results."""

    search: Any  # the slots' search states
    task: jax.Array  # the design each slot is on
    active: jax.Array  # whether each slot still has a design
    tree_level: jax.Array  # (slots, nodes): the step level at each node of a slot's tree
    tree_open: jax.Array  # (slots, nodes): whether the node's run is needed, were it reached
    stale: jax.Array  # (slots,): whether the nodes below a slot's root are out of date
    run: Any  # the lanes' run states
    slot: jax.Array  # the slot each lane works for
    node: jax.Array  # the node of its slot's tree each lane runs (1: the root; 0: free)
    level: jax.Array  # the step level of each lane's run
    pending: jax.Array  # whether each lane waits for its run to start
    results: Any  # every design's result, filled in as searches end
    queued: jax.Array  # the next design of the queue


def _depth(node: jax.Array, deepest: int) -> jax.Array:
    """The depth of a node, at most `deepest` (heap numbering: the root is 1, the children
    of n are 2n and 2n + 1)."""
    depth = jnp.zeros_like(node)
    for k in range(1, deepest + 1):
        depth = depth + (node >= (1 << k)).astype(node.dtype)
    return depth


def search_pool(
    p: Groups,
    horizon: Batch,
    n_valid: jax.Array,
    search: Any,
    settings: SolverSettings = SolverSettings(),
    lanes: int = 16,
    starts: int = 4,
    hint: Batch | None = None,
    speculate: int = 2,
) -> Any:
    """A threshold search (e.g. `ndsweep.engine.thresholds.StepSearch`) for each of N
    designs (every leaf of p and horizon has a leading axis N; only the first `n_valid`
    are searched, the rest are padding) on a pool of `lanes` vmapped lanes. `hint`, shape
    (N,), is each design's guess of its threshold for a hinted search (`search.start`'s).

    The pool has as many design slots as lanes, each carrying one design's search. A lane
    runs one level of a slot's search: the level the search needs next (its root), or,
    speculatively, a level it will need after the runs before it, whichever way they end
    (the nodes of the slot's tree of levels, down to `speculate` runs ahead: the two
    halves of a bisection side by side). When the run at a slot's root ends, the search is
    updated with it; the lanes on the side of the tree that its outcome took move up one
    level (a run already under way, or done, at the search's new root is that root's run),
    and those on the other side are let go. When a search is done, its slot writes the
    result and takes the next design of the queue. A free lane takes a slot's root first
    (every slot's, before any speculation), then the shallowest open node. So no lane
    waits for another's run, and lanes that the queue can no longer fill (the end of a
    block, or a block with fewer designs than lanes) shorten the longest searches instead
    of idling. Starting a run (the equilibrium and the energy stop's barrier) is done for
    at most `starts` lanes per round of the pool, and only in rounds where a lane is
    waiting for one, so that it costs what the runs need, not a start per lane per round.

    Every search runs the levels it would run alone, in its order, and is updated with
    their runs only: the thresholds, brackets and statuses are those of `search` run by run
    (`ndsweep.engine.thresholds.min_climb_torque`), design by design, bit for bit, with any
    `speculate` (0: none); the runs agree to round-off (a lane of a vectorised program
    rounds differently from a lone design).
    """
    n = jax.tree.leaves(p)[0].shape[0]
    lanes = min(lanes, n)
    starts = min(starts, lanes)
    hint = jnp.full(n, jnp.nan) if hint is None else hint
    nodes = 2 ** (speculate + 1) - 1  # a slot's tree, heap-numbered 1 .. nodes
    # free lanes take open nodes shallowest first, then slot by slot (every root first)
    order = jnp.asarray(
        sorted(range(lanes * nodes), key=lambda i: ((i % nodes + 1).bit_length(), i // nodes, i)),
        jnp.int32,
    )

    def start(i):  # the search of design i (an index array, one per slot)
        return jax.vmap(search.start)(_take(p, i), hint[i])

    def tree(s):
        """The levels of one search's tree and whether each is needed (its search not done
        there nor above it): node 2n + b is the search after node n's run climbed (b = 1)
        or not (b = 0). (A loop over the nodes, so that the update is traced once.)"""
        states = jax.tree.map(lambda x: jnp.broadcast_to(x, (nodes, *jnp.shape(x))), s)
        needed = jnp.zeros(nodes, bool).at[0].set(~search.done(s))

        def child(node, carry):
            states, needed = carry
            parent = jax.tree.map(lambda x: x[node // 2 - 1], states)
            made_up = dataclasses.replace(empty_result(), climbed=node % 2 == 1)
            state = search.update(parent, made_up)
            states = jax.tree.map(lambda a, x: a.at[node - 1].set(x), states, state)
            return states, needed.at[node - 1].set(needed[node // 2 - 1] & ~search.done(state))

        states, needed = jax.lax.fori_loop(2, nodes + 1, child, (states, needed))
        return jax.vmap(search.level)(states), needed

    def root(s):  # the root column of `tree`: what a search needs now
        return search.level(s), ~search.done(s)

    def initial(p, level):
        return initial_state(p, step_input(level), settings)

    starts_of = jax.vmap(initial)
    advance_all = jax.vmap(
        lambda r, p, level, h: advance(r, p, step_input(level), h, settings, False)[0]
    )
    slot_ids, lane_ids = jnp.arange(lanes), jnp.arange(lanes)
    results = jax.vmap(lambda i: search.result(search.start(_take(p, i))))(jnp.arange(n))

    def set_root(c: _SearchPool, changed: jax.Array) -> _SearchPool:
        """The root column of the slots `changed`, which also marks their trees stale."""
        level, open_ = jax.vmap(root)(c.search)
        open_ = open_ & c.active
        return c._replace(
            tree_level=c.tree_level.at[:, 0].set(jnp.where(changed, level, c.tree_level[:, 0])),
            tree_open=c.tree_open.at[:, 0].set(jnp.where(changed, open_, c.tree_open[:, 0])),
            stale=c.stale | changed,
        )

    def start_runs(c: _SearchPool) -> _SearchPool:
        # the first `starts` waiting lanes start their runs (the others wait a round)
        idx = jnp.nonzero(c.pending, size=starts, fill_value=lanes)[0]
        safe = jnp.minimum(idx, lanes - 1)
        fresh = starts_of(_take(p, c.task[c.slot[safe]]), c.level[safe])
        run = _put(c.run, idx, fresh)
        return c._replace(run=run, pending=c.pending.at[idx].set(False, mode="drop"))

    def committable(c: _SearchPool) -> jax.Array:
        """Lanes whose run at their slot's root has ended."""
        return (c.node == 1) & ~c.pending & c.run.done

    def commit(c: _SearchPool) -> _SearchPool:
        """Every slot whose root run has ended takes it into its search."""
        ended = committable(c)
        lane_of = (
            jnp.full(lanes, lanes).at[jnp.where(ended, c.slot, lanes)].set(lane_ids, mode="drop")
        )
        has = lane_of < lanes
        safe = jnp.minimum(lane_of, lanes - 1)
        runs = jax.vmap(final_result)(c.run, _take(p, c.task[c.slot]))  # lane by lane
        r = _take(runs, safe)  # each slot's root run
        s = _where(has, jax.vmap(search.update)(c.search, r), c.search)
        finished = has & jax.vmap(search.done)(s)
        results = _put(c.results, jnp.where(finished, c.task, n), jax.vmap(search.result)(s))
        # the lanes of each slot that moved on: those on the side its root's run took
        # move up one level, the others (and the root's own) are let go
        depth = _depth(c.node, speculate)
        below = jnp.maximum(depth - 1, 0)
        first = (c.node >> below) & 1
        moved = has[c.slot] & (c.node > 0)
        keep = moved & (c.node > 1) & ((first == 1) == r.climbed[c.slot]) & ~finished[c.slot]
        up = (1 << below) | (c.node & ((1 << below) - 1))
        node = jnp.where(keep, up, jnp.where(moved, 0, c.node))
        pending = c.pending & (node > 0)
        # Each finished slot takes the next queued design, in slot order.
        new_task = c.queued + jnp.cumsum(finished) - 1
        refill = finished & (new_task < n_valid)
        task = jnp.where(refill, new_task, c.task)
        s = _where(refill, start(jnp.minimum(task, n - 1)), s)
        active = jnp.where(finished, refill, c.active)
        c = c._replace(
            search=s,
            task=task,
            active=active,
            node=node,
            pending=pending,
            results=results,
            queued=c.queued + jnp.sum(finished),
        )
        return set_root(c, has)

    def assign(c: _SearchPool) -> _SearchPool:
        """Free lanes take the open nodes no lane has, roots first (see `order`)."""
        free = c.node == 0

        def held_nodes(c):
            row = jnp.where(c.node > 0, c.slot, lanes)  # (a free lane holds none)
            return jnp.zeros((lanes, nodes), bool).at[row, c.node - 1].set(True, mode="drop")

        held = held_nodes(c)
        spare = jnp.sum(free) > jnp.sum(c.tree_open[:, 0] & ~held[:, 0])

        def grow(c):  # the trees of the stale slots, only when lanes are spare for them
            level, open_ = jax.vmap(tree)(c.search)
            open_ = open_ & c.active[:, None]
            stale = c.stale[:, None]
            return c._replace(
                tree_level=jnp.where(stale, level, c.tree_level),
                tree_open=jnp.where(stale, open_, c.tree_open),
                stale=jnp.zeros_like(c.stale),
            )

        c = jax.lax.cond(spare & jnp.any(c.stale) & (nodes > 1), grow, lambda c: c, c)
        fresh = (jnp.arange(nodes) == 0)[None, :] | ~c.stale[:, None]
        need = (c.tree_open & fresh & ~held).reshape(-1)[order]
        which = order[jnp.minimum(jnp.nonzero(need, size=lanes, fill_value=need.size)[0],
                                  need.size - 1)]  # fmt: skip
        found = jnp.arange(lanes) < jnp.sum(need)
        lane = jnp.nonzero(free, size=lanes, fill_value=lanes)[0]
        lane = jnp.where(found & (lane < lanes), lane, lanes)
        return c._replace(
            slot=c.slot.at[lane].set(which // nodes, mode="drop"),
            node=c.node.at[lane].set(which % nodes + 1, mode="drop"),
            level=c.level.at[lane].set(c.tree_level.reshape(-1)[which], mode="drop"),
            pending=c.pending.at[lane].set(True, mode="drop"),
        )

    def round_(c: _SearchPool) -> _SearchPool:
        c = jax.lax.cond(jnp.any(c.pending), start_runs, lambda c: c, c)
        design = c.task[c.slot]
        run = advance_all(c.run, _take(p, design), c.level, horizon[design])
        c = c._replace(run=run)
        c = jax.lax.while_loop(lambda c: jnp.any(committable(c)), commit, c)
        # a lane let go stops where it is (its run is no one's)
        run = dataclasses.replace(c.run, done=c.run.done | (c.node == 0))
        return assign(c._replace(run=run))

    # every lane starts free, waiting for a node: a placeholder run until then
    shapes = jax.eval_shape(starts_of, _take(p, lane_ids), jnp.zeros(lanes))
    run0 = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)
    run0 = dataclasses.replace(run0, done=jnp.ones(lanes, bool))
    active = slot_ids < n_valid
    search0 = start(slot_ids)
    carry = _SearchPool(
        search=search0,
        task=slot_ids,
        active=active,
        tree_level=jnp.zeros((lanes, nodes)),
        tree_open=jnp.zeros((lanes, nodes), bool),
        stale=jnp.zeros(lanes, bool),
        run=run0,
        slot=jnp.zeros(lanes, jnp.int32),
        node=jnp.zeros(lanes, jnp.int32),
        level=jnp.zeros(lanes),
        pending=jnp.zeros(lanes, bool),
        results=results,
        queued=jnp.minimum(lanes, n_valid),
    )
    carry = assign(set_root(carry, active))
    return jax.lax.while_loop(lambda c: jnp.any(c.active), round_, carry).results
