"""Threshold searches in the lane pool: every design's threshold is the one its own search
finds run by run (`min_climb_torque_jit`, one design per program), and the one the engine
without the pool finds (one design per lane), for both contact models, across blocks and
their padding, with fewer lanes than designs (so that lanes take the queue's next design)."""

import jax
import numpy as np
import pytest

import ndsweep
from ndsweep.engine.batch import ramp_thresholds, stack, step_thresholds
from ndsweep.model.static import static_torque

from .helpers import PAPER_CART

SOLVER = ndsweep.SolverSettings(rtol=1e-6, atol=1e-8)
SEARCH = ndsweep.ThresholdSettings(tol=1e-3)
# a bracket up to 0.87 x the static torque: the four lower steps of `rolling` climb within
# it (their thresholds are 0.63 to 0.84 x static), the three higher ones do not (0.89 to
# 0.95 x static), so the searches that end at the bracket's top are tested too
NARROW = ndsweep.ThresholdSettings(tol=1e-3, bracket=0.87)


def _designs(cart, heights):
    return stack([ndsweep.to_groups(cart, h) for h in heights])


@pytest.fixture(scope="module")
def rolling(cart):
    p = _designs(cart, [0.004, 0.008, 0.012, 0.016, 0.02, 0.03, 0.06])
    # blocks of 4 over the devices, 1 lane each: queues, and a padded last block
    pooled = step_thresholds(p, SOLVER, NARROW, block=4, lanes=1)
    plain = step_thresholds(p, SOLVER, NARROW, block=4, pool=False)
    return p, pooled, plain


def _one_by_one(p, solver, search):
    return [ndsweep.min_climb_torque_jit(_design(p, i), solver, search) for i in range(len(p.h_r))]


def _design(p, i):
    return jax.tree.map(lambda x: x[i], p)


def _assert_same_thresholds(pooled, singles):
    for i, one in enumerate(singles):
        assert np.array_equal(pooled.torque[i], np.asarray(one.torque), equal_nan=True), i
        assert np.array_equal(pooled.lower[i], np.asarray(one.lower), equal_nan=True), i
        assert pooled.status[i] == int(one.status), i
        assert pooled.run.climbed[i] == bool(one.run.climbed), i
        # the runs themselves agree to round-off: a vmapped lane and a lone design round
        # differently (vector width), which the event times carry to t_top (~1e-8; up to
        # ~3e-6 through the friction model's stick/slip switches); a run at another level
        # would differ by far more
        np.testing.assert_allclose(pooled.run.t_top[i], float(one.run.t_top), rtol=1e-5)


def test_pool_finds_each_designs_own_threshold(rolling):
    p, pooled, plain = rolling
    _assert_same_thresholds(pooled, _one_by_one(p, SOLVER, NARROW))
    for field in ("torque", "lower", "status"):
        assert np.array_equal(getattr(pooled, field), getattr(plain, field), equal_nan=True)


def test_pool_thresholds_bracket_the_climb(rolling):
    p, pooled, _ = rolling
    t_static = np.asarray(static_torque(p.h_r, p.b_r, p.cx_b))
    found = np.isfinite(pooled.torque)
    assert found.tolist() == [True] * 4 + [False] * 3
    assert (pooled.status[~found] != ndsweep.Status.OK).all()
    assert (pooled.torque[found] < NARROW.bracket * t_static[found]).all()
    gap = (pooled.torque - pooled.lower)[found]
    assert (gap > 0).all() and (gap <= NARROW.tol * t_static[found] * (1 + 1e-12)).all()
    assert pooled.run.climbed[found].all()
    # the threshold grows with the step (the static torque does)
    assert np.all(np.diff(pooled.torque[found]) > 0)


def test_friction_pool_finds_each_designs_own_threshold():
    cart = ndsweep.load_cart(
        PAPER_CART, {"corner_friction": 0.8, "floor_friction": 0.8, "wheel_inertia": 8e-4}
    )
    p = _designs(cart, [0.008, 0.016, 0.03])
    # test_friction's settings: its compiled single-design search serves here too
    solver = ndsweep.SolverSettings(contact="friction", energy_stop=False)
    search = ndsweep.ThresholdSettings()
    pooled = step_thresholds(p, solver, search, block=4, lanes=1)
    _assert_same_thresholds(pooled, _one_by_one(p, solver, search))


def test_ramp_thresholds_through_the_pool(cart):
    p = _designs(cart, [0.008, 0.016, 0.02])
    rate = cart.units.to_nd(np.array([2.0, 4.0, 8.0]), "torque_rate")  # N m/s
    pooled = ramp_thresholds(p, rate, SOLVER, SEARCH, block=2, lanes=1)
    for i in range(3):
        one = ndsweep.ramp_threshold_jit(_design(p, i), rate[i], SOLVER, SEARCH)
        assert np.array_equal(pooled.torque[i], np.asarray(one.torque), equal_nan=True)
        assert pooled.status[i] == int(one.status)


@pytest.mark.parametrize("bad", [dict(lanes=0), dict(lanes=2.5), dict(block=0), dict(lanes=True)])
def test_bad_lanes_or_block_are_refused(cart, bad):
    p = _designs(cart, [0.008])
    name = next(iter(bad))
    with pytest.raises(ValueError, match=f"{name} must be a positive integer"):
        step_thresholds(p, SOLVER, SEARCH, **bad)
