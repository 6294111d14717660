"""The friction model (docs/model.md, "Contacts with friction"): against an independent
SI reference written from the model's statement alone (tests/reference_slip.py), its limit
cases (no slip, quasi-static rigid climb, standing start), a closed-form slip, the energy
balance and the friction law at every accepted step."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

import ndsweep
from ndsweep.engine.integrate import initial_state, run_to_end
from ndsweep.engine.jitted import min_climb_torque_jit, ramp_threshold_jit, simulate_jit
from ndsweep.engine.settings import SolverSettings
from ndsweep.engine.status import STATUS_NAMES
from ndsweep.engine.trajectory import trajectory
from ndsweep.model import contact as fm
from ndsweep.model.equilibrium import equilibrium
from ndsweep.model.inputs import step_input
from ndsweep.model.static import rigid_min_friction, static_torque

from . import reference as ref
from . import reference_slip as rs
from .helpers import H_HIGH, H_LOW, PAPER_CART, assert_same_run, one_line_error

JW = 8e-4  # kg m^2, the paper cart's wheel (studies/wheel_inertia.py)
FRICTION = SolverSettings(contact="friction", energy_stop=False)
ROLLING = SolverSettings(energy_stop=False)
HORIZON = ndsweep.DEFAULT_HORIZON


@pytest.fixture(scope="module")
def wheel_cart():
    return ndsweep.load_cart(PAPER_CART).replace(wheel_inertia=JW)


def _groups(cart, h, **groups):
    return ndsweep.to_groups(cart, h).replace(**groups)


def _slip_cart(cart, mu_c, mu_f):
    return rs.SlipCart(
        cart.mass,
        cart.wheelbase,
        cart.wheel_radius,
        cart.cm_behind,
        cart.cm_above,
        cart.pitch_inertia,
        cart.k_radial,
        cart.k_vertical,
        cart.damping,
        cart.wheel_inertia,
        mu_c,
        mu_f,
        cart.gravity,
    )


def _standing_start(cart, h):
    """The rest state under the preload, from the independent no-slip reference."""
    th, c = ref.equilibrium(ref.Cart.of(cart), h)[:2]
    return np.array([th, c, 0.0, 0.0, 0.0])


def _rolling_start(cart, h, v0):
    """The state at which a cart rolling at v0 first touches the corner, derived here in SI:
    the front wheel's centre at its floor rest height (vertical balance of weight and floor
    spring, the platform pivoting on the rear wheel), |CF| = r, moving at v0 horizontally."""
    m, b, r, g = cart.mass, cart.wheelbase, cart.wheel_radius, cart.gravity
    e = r - h

    def balance(yf):  # d(gravity + floor spring)/dy_F at rest
        sa = (yf - e) / b
        ca = math.sqrt(1 - sa * sa)
        return m * g * (1 - cart.cm_behind / b - cart.cm_above / b * sa / ca) - cart.k_vertical * (
            e - yf
        )

    yf = brentq(balance, e - 0.01, e)
    xf = -math.sqrt(r * r - yf * yf)
    return np.array([math.atan2(yf, xf), 0.0, -yf * v0 / r**2, -xf * v0 / r, -v0 / (yf + h)])


CASES = {
    # both contacts slip in turn, the floor pushes the wheel into the corner at first
    "mu 0.8 both, 16 mm, 4.5 N m": dict(h=H_HIGH, mu_c=0.8, mu_f=0.8, torque=4.5, v0=0.0),
    # the corner slips, the wheel spins up and gives its energy back to the climb
    "mu_c 0.8, 8.42 mm, 2.3 N m": dict(h=H_LOW, mu_c=0.8, mu_f=0.0, torque=2.3, v0=0.0),
    # rolling in at 0.2 m/s: slip at the touch, a separation and a second touch
    "approach 0.2 m/s, mu 0.8": dict(h=H_HIGH, mu_c=0.8, mu_f=0.8, torque=4.5, v0=0.2),
    # no slip at the corner, the floor takes traction and slips
    "mu_c inf, mu_f 0.6": dict(h=H_HIGH, mu_c=math.inf, mu_f=0.6, torque=4.2, v0=0.0),
}


def _case_run(cart, c, settings):
    """ndsweep's run of one case of CASES."""
    u = cart.units
    p = _groups(
        cart, c["h"], mu_corner=c["mu_c"], mu_floor=c["mu_f"], v0_gb=u.to_nd(c["v0"], "velocity")
    )
    return simulate_jit(p, step_input(u.to_nd(c["torque"], "torque")), HORIZON, settings)


