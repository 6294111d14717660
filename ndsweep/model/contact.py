"""Friction-limited, unilateral contacts (docs/model.md, "Contacts with friction").

The friction model adds the wheel's spin to the state and lets both contacts slip:

    y = (theta, c, theta_dot, c_dot, omega, W_drive, W_damp, W_slip_corner, W_slip_floor,
         S_corner, S_floor)

omega is the wheel's absolute spin rate (counter-clockwise positive; rolling forward is
omega < 0, and rolling on the corner without slip is omega = theta_dot). The W are the work
integrals of the drive, the dampers and the two friction forces, the S the slip distances.
The generalized coordinates are (theta, c, phi) with phi_dot = omega; the mass matrix is the
rolling model's M_q (without J_w) and J_w on phi.

Each contact is in a mode: the corner sticks (omega = theta_dot, its tangential force a
constraint force), slips (F_T = +-mu_corner F_N) or is off (no force at all); the floor,
while in contact, sticks (x_F_dot + omega d = 0) or slips (F_x = -+mu_floor N). While the
corner sticks, omega is eliminated and the equations are the rolling model's with J_w added
to the (theta, theta) entry; at most one constraint force (the floor's, when it sticks) is
solved for, by a scalar Schur complement.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from ..types import Scalar, State
from .groups import Groups
from .physics import Kinematics, drive_with_friction, kinematics, radial_spring

#: Corner modes.
CORNER_STICK, CORNER_SLIP_POS, CORNER_SLIP_NEG, CORNER_OFF = 0, 1, 2, 3
#: Floor friction modes (while the floor contact is on).
FLOOR_STICK, FLOOR_SLIP_POS, FLOOR_SLIP_NEG = 0, 1, 2
#: Length of the friction model's state.
FRICTION_STATE = 11
#: A slip speed below this (over sqrt(g b)) counts as zero when a mode is chosen.
V_TOL = 1e-9


class ContactDynamics(NamedTuple):
    """The accelerations and contact forces of one state in given modes (over m g)."""

    acc: jax.Array  # (theta_ddot, c_ddot, omega_dot)
    F_N: jax.Array  # corner normal force, as applied (>= 0; 0 when off)
    F_N_kv: jax.Array  # the spring-damper's value f_c(c) + D c_dot (it may be < 0)
    F_T: jax.Array  # corner tangential force (> 0 drives the climb)
    n: jax.Array  # floor normal force, as applied (0 when off)
    F_x: jax.Array  # floor tangential force on the tire, along +x
    v_c: jax.Array  # corner slip speed rho (theta_dot - omega)
    v_f: jax.Array  # floor slip speed x_F_dot + omega d
    drive: jax.Array  # torque on the wheel (applied plus the drive's friction)
    power: jax.Array  # (drive, dampers, corner friction, floor friction) power


def _sign(mode: jax.Array) -> jax.Array:
    """+1 for a SLIP_POS mode, -1 for SLIP_NEG (equal codes at both contacts)."""
    return jnp.where(mode == CORNER_SLIP_NEG, -1.0, 1.0)


def _mass_q(k: Kinematics, p: Groups) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(m00, m01, m11): the mass matrix M_q = J_B^T J_B + I J_a J_a^T on (theta, c),
    without the wheel's spin."""
    return (
        k.jb00 * k.jb00 + k.jb10 * k.jb10 + p.I_mb2 * k.ja0 * k.ja0,
        k.jb00 * k.jb01 + k.jb10 * k.jb11 + p.I_mb2 * k.ja0 * k.ja1,
        k.jb01 * k.jb01 + k.jb11 * k.jb11 + p.I_mb2 * k.ja1 * k.ja1,
    )


def slip_speeds(y: State, p: Groups, k: Kinematics) -> tuple[jax.Array, jax.Array]:
    """(v_c, v_f): the tread's slip speed on the corner, (r - c)(theta_dot - omega), and on
    the floor, x_F_dot + omega d (d = y_F + h, the wheel centre's height over the floor)."""
    v_c = k.rho * (y[2] - y[4])
    v_f = k.jf00 * y[2] + k.jf01 * y[3] + y[4] * (k.rho * k.s + p.h)
    return v_c, v_f


