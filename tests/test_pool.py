"""Threshold searches in the lane pool: every design's threshold is the one its own search
finds run by run (`min_climb_torque_jit`, one design per program), and the one the engine
without the pool finds (one design per lane), for both contact models, across blocks and
their padding, with fewer lanes than designs (so that lanes take the queue's next design)
and with lanes to spare (so that searches run their next levels speculatively)."""

import jax
import numpy as np
import pytest

import ndsweep
from ndsweep.engine.batch import TRACE_COUNT, ramp_thresholds, stack, step_thresholds
from ndsweep.engine.jitted import _STORED
from ndsweep.engine.settings import halvings, power_of_two
from ndsweep.engine.thresholds import StepSearch
from ndsweep.model.static import static_torque

from .helpers import PAPER_CART, search_span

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
    # a block of 8 (one padded entry) on 4 lanes: 3 designs queue, and as the queue runs
    # out the free lanes run the last searches' next levels speculatively (two ahead)
    pooled = step_thresholds(p, SOLVER, NARROW, block=8, lanes=4)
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
    # 3 designs on 4 lanes: a lane to spare from the start, more as searches end (the
    # scan's levels and the bisection's, speculatively); blocks of 4, lanes of 1 before
    pooled = step_thresholds(p, solver, search, block=4, lanes=4)
    _assert_same_thresholds(pooled, _one_by_one(p, solver, search))


def test_ramp_thresholds_through_the_pool(cart):
    p = _designs(cart, [0.008, 0.016, 0.02])
    rate = cart.units.to_nd(np.array([2.0, 4.0, 8.0]), "torque_rate")  # N m/s
    pooled = ramp_thresholds(p, rate, SOLVER, SEARCH, block=2, lanes=1)
    for i in range(3):
        one = ndsweep.ramp_threshold_jit(_design(p, i), rate[i], SOLVER, SEARCH)
        assert np.array_equal(pooled.torque[i], np.asarray(one.torque), equal_nan=True)
        assert pooled.status[i] == int(one.status)


def _least_halvings(ratio: float) -> int:
    # counted by brute force: the least k >= 1 with ratio <= 2**k
    k = 1
    while ratio > 2.0**k:
        k += 1
    return k


def test_halvings_are_counted_exactly_on_the_host_and_in_a_trace():
    # at powers of two and one float either side of them a logarithm rounds the wrong way
    ratios = [0.3, 1.0, 1.5, 2.0, 3.0, 15000.0, 1.5 / 1e-3, 0.87 / 1e-3, 2.0 / 2e-3]
    for k in (1, 2, 9, 10, 14, 30, 52, 60):
        ratios += [2.0**k, np.nextafter(2.0**k, 0.0), np.nextafter(2.0**k, np.inf)]
    expected = [_least_halvings(r) for r in ratios]
    assert expected[ratios.index(2.0**9)] == 9 and expected[ratios.index(2.0**9) + 2] == 10
    assert [halvings(r) for r in ratios] == expected
    traced = jax.jit(jax.vmap(halvings))(np.array(ratios))
    assert traced.dtype == np.int32 and traced.tolist() == expected
    ks = np.arange(0, 61)
    assert np.array_equal(jax.jit(power_of_two)(ks), 2.0**ks)
    assert [power_of_two(int(k)) for k in ks] == [2.0 ** int(k) for k in ks]


def _search_run_by_run(p, solver, thresholds):
    """A design's step search driven on the host, one `simulate_jit` run at a time: an
    independent driver of the search's state machine, outside any compiled search."""
    search = StepSearch(solver, thresholds)
    horizon = thresholds.step_horizon_for(p)
    s, runs = search.start(p), 0
    while not bool(search.done(s)):
        level = search.level(s)
        s = search.update(s, ndsweep.simulate_jit(p, ndsweep.step_input(level), horizon, solver))
        runs += 1
    return search.result(s), runs