@pytest.fixture(scope="module")
def runs(wheel_cart):
    """ndsweep's run of each case."""
    return {name: _case_run(wheel_cart, c, FRICTION) for name, c in CASES.items()}


@pytest.mark.parametrize("name", list(CASES))
def test_against_independent_reference(name, wheel_cart, runs):
    """The time to the top agrees with the independent SI reference (its own derivation,
    mode choice and events, scipy DOP853 at rtol 1e-10) to 1e-5."""
    c = CASES[name]
    cart = wheel_cart
    if c["v0"] > 0:
        y0 = _rolling_start(cart, c["h"], c["v0"])
    else:
        y0 = _standing_start(cart, c["h"])
    P = _slip_cart(cart, c["mu_c"], c["mu_f"])
    out = rs.simulate(P, c["h"], lambda t: c["torque"], y0, 1.0, rtol=1e-10, atol=1e-12)
    r = runs[name]
    assert out["t_top"] is not None and bool(r.climbed)
    t_top = float(r.t_top) * cart.units.time
    assert t_top == pytest.approx(out["t_top"], rel=1e-5)


def test_cases_exercise_every_switch(runs):
    """The cases above cover stick/slip switches at both contacts and a separation (so
    that the reference comparison and the energy balance cover them too)."""
    assert all(int(r.n_slip_switches) > 0 for r in runs.values())
    assert any(int(r.n_separations) > 0 for r in runs.values())
    assert any(float(r.slip_time_floor) > 0 for r in runs.values())
    assert any(float(r.slip_time_corner) > 0 for r in runs.values())


def test_energy_balance_closes(runs):
    """E(t) - E(0) = drive + damper + slip work - separation and impact losses, to 1e-6
    m g b, and slip only dissipates; no contact event was ever out of play."""
    for name, r in runs.items():
        assert abs(float(r.energy_residual)) < 1e-6, name
        assert float(r.slip_work) >= 0, name
        assert int(r.n_masked_events) == 0, name


def test_chunking_does_not_change_a_run(wheel_cart, runs):
    """A run is a loop of diffrax solves of at most `chunk_steps` steps each: cutting it
    into chunks of 2 steps instead of 16 gives every output bit for bit, in both contact
    models. (Chunks that short end on rejected steps and right after restarts, where a
    chunk used to go on with the last accepted step instead of its controller's proposal,
    or from the state past the event when no step of it was accepted; then a friction run
    could get stuck for good.)"""
    short = dataclasses.replace(FRICTION, chunk_steps=2)
    for name, c in CASES.items():
        assert_same_run(_case_run(wheel_cart, c, short), runs[name], name)
    u = wheel_cart.units
    p = ndsweep.to_groups(wheel_cart, H_HIGH)
    for torque in (3.0, 4.5):  # the rolling model: one that fails, one that climbs
        ti = step_input(u.to_nd(torque, "torque"))
        a = simulate_jit(p, ti, HORIZON, ROLLING)
        b = simulate_jit(p, ti, HORIZON, dataclasses.replace(ROLLING, chunk_steps=2))
        assert_same_run(a, b, torque)