def _inv2(m00, m01, m11):
    det = m00 * m11 - m01 * m01

    def minv(v):
        return ((m11 * v[0] - m01 * v[1]) / det, (m00 * v[1] - m01 * v[0]) / det)

    return minv


def contact_dynamics(
    y: State,
    p: Groups,
    torque: Scalar,
    floor_on: jax.Array,
    corner_mode: jax.Array,
    floor_mode: jax.Array,
    drive_friction: bool = True,
) -> ContactDynamics:
    """Accelerations and forces of the friction model in the given modes (closed form;
    docs/model.md, "Contacts with friction"). `torque` is the applied torque.
    `drive_friction` (static) False leaves out the drive's Coulomb friction, for designs
    that have none (it spares the hold torque's cost)."""
    k: Kinematics = kinematics(y, p)
    c, thd, cd, om = y[1], y[2], y[3], y[4]
    rho, s = k.rho, k.s
    corner_on = corner_mode != CORNER_OFF
    stick_c = corner_mode == CORNER_STICK
    # Normal forces: the corner's clamped spring-damper, the floor's as in the rolling model.
    fn_kv = radial_spring(c, p) + p.D * cd
    fn = jnp.where(corner_on, jnp.maximum(fn_kv, 0.0), 0.0)
    delta = p.e - rho * s
    n = p.K_v * delta - p.D * k.yf_dot
    n = jnp.where(p.clamp_floor > 0.5, jnp.maximum(n, 0.0), n)
    n = jnp.where(floor_on, n, 0.0)
    d = rho * s + p.h  # the wheel centre's height over the floor: the floor's lever arm
    has_floor_friction = floor_on & (p.mu_floor > 0)
    stick_f = has_floor_friction & (floor_mode == FLOOR_STICK)
    fx_slip = jnp.where(
        has_floor_friction, -_sign(floor_mode) * p.mu_floor * jnp.maximum(n, 0.0), 0.0
    )
    # Generalized forces on (theta, c) other than the drive and the tangential forces.
    q0 = -k.jb10 + n * k.jf10
    q1 = -k.jb11 - fn + n * k.jf11
    f0 = q0 - (k.jb00 * k.bb0 + k.jb10 * k.bb1) - p.I_mb2 * k.ja0 * k.ba
    f1 = q1 - (k.jb01 * k.bb0 + k.jb11 * k.bb1) - p.I_mb2 * k.ja1 * k.ba
    m00, m01, m11 = _mass_q(k, p)
    jw = p.Jw_mb2

    # A: the corner sticks, omega = theta_dot is eliminated (the rolling model + J_w).
    minv_a = _inv2(m00 + jw, m01, m11)
    wa = (k.jf00 + d, k.jf01)  # d v_f / d(theta_dot, c_dot) with omega = theta_dot
    drive_a = torque if not drive_friction else drive_with_friction(
        torque, p, k.ad - thd, (k.ja0 - 1.0, k.ja1), minv_a,
        (f0 + fx_slip * wa[0], f1 + fx_slip * wa[1]), k.ba,
    )  # fmt: skip
    fa = (f0 + drive_a * (k.ja0 - 1.0), f1 + drive_a * k.ja1)
    ma_f, ma_w = minv_a(fa), minv_a(wa)
    lam_a = -(wa[0] * ma_f[0] + wa[1] * ma_f[1] + k.bf0 + thd * k.yf_dot) / (
        wa[0] * ma_w[0] + wa[1] * ma_w[1]
    )
    fx_a = jnp.where(stick_f, lam_a, fx_slip)
    acc_a = minv_a((fa[0] + fx_a * wa[0], fa[1] + fx_a * wa[1]))
    ft_a = (jw * acc_a[0] + drive_a - fx_a * d) / rho

    # B: the corner slips or is off; omega is free (3 degrees of freedom).
    ft_b = jnp.where(corner_on, _sign(corner_mode) * p.mu_corner * fn, 0.0)
    ft_b = jnp.where(stick_c, 0.0, ft_b)  # (unused where the corner sticks; keeps it finite)
    minv_q = _inv2(m00, m01, m11)
    jw_safe = jnp.where(jw > 0, jw, 1.0)

    def minv_b(v):
        vq = minv_q(v[:2])
        return (vq[0], vq[1], v[2] / jw_safe)

    wb = (k.jf00, k.jf01, d)
    fb0 = (f0 - rho * ft_b, f1, rho * ft_b)
    drive_b = torque if not drive_friction else drive_with_friction(
        torque, p, k.ad - om, (k.ja0, k.ja1, -1.0), minv_b,
        (fb0[0] + fx_slip * wb[0], fb0[1] + fx_slip * wb[1], fb0[2] + fx_slip * wb[2]), k.ba,
    )  # fmt: skip
    fb = (fb0[0] + drive_b * k.ja0, fb0[1] + drive_b * k.ja1, fb0[2] - drive_b)
    mb_f, mb_w = minv_b(fb), minv_b(wb)
    lam_b = -(sum(a * b for a, b in zip(wb, mb_f, strict=True)) + k.bf0 + om * k.yf_dot) / sum(
        a * b for a, b in zip(wb, mb_w, strict=True)
    )
    fx_b = jnp.where(stick_f, lam_b, fx_slip)
    acc_b = minv_b((fb[0] + fx_b * wb[0], fb[1] + fx_b * wb[1], fb[2] + fx_b * wb[2]))

    acc = jnp.where(
        stick_c,
        jnp.stack([acc_a[0], acc_a[1], acc_a[0]]),
        jnp.stack([acc_b[0], acc_b[1], acc_b[2]]),
    )
    ft = jnp.where(stick_c, ft_a, ft_b)
    fx = jnp.where(stick_c, fx_a, fx_b)
    drive = jnp.where(stick_c, drive_a, drive_b)
    v_c, v_f = slip_speeds(y, p, k)
    # Powers: drive on the relative rotation; the dampers' share of the normal forces (the
    # springs are in the potential); the friction forces on the slip speeds (<= 0).
    p_drive = drive * (k.ad - om)
    p_damp = (
        -(fn - jnp.where(corner_on, radial_spring(c, p), 0.0)) * cd
        + (n - jnp.where(floor_on, p.K_v * delta, 0.0)) * k.yf_dot
    )
    p_corner = jnp.where(stick_c, 0.0, -ft * v_c)
    p_floor = jnp.where(stick_f, 0.0, fx * v_f)
    return ContactDynamics(
        acc=acc,
        F_N=fn,
        F_N_kv=fn_kv,
        F_T=ft,
        n=n,
        F_x=fx,
        v_c=v_c,
        v_f=v_f,
        drive=drive,
        power=jnp.stack([p_drive, p_damp, p_corner, p_floor]),
    )


