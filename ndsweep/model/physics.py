"""Forces and equations of motion of the elastic-wheel model (docs/model.md, "Energies and
forces", "Equations of motion"), all non-dimensional (length b, mass m, time sqrt(b/g), so
m = b = g = 1).

Generalized coordinates q = (theta, c); the state is y = (theta, c, theta_dot, c_dot).
The equations of motion are derived here from the kinetic energy by automatic
differentiation (Lagrange's equations for a point mass at B plus a pitch inertia):

    sum_i  m (d2B/dt2 . dB/dq_i) + I alpha_ddot dalpha/dq_i = Q_i,

with d2B/dt2 = J_B q_ddot + (q_dot^T Hess(B) q_dot) and the same for alpha. The 2x2 mass
matrix is solved in closed form. Tests check this against a hand-derived numpy version.
"""

from __future__ import annotations

import functools
import operator
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike
from jaxtyping import Array

from ..types import Contact, Coords, Scalar, ScalarArray, State, Vec2
from .geometry import _bias, _rate, centre_of_mass, floor_penetration, platform_angle, wheel_centre
from .groups import Groups
from .inputs import applied_torque


def floor_force(q: Coords, qd: Coords, p: Groups, contact: Contact) -> ScalarArray:
    """Vertical floor force on the tire, K_v delta + D delta_dot while in contact (0 off).
    With `p.clamp_floor` = 1 it is clamped at zero, so the floor cannot pull."""
    delta = floor_penetration(q, p)
    ddelta = _rate(floor_penetration, q, qd, p)
    n = p.K_v * delta + p.D * ddelta
    n = jnp.where(p.clamp_floor > 0.5, jnp.maximum(n, 0.0), n)
    return jnp.where(contact, n, 0.0)


def corner_forces(
    y: State, torque: Scalar, p: Groups, theta_ddot: Scalar = 0.0
) -> tuple[ScalarArray, ScalarArray, ScalarArray]:
    """Forces at the step corner (paper eqs. 30-32; docs/model.md, "Energies and forces").

    The tangential force follows from the moments on the wheel about its axle: the motor's
    torque spins the wheel up (J_w theta_ddot) and the rest is carried at the corner.

    Returns:
        (F_N, F_T, mu_c): radial normal force K c + D c_dot, tangential force
        (T_f + J_w theta_ddot)/(r - c) (T_f/(r - c) for the paper's massless wheel), and the
        friction factor needed to prevent slip F_T/F_N (all over m g).
    """
    c, cd = y[1], y[3]
    fn = radial_spring(c, p) + p.D * cd
    ft = (torque + p.Jw_mb2 * theta_ddot) / (p.r - c)
    return fn, ft, ft / fn


def radial_spring(c: Scalar, p: Groups) -> ScalarArray:
    """Radial spring force over m g: K c, stiffened by (1 + beta c/r) in compression."""
    return p.K * c * (1.0 + p.stiffening * jnp.maximum(c, 0.0) / p.r)


#: Relative rotation rate of wheel and platform below which the drive sticks (non-dim.).
STICK_RATE = 1e-6


def _dot(a: tuple | Array, b: tuple | Array) -> ScalarArray:
    """a . b for two short tuples, written out left to right (a0 b0 + a1 b1 + ...)."""
    return functools.reduce(operator.add, (x * y for x, y in zip(a, b, strict=True)))


def drive_with_friction(
    applied: Scalar,
    p: Groups,
    omega: Scalar,
    jr: tuple | Array,
    minv: Callable,
    f: tuple | Array,
    bias: Scalar,
) -> ScalarArray:
    """Torque on the wheel: the applied torque plus Coulomb friction of the drive.

    Slipping (|omega| > STICK_RATE, omega the rotation rate of the wheel relative to the
    platform) the friction is -T_c sign(omega). Sticking, it is whatever keeps omega
    constant, T* - applied, as long as that is within +-T_c (Karnopp's model). T* follows
    from the mass matrix: jr . M^-1 (f + T* jr) + bias = 0, with jr = d(omega)/d(q_dot),
    f the other generalized forces and bias the velocity-squared part of omega's rate.
    The generalized vectors may have any length (2 in the rolling model, 3 in the friction
    model, `ndsweep.model.contact`).
    """
    minv_f = minv(f)
    minv_j = minv(jr)
    hold = -(_dot(jr, minv_f) + bias) / _dot(jr, minv_j)
    stick = jnp.clip(hold - applied, -p.friction_mgb, p.friction_mgb)
    slip = -p.friction_mgb * jnp.sign(omega)
    friction = jnp.where(jnp.abs(omega) > STICK_RATE, slip, stick)
    return applied + jnp.where(p.friction_mgb > 0, friction, 0.0)