def test_event_search_ends_on_a_steep_event_function():
    """optimistix's bisection asks for |f| < atol at the root as well as a short bracket;
    for f = -1e4 (t - a) - 1e4 ulp(a)/2 with a = 4.3, whose root lies half-way between two
    floats, |f| is 4.4e-12 at both, so it runs to its step limit. The event search ends
    once the bracket holds no float inside, at one of those two floats (closed form)."""
    import optimistix as optx

    from ndsweep.engine.integrate import _EventBisection

    a = 4.3
    half = 0.5 * 1e4 * np.spacing(a)  # the root, a - spacing/2, lies between two floats

    def fn(t, _):
        return -(1e4 * (t - a) + half)  # falls through 0, as the events do (flip=True)

    opts = dict(lower=4.2, upper=4.4)
    plain = optx.root_find(fn, optx.Bisection(rtol=1e-13, atol=1e-13, flip=True), 4.4,
                           options=opts, throw=False)  # fmt: skip
    assert plain.result != optx.RESULTS.successful
    ours = optx.root_find(fn, _EventBisection(rtol=1e-13, atol=1e-13, flip=True), 4.4,
                          options=opts, throw=False)  # fmt: skip
    assert ours.result == optx.RESULTS.successful
    assert float(ours.value) in (a - np.spacing(a), a)  # the two floats around the root


def test_stiff_tire_run_with_many_contact_events_climbs_as_the_reference(wheel_cart):
    """A stiff tire (K = 2000) on a 29.5 mm step at mu = 0.8 under 6.2 N m: the wheel
    leaves and touches the corner 49 times before it climbs. Its corner-force events are
    steep; before the event search's fix this run ended at 0.94 s as solver_failure (not
    climbed), where the independent reference climbs at 1.009 s."""
    cart = wheel_cart
    cart = cart.replace(k_radial=2000.0 * cart.mass * cart.gravity / cart.wheelbase)
    h, mu, torque = 0.02952, 0.8, 6.2
    p = _groups(cart, h, mu_corner=mu, mu_floor=mu)
    assert float(p.K) == pytest.approx(2000.0)
    u = cart.units
    r = simulate_jit(p, step_input(u.to_nd(torque, "torque")), HORIZON, FRICTION)
    out = rs.simulate(_slip_cart(cart, mu, mu), h, lambda t: torque, _standing_start(cart, h),
                      3.0, rtol=1e-10, atol=1e-12)  # fmt: skip
    assert STATUS_NAMES[int(r.status)] == "ok" and bool(r.climbed)
    assert out["t_top"] is not None
    # 49 contact events amplify the default tolerances' error (1e-7): 5e-4 here
    assert float(r.t_top) * u.time == pytest.approx(out["t_top"], rel=2e-3)


def test_energy_balance_when_the_corner_touches_again_compressed(wheel_cart):
    """A tire that leaves the corner still compressed (its spring-damper force falling to
    0 with c > 0) and touches it again at c > 0 gets its spring energy back: the balance
    closes to round-off."""
    p = _groups(wheel_cart, H_HIGH, mu_corner=0.8, mu_floor=0.8)
    q0, _ = equilibrium(p, p.preload_mgb)
    c = 3e-5 / wheel_cart.wheelbase
    cd = -1.0001 * float(p.K) * c / float(p.D)  # just past separation: F_N < 0
    y = np.zeros(fm.FRICTION_STATE)
    y[0], y[1], y[3] = float(q0[0]), c, cd
    # a torque that presses it back at once (without the spring energy booked at the touch,
    # the residual is 1.4e-9 here)
    run = _run_from(p, y, False, 0.2, torque=0.04)
    assert abs(float(run.energy_residual)) < 1e-10
    assert int(run.n_masked_events) == 0