def friction_rates(
    y: State,
    p: Groups,
    torque: Scalar,
    floor_on: jax.Array,
    corner_mode: jax.Array,
    floor_mode: jax.Array,
    drive_friction: bool = True,
) -> tuple[State, ContactDynamics]:
    """dy/dt of the friction model's state, and the dynamics it came from."""
    dyn = contact_dynamics(y, p, torque, floor_on, corner_mode, floor_mode, drive_friction)
    slip_c = (corner_mode == CORNER_SLIP_POS) | (corner_mode == CORNER_SLIP_NEG)
    slip_f = floor_on & (p.mu_floor > 0) & (floor_mode != FLOOR_STICK)
    rates = jnp.concatenate(
        [
            y[2:4],
            dyn.acc[:2],
            dyn.acc[2:],
            dyn.power,
            jnp.stack(
                [
                    jnp.where(slip_c, jnp.abs(dyn.v_c), 0.0),
                    jnp.where(slip_f, jnp.abs(dyn.v_f), 0.0),
                ]
            ),
        ]
    )
    return rates, dyn


def event_parts(
    y: State,
    p: Groups,
    torque: Scalar,
    floor_on: jax.Array,
    corner_mode: jax.Array,
    floor_mode: jax.Array,
    hysteresis: float,
    drive_friction: bool = True,
) -> jax.Array:
    """The friction model's contact events, each positive inside the current modes and
    falling through 0 when they must change: (corner on/off, corner stick/slip, floor
    stick/slip). The floor contact and top events are the rolling model's."""
    dyn = contact_dynamics(y, p, torque, floor_on, corner_mode, floor_mode, drive_friction)
    corner_on = corner_mode != CORNER_OFF
    stick_c = corner_mode == CORNER_STICK
    inf = jnp.inf
    # on: separates when F_N falls to 0; off: touches again once c > 0 and F_N > 0.
    touch = jnp.where(corner_on, dyn.F_N_kv, jnp.maximum(-y[1], -dyn.F_N_kv)) + hysteresis
    finite_mu = jnp.isfinite(p.mu_corner)
    mu_fn = jnp.where(finite_mu, p.mu_corner, 0.0) * dyn.F_N
    corner = jnp.where(
        stick_c,
        jnp.where(finite_mu, mu_fn - jnp.abs(dyn.F_T), inf),
        _sign(corner_mode) * dyn.v_c,
    )
    corner = jnp.where(corner_on, corner + hysteresis, inf)
    has_floor_friction = floor_on & (p.mu_floor > 0)
    floor = jnp.where(
        floor_mode == FLOOR_STICK,
        p.mu_floor * jnp.maximum(dyn.n, 0.0) - jnp.abs(dyn.F_x),
        _sign(floor_mode) * dyn.v_f,
    )
    floor = jnp.where(has_floor_friction, floor + hysteresis, inf)
    return jnp.stack([touch, corner, floor])


