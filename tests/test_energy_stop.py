"""The energy stop: a run under a constant torque whose energy is below the potential
barrier ahead of it is ended as not climbed. Checked against its premises (the energy never
grows; the barrier is the minimum over c, by a dense grid) and against runs to the horizon."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ndsweep
from ndsweep import SolverSettings, simulate_jit, step_input
from ndsweep.engine.energy_stop import barrier
from ndsweep.engine.pool import simulate_pool
from ndsweep.model.energy import energy, potential
from ndsweep.model.equilibrium import equilibrium

from .helpers import H_HIGH, H_LOW

FULL = SolverSettings(energy_stop=False)


@jax.jit
def _grid_minimum(p, torque, thetas, cs):
    """min over the grid cs of `potential` on each line theta = thetas[i]."""
    v = jax.vmap(lambda th: jax.vmap(lambda c: potential(jnp.stack([th, c]), p, torque))(cs))
    return jnp.min(v(thetas), axis=1)


@pytest.mark.parametrize("h", [0.004, 0.016, 0.03])
@pytest.mark.parametrize("K", [20.0, 146.0, 1000.0])
def test_barrier_is_the_minimum_over_c(cart, h, K):
    """Each wall equals the minimum of `potential` over a dense grid of c (never above it:
    a wall above the true minimum could stop a run that would climb)."""
    p = ndsweep.to_groups(cart, h).replace(K=K)
    q0, _ = equilibrium(p, p.preload_mgb)
    t_static = float(ndsweep.static_torque(p.h_r, p.b_r, p.cx_b))
    cs = jnp.linspace(-0.6 * p.r, 0.95 * p.r, 20001)
    for ratio in (0.5, 1.0):
        torque = ratio * t_static
        thetas, walls = barrier(p, torque, q0)
        grid = _grid_minimum(p, torque, thetas, cs)
        assert float(jnp.max(walls - grid)) <= 1e-12
        # the grid's spacing in c bounds how far below it the true minimum can be
        assert float(jnp.min(walls - grid)) > -1e-6


def test_energy_never_grows_under_a_constant_torque(cart, groups, horizon):
    """The premise: with the dampers on, kinetic + potential energy only falls."""
    p = groups[H_HIGH]
    torque = 3.5 / cart.units.torque
    df, run = ndsweep.trajectory(p, step_input(torque), horizon)
    assert not bool(run.climbed) and float(run.t_end) == pytest.approx(horizon)
    e = (df.E_kinetic + df.E_spring + df.E_gravity + torque * (df.theta - df.alpha)).to_numpy()
    assert np.all(np.diff(e) < 1e-9)
    assert e[0] - e[-1] > 1e-5  # the dampers did take energy out
    # `energy` is the same sum
    ys = np.column_stack([df.theta, df.c, np.zeros(len(df)), np.zeros(len(df))])
    e_pot = jax.vmap(lambda y, k: energy(y, p, torque, k))(jnp.asarray(ys), jnp.asarray(df.contact))
    np.testing.assert_allclose(e_pot + df.E_kinetic.to_numpy(), e, atol=1e-12)


def test_stop_agrees_with_runs_to_the_horizon(groups, horizon):
    """Random designs and levels around the threshold: the same climbed flag with and
    without the stop, and a stopped run never climbs when run to the horizon."""
    rng = np.random.default_rng(7)
    stopped = 0
    for _ in range(16):
        h = rng.choice([H_LOW, H_HIGH])
        p = groups[h].replace(K=float(rng.uniform(40.0, 600.0)), D=float(rng.uniform(0.0, 1.0)))
        level = float(rng.uniform(0.6, 1.05)) * float(ndsweep.static_torque(p.h_r, p.b_r, p.cx_b))
        fast = simulate_jit(p, step_input(level), horizon)
        full = simulate_jit(p, step_input(level), horizon, FULL)
        assert bool(fast.climbed) == bool(full.climbed)
        if bool(fast.energy_stop):
            stopped += 1
            assert float(fast.t_end) < float(full.t_end)
            assert int(fast.steps) < int(full.steps)
        else:
            assert int(fast.steps) == int(full.steps)
    assert stopped >= 3


@pytest.mark.parametrize("h", [H_LOW, H_HIGH])
def test_thresholds_found_with_the_stop_hold_without_it(groups, horizon, min_torques, h):
    """The bisection's bracket, found with the stop, is a bracket for runs to the horizon."""
    th = min_torques[h]
    p = groups[h]
    assert bool(simulate_jit(p, step_input(float(th.torque)), horizon, FULL).climbed)
    assert not bool(simulate_jit(p, step_input(float(th.lower)), horizon, FULL).climbed)


def test_ramps_are_not_stopped(groups, horizon):
    """A rising torque has no fixed potential: no energy stop while it rises, and one once
    it levels off at a cap below what climbs."""
    p = groups[H_HIGH]
    run = simulate_jit(p, ndsweep.ramp_input(p.preload_mgb, 1e-4), horizon)
    assert not bool(run.climbed) and not bool(run.energy_stop)
    cap = 0.5 * float(ndsweep.static_torque(p.h_r, p.b_r, p.cx_b))
    t_cap = (cap - float(p.preload_mgb)) / 1e-2
    assert 0 < t_cap < horizon
    capped = simulate_jit(p, ndsweep.TorqueInput(p.preload_mgb, 1e-2, cap), horizon)
    assert bool(capped.energy_stop) and not bool(capped.climbed)
    assert float(capped.t_end) >= t_cap