def test_a_search_takes_its_tolerance_and_bracket_as_data(cart):
    # One compiled search serves every tolerance and bracket (they go in as data, like
    # the solver's): each setting's threshold is the one the search driven run by run
    # finds, bit for bit, with the number of runs its own halvings need.
    p = ndsweep.to_groups(cart, 0.016)  # (its threshold is 0.84 x static)
    t_static = float(static_torque(p.h_r, p.b_r, p.cx_b))
    low = ndsweep.ThresholdSettings(tol=1e-3, bracket=0.5)
    ndsweep.min_climb_torque_jit(p, SOLVER)  # the program, at the default search
    before = TRACE_COUNT["min_climb_torque"]
    for search, expected_runs in (
        (ndsweep.ThresholdSettings(tol=1.5 / 512), 1 + 9),  # bracket / tol = 2**9
        (ndsweep.ThresholdSettings(tol=2e-3, bracket=2.0), 1 + 10),
        (NARROW, 1 + 10),
        (low, 1),  # its top, 0.5 x static, does not climb: the search ends there
    ):
        compiled = ndsweep.min_climb_torque_jit(p, SOLVER, search)
        driven, runs = _search_run_by_run(p, SOLVER, search)
        for field in ("torque", "lower", "status"):
            a, b = np.asarray(getattr(compiled, field)), np.asarray(getattr(driven, field))
            assert np.array_equal(a, b, equal_nan=True), (search, field)
        assert runs == expected_runs, search
        if search is not low:
            gap = float(compiled.torque - compiled.lower)
            assert 0 < gap <= search.tol * t_static * (1 + 1e-12)
    assert np.isnan(compiled.torque) and int(compiled.status) == ndsweep.Status.NO_CLIMB_IN_BRACKET
    assert TRACE_COUNT["min_climb_torque"] == before  # no trace for any of them
    # and one stored program for all of them (not one each, loaded from an earlier run)
    program = _STORED["min_climb_torque"]
    paths = {
        program.path_for(p, np.float64(13.6), settings=SOLVER, thresholds=search.search())
        for search in (ndsweep.ThresholdSettings(), NARROW, low)
    }
    assert len(paths) == 1 and None not in paths


@pytest.mark.parametrize("bad", [dict(tol=0.0), dict(tol=-1e-4), dict(bracket=float("nan"))])
def test_bad_search_settings_are_refused(cart, bad):
    # taken as data, a zero, negative or NaN tolerance or bracket would not fail in the
    # compiled search: it would search wrongly
    p = ndsweep.to_groups(cart, 0.016)
    name = next(iter(bad))
    search = ndsweep.ThresholdSettings(**bad)
    with pytest.raises(ValueError, match=f"{name} must be a positive finite number"):
        ndsweep.min_climb_torque_jit(p, SOLVER, search)
    with pytest.raises(ValueError, match=f"{name} must be a positive finite number"):
        step_thresholds(_designs(cart, [0.016]), SOLVER, search)


@pytest.mark.parametrize("bad", [dict(lanes=0), dict(lanes=2.5), dict(block=0), dict(lanes=True)])
def test_bad_lanes_or_block_are_refused(cart, bad):
    p = _designs(cart, [0.008])
    name = next(iter(bad))
    with pytest.raises(ValueError, match=f"{name} must be a positive integer"):
        step_thresholds(p, SOLVER, SEARCH, **bad)


@pytest.mark.parametrize("bad", [-1, 5, 1.0, True])
def test_bad_speculation_is_refused(cart, bad):
    p = _designs(cart, [0.008])
    with pytest.raises(ValueError, match="speculate must be a whole number from 0 to 4"):
        step_thresholds(p, SOLVER, SEARCH, speculate=bad)


def _searched(search, p, level_climbs, hints, tags):
    """Drive `search` on design p against a made-up monotone climb (`level >= T`): per
    (T, hint, tag), the threshold, its lower end, the status, the kept run's level (held in
    its t_top) and the runs made."""
    import dataclasses

    import jax.numpy as jnp

    from ndsweep.engine.results import empty_result

    def one(T, hint, tag):
        def body(c):
            s, n = c
            lv = search.level(s)
            # a run "fails" (a status code) by its tag, so that the kept run is checked too
            r = dataclasses.replace(
                empty_result(), climbed=lv >= T, t_top=lv, status=jnp.asarray(tag, jnp.int32)
            )
            return search.update(s, r), n + 1

        start = (search.start(p, hint), jnp.array(0))
        s, n = jax.lax.while_loop(lambda c: ~search.done(c[0]), body, start)
        res = search.result(s)
        return res.torque, res.lower, res.status, res.run.t_top, n

    return [np.asarray(x) for x in jax.jit(jax.vmap(one))(level_climbs, hints, tags)]