def _slip_rates(y: State, p: Groups, dyn: ContactDynamics) -> tuple[jax.Array, jax.Array]:
    """The rates of the slip speeds (v_c, v_f) at state y under dynamics dyn (at v = 0)."""
    k = kinematics(y, p)
    th_dd, c_dd, om_dot = dyn.acc[0], dyn.acc[1], dyn.acc[2]
    vc_dot = -y[3] * (y[2] - y[4]) + k.rho * (th_dd - om_dot)
    xf_dd = k.jf00 * th_dd + k.jf01 * c_dd + k.bf0
    vf_dot = xf_dd + om_dot * (k.rho * k.s + p.h) + y[4] * k.yf_dot
    return vc_dot, vf_dot


#: The (corner, floor) modes a contact at rest may take, most sticking first.
_CANDIDATES = jnp.array(
    [
        (CORNER_STICK, FLOOR_STICK),
        (CORNER_SLIP_POS, FLOOR_STICK),
        (CORNER_SLIP_NEG, FLOOR_STICK),
        (CORNER_STICK, FLOOR_SLIP_POS),
        (CORNER_STICK, FLOOR_SLIP_NEG),
        (CORNER_SLIP_POS, FLOOR_SLIP_POS),
        (CORNER_SLIP_POS, FLOOR_SLIP_NEG),
        (CORNER_SLIP_NEG, FLOOR_SLIP_POS),
        (CORNER_SLIP_NEG, FLOOR_SLIP_NEG),
    ],
    dtype=jnp.int32,
)