def generalized_forces(t: Scalar, y: State, p: Groups, torque: Scalar, contact: Contact) -> Vec2:
    """Q = -dU/dq + damping + floor + motor torque, for q = (theta, c)."""
    return passive_forces(y, p, contact) + torque * motor_direction(y[:2], p)


def motor_direction(q: Coords, p: Groups) -> Vec2:
    """d(alpha - theta)/dq: the motor torque's generalized force per unit torque. The
    wheel's rotation rate relative to the platform is omega = alpha_dot - theta_dot."""
    grad_alpha = jax.grad(lambda qq: platform_angle(qq, p))(q)
    return grad_alpha - jnp.array([1.0, 0.0])


def passive_forces(y: State, p: Groups, contact: Contact) -> Vec2:
    """Generalized forces of gravity, the radial spring-damper and the floor."""
    q, qd = y[:2], y[2:]
    grad_yb = jax.grad(lambda qq: centre_of_mass(qq, p)[1])(q)
    grad_yf = jax.grad(lambda qq: wheel_centre(qq, p)[1])(q)
    radial = jnp.stack([0.0, -radial_spring(q[1], p) - p.D * qd[1]])
    # The floor pushes F up with force n: generalized force n dy_F/dq.
    floor = floor_force(q, qd, p, contact) * grad_yf
    return -grad_yb + radial + floor


def accelerations_lagrange(
    t: Scalar, y: State, p: Groups, torque: Scalar, contact: Contact
) -> Vec2:
    """(theta_ddot, c_ddot) from Lagrange's equations by automatic differentiation of the
    geometry. The definition; `accelerations` is the same in closed form, and faster."""
    q, qd = y[:2], y[2:]
    jb = jax.jacfwd(lambda qq: centre_of_mass(qq, p))(q)  # 2x2, rows x/y
    ja = jax.grad(lambda qq: platform_angle(qq, p))(q)  # 2
    bb = _bias(centre_of_mass, q, qd, p)
    ba = _bias(platform_angle, q, qd, p)
    # the wheel spins with the line C->F (it pivots on the corner without slip): + J_w th_d^2 / 2
    e0 = jnp.array([1.0, 0.0])
    mass = jb.T @ jb + p.I_mb2 * jnp.outer(ja, ja) + p.Jw_mb2 * jnp.outer(e0, e0)
    rhs = passive_forces(y, p, contact) - jb.T @ bb - p.I_mb2 * ja * ba
    jr = motor_direction(q, p)
    drive = drive_with_friction(
        torque, p, jr @ qd, jr, lambda v: jnp.linalg.solve(mass, v), rhs, ba
    )
    rhs = rhs + drive * jr
    det = mass[0, 0] * mass[1, 1] - mass[0, 1] * mass[1, 0]
    return jnp.stack(
        [
            (mass[1, 1] * rhs[0] - mass[0, 1] * rhs[1]) / det,
            (mass[0, 0] * rhs[1] - mass[1, 0] * rhs[0]) / det,
        ]
    )


class Kinematics(NamedTuple):
    """The velocity-dependent geometry of one state (docs/model.md, "Equations of motion"):
    rho = r - c, sin/cos theta, y_F's rate, sin/cos alpha and alpha's rate, the Jacobians of
    F, alpha and B (entries jXij: row x/y, column theta/c) and their velocity-squared
    terms b_F, b_alpha, b_B."""

    rho: jax.Array
    s: jax.Array
    co: jax.Array
    yf_dot: jax.Array
    sa: jax.Array
    ca: jax.Array
    ad: jax.Array
    jf00: jax.Array
    jf01: jax.Array
    jf10: jax.Array
    jf11: jax.Array
    bf0: jax.Array
    bf1: jax.Array
    ja0: jax.Array
    ja1: jax.Array
    ba: jax.Array
    jb00: jax.Array
    jb01: jax.Array
    jb10: jax.Array
    jb11: jax.Array
    bb0: jax.Array
    bb1: jax.Array


