"""The library of effects: neutral values give the baseline exactly, and each effect does
what its physics says (closed forms, an independent integration, energy)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import ndsweep
from ndsweep import SolverSettings, simulate_jit, step_input
from ndsweep.model.effects import EFFECTS
from ndsweep.model.inputs import lagged
from ndsweep.model.physics import accelerations, accelerations_lagrange

from .helpers import H_HIGH, assert_same_run


def test_neutral_effects_are_the_baseline(cart, groups, horizon):
    p = groups[H_HIGH]
    neutral = {e.key: e.neutral for e in EFFECTS.values()}
    assert ndsweep.to_groups(cart.replace(**neutral), H_HIGH) == p
    explicit = p.replace(friction_mgb=0.0, stiffening=0.0, efficiency=1.0, lag=0.0)
    for level in (3.5, 4.2):
        a = simulate_jit(p, step_input(level / cart.units.torque), horizon)
        b = simulate_jit(explicit, step_input(level / cart.units.torque), horizon)
        assert_same_run(a, b, level)


def test_closed_form_equations_with_effects_match_lagrange(groups):
    """Friction (slipping and sticking) and stiffening in the closed-form EOM equal the
    autodiff Lagrangian derivation with the same effects."""
    p = groups[H_HIGH].replace(friction_mgb=0.004, stiffening=30.0)
    rng = np.random.default_rng(5)
    for _ in range(10):
        y = jnp.array(
            [rng.uniform(1.8, 2.3), rng.uniform(0, 4e-3), rng.normal(), rng.normal(0, 0.05)]
        )
        for slipping in (True, False):
            yy = y if slipping else y.at[2].set(0.0).at[3].set(0.0)
            a = accelerations(0.0, yy, p, 0.04, True)
            b = accelerations_lagrange(0.0, yy, p, 0.04, True)
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)


def test_lag_closed_form_matches_integration():
    """The lagged command u (tau u' = T - u) against scipy's integration of that ODE."""
    ti = ndsweep.TorqueInput(0.03, 0.004, 0.05)  # a ramp to a cap
    tau, u0 = 0.7, 0.01
    sol = solve_ivp(
        lambda t, u: [(float(ti(t)) - u[0]) / tau],
        (0, 12),
        [u0],
        rtol=1e-10,
        atol=1e-12,
        dense_output=True,
        max_step=0.01,
    )
    ts = np.linspace(0, 12, 49)
    ours = jax.vmap(lambda t: lagged(ti, jnp.asarray(tau), jnp.asarray(u0), t))(jnp.asarray(ts))
    np.testing.assert_allclose(ours, sol.sol(ts)[0], atol=1e-8)


def test_efficiency_scales_the_commanded_threshold(groups):
    """eta applies to the whole command, preload included: the commanded threshold is the
    baseline's with an eta-scaled preload, over eta."""
    eta = 0.8
    p = groups[H_HIGH]
    with_eta = ndsweep.min_climb_torque_jit(p.replace(efficiency=eta))
    scaled = ndsweep.min_climb_torque_jit(p.replace(preload_mgb=eta * p.preload_mgb))
    assert float(with_eta.torque) == pytest.approx(float(scaled.torque) / eta, rel=3e-4)


def test_lag_delays_a_ramp_by_rate_times_tau(cart, groups):
    p = groups[H_HIGH]
    rate = 1.0 / cart.units.torque * cart.units.time  # 1 N m/s
    base = ndsweep.ramp_threshold_jit(p, rate)
    tau = 0.1 / cart.units.time  # 0.1 s
    lag = ndsweep.ramp_threshold_jit(p.replace(lag=tau), rate)
    shift = (float(lag.torque) - float(base.torque)) * cart.units.torque
    assert shift == pytest.approx(0.1 * 1.0, rel=0.03)


def test_friction_raises_the_threshold_by_about_t_c(cart, groups, min_torques):
    t_c = 0.3
    p = groups[H_HIGH].replace(friction_mgb=t_c / cart.units.torque)
    th = ndsweep.min_climb_torque_jit(p)
    rise = (float(th.torque) - float(min_torques[H_HIGH].torque)) * cart.units.torque
    assert 0.8 * t_c < rise < 1.2 * t_c


def test_friction_sticks_and_dissipates(cart, groups, horizon):
    p = groups[H_HIGH].replace(D=0.0, friction_mgb=0.5 / cart.units.torque)
    # below preload + T_c the drive sticks: nothing moves
    held = float(p.preload_mgb) + 0.4 / cart.units.torque
    df, run = ndsweep.trajectory(p, step_input(held), horizon)
    assert not bool(run.climbed)
    assert np.ptp(df.theta) < 1e-6
    # above it, the wheel moves, and (no dampers) only friction takes energy out
    level = 3.6 / cart.units.torque
    df, run = ndsweep.trajectory(p, step_input(level), horizon)
    e = (df.E_kinetic + df.E_spring + df.E_gravity + level * (df.theta - df.alpha)).to_numpy()
    assert np.ptp(df.theta) > 1e-3
    assert np.all(np.diff(e) < 1e-8) and e[0] - e[-1] > 1e-5


def test_stiffening_conserves_energy(cart, groups, horizon):
    p = groups[H_HIGH].replace(D=0.0, stiffening=50.0)
    level = 3.9 / cart.units.torque
    df, run = ndsweep.trajectory(
        p, step_input(level), horizon, SolverSettings(rtol=1e-10, atol=1e-12)
    )
    e = (df.E_kinetic + df.E_spring + df.E_gravity + level * (df.theta - df.alpha)).to_numpy()
    assert df.c.max() > 1e-3  # compressed into the stiffened range
    assert np.max(np.abs(e - e[0])) / abs(e[0]) < 1e-6