def test_lane_pool_equals_vmapped_runs(groups, horizon):
    """The lane pool (more runs than lanes, so lanes are refilled) gives each run's result."""

    rng = np.random.default_rng(3)
    n = 24
    p = groups[H_HIGH]
    designs = jax.tree.map(lambda x: jnp.full(n, x), p).replace(
        K=jnp.asarray(rng.uniform(60, 400, n))
    )
    levels = jnp.asarray(rng.uniform(0.5, 1.1, n)) * float(
        ndsweep.static_torque(p.h_r, p.b_r, p.cx_b)
    )
    inputs = ndsweep.TorqueInput(levels, jnp.zeros(n), jnp.full(n, jnp.inf))
    hz = jnp.full(n, horizon)
    pooled = jax.jit(lambda d, i, h: simulate_pool(d, i, h, lanes=5))(designs, inputs, hz)
    lanes = jax.jit(jax.vmap(ndsweep.simulate))(designs, inputs, hz)
    for field in ("climbed", "status", "n_switches", "steps", "energy_stop"):
        np.testing.assert_array_equal(getattr(pooled, field), getattr(lanes, field), err_msg=field)
    for field in ("t_end", "t_liftoff", "t_top", "max_compression", "max_mu_c", "min_F_N"):
        np.testing.assert_allclose(
            getattr(pooled, field), getattr(lanes, field), rtol=1e-8, err_msg=field
        )
    assert bool(pooled.climbed.any()) and not bool(pooled.climbed.all())


def _lag_bound(df, level_wheel):
    """The lagged run's bound F = E under the torque of the moment + (3 pi / 2) g, and the
    energy under the final torque, from a trajectory's columns (docs/model.md)."""
    e_other = (df.E_kinetic + df.E_spring + df.E_gravity).to_numpy()
    phi = (df.alpha - df.theta).to_numpy()
    torque = df.torque.to_numpy()
    gap = level_wheel - torque
    naive = e_other - torque * phi
    return naive + 1.5 * np.pi * gap, e_other - level_wheel * phi, naive, gap


def test_lagged_bound_never_grows(cart, groups, horizon):
    """The premise of the lagged stop: along a lagged run to the horizon, F never grows and
    bounds the energy under the final torque, while the energy under the torque of the
    moment does grow (the lag feeds it)."""
    p = groups[H_HIGH].replace(lag=0.12 / cart.units.time)
    level = 3.3 / cart.units.torque
    df, run = ndsweep.trajectory(p, step_input(level), horizon)
    assert not bool(run.climbed) and float(run.t_end) == pytest.approx(horizon)
    bound, final, naive, gap = _lag_bound(df, float(p.efficiency) * level)
    assert gap[0] > 0.01 and np.all(gap >= 0) and gap[-1] < 1e-3 * gap[0]
    assert np.all(np.diff(bound) < 1e-9)
    assert np.all(final <= bound + 1e-12)
    assert np.max(np.diff(naive)) > 1e-6


def test_lagged_stop_agrees_with_runs_to_the_horizon(cart, groups, horizon):
    """Random lagged designs (tau 0.01 to 0.4 s), step levels around the threshold and a
    capped ramp: the same climbed flag with and without the stop, and the stop saves steps."""
    rng = np.random.default_rng(11)
    stopped = climbed = 0
    for k in range(16):
        h = rng.choice([H_LOW, H_HIGH])
        tau = float(rng.uniform(0.01, 0.4)) / cart.units.time
        p = groups[h].replace(K=float(rng.uniform(40.0, 600.0)), lag=tau)
        t_static = float(ndsweep.static_torque(p.h_r, p.b_r, p.cx_b))
        level = float(rng.uniform(0.6, 1.1)) * t_static
        if k % 4 == 3:  # a fast ramp capped at the level
            torque_input = ndsweep.TorqueInput(p.preload_mgb, 0.5, level)
        else:
            torque_input = step_input(level)
        fast = simulate_jit(p, torque_input, horizon)
        full = simulate_jit(p, torque_input, horizon, FULL)
        assert bool(fast.climbed) == bool(full.climbed)
        climbed += bool(full.climbed)
        if bool(fast.energy_stop):
            stopped += 1
            assert not bool(full.climbed) and int(fast.steps) < int(full.steps)
        else:
            assert int(fast.steps) == int(full.steps)
    assert stopped >= 5 and climbed >= 3


@pytest.mark.parametrize("kind", ["step", "capped ramp", "lag falls"])
def test_lagged_stop_setup_is_the_applied_torque(cart, groups, kind):
    """The stop's gap at t_const is the level less the torque the wheel gets then (from
    `applied_torque`, the model's own lagged torque); a lag falling to its level gets no
    stop; the back wall is the potential on theta = pi at c = 0, below it at other c."""
    from ndsweep.engine.energy_stop import energy_stop_setup
    from ndsweep.model.inputs import applied_torque

    p = groups[H_HIGH].replace(lag=0.1 / cart.units.time, efficiency=0.8)
    q0, _ = equilibrium(p, p.preload_mgb)
    level = 3.0 / cart.units.torque
    torque_input = {
        "step": step_input(level),
        "capped ramp": ndsweep.TorqueInput(p.preload_mgb, 0.05, level),
        "lag falls": step_input(0.5 * float(p.preload_mgb)),
    }[kind]
    stop = energy_stop_setup(p, torque_input, q0, True)
    if kind == "lag falls":
        assert float(stop.const_from) == np.inf
        return
    t_c = float(stop.const_from)
    assert t_c == pytest.approx(0.0 if kind == "step" else (level - float(p.preload_mgb)) / 0.05)
    wheel = float(applied_torque(p, torque_input, t_c))
    assert float(stop.gap) == pytest.approx(0.8 * level - wheel, rel=1e-12)
    assert float(stop.gap) > 0
    at_pi = [float(potential(jnp.array([np.pi, c]), p, 0.8 * level)) for c in (-0.1, 0.05, 0.2)]
    assert float(stop.back_wall) < min(at_pi)