def test_hinted_search_is_the_plain_search_with_fewer_runs(cart):
    """Where climbing is monotone in the level, a hinted search finds the plain search's
    threshold, lower end, status and kept run, bit for bit, whatever the hint (close, far,
    beyond either end of the bracket, none), and from fewer runs when the hint is close.
    The climb is made up (`level >= T`), so every level's outcome is known exactly."""
    from ndsweep.engine.thresholds import StepSearch

    p = ndsweep.to_groups(cart, 0.016)
    plain = StepSearch(SOLVER, ndsweep.ThresholdSettings())
    hinted = StepSearch(SOLVER, ndsweep.ThresholdSettings(), hinted=True)
    s0 = plain.start(p)
    base, top = float(s0.base), float(s0.top)
    spacing = (top - base) / 2 ** ndsweep.ThresholdSettings().iterations
    rng = np.random.default_rng(3)
    n = 600
    T = rng.uniform(base, top, n)
    T[:20], T[20:40], T[40:60] = top, top * 1.01, base  # the top, above it, all climb
    # in bisection spacings: every other one within 4, the rest 1 to 10^4 off
    size = np.where(np.arange(n) % 2, rng.uniform(0, 4, n), 10 ** rng.uniform(0, 4, n))
    shift = rng.choice([-1, 1], n) * size
    hint = T + shift * spacing
    hint[60:80], hint[80:100], hint[100:120] = np.nan, 2 * top, base - 1.0
    tags = np.arange(n) % 5
    a = _searched(plain, p, T, hint, tags)
    b = _searched(hinted, p, T, hint, tags)
    for x, y in zip(a[:4], b[:4], strict=True):
        np.testing.assert_array_equal(x, y)
    assert np.isnan(a[0][20:40]).all() and np.isfinite(a[0][40:]).all()  # both outcomes seen
    plain_runs, hinted_runs = a[4], b[4]
    inside = np.arange(n) >= 120
    close = inside & (np.abs(shift) <= 4)
    assert (plain_runs[inside] == ndsweep.ThresholdSettings().iterations + 1).all()
    # within 4 spacings: 2 probes and the few halvings between them
    assert hinted_runs[close].mean() < 7 and hinted_runs[close].max() <= 8
    # no hint: the plain search's runs exactly
    np.testing.assert_array_equal(hinted_runs[60:80], plain_runs[60:80])


def test_hinted_pool_finds_the_plain_thresholds(cart):
    """The engine's hinted searches (real runs) find the plain searches' thresholds, bit
    for bit, for hints close to, far from, and without a threshold. (Discovery's settings
    and block: the programs its tests compile serve here too.)"""
    from ndsweep.calibration.predict import BLOCK, FIT_SETTINGS

    p = _designs(cart, [0.004, 0.008, 0.012, 0.016, 0.02, 0.03, 0.06])
    search = ndsweep.ThresholdSettings()
    plain = step_thresholds(p, FIT_SETTINGS, search, block=BLOCK)
    assert np.isfinite(plain.torque).all()
    spacing = search_span(p, search) / 2**search.iterations
    offsets = [0.0, 3.0, -2.5, 300.0, np.nan]
    hints = np.concatenate([plain.torque + o * spacing for o in offsets])
    many = jax.tree.map(lambda x: np.tile(x, len(offsets)), p)
    hinted = step_thresholds(many, FIT_SETTINGS, search, block=BLOCK, hint=hints)
    for field in ("torque", "lower", "status"):
        np.testing.assert_array_equal(
            getattr(hinted, field), np.tile(getattr(plain, field), len(offsets))
        )
    np.testing.assert_array_equal(hinted.run.climbed, np.tile(plain.run.climbed, len(offsets)))
    np.testing.assert_allclose(hinted.run.t_top, np.tile(plain.run.t_top, len(offsets)), rtol=1e-5)