def test_friction_law_at_every_step(wheel_cart):
    """|F_T| <= mu_c F_N and |F_x| <= mu_f N at every accepted step (1e-9 relative), F_N >= 0,
    and a sticking contact does not slide."""
    c = CASES["approach 0.2 m/s, mu 0.8"]
    u = wheel_cart.units
    p = _groups(wheel_cart, c["h"], mu_corner=0.8, mu_floor=0.8, v0_gb=u.to_nd(0.2, "velocity"))
    df, run = trajectory(p, step_input(u.to_nd(4.5, "torque")), HORIZON, FRICTION)
    assert bool(run.climbed) and int(run.n_separations) > 0
    assert (df.F_N >= 0).all()
    assert (df.F_T.abs() <= 0.8 * df.F_N * (1 + 1e-9) + 1e-15).all()
    n = np.maximum(df.Fy_floor, 0.0)
    assert (df.F_x.abs() <= 0.8 * n * (1 + 1e-9) + 1e-15).all()
    off = df.corner_mode == fm.CORNER_OFF
    assert off.any() and (df.F_N[off] == 0).all() and (df.F_T[off] == 0).all()
    stuck = df.corner_mode == fm.CORNER_STICK
    assert stuck.any() and (df.v_corner[stuck].abs() < 1e-9).all()
    floor_stuck = df.contact & (df.floor_mode == fm.FLOOR_STICK)
    assert floor_stuck.any() and (df.v_floor[floor_stuck].abs() < 1e-7).all()


def test_no_slip_limit_is_the_rolling_model(wheel_cart):
    """mu_corner = inf, a frictionless floor and a standing start: the friction model is
    the rolling model (with J_w): equal top times to 1e-6 and the same thresholds."""
    u = wheel_cart.units
    for h in (H_LOW, H_HIGH):
        p = ndsweep.to_groups(wheel_cart, h)
        for torque in (3.0, 4.0, 5.0):
            ti = step_input(u.to_nd(torque, "torque"))
            a = simulate_jit(p, ti, HORIZON, ROLLING)
            b = simulate_jit(p, ti, HORIZON, FRICTION)
            assert bool(a.climbed) == bool(b.climbed)
            if bool(a.climbed):
                assert float(b.t_top) == pytest.approx(float(a.t_top), rel=1e-6)
            assert int(b.n_slip_switches) == 0 and float(b.slip_time_corner) == 0
        ta = min_climb_torque_jit(p, ROLLING)
        tb = min_climb_torque_jit(p, FRICTION)
        tol = 1e-4 * float(static_torque(p.h_r, p.b_r, p.cx_b))
        assert abs(float(ta.torque) - float(tb.torque)) <= tol


def test_quasi_static_rigid_limit(wheel_cart):
    """A very stiff tire on a slow ramp: with mu_c just above the rigid wheel's least
    friction |cot theta_0| it climbs at the no-slip threshold; just below, it slips and
    cannot climb."""
    stiff = wheel_cart.replace(
        k_radial=20 * wheel_cart.k_radial, k_vertical=20 * wheel_cart.k_vertical
    )
    p = ndsweep.to_groups(stiff, H_HIGH)
    mu0 = float(rigid_min_friction(p.h_r))
    rate = 0.01 * float(static_torque(p.h_r, p.b_r, p.cx_b))
    no_slip = ramp_threshold_jit(p, rate, FRICTION)
    above = ramp_threshold_jit(p.replace(mu_corner=1.03 * mu0), rate, FRICTION)
    below = ramp_threshold_jit(p.replace(mu_corner=0.97 * mu0), rate, FRICTION)
    assert bool(no_slip.run.climbed) and bool(above.run.climbed)
    assert float(above.torque) == pytest.approx(float(no_slip.torque), rel=1e-3)
    assert float(above.run.slip_time_corner) > 0  # it did slip, and still climbed
    assert not bool(below.run.climbed)
    assert STATUS_NAMES[int(below.status)] == "slips"


