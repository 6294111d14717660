"""The elastic-wheel model (paper II.B, MODEL.md): geometry, energies, forces and the
equations of motion, all non-dimensional (length b, mass m, time sqrt(b/g), so m = b = g = 1).

Generalized coordinates q = (theta, c); the state is y = (theta, c, theta_dot, c_dot).
The equations of motion are derived here from the kinetic energy by automatic
differentiation (Lagrange's equations for a point mass at B plus a pitch inertia):

    sum_i  m (d2B/dt2 . dB/dq_i) + I alpha_ddot dalpha/dq_i = Q_i,

with d2B/dt2 = J_B q_ddot + (q_dot^T Hess(B) q_dot) and the same for alpha. The 2x2 mass
matrix is solved in closed form. Tests check this against a hand-derived numpy version.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._groups import Groups
from ._inputs import TorqueInput


def wheel_centre(q, p: Groups):
    """Front wheel centre F = (r - c)(cos theta, sin theta)."""
    theta, c = q[0], q[1]
    rho = p.r - c
    return jnp.stack([rho * jnp.cos(theta), rho * jnp.sin(theta)])


def platform_angle(q, p: Groups):
    """Platform pitch alpha, from sin alpha = ((r - c) sin theta - e)/b with cos alpha > 0."""
    sa = wheel_centre(q, p)[1] - p.e
    return jnp.arctan2(sa, jnp.sqrt(1.0 - sa**2))


def centre_of_mass(q, p: Groups):
    """B = F - c_x (cos alpha, sin alpha) + c_y (-sin alpha, cos alpha)."""
    f = wheel_centre(q, p)
    a = platform_angle(q, p)
    ca, sa = jnp.cos(a), jnp.sin(a)
    return f + jnp.stack([-p.cx_b * ca - p.cy_b * sa, -p.cx_b * sa + p.cy_b * ca])


def floor_penetration(q, p: Groups):
    """delta = e - (r - c) sin theta: how far the undeformed tire would sink into the lower
    floor. The tire touches the floor iff delta > 0."""
    return p.e - wheel_centre(q, p)[1]


def _rate(fn, q, qd, p):
    """d fn(q)/dt = J q_dot."""
    return jax.jvp(lambda qq: fn(qq, p), (q,), (qd,))[1]


def _bias(fn, q, qd, p):
    """The velocity-squared part of d2 fn(q)/dt2: q_dot^T Hess(fn) q_dot."""
    return jax.jvp(lambda qq: _rate(fn, qq, qd, p), (q,), (qd,))[1]


def floor_force(q, qd, p: Groups, contact):
    """Vertical floor force on the tire, K_v delta + D delta_dot while in contact (0 off).
    With `p.clamp_floor` = 1 it is clamped at zero, so the floor cannot pull."""
    delta = floor_penetration(q, p)
    ddelta = _rate(floor_penetration, q, qd, p)
    n = p.K_v * delta + p.D * ddelta
    n = jnp.where(p.clamp_floor > 0.5, jnp.maximum(n, 0.0), n)
    return jnp.where(contact, n, 0.0)


def corner_forces(y, torque, p: Groups):
    """Forces at the step corner (paper eqs. 30-32).

    Returns:
        (F_N, F_T, mu_c): radial normal force K c + D c_dot, tangential force T_f/(r - c),
        and the friction factor needed to prevent slip F_T/F_N (all over m g).
    """
    c, cd = y[1], y[3]
    fn = radial_spring(c, p) + p.D * cd
    ft = torque / (p.r - c)
    return fn, ft, ft / fn


def radial_spring(c, p: Groups):
    """Radial spring force over m g: K c, stiffened by (1 + beta c/r) in compression."""
    return p.K * c * (1.0 + p.stiffening * jnp.maximum(c, 0.0) / p.r)


def radial_spring_energy(c, p: Groups):
    """The integral of `radial_spring` from 0 to c, over m g b."""
    return 0.5 * p.K * c**2 + p.K * p.stiffening * jnp.maximum(c, 0.0) ** 3 / (3.0 * p.r)


#: Relative rotation rate of wheel and platform below which the drive sticks (non-dim.).
STICK_RATE = 1e-6


def lagged(torque_input: TorqueInput, tau, initial, t):
    """The commanded T(t) = min(start + rate t, cap) through a first-order lag tau
    (tau u' = T - u, u(0) = initial), in closed form; exactly T(t) for tau = 0."""
    ti = torque_input
    ts = jnp.where(tau > 0, tau, 1.0)
    capped = (ti.rate > 0) & jnp.isfinite(ti.cap)
    t_cap = jnp.where(
        capped, jnp.maximum((ti.cap - ti.start) / jnp.where(capped, ti.rate, 1.0), 0.0), jnp.inf
    )
    at_cap = ti.start >= ti.cap  # the command is the cap from t = 0
    lin_start = jnp.where(at_cap, ti.cap, ti.start)
    lin_rate = jnp.where(at_cap, 0.0, ti.rate)

    def ramp_part(t):  # the response to start + rate t from u(0) = initial
        return (
            lin_start
            + lin_rate * (t - ts)
            + (initial - lin_start + lin_rate * ts) * jnp.exp(-t / ts)
        )

    t_c = jnp.where(at_cap, jnp.inf, t_cap)
    t_c_safe = jnp.where(jnp.isfinite(t_c), t_c, 0.0)
    after = ti.cap + (ramp_part(t_c_safe) - ti.cap) * jnp.exp(-(t - t_c_safe) / ts)
    u = jnp.where(t < t_c, ramp_part(t), after)
    return jnp.where(tau > 0, u, ti(t))


def applied_torque(p: Groups, torque_input, t):
    """The torque the drive applies to the wheel: efficiency times the commanded torque,
    through the motor lag (which starts from the commanded preload)."""
    if isinstance(torque_input, TorqueInput):
        command = lagged(torque_input, p.lag, p.preload_mgb, t)
    else:  # any other profile: no lag
        command = torque_input(t)
    return p.efficiency * command


def drive_with_friction(applied, p: Groups, omega, jr, minv, f, bias):
    """Torque on the wheel: the applied torque plus Coulomb friction of the drive.

    Slipping (|omega| > STICK_RATE, omega the rotation rate of the wheel relative to the
    platform) the friction is -T_c sign(omega). Sticking, it is whatever keeps omega
    constant, T* - applied, as long as that is within +-T_c (Karnopp's model). T* follows
    from the mass matrix: jr . M^-1 (f + T* jr) + bias = 0, with jr = d(omega)/d(q_dot),
    f the other generalized forces and bias the velocity-squared part of omega's rate.
    """
    minv_f = minv(f)
    minv_j = minv(jr)
    hold = -(jr[0] * minv_f[0] + jr[1] * minv_f[1] + bias) / (jr[0] * minv_j[0] + jr[1] * minv_j[1])
    stick = jnp.clip(hold - applied, -p.friction_mgb, p.friction_mgb)
    slip = -p.friction_mgb * jnp.sign(omega)
    friction = jnp.where(jnp.abs(omega) > STICK_RATE, slip, stick)
    return applied + jnp.where(p.friction_mgb > 0, friction, 0.0)


def kinetic_energy(y, p: Groups):
    q, qd = y[:2], y[2:]
    vb = _rate(centre_of_mass, q, qd, p)
    ad = _rate(platform_angle, q, qd, p)
    return 0.5 * jnp.sum(vb**2) + 0.5 * p.I_mb2 * ad**2


def spring_energy(y, p: Groups, contact):
    """Radial spring plus (in contact) floor spring energy, over m g b."""
    q = y[:2]
    delta = floor_penetration(q, p)
    return radial_spring_energy(y[1], p) + jnp.where(contact, 0.5 * p.K_v * delta**2, 0.0)


def gravity_energy(y, p: Groups):
    """m g y_B over m g b (zero at the corner's height)."""
    return centre_of_mass(y[:2], p)[1]


def generalized_forces(t, y, p: Groups, torque, contact):
    """Q = -dU/dq + damping + floor + motor torque, for q = (theta, c)."""
    return passive_forces(y, p, contact) + torque * motor_direction(y[:2], p)


def motor_direction(q, p: Groups):
    """d(alpha - theta)/dq: the motor torque's generalized force per unit torque. The
    wheel's rotation rate relative to the platform is omega = alpha_dot - theta_dot."""
    grad_alpha = jax.grad(lambda qq: platform_angle(qq, p))(q)
    return grad_alpha - jnp.array([1.0, 0.0])


def passive_forces(y, p: Groups, contact):
    """Generalized forces of gravity, the radial spring-damper and the floor."""
    q, qd = y[:2], y[2:]
    grad_yb = jax.grad(lambda qq: centre_of_mass(qq, p)[1])(q)
    grad_yf = jax.grad(lambda qq: wheel_centre(qq, p)[1])(q)
    radial = jnp.stack([0.0, -radial_spring(q[1], p) - p.D * qd[1]])
    # The floor pushes F up with force n: generalized force n dy_F/dq.
    floor = floor_force(q, qd, p, contact) * grad_yf
    return -grad_yb + radial + floor


def accelerations_lagrange(t, y, p: Groups, torque, contact):
    """(theta_ddot, c_ddot) from Lagrange's equations by automatic differentiation of the
    geometry. The definition; `accelerations` is the same in closed form, and faster."""
    q, qd = y[:2], y[2:]
    jb = jax.jacfwd(lambda qq: centre_of_mass(qq, p))(q)  # 2x2, rows x/y
    ja = jax.grad(lambda qq: platform_angle(qq, p))(q)  # 2
    bb = _bias(centre_of_mass, q, qd, p)
    ba = _bias(platform_angle, q, qd, p)
    mass = jb.T @ jb + p.I_mb2 * jnp.outer(ja, ja)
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


def accelerations(t, y, p: Groups, torque, contact):
    """(theta_ddot, c_ddot) in closed form: the same equations as `accelerations_lagrange`
    (tested to agree), written out so that one evaluation costs one sin, one cos and one
    sqrt instead of the dozens an autodiff expansion recomputes. With rho = r - c:

        F_dd = J_F q_dd + b_F,  alpha_dd = J_a q_dd + b_a,  B = F + u(alpha),
        B_dd = (J_F + u' J_a) q_dd + b_F + u' b_a - u alpha_d^2,
        (J_B^T J_B + I J_a J_a^T) q_dd = Q - J_B^T b_B - I J_a b_a.
    """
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
    # Generalized forces: gravity, radial spring-damper, motor, floor.
    n = p.K_v * (p.e - rho * s) - p.D * yf_dot
    n = jnp.where(p.clamp_floor > 0.5, jnp.maximum(n, 0.0), n)
    n = jnp.where(contact, n, 0.0)
    q0 = -jb10 + n * jf10
    q1 = -jb11 - radial_spring(c, p) - p.D * cd + n * jf11
    f0 = q0 - (jb00 * bb0 + jb10 * bb1) - p.I_mb2 * ja0 * ba
    f1 = q1 - (jb01 * bb0 + jb11 * bb1) - p.I_mb2 * ja1 * ba
    m00 = jb00 * jb00 + jb10 * jb10 + p.I_mb2 * ja0 * ja0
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


def vector_field(t, y, args):
    """dy/dt for diffrax. args = (groups, torque_input, contact)."""
    p, torque_input, contact = args
    acc = accelerations(t, y, p, applied_torque(p, torque_input, t), contact)
    return jnp.concatenate([y[2:], acc])


def static_forces(q, p: Groups, torque):
    """`generalized_forces` at rest (q_dot = 0) in floor contact, unclamped, in closed form
    (the terms of `accelerations` without velocities; cheaper to trace and differentiate)."""
    th, c = q[0], q[1]
    rho = p.r - c
    s, co = jnp.sin(th), jnp.cos(th)
    sa = rho * s - p.e
    ca = jnp.sqrt(1.0 - sa * sa)
    jf10, jf11 = rho * co, -s
    ja0, ja1 = jf10 / ca, jf11 / ca
    up1 = -p.cx_b * ca - p.cy_b * sa
    jb10, jb11 = jf10 + up1 * ja0, jf11 + up1 * ja1
    n = p.K_v * (p.e - rho * s)
    q0 = -jb10 + n * jf10 + torque * (ja0 - 1.0)
    q1 = -jb11 - radial_spring(c, p) + n * jf11 + torque * ja1
    return jnp.stack([q0, q1])


def equilibrium(p: Groups, torque, iterations: int = 60):
    """Static equilibrium in floor contact under a constant torque, by damped Newton from
    the unloaded rest state.

    Returns:
        (q, residual_norm): q = (theta, c) at rest, and |Q(q)| there.
    """
    # At rest in contact the floor force is K_v delta > 0, so clamping is irrelevant there;
    # solving unclamped keeps Newton off the kink of max(., 0) at the rigid start (delta = 0).
    p = p.replace(clamp_floor=0.0)

    def residual(q):
        return static_forces(q, p, torque)

    def newton(_, q):
        jac = jax.jacfwd(residual)(q)
        step = jnp.linalg.solve(jac, residual(q))
        # Damped: at most 0.05 rad and 5 % of r per iteration, to stay in the physical basin.
        scale = jnp.maximum(1.0, jnp.max(jnp.abs(step) / jnp.stack([0.05, 0.05 * p.r])))
        return q - step / scale

    # Start from the unloaded rest state: no torque, so no horizontal force and F_N = 0:
    # c = 0, the wheel touching the corner and sunk into the floor under the front axle's
    # share of the weight, (1 - c_x/b) m g.
    sink = (1.0 - p.cx_b) / p.K_v
    q0 = jnp.stack(
        [jnp.pi - jnp.arcsin(jnp.clip((p.e - sink) / p.r, -1.0, 1.0)), jnp.zeros_like(p.h_r)]
    )

    # Until converged (a handful of steps as a rule; `iterations` at most).
    def more(carry):
        i, _, r = carry
        return (i < iterations) & (r > 1e-13)

    def step(carry):
        i, q, _ = carry
        q = newton(i, q)
        return i + 1, q, jnp.linalg.norm(residual(q))

    _, q, _ = jax.lax.while_loop(more, step, (0, q0, jnp.linalg.norm(residual(q0))))
    # Two more steps settle q on the floating-point fixed point, so that a run's start does
    # not depend on the round-off of the step where it crossed the tolerance.
    q = jax.lax.fori_loop(0, 2, newton, q)
    return q, jnp.linalg.norm(residual(q))


def potential(q, p: Groups, torque):
    """Potential energy under a constant torque, over m g b: radial spring, floor spring
    (where the undeformed tire would sink into the floor, delta > 0), gravity, and the
    motor's work -T (alpha - theta) (its generalized force is T (dalpha/dq - (1, 0))).

    With the torque constant, kinetic energy + potential never grows: the only other
    forces are the dampers (radial and floor, clamped or not) and the drive's Coulomb
    friction, which only dissipate.
    """
    delta = floor_penetration(q, p)
    y = jnp.concatenate([q, jnp.zeros(2)])
    return (
        radial_spring_energy(q[1], p)
        + 0.5 * p.K_v * jnp.maximum(delta, 0.0) ** 2
        + gravity_energy(y, p)
        + torque * (q[0] - platform_angle(q, p))
    )


def energy(y, p: Groups, torque, contact):
    """Kinetic energy + `potential` at state y (the floor spring counts only in contact)."""
    delta = floor_penetration(y[:2], p)
    floor = jnp.where(contact, 0.0, -0.5 * p.K_v * jnp.maximum(delta, 0.0) ** 2)
    return kinetic_energy(y, p) + potential(y[:2], p, torque) + floor


_BACKTRACK = 0.5 ** jnp.arange(6)


def barrier(p: Groups, torque, q_start, n_theta: int = 16, newton_steps: int = 4):
    """The lowest potential on lines theta = const between the top and the start.

    Returns (thetas, walls): walls[i] = min over c of `potential` at theta = thetas[i], for
    thetas spaced from pi/2 (excluded) to the start angle. Every path from theta > thetas[i]
    to the top crosses that line, so a run whose energy (non-increasing under a constant
    torque) is below walls[i] while theta > thetas[i] can never climb.

    The minimum over c is followed from the start state q_start down the lines by Newton
    steps on dV/dc with backtracking, each kept only where it lowers V. V is convex in c
    for a physical tire (the radial spring dominates its c-curvature, the floor term is
    convex), so this is the minimum; tests check it against a dense grid in c.
    """
    theta0, c0 = q_start[0], q_start[1]
    thetas = jnp.pi / 2 + (theta0 - jnp.pi / 2) * jnp.arange(1, n_theta + 1) / n_theta

    def line(c, theta):
        # `potential` on the line, with its first two c-derivatives in closed form
        # (sin alpha = sa, cos alpha = ca; tests check V against `potential`).
        s = jnp.sin(theta)

        def f(c):
            sa = (p.r - c) * s - p.e
            ca = jnp.sqrt(1.0 - sa * sa)
            delta = -sa
            v = (
                radial_spring_energy(c, p)
                + 0.5 * p.K_v * jnp.maximum(delta, 0.0) ** 2
                + (p.r - c) * s
                - p.cx_b * sa
                + p.cy_b * ca
                + torque * (theta - jnp.arctan2(sa, ca))
            )
            stiff = p.stiffening * jnp.maximum(c, 0.0) / p.r
            g = p.K * c * (1.0 + stiff) + p.K_v * jnp.maximum(delta, 0.0) * s - s + p.cx_b * s
            g = g + (p.cy_b * sa + torque) * s / ca
            h = p.K * (1.0 + 2.0 * stiff) + jnp.where(delta > 0, p.K_v * s * s, 0.0)
            h = h - (p.cy_b + torque * sa) * s * s / ca**3
            return v, g, h

        def newton(_, cv):
            c, v = cv
            _, g, h = f(c)
            step = jnp.clip(jnp.where(h > 0, g / h, g / p.K), -0.1 * p.r, 0.1 * p.r)
            # Backtracking: the floor term's curvature jumps at delta = 0, where a full
            # Newton step can overshoot; the best of the halved steps always lowers V.
            trial = c - step * _BACKTRACK
            v_trial = jax.vmap(f)(trial)[0]
            k = jnp.argmin(v_trial)
            better = v_trial[k] < v
            return jnp.where(better, trial[k], c), jnp.where(better, v_trial[k], v)

        return jax.lax.fori_loop(0, newton_steps, newton, (c, f(c)[0]))

    _, walls = jax.lax.scan(line, c0, thetas[::-1])
    return thetas, walls[::-1]
