"""An independent implementation of the elastic-wheel model for tests: SI units, numpy,
equations of motion derived by hand (not by autodiff), integrated with scipy's solve_ivp and
its own terminal events. Shares no code with ndsweep.

Hand derivation (q = (theta, c), rho = r - c):
    F = rho (cos th, sin th);  sin a = (rho sin th - e)/b;  a_dot = yF_dot/(b cos a)
    F_dd = J_F q_dd + bF,  J_F = [[-rho s, -cos], [rho cos, -s]],
        bF = (2 c_d th_d s - rho th_d^2 cos, -2 c_d th_d cos - rho th_d^2 s)
    a_dd = J_a q_dd + b_a,  J_a = (rho cos, -s)/(b cos a),  b_a = (bF_y + b sin a a_d^2)/(b cos a)
    B = F + u(a),  u = (-cx cos a - cy sin a, -cx sin a + cy cos a),  u' = du/da,  u'' = -u
    B_dd = (J_F + u' J_a) q_dd + bF + u' b_a - u a_d^2
    m B_dd . dB/dq_i + I a_dd da/dq_i = Q_i.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import fsolve


class Cart:
    def __init__(self, m, b, r, cx, cy, inertia, kc, kv, kd, pre, g=9.81, clamp=False, jw=0.0):
        self.m, self.b, self.r, self.cx, self.cy, self.I = m, b, r, cx, cy, inertia
        self.kc, self.kv, self.kd, self.pre, self.g, self.clamp = kc, kv, kd, pre, g, clamp
        self.jw = jw  # the wheel's spin inertia; it pivots on the corner, spinning at theta_dot

    @classmethod
    def of(cls, cart, clamp=False):
        """The same cart as an `ndsweep.Cart` (any object with its SI attributes)."""
        return cls(
            cart.mass,
            cart.wheelbase,
            cart.wheel_radius,
            cart.cm_behind,
            cart.cm_above,
            cart.pitch_inertia,
            cart.k_radial,
            cart.k_vertical,
            cart.damping,
            cart.preload,
            cart.gravity,
            clamp=clamp,
            jw=cart.wheel_inertia,
        )


def _kin(y, P, h):
    th, c, thd, cd = y
    e = P.r - h
    rho = P.r - c
    s, co = math.sin(th), math.cos(th)
    yF = rho * s
    ydF = -cd * s + rho * thd * co
    sa = (yF - e) / P.b
    ca = math.sqrt(1 - sa * sa)
    ad = ydF / (P.b * ca)
    JF = np.array([[-rho * s, -co], [rho * co, -s]])
    bF = np.array([2 * cd * thd * s - rho * thd**2 * co, -2 * cd * thd * co - rho * thd**2 * s])
    Ja = np.array([rho * co, -s]) / (P.b * ca)
    ba = (bF[1] + P.b * sa * ad**2) / (P.b * ca)
    u = np.array([-P.cx * ca - P.cy * sa, -P.cx * sa + P.cy * ca])
    up = np.array([P.cx * sa - P.cy * ca, -P.cx * ca - P.cy * sa])
    JB = JF + np.outer(up, Ja)
    bB = bF + up * ba - u * ad**2
    delta = e - yF
    return dict(
        JB=JB,
        bB=bB,
        Ja=Ja,
        ba=ba,
        JF=JF,
        delta=delta,
        ddelta=-ydF,
        ad=ad,
        yB=yF + u[1],
        sa=sa,
        ca=ca,
    )


def forces(y, P, h, torque, contact):
    k = _kin(y, P, h)
    c, cd = y[1], y[3]
    Q = -P.m * P.g * k["JB"][1]  # gravity: -m g dyB/dq
    Q = Q + np.array([0.0, -P.kc * c - P.kd * cd])
    Q = Q + torque * (k["Ja"] - np.array([1.0, 0.0]))
    if contact:
        n = P.kv * k["delta"] + P.kd * k["ddelta"]
        if P.clamp:
            n = max(n, 0.0)
        Q = Q + n * k["JF"][1]  # floor pushes F up: n dyF/dq
    return Q, k


def rhs(t, y, P, h, torque_fn, contact):
    Q, k = forces(y, P, h, torque_fn(t), contact)
    M = P.m * k["JB"].T @ k["JB"] + P.I * np.outer(k["Ja"], k["Ja"])
    M[0, 0] += P.jw  # T += J_w theta_dot^2 / 2
    f = Q - P.m * k["JB"].T @ k["bB"] - P.I * k["Ja"] * k["ba"]
    qdd = np.linalg.solve(M, f)
    return np.array([y[2], y[3], qdd[0], qdd[1]])


def energy(y, P, h, torque, contact):
    """T + U - T_f (alpha - theta): conserved with no damping and constant torque."""
    k = _kin(y, P, h)
    vB = k["JB"] @ y[2:]
    kin = 0.5 * P.m * vB @ vB + 0.5 * P.I * k["ad"] ** 2 + 0.5 * P.jw * y[2] ** 2
    U = 0.5 * P.kc * y[1] ** 2 + P.m * P.g * k["yB"]
    if contact:
        U += 0.5 * P.kv * k["delta"] ** 2
    alpha = math.atan2(k["sa"], k["ca"])
    return kin + U - torque * (alpha - y[0])


def equilibrium(P, h):
    th0 = math.pi - math.asin((P.r - h) / P.r)
    q = fsolve(
        lambda q: forces(np.array([q[0], q[1], 0, 0]), P, h, P.pre, True)[0], [th0, 0.0], xtol=1e-12
    )
    return np.array([q[0], q[1], 0.0, 0.0])


def simulate(P, h, torque_fn, horizon, rtol=1e-9, atol=1e-12, max_switches=200, method="DOP853"):
    """Returns dict(climbed, t_top, t_liftoff, switches)."""
    y = equilibrium(P, h)
    t, contact, switches, t_lift = 0.0, True, 0, math.nan
    e = P.r - h

    def top(t, y, *a):
        return y[0] - math.pi / 2

    top.terminal, top.direction = True, -1
    while t < horizon and switches <= max_switches:

        def floor(t, y, *a, _c=contact):
            d = e - (P.r - y[1]) * math.sin(y[0])
            return d if _c else -d

        floor.terminal, floor.direction = True, -1
        sol = solve_ivp(
            rhs,
            (t, horizon),
            y,
            method=method,
            args=(P, h, torque_fn, contact),
            events=(floor, top),
            rtol=rtol,
            atol=atol,
        )
        if sol.t_events[1].size:
            return dict(climbed=True, t_top=sol.t_events[1][0], t_liftoff=t_lift, switches=switches)
        if sol.t_events[0].size:
            t = sol.t_events[0][0]
            y = sol.y_events[0][0]
            if contact and math.isnan(t_lift):
                t_lift = t
            contact = not contact
            switches += 1
            continue
        break
    return dict(climbed=False, t_top=math.nan, t_liftoff=t_lift, switches=switches)


def min_step_torque(P, h, horizon, lo, hi, tol):
    """Bisection on the step level [N m]."""
    assert simulate(P, h, lambda t: hi, horizon)["climbed"]
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if simulate(P, h, lambda t, m=mid: m, horizon)["climbed"]:
            hi = mid
        else:
            lo = mid
    return hi