@jax.jit
def _run_from(p, y, corner_on, horizon, torque):
    """Run the friction model from a given state, in floor contact, the modes chosen by the
    engine (the engine's own loop). One program for every call: the groups, the state, the
    horizon and the torque are its arguments, not constants baked into a program each
    (the torque is passed by keyword in every call: a default would be such a constant)."""
    from ndsweep.engine.integrate import _settle

    ti = step_input(torque)
    s = initial_state(p, ti, FRICTION)
    on = jnp.array(True)
    y, corner, floor_mode, mask, lost = _settle(
        jnp.asarray(y), p, torque, on, corner_on, jnp.array(False), FRICTION.contact_hysteresis
    )
    s = dataclasses.replace(
        s,
        y=y,
        corner=corner,
        floor_mode=floor_mode,
        event_mask=mask,
        lost=lost,
        energy0=fm.contact_energy(y, p, True, corner != fm.CORNER_OFF) + lost,
        done=jnp.array(False),
        restart=jnp.array(True),
    )
    return run_to_end(s, p, ti, horizon, FRICTION)


def _spun_wheel(cart, w0):
    """(groups, state): the cart at rest on the floor away from the corner, its wheel spun
    backwards at w0 [rad/s]."""
    p = ndsweep.to_groups(cart, H_HIGH)
    yf = float(fm.floor_rest(p))
    xf = -1.2 * float(p.r)  # the tire is clear of the corner
    y = np.zeros(fm.FRICTION_STATE)
    y[0], y[1] = math.atan2(yf, xf), float(p.r) - math.hypot(xf, yf)
    y[4] = cart.units.to_nd(w0, "angular_rate")
    return p, y


def test_wheel_spun_on_the_floor_closed_form(wheel_cart):
    """A wheel spun backwards on the floor, away from the corner, with no torque: the floor's
    friction mu N decelerates the spin, J_w omega' = -mu N d, until the wheel rolls, after
    t* = omega_0 d / (mu N (d^2/J_w + 1/m)) (the cart is pushed back too). A light wheel
    (J_w = 8e-6 kg m^2) stops slipping before the load on the floor changes: the closed form
    holds to 1e-3. With the paper's wheel the load shifts during the slip; there the engine
    matches the independent reference."""
    light = wheel_cart.replace(floor_friction=0.5, wheel_inertia=8e-6)
    u = light.units
    p, y = _spun_wheel(light, 20.0)
    run = _run_from(p, y, False, 1.0, torque=0.0)
    t_slip = float(run.slip_time_floor) * u.time
    d = (float(fm.floor_rest(p)) + float(p.h)) * light.wheelbase
    n_floor = light.k_vertical * (float(p.e) - float(fm.floor_rest(p))) * light.wheelbase
    t_star = 20.0 * d / (0.5 * n_floor * (d * d / light.wheel_inertia + 1 / light.mass))
    assert t_slip == pytest.approx(t_star, rel=1e-3)
    assert int(run.n_slip_switches) == 1  # slip -> stick once, then it rolls

    cart = wheel_cart.replace(floor_friction=0.5)
    p, y = _spun_wheel(cart, 20.0)
    run = _run_from(p, y, False, 1.0, torque=0.0)
    P = _slip_cart(cart, math.inf, 0.5)
    y_si = np.array([y[0], y[1] * cart.wheelbase, 0.0, 0.0, 20.0])
    out = rs.simulate(P, H_HIGH, lambda t: 0.0, y_si, 0.02, rtol=1e-11, atol=1e-13)
    t_ref = out["modes"][1][0]  # the first change of modes: the floor sticks
    assert float(run.slip_time_floor) * cart.units.time == pytest.approx(t_ref, rel=1e-5)


