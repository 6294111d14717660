"""The wheel's spin inertia J_w (issue 9, first part): while the wheel pivots on the corner
it spins with the line C->F, so it adds (1/2) J_w theta_dot^2 to the kinetic energy. J_w = 0
is the paper's massless wheel."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ndsweep
from ndsweep.model.physics import accelerations, accelerations_lagrange

from . import reference as ref
from .helpers import H_HIGH, ref_cart

J_W = 0.05  # kg m^2: far above the paper's wheel (~8e-4), so that the term shows

_acc = jax.jit(lambda y, p, torque, contact: accelerations(0.0, y, p, torque, contact))


@pytest.fixture(scope="module")
def heavy_wheel(cart):
    return cart.replace(wheel_inertia=J_W)


def test_group_and_columns(heavy_wheel):
    p = ndsweep.to_groups(heavy_wheel, H_HIGH)
    assert float(p.Jw_mb2) == pytest.approx(J_W / (20.64 * 0.477**2), rel=1e-12)
    back, _ = ndsweep.from_groups(p, 20.64, 0.477)
    assert back.wheel_inertia == pytest.approx(J_W, rel=1e-12)


@pytest.mark.parametrize("contact", [True, False])
def test_accelerations_match_hand_derivation(heavy_wheel, contact):
    """Against tests/reference.py, whose mass matrix gets J_w by hand in SI units."""
    rng = np.random.default_rng(7)
    P = ref_cart(heavy_wheel)
    p = ndsweep.to_groups(heavy_wheel, H_HIGH)
    u = heavy_wheel.units
    for _ in range(10):
        y = np.array(
            [rng.uniform(1.7, 2.3), rng.uniform(-1e-3, 5e-3), rng.normal(0, 1), rng.normal(0, 0.05)]
        )
        torque = rng.uniform(0, 6)
        a_ref = ref.rhs(0.0, y, P, H_HIGH, lambda t, tq=torque: tq, contact)[2:]
        y_nd = jnp.asarray([y[0], y[1] / 0.477, y[2] * u.time, y[3] * u.time / 0.477])
        a = np.asarray(_acc(y_nd, p, torque / u.torque, contact))
        np.testing.assert_allclose(a[0] / u.time**2, a_ref[0], rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(a[1] * 0.477 / u.time**2, a_ref[1], rtol=1e-10, atol=1e-9)


def test_closed_form_equals_autodiff_lagrangian(heavy_wheel):
    p = ndsweep.to_groups(heavy_wheel, H_HIGH).replace(friction_mgb=0.004)
    rng = np.random.default_rng(8)
    for _ in range(6):
        y = jnp.array(
            [rng.uniform(1.8, 2.3), rng.uniform(0, 4e-3), rng.normal(), rng.normal(0, 0.05)]
        )
        for contact in (True, False):
            a = accelerations(0.0, y, p, 0.04, contact)
            b = accelerations_lagrange(0.0, y, p, 0.04, contact)
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)


def test_energy_conserved_with_a_spinning_wheel(heavy_wheel):
    """No damping, constant torque: T (with the wheel's spin) + U - T_f (alpha - theta) stays
    constant across floor-contact switches."""
    p = ndsweep.to_groups(heavy_wheel, H_HIGH).replace(D=0.0)
    tight = ndsweep.SolverSettings(rtol=1e-11, atol=1e-13)
    level = heavy_wheel.units.to_nd(3.9, "torque")
    df, run = ndsweep.trajectory(p, ndsweep.step_input(level), ndsweep.DEFAULT_HORIZON, tight)
    assert int(run.n_switches) >= 1
    energy = df.E_kinetic + df.E_spring + df.E_gravity - df.torque * (df.alpha - df.theta)
    once = df.drop_duplicates("t")  # a switch has two rows at one time
    spin = 0.5 * float(p.Jw_mb2) * np.gradient(once.theta, once.t) ** 2
    assert spin.max() > 1e-3 * once.E_kinetic.max()  # the wheel's spin carries energy
    assert (energy - energy.iloc[0]).abs().max() / abs(energy.iloc[0]) < 1e-6


def test_run_matches_the_independent_integrator(heavy_wheel):
    h, torque = H_HIGH, 4.2
    P = ref_cart(heavy_wheel)
    u = heavy_wheel.units
    r = ref.simulate(P, h, lambda t: torque, 3.0)
    p = ndsweep.to_groups(heavy_wheel, h)
    ours = ndsweep.simulate_jit(
        p, ndsweep.step_input(u.to_nd(torque, "torque")), u.to_nd(3.0, "time")
    )
    assert bool(ours.climbed) and r["climbed"]
    assert u.to_si(float(ours.t_top), "time") == pytest.approx(r["t_top"], rel=1e-5)
    # and the wheel's inertia slows the climb measurably
    light = ndsweep.simulate_jit(
        ndsweep.to_groups(heavy_wheel.replace(wheel_inertia=0.0), h),
        ndsweep.step_input(u.to_nd(torque, "torque")),
        u.to_nd(3.0, "time"),
    )
    assert float(ours.t_top) > float(light.t_top) * 1.001


def test_vanishing_wheel_inertia_recovers_the_massless_wheel(cart, min_torques):
    p = ndsweep.to_groups(cart.replace(wheel_inertia=1e-9), H_HIGH)
    assert float(p.Jw_mb2) > 0
    th = ndsweep.min_climb_torque_jit(p)
    base = min_torques[H_HIGH]
    assert float(th.torque) == pytest.approx(float(base.torque), rel=1e-6)


@pytest.mark.parametrize("j_w", [0.0, J_W])
def test_corner_force_balances_the_carts_horizontal_momentum(cart, j_w):
    """The corner is the only contact that takes horizontal force (the floor and the rear
    wheel are frictionless), so m x_B'' = F_N cos(theta) + F_T sin(theta): an independent
    check of F_T = (T + J_w theta'')/(r - c), from the moments on the wheel."""
    from ndsweep.model.geometry import centre_of_mass
    from ndsweep.model.physics import corner_forces

    p = ndsweep.to_groups(cart.replace(wheel_inertia=j_w), H_HIGH)
    rng = np.random.default_rng(9)
    for _ in range(8):
        y = jnp.array(
            [rng.uniform(1.7, 2.3), rng.uniform(1e-4, 4e-3), rng.normal(), rng.normal(0, 0.05)]
        )
        torque, contact = rng.uniform(0.02, 0.06), bool(rng.integers(2))
        q, qd = y[:2], y[2:]
        qdd = accelerations(0.0, y, p, torque, contact)

        def velocity(q, qd=qd):
            return jax.jvp(lambda qq: centre_of_mass(qq, p), (q,), (qd,))[1]

        # B'' = J_B q'' + (d/dt J_B) q'
        b_dd = jax.jvp(lambda qq: centre_of_mass(qq, p), (q,), (qdd,))[1]
        b_dd = b_dd + jax.jvp(velocity, (q,), (qd,))[1]
        fn, ft, _ = corner_forces(y, torque, p, qdd[0])
        horizontal = fn * jnp.cos(y[0]) + ft * jnp.sin(y[0])
        np.testing.assert_allclose(b_dd[0], horizontal, rtol=1e-9, atol=1e-12)


def test_running_friction_factor_is_the_time_series_one(heavy_wheel, horizon):
    """A run's max_mu_c (the running extreme over its accepted steps, whose theta'' comes from
    each step's last stage) is the largest F_T/F_N of its time series, whose rows evaluate
    the accelerations afresh; the wheel's J_w theta'' term moves it by far more than the
    tolerance, so a wrong theta'' fails. (The two agree where the largest factor is at an
    ordinary accepted step, as here, just after the torque step: the extremes also see the
    end of a step that holds an event, past it, which the series stops short of.)"""
    p = ndsweep.to_groups(heavy_wheel, H_HIGH)
    level = 1.2 * float(ndsweep.min_climb_torque_jit(p).torque)
    df, run = ndsweep.trajectory(p, ndsweep.step_input(level), horizon)
    assert bool(run.climbed)
    on = df.F_N > 0
    series = float(np.max(df.mu_c[on]))
    np.testing.assert_allclose(float(run.max_mu_c), series, rtol=1e-9)
    rho = float(p.r) - df.c[on]
    without_spin = float(np.max(df.torque[on] / rho / df.F_N[on]))
    assert abs(without_spin - series) > 1e-3 * series
