"""The batched engine: one function per job, over a batch of designs.

- `step_thresholds`: the minimum step torque of each design (bisection, lane by lane;
  with `hint`, a search that starts around a guess of each threshold);
- `ramp_thresholds`: the ramp threshold of each design;
- `run_batch`: one step-input run per design, through the lane pool (a block of up to 16,
  design by design in the unbatched program).

Each cuts the batch into blocks of a fixed size (the last one padded by repeating its last
design), so that a job compiles once per block size however many blocks it runs, and
splits every block over the JAX devices of the process (one per CPU core, as configured
by `ndsweep.configure`). The results are `eqx.Module`s with numpy leaves, one entry per
design, in order.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..config import sweep_devices
from ..errors import is_positive_int
from ..model.groups import Groups
from ..model.inputs import TorqueInput
from ..types import Batch
from .results import RunResult, Threshold
from .settings import SolverSettings, ThresholdSettings
from .stored import TRACE_COUNT as TRACE_COUNT  # (re-exported: traces by entry point)
from .stored import StoredJit, clear

#: Each device's share of a block, when it is larger than this, is rounded up to a whole
#: number of these lanes: the float64 values of one AVX-512 vector. XLA computes an array's
#: tail past its last whole vector with scalar code, whose transcendental functions round
#: differently; with whole vectors only, a design's result does not depend on where in a
#: block it falls, so results are the same, bit for bit, whatever its neighbours and the
#: chunk size. A share of this size or smaller is all tail (scalar code, one lane as
#: another) and stays as it is: padding it would cost a small batch several times its
#: work, since every lane of a vectorised loop runs each step.
LANE_QUANTUM = 8

#: `run_batch` runs a block of up to this many runs design by design, in the unbatched
#: program (`_one_by_one`), its designs dealt to all the devices, instead of through the
#: lane pool: a pool of 8 to 16 lanes costs a step about what 8 to 16 lone runs' steps
#: cost, and a block of under 16 would get one device. The line depends on the block
#: alone, never on the devices, so results never depend on the device count.
ONE_BY_ONE_MAX = 16


def block_devices(block: int) -> list:
    """The devices a block of `block` entries is split over: as many of the sweep's as
    give each a share of at least `LANE_QUANTUM` (at least one). A block of under 16 runs
    on one device whatever the device count, so that a share under 8, computed partly in
    scalar code, is the same share on every machine: results never depend on the number
    of devices."""
    devices = sweep_devices()
    return devices[: max(1, min(len(devices), block // LANE_QUANTUM))]


def device_share(block: int) -> int:
    """How many entries of a block of `block` each device gets (see `LANE_QUANTUM`)."""
    share = -(-block // len(block_devices(block)))
    return share if share <= LANE_QUANTUM else -(-share // LANE_QUANTUM) * LANE_QUANTUM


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
    return _take(tree, np.minimum(np.arange(size), n - 1))


# The block functions take the horizon as data, so that they compile once per solver and
# search settings whatever the horizon. Each takes `valid`, which marks the block's padding
# (the last entries of a device's share), so that the pools do not run it. Each runs one
# device's share of a block, as a plain program: every device runs the same program (see
# `_blocks`).
# (Each imports the integrator only when it is traced: a process that loads stored block
# functions never imports it.)
def _step(
    p: Groups,
    horizon: Batch,
    valid: Batch,
    solver: SolverSettings,
    thresholds: ThresholdSettings,
    lanes: int,
    speculate: int,
) -> Threshold:
    return _search(p, horizon, None, valid, solver, thresholds, lanes, speculate)


def _step_hinted(
    p: Groups,
    horizon: Batch,
    hint: Batch,
    valid: Batch,
    solver: SolverSettings,
    thresholds: ThresholdSettings,
    lanes: int,
    speculate: int,
) -> Threshold:
    return _search(p, horizon, hint, valid, solver, thresholds, lanes, speculate)


def _search(
    p: Groups,
    horizon: Batch,
    hint: Batch | None,
    valid: Batch,
    solver: SolverSettings,
    thresholds: ThresholdSettings,
    lanes: int,
    speculate: int,
) -> Threshold:
    """A share's step searches in the lane pool (hinted where `hint` is given)."""
    from .pool import search_pool
    from .thresholds import StepSearch

    search = StepSearch(solver, thresholds, hinted=hint is not None)
    n_valid = jnp.sum(valid)
    starts = max(1, lanes // 4)
    return search_pool(p, horizon, n_valid, search, solver, lanes, starts, hint, speculate)


def _step_vmap(
    p: Groups, horizon: Batch, valid: Batch, solver: SolverSettings, thresholds: ThresholdSettings
) -> Threshold:
    from .thresholds import min_climb_torque

    def one(p, horizon):
        return min_climb_torque(p, solver, thresholds, horizon)

    return jax.vmap(one)(p, horizon)


def _ramp(
    p: Groups,
    rate: Batch,
    horizon: Batch,
    valid: Batch,
    solver: SolverSettings,
    thresholds: ThresholdSettings,
    lanes: int,
) -> Threshold:
    # a ramp's threshold is read off one run: its runs go through the lane pool
    from .pool import simulate_pool
    from .thresholds import ramp_result

    def pool(p, rate, horizon, valid):
        ramps = TorqueInput(p.preload_mgb, rate, jnp.full_like(rate, jnp.inf))
        runs = simulate_pool(p, ramps, horizon, solver, lanes, jnp.sum(valid))
        return jax.vmap(lambda r: ramp_result(r, solver))(runs)

    return pool(p, rate, horizon, valid)


def _run(
    p: Groups, level: Batch, horizon: Batch, valid: Batch, solver: SolverSettings, lanes: int
) -> RunResult:
    # Single runs go through a lane pool, which refills a finished lane with the next run
    # instead of waiting for the slowest. (A block of up to `ONE_BY_ONE_MAX` never gets
    # here: `run_batch` runs it design by design, `_one_by_one`.)
    from .pool import simulate_pool

    levels = TorqueInput(level, jnp.zeros_like(level), jnp.full_like(level, jnp.inf))
    return simulate_pool(p, levels, horizon, solver, lanes, jnp.sum(valid))


def _one_by_one(p: Groups, level: np.ndarray, horizon: np.ndarray, solver: SolverSettings) -> Any:
    """Each design's run by the unbatched program, `simulate_jit`'s own (one compile
    serves both, and the numbers are its, bit for bit), the designs dealt to the devices
    in turn and all dispatched before any is awaited, packed and unpacked once for all
    (`StoredJit.each_entry`). A vectorised loop's step costs about as much on 4 lanes as
    on 64, so a few runs cost less this way than in the pool (`ONE_BY_ONE_MAX`)."""
    from .jitted import simulate_program

    n = batch_size(p)
    devices = sweep_devices()
    on = [devices[i % len(devices)] for i in range(n)]
    # `step_input`, batched (made from its leaves: a module's checked constructor costs a
    # lone run more than its packing)
    inputs = jax.tree.unflatten(_STEP_INPUT, [level, np.zeros(n), np.full(n, np.inf)])
    return simulate_program().each_entry((p, inputs, horizon), on, settings=solver)()


_STEP_INPUT = jax.tree.structure(TorqueInput(0.0, 0.0, np.inf))

#: What the block functions import when they are traced.
_NEEDS = ("ndsweep.engine.pool", "ndsweep.engine.thresholds")

_JOBS = {
    name: StoredJit(name, fn, needs=_NEEDS)
    for name, fn in (
        ("step_thresholds", _step),
        ("step_thresholds_hinted", _step_hinted),
        ("step_thresholds_vmap", _step_vmap),
        ("ramp_thresholds", _ramp),
        ("run_batch", _run),
    )
}


def _take(tree: Any, index: np.ndarray) -> Any:
    return jax.tree.map(lambda x: np.asarray(x)[index], tree)


def _slice(tree: Any, start: int, stop: int) -> Any:
    return jax.tree.map(lambda x: np.asarray(x)[start:stop], tree)


def _blocks(job: str, args: tuple, block: int, **static: Any) -> Any:
    """The `job` over the batched `args` in blocks of `block` (rounded up to the devices
    and to whole vectors, `device_share`), padded; the results concatenated and cut back
    to the batch (`_dispatch`, awaited)."""
    return _dispatch(job, args, block, **static)()


def _dispatch(job: str, args: tuple, block: int, **static: Any) -> Callable[[], Any]:
    """`_blocks` without waiting: every block is dispatched, and the returned function
    awaits the results and assembles them (so that jobs dispatched one after the other
    queue on the devices with no wait between them).

    A block is dealt to the devices like cards (device d gets entries d, d + D, ...), so
    that a block's designs, which are neighbours on a grid and alike in cost, and its
    padding are shared evenly. Each device runs its share with the same plain program
    (compiled once per share size; the compile cache loads it for the other devices,
    `ndsweep.config`), all dispatched before any result is awaited, so the devices
    compute side by side and a slow lane holds up only its own device. (One SPMD
    program over all the devices, `shard_map`, would be compiled differently for each
    device count, and the friction model's results would then depend on it in the last
    bits; the plain program's do not depend on the share size.)"""
    for name, value in (("block", block), *((k, static[k]) for k in ("lanes",) if k in static)):
        if not is_positive_int(value):
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    fn = _JOBS[job]
    n = batch_size(args)
    devices = block_devices(block)
    block = device_share(block) * len(devices)
    deal = np.arange(block).reshape(-1, len(devices)).T  # (device, its share)
    pending = []
    undeal = np.argsort(deal.ravel())
    for start in range(0, n, block):
        part = _slice(args, start, start + block)
        size = batch_size(part)
        valid = np.arange(block) < size
        part = pad(part, block)
        # a device whose share is all padding (a small batch) is not called: its rows
        # are the first device's, cut away below with the rest of the padding
        busy = [d for d in range(len(devices)) if valid[deal[d]].any()]
        shares = [(*_take(part, deal[d]), valid[deal[d]]) for d in busy]
        pending.append((fn.each(shares, [devices[d] for d in busy], **static), size))

    def collect() -> Any:
        outs = []
        for on_devices, size in pending:
            results = on_devices()
            results += [results[0]] * (len(devices) - len(results))
            out = jax.tree.map(lambda *xs: np.concatenate(xs), *results)
            outs.append(_slice(_take(out, undeal), 0, size))
        return jax.tree.map(lambda *xs: np.concatenate(xs), *outs)

    return collect


def step_thresholds(
    p: Groups,
    settings: SolverSettings = SolverSettings(),
    thresholds: ThresholdSettings = ThresholdSettings(),
    block: int = 16,
    lanes: int = 16,
    pool: bool = True,
    hint: Batch | None = None,
    speculate: int = 2,
) -> Threshold:
    """The minimum step torque of every design of the batched groups `p`.

    **Arguments:**
        p: batched groups (every leaf of shape (N,)).
        settings, thresholds: integrator and search settings.
        block: designs per compiled call (one compile per block size), rounded up to
            the devices and to whole vectors (`device_share`).
        lanes: the search pool's vmapped lanes per device (`ndsweep.engine.pool.
            search_pool`): each lane takes the next run of its design's search, or the
            next design, as soon as its run ends. A multiple of `LANE_QUANTUM` (8) keeps
            every design's result independent of its lane, bit for bit.
        pool: False runs one design per lane, each lane's search waiting for the block's
            slowest run at every level (the engine before the pool; same results, bit for
            bit, kept for comparison).
        hint: a guess of each design's threshold (shape (N,), over m g b; NaN: none), for
            a hinted search in the pool (rolling model; `StepSearch(hinted=True)`): it
            probes around the guess first and runs only the bisection's levels those
            probes leave open. Where climbing is monotone in the level, the results are
            those of the plain search, bit for bit, from fewer runs when the guesses are
            close (a discovery fit's forward differences: about 7 runs instead of 15).
            The friction model's search ignores it.
        speculate: how many runs ahead a design's search may run speculatively on lanes
            that the block's queue leaves free (`ndsweep.engine.pool.search_pool`): its
            next levels whichever way the runs before them end, so that the last searches
            of a block, or a block of fewer designs than lanes, finish sooner. 0: none.
            The results do not depend on it, bit for bit.

    **Returns:** a batched `Threshold` (numpy leaves of leading size N).

    Example:
        >>> p = stack([to_groups(cart, h) for h in (0.008, 0.016)])
        >>> step_thresholds(p).torque * cart.units.torque  # N m
    """
    return step_thresholds_later(p, settings, thresholds, block, lanes, pool, hint, speculate)()


def step_thresholds_later(
    p: Groups,
    settings: SolverSettings = SolverSettings(),
    thresholds: ThresholdSettings = ThresholdSettings(),
    block: int = 16,
    lanes: int = 16,
    pool: bool = True,
    hint: Batch | None = None,
    speculate: int = 2,
) -> Callable[[], Threshold]:
    """`step_thresholds` dispatched: returns the function that awaits its result, so that
    the caller can dispatch more work first."""
    if isinstance(speculate, bool) or not isinstance(speculate, int) or not 0 <= speculate <= 4:
        raise ValueError(f"speculate must be a whole number from 0 to 4, got {speculate!r}")
    horizon = np.asarray(thresholds.step_horizon_for(p))
    args: tuple = (p, horizon)
    if not pool:
        job, static = "step_thresholds_vmap", {}
    elif hint is None or settings.friction:
        job, static = "step_thresholds", dict(lanes=lanes, speculate=speculate)
    else:
        hint = np.broadcast_to(np.asarray(hint, dtype=np.float64), (batch_size(p),))
        static = dict(lanes=lanes, speculate=speculate)
        job, args = "step_thresholds_hinted", (p, horizon, hint)
    return _dispatch(job, args, block, solver=settings, thresholds=thresholds.search(), **static)


def ramp_thresholds(
    p: Groups,
    rate: Batch,
    settings: SolverSettings = SolverSettings(),
    thresholds: ThresholdSettings = ThresholdSettings(),
    block: int = 16,
    lanes: int = 16,
) -> Threshold:
    """The ramp threshold of every design of `p`, each at its ramp rate `rate` (shape (N,),
    over m g b per time unit), from one run each, through the lane pool. Arguments and
    returns as for `step_thresholds`."""
    return ramp_thresholds_later(p, rate, settings, thresholds, block, lanes)()


def ramp_thresholds_later(
    p: Groups,
    rate: Batch,
    settings: SolverSettings = SolverSettings(),
    thresholds: ThresholdSettings = ThresholdSettings(),
    block: int = 16,
    lanes: int = 16,
) -> Callable[[], Threshold]:
    """`ramp_thresholds` dispatched: returns the function that awaits its result."""
    rate = np.broadcast_to(np.asarray(rate, dtype=np.float64), (batch_size(p),))
    horizon = np.asarray(thresholds.ramp_horizon_for(p, rate))
    return _dispatch(
        "ramp_thresholds",
        (p, rate, horizon),
        block,
        solver=settings,
        thresholds=thresholds.search(),
        lanes=lanes,
    )


def run_batch(
    p: Groups,
    level: Batch,
    horizon: Batch,
    settings: SolverSettings = SolverSettings(),
    block: int | None = None,
    lanes: int = 64,
) -> RunResult:
    """One run per design of `p` under a step input from the preload to `level` (shape
    (N,), over m g b), to the non-dimensional `horizon` (shape (N,)), through the lane pool
    (a block of up to 16: design by design, in the unbatched program).

    **Arguments:**
        p: batched groups.
        level, horizon: the step level and the horizon of each run.
        settings: integrator settings.
        block: runs per compiled call (rounded up as in `step_thresholds`); None: 256, or
            for a smaller batch the least power of two that holds it (`fitted_block`).
            A study passes its chunk size, so that every chunk, the last one too, runs
            the same program; lanes: the pool's vmapped lanes per device (best a multiple
            of `LANE_QUANTUM`). A block of up to `ONE_BY_ONE_MAX` (16) runs design by
            design in `simulate_jit`'s own program (its numbers, bit for bit), the designs
            dealt to the devices in turn; a larger one through the pool.

    **Returns:** a batched `RunResult` (numpy leaves of leading size N).
    """
    n = batch_size(p)
    level = np.broadcast_to(np.asarray(level, dtype=np.float64), (n,))
    horizon = np.broadcast_to(np.asarray(horizon, dtype=np.float64), (n,))
    if block is None:
        block = fitted_block(n)
    for name, value in (("block", block), ("lanes", lanes)):
        if not is_positive_int(value):
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if n == 0:
        raise ValueError("run_batch needs at least one design")
    if block <= ONE_BY_ONE_MAX:
        return _one_by_one(p, level, horizon, settings)
    return _blocks("run_batch", (p, level, horizon), block, solver=settings, lanes=lanes)


def fitted_block(n: int, largest: int = 256) -> int:
    """`run_batch`'s block for a batch of `n` when the caller names none: `largest`, or the
    least power of two that holds a smaller batch. (A block of 256 for a batch of 4 ran 64
    lanes of the pool for 4 runs: 11 to 21 ms a run, against 1.6 to 2.4 ms now.) The
    powers of two keep the compiled programs to a few sizes. A batch of up to 16 (a block
    of 1 to 16) runs in the unbatched program, and so rounds differently from the same
    runs in a larger batch; from 17 on, every share is whole vectors, as in the full
    block."""
    return min(largest, 1 << max(0, n - 1).bit_length())


def clear_compiled(job: str | None = None) -> None:
    """Forget the compiled block functions of `job` ("step_thresholds",
    "step_thresholds_hinted", "step_thresholds_vmap", "ramp_thresholds" or "run_batch";
    None: all), here and in the
    store, so that its next call traces again. (A `run_batch` block of up to 16 runs
    `simulate_jit`'s program: `ndsweep.engine.stored.clear("simulate")` forgets it.)"""
    for name in _JOBS:
        if job is None or job == name:
            clear(name)