def kinematics(y: State, p: Groups) -> Kinematics:
    """`Kinematics` of state y = (theta, c, theta_dot, c_dot, ...) in closed form."""
    th, c, thd, cd = y[0], y[1], y[2], y[3]
    rho = p.r - c
    s, co = jnp.sin(th), jnp.cos(th)
    yf_dot = -cd * s + rho * thd * co
    sa = rho * s - p.e
    ca = jnp.sqrt(1.0 - sa * sa)
    ad = yf_dot / ca
    # Jacobian of F (columns theta, c) and its velocity-squared term.
    jf00, jf01, jf10, jf11 = -rho * s, -co, rho * co, -s
    bf0 = 2.0 * cd * thd * s - rho * thd * thd * co
    bf1 = -2.0 * cd * thd * co - rho * thd * thd * s
    ja0, ja1 = jf10 / ca, jf11 / ca
    ba = (bf1 + sa * ad * ad) / ca
    u0, u1 = -p.cx_b * ca - p.cy_b * sa, -p.cx_b * sa + p.cy_b * ca
    up0, up1 = p.cx_b * sa - p.cy_b * ca, -p.cx_b * ca - p.cy_b * sa
    jb00, jb01 = jf00 + up0 * ja0, jf01 + up0 * ja1
    jb10, jb11 = jf10 + up1 * ja0, jf11 + up1 * ja1
    bb0 = bf0 + up0 * ba - u0 * ad * ad
    bb1 = bf1 + up1 * ba - u1 * ad * ad
    return Kinematics(
        rho,
        s,
        co,
        yf_dot,
        sa,
        ca,
        ad,
        jf00,
        jf01,
        jf10,
        jf11,
        bf0,
        bf1,
        ja0,
        ja1,
        ba,
        jb00,
        jb01,
        jb10,
        jb11,
        bb0,
        bb1,
    )


def accelerations(t: Scalar, y: State, p: Groups, torque: Scalar, contact: Contact) -> Vec2:
    """(theta_ddot, c_ddot) in closed form: the same equations as `accelerations_lagrange`
    (tested to agree), written out so that one evaluation costs one sin, one cos and one
    sqrt instead of the dozens an autodiff expansion recomputes. With rho = r - c:

        F_dd = J_F q_dd + b_F,  alpha_dd = J_a q_dd + b_a,  B = F + u(alpha),
        B_dd = (J_F + u' J_a) q_dd + b_F + u' b_a - u alpha_d^2,
        (J_B^T J_B + I J_a J_a^T) q_dd = Q - J_B^T b_B - I J_a b_a.
    """
    k = kinematics(y, p)
    c, thd, cd = y[1], y[2], y[3]
    rho, s, yf_dot, ad, ba = k.rho, k.s, k.yf_dot, k.ad, k.ba
    jf10, jf11, ja0, ja1 = k.jf10, k.jf11, k.ja0, k.ja1
    jb00, jb01, jb10, jb11, bb0, bb1 = k.jb00, k.jb01, k.jb10, k.jb11, k.bb0, k.bb1
    # Generalized forces: gravity, radial spring-damper, motor, floor.
    n = p.K_v * (p.e - rho * s) - p.D * yf_dot
    n = jnp.where(p.clamp_floor > 0.5, jnp.maximum(n, 0.0), n)
    n = jnp.where(contact, n, 0.0)
    q0 = -jb10 + n * jf10
    q1 = -jb11 - radial_spring(c, p) - p.D * cd + n * jf11
    f0 = q0 - (jb00 * bb0 + jb10 * bb1) - p.I_mb2 * ja0 * ba
    f1 = q1 - (jb01 * bb0 + jb11 * bb1) - p.I_mb2 * ja1 * ba
    m00 = jb00 * jb00 + jb10 * jb10 + p.I_mb2 * ja0 * ja0 + p.Jw_mb2  # wheel spin: theta_dot
    m01 = jb00 * jb01 + jb10 * jb11 + p.I_mb2 * ja0 * ja1
    m11 = jb01 * jb01 + jb11 * jb11 + p.I_mb2 * ja1 * ja1
    det = m00 * m11 - m01 * m01
    # Motor (with the drive's friction): generalized force drive * (ja0 - 1, ja1).
    jr0, jr1 = ja0 - 1.0, ja1

    def minv(v):
        return ((m11 * v[0] - m01 * v[1]) / det, (m00 * v[1] - m01 * v[0]) / det)

    drive = drive_with_friction(torque, p, ad - thd, (jr0, jr1), minv, (f0, f1), ba)
    f0 = f0 + drive * jr0
    f1 = f1 + drive * jr1
    return jnp.stack([(m11 * f0 - m01 * f1) / det, (m00 * f1 - m01 * f0) / det])


def vector_field(t: ArrayLike, y: State, args: tuple) -> State:
    """dy/dt for diffrax. args = (groups, torque_input, contact) (`engine.integrate.Args`)."""
    t = jnp.asarray(t)
    p, torque_input, contact = args[0], args[1], args[2]
    acc = accelerations(t, y, p, applied_torque(p, torque_input, t), contact)
    return jnp.concatenate([y[2:], acc])
