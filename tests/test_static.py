"""Static rigid model (paper II.A) against Table II and closed forms."""

import math

import numpy as np
import pytest

import ndsweep
from ndsweep import static_torque, static_torque_along_climb

from .helpers import H_HIGH, H_LOW


@pytest.mark.parametrize("h, table", [(H_LOW, 3.53), (H_HIGH, 4.63)])
def test_static_torque_matches_table_ii(cart, h, table):
    p = ndsweep.to_groups(cart, h)
    t = float(static_torque(p.h_r, p.b_r, p.cx_b)) * cart.units.torque
    assert abs(t - table) / table < 0.01


@pytest.mark.parametrize("h", [0.002, H_LOW, H_HIGH, 0.05, 0.07])
def test_nondimensional_formula_equals_dimensional(cart, h):
    m, g, b, r, cx = cart.mass, cart.gravity, cart.wheelbase, cart.wheel_radius, cart.cm_behind
    s = math.sqrt(h * (2 * r - h)) / r
    dimensional = m * g * r * s * (b - cx) / (b + r * s)
    p = ndsweep.to_groups(cart, h)
    assert float(static_torque(p.h_r, p.b_r, p.cx_b)) * cart.units.torque == pytest.approx(
        dimensional, rel=1e-12
    )


def test_printed_eq1_with_half_wheelbase(cart):
    """docs/model.md: eq. (1) as printed (c_x = b/2) gives 3.23 / 4.24 N m."""
    for h, expect in [(H_LOW, 3.23), (H_HIGH, 4.24)]:
        p = ndsweep.to_groups(cart, h)
        t = float(static_torque(p.h_r, p.b_r, 0.5)) * cart.units.torque
        assert t == pytest.approx(expect, abs=0.02)


def test_torque_along_climb_by_virtual_work(cart):
    """T(theta) equals -dU/dtheta / (1 - dalpha/dtheta) by finite differences of the
    rigid geometry, starts at the base-of-step torque, and vanishes near the top."""
    p = ndsweep.to_groups(cart, H_HIGH)
    gd = p.as_dict()
    r = 1 / gd["b_r"]
    e = r * (1 - gd["h_r"])

    def geom(th):
        sa = r * math.sin(th) - e
        a = math.asin(sa)
        yb = r * math.sin(th) - gd["cx_b"] * math.sin(a) + gd["cy_b"] * math.cos(a)
        return yb, a

    th0 = float(ndsweep.start_angle(p.h_r))
    for th in np.linspace(th0, math.pi / 2 + 0.05, 7):
        eps = 1e-6
        (y1, a1), (y2, a2) = geom(th + eps), geom(th - eps)
        fd = -((y1 - y2) / (2 * eps)) / (1 - (a1 - a2) / (2 * eps))
        got = float(static_torque_along_climb(th, p.h_r, p.b_r, p.cx_b, p.cy_b))
        assert got == pytest.approx(fd, rel=1e-6, abs=1e-9)
    t0 = float(static_torque_along_climb(th0, p.h_r, p.b_r, p.cx_b, p.cy_b))
    assert t0 == pytest.approx(float(static_torque(p.h_r, p.b_r, p.cx_b)), rel=1e-12)
    near_top = float(static_torque_along_climb(math.pi / 2 + 0.01, p.h_r, p.b_r, p.cx_b, p.cy_b))
    assert abs(near_top) < 0.1 * t0


def test_rigid_min_friction_closed_form_and_quasi_static_limit(cart):
    """mu_min = |cot theta_0| from statics (docs/model.md). Under a slow ramp on a stiff tire
    the elastic model is quasi-static until it lifts off: the friction factor it needs is
    |cot theta| along the way, and mu_min at the start."""
    h_r = np.array([0.05, 0.2168, 0.5])
    theta0 = np.asarray(ndsweep.start_angle(h_r))
    np.testing.assert_allclose(ndsweep.rigid_min_friction(h_r), np.abs(1 / np.tan(theta0)))
    p = ndsweep.to_groups(cart, H_HIGH).replace(K=2000.0, K_v=2000.0)
    rate = 1e-3  # the static torque in ~50 time units
    horizon = ndsweep.ThresholdSettings().ramp_horizon_for(p, rate)
    df, run = ndsweep.trajectory(p, ndsweep.ramp_input(p.preload_mgb, rate), horizon)
    assert bool(run.climbed)
    before = df[df.contact & (df.t < float(run.t_liftoff))]
    assert len(before) > 100
    # (within 1 %: the ramp's start excites a small oscillation)
    np.testing.assert_allclose(before.mu_c, np.abs(1 / np.tan(before.theta)), rtol=1e-2)
    expected = float(ndsweep.rigid_min_friction(p.h_r))
    assert before.mu_c.iloc[0] == pytest.approx(expected, rel=0.01)


def test_host_code_gets_numpy_and_the_same_floats_as_a_compiled_program():
    # Host code (a study's columns, a horizon, `ndsweep torque`) evaluates these in numpy,
    # compiled code in XLA: a design's static torque must not depend on which did it.
    import jax

    from ndsweep.model.static import rigid_min_friction

    rng = np.random.default_rng(0)
    h_r, b_r, cx_b = (
        rng.uniform(0.01, 0.9, 1000),
        rng.uniform(0.1, 2.0, 1000),
        rng.uniform(0.0, 0.9, 1000),
    )
    host = static_torque(h_r, b_r, cx_b)
    assert type(host) is np.ndarray
    assert np.array_equal(host, np.asarray(jax.jit(static_torque)(h_r, b_r, cx_b)))
    mu = rigid_min_friction(h_r)
    assert type(mu) is np.ndarray
    assert np.array_equal(mu, np.asarray(jax.jit(rigid_min_friction)(h_r)))
    # and the formula op by op in jax.numpy (what host code computed before)
    jh, jb, jc = (jax.numpy.asarray(x) for x in (h_r, b_r, cx_b))
    s, rb = jax.numpy.sqrt(jh * (2.0 - jh)), 1.0 / jb
    assert np.array_equal(host, np.asarray(rb * s * (1.0 - jc) / (1.0 + rb * s)))
    assert np.array_equal(mu, np.asarray(s / (1.0 - jh)))