def test_approach_speed_lowers_the_torque(wheel_cart):
    """The minimum step torque does not grow with the approach speed at small v0 (as the
    paper says), and a rolling start at v0 -> 0 with no preload is the standing start
    with no preload (both touch the corner at rest with no force)."""
    u = wheel_cart.units
    base = _groups(wheel_cart, H_HIGH, mu_corner=1.2, mu_floor=1.2)
    speeds = (1e-6, 0.02, 0.05, 0.1)
    torques = [
        float(min_climb_torque_jit(base.replace(v0_gb=u.to_nd(v, "velocity")), FRICTION).torque)
        for v in speeds
    ]
    assert all(np.isfinite(torques))
    assert all(b <= a for a, b in zip(torques, torques[1:], strict=False)), torques
    assert torques[-1] < torques[0] - 0.05 / u.torque  # and it does lower it
    no_pre = base.replace(preload_mgb=0.0)
    standing = min_climb_torque_jit(no_pre, FRICTION)
    creeping = min_climb_torque_jit(no_pre.replace(v0_gb=u.to_nd(1e-6, "velocity")), FRICTION)
    tol = 2e-4 * float(static_torque(base.h_r, base.b_r, base.cx_b))
    assert abs(float(standing.torque) - float(creeping.torque)) <= tol


def test_slips_status_in_a_search(wheel_cart):
    """At 16 mm with mu = 0.5 no torque in the bracket climbs and the tire slipped: status
    `slips`, not `no_climb_in_bracket`; the no-slip search of the same design finds one."""
    p = _groups(wheel_cart, H_HIGH, mu_corner=0.5, mu_floor=0.5)
    th = min_climb_torque_jit(p, FRICTION)
    assert STATUS_NAMES[int(th.status)] == "slips" and math.isnan(float(th.torque))
    assert (
        STATUS_NAMES[int(min_climb_torque_jit(ndsweep.to_groups(wheel_cart, H_HIGH)).status)]
        == "ok"
    )


@pytest.mark.parametrize(
    "extra, named",
    [
        (("--mu", "0"), "--mu"),
        (("--mu-corner", "-0.5"), "--mu-corner"),
        (("--mu-floor", "-0.5"), "--mu-floor"),
        (("--approach-speed", "-1"), "--approach-speed"),
        (("--set", "wheel_inertia=-1"), "wheel_inertia"),
        (("--set", "corner_friction=0"), "corner_friction"),
        (("--set", "floor_friction=inf"), "floor_friction"),
        (("--mu", "0.8"), "wheel_inertia"),  # the paper cart's wheel is massless
    ],
)
def test_bad_friction_input_is_one_line(capsys, extra, named):
    from ndsweep.cli import main

    code = main(["torque", "--cart", str(PAPER_CART), "--step-height", "0.016", *extra])
    err = capsys.readouterr().err
    assert code == 2 and one_line_error(err) and named in err, err