def select_modes(
    y: State,
    p: Groups,
    torque: Scalar,
    floor_on: jax.Array,
    corner_on: jax.Array,
    drive_friction: bool = True,
) -> tuple[jax.Array, jax.Array]:
    """The consistent (corner, floor) modes at state y (docs/model.md, "Events and mode
    changes"). A contact slipping faster than V_TOL slips on in that direction. For the
    contacts at rest every combination is tried, the most sticking first, and the first
    consistent one is taken: each sticking contact's constraint force inside its friction
    cone, each contact that starts to slip accelerating in its slip direction (the two
    contacts are chosen together: one's slip changes the other's force). If none is
    consistent (a degenerate point), the contacts are settled one after the other."""
    v_c, v_f = slip_speeds(y, p, kinematics(y, p))
    moving_c = jnp.abs(v_c) > V_TOL
    moving_f = jnp.abs(v_f) > V_TOL
    slip_c = jnp.where(v_c > 0, CORNER_SLIP_POS, CORNER_SLIP_NEG)
    slip_f = jnp.where(v_f > 0, FLOOR_SLIP_POS, FLOOR_SLIP_NEG)
    floor_friction = floor_on & (p.mu_floor > 0)

    def fixed(modes):
        corner, floor = modes[0], modes[1]
        corner = jnp.where(moving_c, slip_c, corner)
        corner = jnp.where(corner_on, corner, CORNER_OFF)
        floor = jnp.where(moving_f, slip_f, floor)
        floor = jnp.where(floor_friction, floor, FLOOR_SLIP_POS)
        return corner.astype(jnp.int32), floor.astype(jnp.int32)

    def consistent(modes):
        corner, floor = fixed(modes)
        dyn = contact_dynamics(y, p, torque, floor_on, corner, floor, drive_friction)
        vc_dot, vf_dot = _slip_rates(y, p, dyn)
        ok_c = jnp.where(
            corner == CORNER_STICK,
            jnp.abs(dyn.F_T) <= p.mu_corner * dyn.F_N,
            moving_c | (corner == CORNER_OFF) | (_sign(corner) * vc_dot >= 0),
        )
        ok_f = jnp.where(
            floor == FLOOR_STICK,
            jnp.abs(dyn.F_x) <= p.mu_floor * jnp.maximum(dyn.n, 0.0),
            moving_f | ~floor_friction | (_sign(floor) * vf_dot >= 0),
        )
        return ok_c & ok_f

    ok = jax.vmap(consistent)(_CANDIDATES)
    first = jnp.argmax(ok)
    chosen = fixed(_CANDIDATES[first])

    def settle(_, modes):  # the fallback: make each violated stick slip, twice
        corner, floor = modes
        dyn = contact_dynamics(y, p, torque, floor_on, corner, floor, drive_friction)
        over_c = (corner == CORNER_STICK) & (jnp.abs(dyn.F_T) > p.mu_corner * dyn.F_N)
        corner = jnp.where(over_c, jnp.where(dyn.F_T > 0, CORNER_SLIP_POS, CORNER_SLIP_NEG), corner)
        over_f = (floor == FLOOR_STICK) & (jnp.abs(dyn.F_x) > p.mu_floor * jnp.maximum(dyn.n, 0.0))
        floor = jnp.where(over_f, jnp.where(dyn.F_x > 0, FLOOR_SLIP_NEG, FLOOR_SLIP_POS), floor)
        return corner.astype(jnp.int32), floor.astype(jnp.int32)

    fallback = jax.lax.fori_loop(0, 2, settle, fixed(_CANDIDATES[0]))
    any_ok = jnp.any(ok)
    return (
        jnp.where(any_ok, chosen[0], fallback[0]).astype(jnp.int32),
        jnp.where(any_ok, chosen[1], fallback[1]).astype(jnp.int32),
    )


def corner_impact(y: State, p: Groups) -> tuple[State, jax.Array]:
    """The plastic tangential impact of a wheel that touches the corner again with
    mu_corner = inf while slipping: the impulse along the corner's tangential constraint
    that stops the slip (docs/model.md, "Contacts with friction"). Returns the new state
    and the kinetic energy it took."""
    k = kinematics(y, p)
    m00, m01, m11 = _mass_q(k, p)
    minv_q = _inv2(m00, m01, m11)
    rho = k.rho
    w = (rho, 0.0 * rho, -rho)
    mq = minv_q((w[0], w[1]))
    mw = (mq[0], mq[1], w[2] / p.Jw_mb2)
    v = rho * (y[2] - y[4])
    lam = -v / (w[0] * mw[0] + w[2] * mw[2])
    du = jnp.stack([mw[0], mw[1], mw[2]]) * lam
    u = jnp.stack([y[2], y[3], y[4]])
    u_new = u + du
    u_new = u_new.at[2].set(u_new[0])  # exactly rolling (round-off)
    # the kinetic energy it takes: (1/2) v^2 / (W M^-1 W^T)
    loss = 0.5 * v * v / (w[0] * mw[0] + w[2] * mw[2])
    return y.at[2:5].set(u_new), loss


