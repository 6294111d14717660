"""The batched engine: one function per job, over a batch of designs.

- `step_thresholds`: the minimum step torque of each design (bisection, lane by lane);
- `ramp_thresholds`: the ramp threshold of each design;
- `run_batch`: one step-input run per design, through the lane pool.

Each cuts the batch into blocks of a fixed size (the last one padded by repeating its last
design), so that a job compiles once per block size however many blocks it runs, and
splits every block over the JAX devices of the process (one per CPU core, as configured
by `ndsweep.configure`). The results are `eqx.Module`s with numpy leaves, one entry per
design, in order.
"""

from __future__ import annotations

import collections
import functools
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..model.groups import Groups
from ..model.inputs import TorqueInput
from ..types import Batch
from .integrate import RunResult
from .pool import simulate_pool
from .settings import SolverSettings, ThresholdSettings
from .thresholds import Threshold, min_climb_torque, ramp_threshold

#: How many times each job's block function has been traced, by job name.
TRACE_COUNT: collections.Counter[str] = collections.Counter()


def device_multiple() -> int:
    """Blocks are rounded up to a multiple of this (the devices a block is split over)."""
    return len(jax.devices())


def stack(items: Sequence[Any]) -> Any:
    """Stack a sequence of equal pytrees (e.g. unbatched `Groups`) into one batched pytree."""
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *items)


def batch_size(tree: Any) -> int:
    """The length of the leading axis of a batched pytree."""
    return int(np.shape(jax.tree.leaves(tree)[0])[0])


def pad(tree: Any, size: int) -> Any:
    """The batched pytree `tree` padded to `size` entries by repeating its last one."""
    n = batch_size(tree)
    if n > size:
        raise ValueError(f"a batch of {n} does not fit a block of {size}")
    index = np.minimum(np.arange(size), n - 1)
    return jax.tree.map(lambda x: np.asarray(x)[index], tree)


def _sharded(batched: Callable) -> Callable:
    """`batched` jitted, each device running its share of the lanes with its own loops (so
    that a slow lane holds up only its own part of the block)."""
    devices = jax.devices()
    if len(devices) == 1:
        return jax.jit(batched)
    mesh = jax.sharding.Mesh(np.array(devices), ("lanes",))
    spec = jax.sharding.PartitionSpec("lanes")
    return jax.jit(
        jax.shard_map(batched, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
    )


# The block functions take the horizon as data, so that they compile once per solver and
# search settings whatever the horizon.
@functools.cache
def _step_block(solver: SolverSettings, thresholds: ThresholdSettings) -> Callable:
    def one(p, horizon):
        TRACE_COUNT["step_thresholds"] += 1  # Python side effect: once per trace
        return min_climb_torque(p, solver, thresholds, horizon)

    return _sharded(jax.vmap(one))


@functools.cache
def _ramp_block(solver: SolverSettings, thresholds: ThresholdSettings) -> Callable:
    def one(p, rate, horizon):
        TRACE_COUNT["ramp_thresholds"] += 1
        return ramp_threshold(p, rate, solver, thresholds, horizon)

    return _sharded(jax.vmap(one))


@functools.cache
def _run_block(solver: SolverSettings, lanes: int) -> Callable:
    # Single runs go through a lane pool, which refills a finished lane with the next run
    # instead of waiting for the slowest.
    def pool(p, level, horizon):
        TRACE_COUNT["run_batch"] += 1
        levels = TorqueInput(level, jnp.zeros_like(level), jnp.full_like(level, jnp.inf))
        return simulate_pool(p, levels, horizon, solver, lanes)

    return _sharded(pool)


def _slice(tree: Any, start: int, stop: int) -> Any:
    return jax.tree.map(lambda x: np.asarray(x)[start:stop], tree)


def _blocks(fn: Callable, args: tuple, block: int) -> Any:
    """`fn` over the batched `args` in blocks of `block` (rounded up to the devices),
    padded; the results concatenated and cut back to the batch."""
    n = batch_size(args)
    block = -(-block // device_multiple()) * device_multiple()
    outs = []
    for start in range(0, n, block):
        part = _slice(args, start, start + block)
        out = jax.device_get(fn(*pad(part, block)))
        outs.append(_slice(out, 0, batch_size(part)))
    return jax.tree.map(lambda *xs: np.concatenate(xs), *outs)


def step_thresholds(
    p: Groups,
    settings: SolverSettings = SolverSettings(),
    thresholds: ThresholdSettings = ThresholdSettings(),
    block: int = 16,
) -> Threshold:
    """The minimum step torque of every design of the batched groups `p`.

    **Arguments:**
        p: batched groups (every leaf of shape (N,)).
        settings, thresholds: integrator and search settings.
        block: designs per compiled call (one compile per block size).

    **Returns:** a batched `Threshold` (numpy leaves of leading size N).

    Example:
        >>> p = stack([to_groups(cart, h) for h in (0.008, 0.016)])
        >>> step_thresholds(p).torque * cart.units.torque  # N m
    """
    horizon = np.asarray(thresholds.step_horizon_for(p))
    return _blocks(_step_block(settings, thresholds.search()), (p, horizon), block)


def ramp_thresholds(
    p: Groups,
    rate: Batch,
    settings: SolverSettings = SolverSettings(),
    thresholds: ThresholdSettings = ThresholdSettings(),
    block: int = 16,
) -> Threshold:
    """The ramp threshold of every design of `p`, each at its ramp rate `rate` (shape (N,),
    over m g b per time unit). Arguments and returns as for `step_thresholds`."""
    rate = np.broadcast_to(np.asarray(rate, dtype=np.float64), (batch_size(p),))
    horizon = np.asarray(thresholds.ramp_horizon_for(p, rate))
    return _blocks(_ramp_block(settings, thresholds.search()), (p, rate, horizon), block)


def run_batch(
    p: Groups,
    level: Batch,
    horizon: Batch,
    settings: SolverSettings = SolverSettings(),
    block: int = 256,
    lanes: int = 64,
) -> RunResult:
    """One run per design of `p` under a step input from the preload to `level` (shape
    (N,), over m g b), to the non-dimensional `horizon` (shape (N,)), through the lane pool.

    **Arguments:**
        p: batched groups.
        level, horizon: the step level and the horizon of each run.
        settings: integrator settings.
        block: runs per compiled call; lanes: the pool's vmapped lanes per device.

    **Returns:** a batched `RunResult` (numpy leaves of leading size N).
    """
    n = batch_size(p)
    level = np.broadcast_to(np.asarray(level, dtype=np.float64), (n,))
    horizon = np.broadcast_to(np.asarray(horizon, dtype=np.float64), (n,))
    return _blocks(_run_block(settings, lanes), (p, level, horizon), block)


def clear_compiled(job: str | None = None) -> None:
    """Forget the compiled block functions of `job` ("step_thresholds", "ramp_thresholds" or
    "run_batch"; None: all), so that its next call traces again."""
    jobs = {"step_thresholds": _step_block, "ramp_thresholds": _ramp_block, "run_batch": _run_block}
    for name, cached in jobs.items():
        if job is None or job == name:
            cached.cache_clear()