def _lagrange_accelerations(y, p, torque, floor_on, corner_on, F_T, F_x):
    """(theta'', c'', omega') from Lagrange's equations by automatic differentiation, for
    given tangential contact forces: L = KE - U on q = (theta, c, phi), the friction forces'
    generalized forces from the velocities of the tread points they act on (autodiff of
    v = F_dot + omega x (P - F)), the dampers and the motor by virtual work. Nothing here
    comes from ndsweep.model.contact."""
    from ndsweep.model.energy import radial_spring_energy
    from ndsweep.model.geometry import centre_of_mass, platform_angle, wheel_centre

    def kinetic(q, qd):
        vb = jax.jvp(lambda qq: centre_of_mass(qq[:2], p), (q,), (qd,))[1]
        ad = jax.jvp(lambda qq: platform_angle(qq[:2], p), (q,), (qd,))[1]
        return 0.5 * vb @ vb + 0.5 * p.I_mb2 * ad**2 + 0.5 * p.Jw_mb2 * qd[2] ** 2

    def potential(q):
        delta = p.e - wheel_centre(q[:2], p)[1]
        return (
            centre_of_mass(q[:2], p)[1]
            + jnp.where(corner_on, radial_spring_energy(q[1], p), 0.0)
            + jnp.where(floor_on, 0.5 * p.K_v * delta**2, 0.0)
        )

    def tread_velocity(q, qd, point):  # material velocity of the tire at `point`
        f = wheel_centre(q[:2], p)
        fd = jax.jvp(lambda qq: wheel_centre(qq[:2], p), (q,), (qd,))[1]
        rel = point(f) - f
        return fd + qd[2] * jnp.stack([-rel[1], rel[0]])

    def corner_point(f):
        return jnp.zeros(2)

    def floor_point(f):
        return jnp.stack([f[0], -p.h])

    q = jnp.stack([y[0], y[1], 0.0])
    qd = jnp.stack([y[2], y[3], y[4]])
    tangent = jnp.stack([-jnp.sin(q[0]), jnp.cos(q[0])])
    # generalized force of a force `force` on a tread point: (d v_point / d qdot)^T force
    jc = jax.jacfwd(lambda v: tread_velocity(q, v, corner_point))(qd)
    jf = jax.jacfwd(lambda v: tread_velocity(q, v, floor_point))(qd)
    q_fric = jc.T @ (-F_T * tangent) + jf.T @ jnp.stack([F_x, 0.0])
    ja = jax.grad(lambda qq: platform_angle(qq[:2], p))(q)
    q_motor = torque * (ja - jnp.array([0.0, 0.0, 1.0]))
    # dampers: radial on c; floor on delta = e - y_F (delta_dot = -y_F_dot)
    yf_dot = jax.jvp(lambda qq: wheel_centre(qq[:2], p)[1], (q,), (qd,))[1]
    grad_yf = jax.grad(lambda qq: wheel_centre(qq[:2], p)[1])(q)
    q_damp = jnp.where(corner_on, -p.D * qd[1], 0.0) * jnp.array([0.0, 1.0, 0.0])
    q_damp = q_damp + jnp.where(floor_on, -p.D * yf_dot, 0.0) * grad_yf
    # d/dt dL/dqdot - dL/dq = Q:  M qdd = Q + dL/dq - (d2L/dqdot dq) qdot
    mass = jax.hessian(kinetic, argnums=1)(q, qd)
    mixed = jax.jacfwd(jax.grad(kinetic, argnums=1), argnums=0)(q, qd)
    dl_dq = jax.grad(kinetic, argnums=0)(q, qd) - jax.grad(potential)(q)
    rhs = q_fric + q_motor + q_damp + dl_dq - mixed @ qd
    return jnp.linalg.solve(mass, rhs)


# one compiled program each, shared by every mode below (eager, each case's hundreds of
# small operations compile one by one)
_dynamics_jit = jax.jit(fm.contact_dynamics)
_lagrange_jit = jax.jit(_lagrange_accelerations)


def _tread_acceleration(y, p, acc):
    """The rate of the floor tread point's x velocity, d/dt (F_dot + omega x (P - F))_x,
    by autodiff along (q_dot, q_ddot), with P the contact point below F."""
    from ndsweep.model.geometry import wheel_centre

    def velocity(q, qd):
        f = wheel_centre(q[:2], p)
        fd = jax.jvp(lambda qq: wheel_centre(qq[:2], p), (q,), (qd,))[1]
        return fd[0] + qd[2] * (f[1] + p.h)

    q = jnp.stack([y[0], y[1], 0.0])
    qd = jnp.stack([y[2], y[3], y[4]])
    return jax.jvp(velocity, (q, qd), (qd, jnp.asarray(acc)))[1]