def project_to_rest(y: State, p: Groups, corner_rest: jax.Array, floor_rest: jax.Array) -> State:
    """y with the velocities moved, by the least kinetic energy, so that the slip speeds of
    the contacts at rest (`corner_rest`, `floor_rest`) are exactly 0: u + M^-1 W^T lam with
    W u_new = 0 for those contacts (a 2x2 system; the others' rows are left out). The
    velocities change only by the round-off or drift of slip speeds below V_TOL."""
    k = kinematics(y, p)
    m00, m01, m11 = _mass_q(k, p)
    minv_q = _inv2(m00, m01, m11)
    jw = jnp.where(p.Jw_mb2 > 0, p.Jw_mb2, 1.0)

    def minv(w):
        q = minv_q((w[0], w[1]))
        return jnp.stack([q[0], q[1], w[2] / jw])

    w_c = jnp.stack([k.rho, 0.0 * k.rho, -k.rho])  # v_c = w_c . u
    w_f = jnp.stack([k.jf00, k.jf01, k.rho * k.s + p.h])  # v_f = w_f . u
    u = y[jnp.array([2, 3, 4])]
    b_c, b_f = minv(w_c), minv(w_f)
    g00 = jnp.where(corner_rest, w_c @ b_c, 1.0)
    g01 = jnp.where(corner_rest & floor_rest, w_c @ b_f, 0.0)
    g11 = jnp.where(floor_rest, w_f @ b_f, 1.0)
    r0 = jnp.where(corner_rest, -(w_c @ u), 0.0)
    r1 = jnp.where(floor_rest, -(w_f @ u), 0.0)
    det = g00 * g11 - g01 * g01
    lam_c = (r0 * g11 - g01 * r1) / det
    lam_f = (g00 * r1 - g01 * r0) / det
    return y.at[2:5].set(u + lam_c * b_c + lam_f * b_f)


def contact_energy(y: State, p: Groups, floor_on: ArrayLike, corner_on: ArrayLike) -> jax.Array:
    """Kinetic energy (with the wheel's spin J_w omega^2/2) + gravity + the springs of the
    contacts that are on, over m g b."""
    from .energy import radial_spring_energy
    from .geometry import _rate, centre_of_mass, platform_angle

    q, qd = y[:2], y[2:4]
    vb = _rate(centre_of_mass, q, qd, p)
    ad = _rate(platform_angle, q, qd, p)
    delta = p.e - (p.r - y[1]) * jnp.sin(y[0])
    return (
        0.5 * jnp.sum(vb**2)
        + 0.5 * p.I_mb2 * ad**2
        + 0.5 * p.Jw_mb2 * y[4] ** 2
        + centre_of_mass(q, p)[1]
        + jnp.where(corner_on, radial_spring_energy(y[1], p), 0.0)
        + jnp.where(floor_on, 0.5 * p.K_v * delta**2, 0.0)
    )


def floor_rest(p: Groups, iterations: int = 30) -> jax.Array:
    """The wheel centre's height y_F of the cart standing at rest on the lower floor, away
    from the corner, with no torque (vertical balance of weight and floor spring)."""

    def dv(yf):  # d/dy_F of gravity + floor spring, the platform pivoting on the rear wheel
        sa = yf - p.e
        ca = jnp.sqrt(1.0 - sa * sa)
        return 1.0 - p.cx_b - p.cy_b * sa / ca - p.K_v * (p.e - yf)

    def newton(_, yf):
        return yf - dv(yf) / jax.grad(dv)(yf)

    return jax.lax.fori_loop(0, iterations, newton, p.e - (1.0 - p.cx_b) / p.K_v)


def approach_state(p: Groups) -> State:
    """The friction model's state at the instant a wheel rolling at v0 on the lower floor
    first touches the corner (c = 0): the cart level at its floor rest height, moving as a
    rigid body at v0 toward the step, the wheel rolling (omega = -v0/d)."""
    yf = floor_rest(p)
    r = p.r
    xf = -jnp.sqrt(r * r - yf * yf)
    v0 = p.v0_gb
    th = jnp.arctan2(yf, xf)
    thd = -yf * v0 / (r * r)
    cd = -xf * v0 / r
    om = -v0 / (yf + p.h)
    z = jnp.zeros_like(th)
    return jnp.stack([th, z, thd, cd, om, z, z, z, z, z, z])