@pytest.mark.parametrize(
    "corner, floor, on",
    [
        (fm.CORNER_SLIP_POS, fm.FLOOR_SLIP_NEG, True),
        (fm.CORNER_SLIP_NEG, fm.FLOOR_STICK, True),
        (fm.CORNER_STICK, fm.FLOOR_SLIP_POS, True),
        (fm.CORNER_STICK, fm.FLOOR_STICK, True),
        (fm.CORNER_OFF, fm.FLOOR_SLIP_POS, True),
        (fm.CORNER_OFF, fm.FLOOR_STICK, True),
        (fm.CORNER_SLIP_POS, fm.FLOOR_SLIP_POS, False),
    ],
)
def test_closed_form_equals_autodiff_lagrangian(wheel_cart, corner, floor, on):
    """In every mode, the closed-form accelerations equal Lagrange's equations by autodiff
    with the same contact forces, to 1e-10; where a contact sticks, its constraint force
    keeps its slip speed constant (the slip acceleration is 0)."""
    p = _groups(wheel_cart, H_HIGH, mu_corner=0.7, mu_floor=0.6)
    q0, _ = equilibrium(p, p.preload_mgb)
    c = q0[1] if corner != fm.CORNER_OFF else -0.002
    thd, cd = -0.3, 0.01
    om = thd if corner == fm.CORNER_STICK else -2.0
    y = jnp.concatenate([jnp.stack([q0[0], c, thd, cd, om]), jnp.zeros(6)])
    floor_on = jnp.array(on)
    torque = 0.05
    dyn = _dynamics_jit(y, p, torque, floor_on, jnp.array(corner), jnp.array(floor))
    lagrange = _lagrange_jit(y, p, dyn.drive, floor_on, corner != fm.CORNER_OFF, dyn.F_T, dyn.F_x)
    np.testing.assert_allclose(np.asarray(dyn.acc), np.asarray(lagrange), rtol=1e-10, atol=1e-10)
    if corner == fm.CORNER_STICK:
        assert abs(float(dyn.acc[0] - dyn.acc[2])) < 1e-12  # omega' = theta''
    if floor == fm.FLOOR_STICK and on:  # d/dt of the floor tread's velocity, by autodiff
        assert abs(float(_tread_acceleration(y, p, dyn.acc))) < 1e-10
    if corner in (fm.CORNER_SLIP_POS, fm.CORNER_SLIP_NEG):
        sign = 1.0 if corner == fm.CORNER_SLIP_POS else -1.0
        assert float(dyn.F_T) == pytest.approx(sign * 0.7 * float(dyn.F_N), rel=1e-12)


@pytest.mark.parametrize(
    "axis",
    ["mu = [0.0]", "mu_corner = [-1.0]", "mu_floor = [-0.1]", "approach_speed = [-0.2]",
     "wheel_inertia = [-1e-4]", "v0_gb = [-0.01]"],
)  # fmt: skip
def test_bad_friction_axes_are_one_line(tmp_path, capsys, axis):
    from ndsweep.cli import main

    study = tmp_path / "s.toml"
    study.write_text(
        f'kind = "min_torque"\n[base]\ncart = "{PAPER_CART}"\nstep_height = 0.016\n[grid]\n{axis}\n'
    )
    assert main(["run", str(study), "--out", str(tmp_path / "o.parquet")]) == 2
    err = capsys.readouterr().err
    assert one_line_error(err), err
    name = axis.split()[0]  # named as written, SI axes and mu too
    assert str(study) in err and f"'{name}'" in err, err


def test_no_slip_limit_with_drive_friction(wheel_cart):
    """The drive's Coulomb friction through the friction model (kept on by `for_groups`
    where a design has it) equals the rolling model's, at mu = inf."""
    p = ndsweep.to_groups(wheel_cart.replace(friction_torque=0.3), H_HIGH)
    assert ROLLING.for_groups(p.replace(mu_corner=5.0)).drive_friction
    assert not ROLLING.for_groups(p.replace(friction_mgb=0.0, mu_corner=5.0)).drive_friction
    settings = dataclasses.replace(FRICTION, drive_friction=True)
    u = wheel_cart.units
    for torque in (4.6, 5.2):
        ti = step_input(u.to_nd(torque, "torque"))
        a = simulate_jit(p, ti, HORIZON, ROLLING)
        b = simulate_jit(p, ti, HORIZON, settings)
        assert bool(a.climbed) and bool(b.climbed)
        assert float(b.t_top) == pytest.approx(float(a.t_top), rel=1e-6)
