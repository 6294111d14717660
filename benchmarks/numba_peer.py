"""The strongest peer a performance-minded user would write: the paper's elastic-wheel model
(rolling about the corner, the floor spring-damper switching on and off) integrated by a
numba-compiled adaptive Dormand-Prince 5(4) loop, `prange` over the trajectories.

Everything is as in ndsweep's rolling model: the non-dimensional equations (m = b = g = 1,
hand-derived as in tests/reference.py, not ndsweep's code), the start state (ndsweep's
equilibrium under the preload, passed in), the tolerances (RMS norm of
err / (atol + rtol max(|y0|, |y1|))), the step cap, the I controller (safety 0.9, factor
0.2 to 10), and the events: the floor switch at delta = -/+ hysteresis and the top at
theta = pi/2, each located on Hairer's dense output by bisection to the same tolerance.
Numba is a benchmark-only dependency (the `bench` extra).
"""

from __future__ import annotations

import math

import numba
import numpy as np

# Dormand-Prince 5(4): nodes, stages, 5th-order weights (= a7j, FSAL), error weights, dense output
C2, C3, C4, C5 = 0.2, 0.3, 0.8, 8.0 / 9.0
A21 = 0.2
A31, A32 = 3.0 / 40.0, 9.0 / 40.0
A41, A42, A43 = 44.0 / 45.0, -56.0 / 15.0, 32.0 / 9.0
A51, A52, A53, A54 = 19372.0 / 6561.0, -25360.0 / 2187.0, 64448.0 / 6561.0, -212.0 / 729.0
A61, A62, A63 = 9017.0 / 3168.0, -355.0 / 33.0, 46732.0 / 5247.0
A64, A65 = 49.0 / 176.0, -5103.0 / 18656.0
A71, A73, A74, A75, A76 = 35.0 / 384.0, 500.0 / 1113.0, 125.0 / 192.0, -2187.0 / 6784.0, 11.0 / 84.0
E1, E3, E4 = 71.0 / 57600.0, -71.0 / 16695.0, 71.0 / 1920.0
E5, E6, E7 = -17253.0 / 339200.0, 22.0 / 525.0, -1.0 / 40.0
D1, D3, D4 = (
    -12715105075.0 / 11282082432.0,
    87487479700.0 / 32700410799.0,
    -10690763975.0 / 1880347072.0,
)
D5, D6, D7 = 701980252875.0 / 199316789632.0, -1453857185.0 / 822651844.0, 69997945.0 / 29380423.0

# the groups' places in the parameter vector
H_R, B_R, CX, CY, K, KV, D, I_MB2 = range(8)


@numba.njit(cache=True, fastmath=False)
def field(y, contact, p, torque, out):
    """dy/dt of (theta, c, theta_dot, c_dot) in floor contact or not (m = b = g = 1)."""
    th, c, thd, cd = y[0], y[1], y[2], y[3]
    r = 1.0 / p[B_R]
    e = r - p[H_R] * r
    rho = r - c
    s, co = math.sin(th), math.cos(th)
    yf = rho * s
    ydf = -cd * s + rho * thd * co
    sa = yf - e
    ca = math.sqrt(1.0 - sa * sa)
    ad = ydf / ca
    jf00, jf01, jf10, jf11 = -rho * s, -co, rho * co, -s
    bf0 = 2.0 * cd * thd * s - rho * thd * thd * co
    bf1 = -2.0 * cd * thd * co - rho * thd * thd * s
    ja0, ja1 = rho * co / ca, -s / ca
    ba = (bf1 + sa * ad * ad) / ca
    cx, cy = p[CX], p[CY]
    u0, u1 = -cx * ca - cy * sa, -cx * sa + cy * ca
    up0, up1 = cx * sa - cy * ca, -cx * ca - cy * sa
    jb00, jb01 = jf00 + up0 * ja0, jf01 + up0 * ja1
    jb10, jb11 = jf10 + up1 * ja0, jf11 + up1 * ja1
    bb0 = bf0 + up0 * ba - u0 * ad * ad
    bb1 = bf1 + up1 * ba - u1 * ad * ad
    q0 = -jb10 + torque * (ja0 - 1.0)
    q1 = -jb11 - p[K] * c - p[D] * cd + torque * ja1
    if contact:
        n = p[KV] * (e - yf) + p[D] * (-ydf)
        q0 += n * jf10
        q1 += n * jf11
    inertia = p[I_MB2]
    m00 = jb00 * jb00 + jb10 * jb10 + inertia * ja0 * ja0
    m01 = jb00 * jb01 + jb10 * jb11 + inertia * ja0 * ja1
    m11 = jb01 * jb01 + jb11 * jb11 + inertia * ja1 * ja1
    f0 = q0 - (jb00 * bb0 + jb10 * bb1) - inertia * ja0 * ba
    f1 = q1 - (jb01 * bb0 + jb11 * bb1) - inertia * ja1 * ba
    det = m00 * m11 - m01 * m01
    out[0] = thd
    out[1] = cd
    out[2] = (m11 * f0 - m01 * f1) / det
    out[3] = (m00 * f1 - m01 * f0) / det


@numba.njit(cache=True)
def _event(y, contact, p, hysteresis):
    """Both events' values, positive inside the regime: (floor, top)."""
    r = 1.0 / p[B_R]
    delta = r - p[H_R] * r - (r - y[1]) * math.sin(y[0])
    floor = (delta if contact else -delta) + hysteresis
    return floor, y[0] - math.pi / 2.0


@numba.njit(cache=True)
def _dense(r1, r2, r3, r4, r5, theta, out):
    for i in range(4):
        out[i] = r1[i] + theta * (
            r2[i] + (1.0 - theta) * (r3[i] + theta * (r4[i] + (1.0 - theta) * r5[i]))
        )


@numba.njit(cache=True)
def run(y0, p, torque, horizon, rtol, atol, dtmax, hysteresis, event_tol, max_steps, max_switches):
    """One run: (climbed, t_top, t_liftoff, switches, steps)."""
    y = y0.copy()
    k1, k2, k3, k4 = np.empty(4), np.empty(4), np.empty(4), np.empty(4)
    k5, k6, k7 = np.empty(4), np.empty(4), np.empty(4)
    ys, y1, yi = np.empty(4), np.empty(4), np.empty(4)
    r2, r3, r4, r5 = np.empty(4), np.empty(4), np.empty(4), np.empty(4)
    t, h, contact = 0.0, 1e-3, True
    switches, steps, t_lift = 0, 0, math.nan
    field(y, contact, p, torque, k1)
    while t < horizon and steps < max_steps:
        h = min(h, dtmax, horizon - t)
        for i in range(4):
            ys[i] = y[i] + h * A21 * k1[i]
        field(ys, contact, p, torque, k2)
        for i in range(4):
            ys[i] = y[i] + h * (A31 * k1[i] + A32 * k2[i])
        field(ys, contact, p, torque, k3)
        for i in range(4):
            ys[i] = y[i] + h * (A41 * k1[i] + A42 * k2[i] + A43 * k3[i])
        field(ys, contact, p, torque, k4)
        for i in range(4):
            ys[i] = y[i] + h * (A51 * k1[i] + A52 * k2[i] + A53 * k3[i] + A54 * k4[i])
        field(ys, contact, p, torque, k5)
        for i in range(4):
            ys[i] = y[i] + h * (A61 * k1[i] + A62 * k2[i] + A63 * k3[i] + A64 * k4[i] + A65 * k5[i])
        field(ys, contact, p, torque, k6)
        for i in range(4):
            y1[i] = y[i] + h * (A71 * k1[i] + A73 * k3[i] + A74 * k4[i] + A75 * k5[i] + A76 * k6[i])
        field(y1, contact, p, torque, k7)
        err = 0.0
        for i in range(4):
            ei = h * (E1 * k1[i] + E3 * k3[i] + E4 * k4[i] + E5 * k5[i] + E6 * k6[i] + E7 * k7[i])
            sc = atol + rtol * max(abs(y[i]), abs(y1[i]))
            err += (ei / sc) ** 2
        err = math.sqrt(err / 4.0)
        steps += 1
        if err > 1.0:  # rejected
            h *= max(0.2, 0.9 * err**-0.2)
            continue
        # accepted: events on this step?
        f_floor, f_top = _event(y1, contact, p, hysteresis)
        if f_floor <= 0.0 or f_top <= 0.0:
            for i in range(4):
                r2[i] = y1[i] - y[i]
                r3[i] = h * k1[i] - r2[i]
                r4[i] = r2[i] - h * k7[i] - r3[i]
                r5[i] = h * (
                    D1 * k1[i] + D3 * k3[i] + D4 * k4[i] + D5 * k5[i] + D6 * k6[i] + D7 * k7[i]
                )
            lo, hi = 0.0, 1.0  # the first crossing of min(floor, top)
            while (hi - lo) * h > event_tol:
                mid = 0.5 * (lo + hi)
                _dense(y, r2, r3, r4, r5, mid, yi)
                a, b = _event(yi, contact, p, hysteresis)
                if min(a, b) <= 0.0:
                    hi = mid
                else:
                    lo = mid
            _dense(y, r2, r3, r4, r5, hi, yi)
            a, b = _event(yi, contact, p, hysteresis)
            t = t + hi * h
            if b <= a:  # the top
                return True, t, t_lift, switches, steps
            for i in range(4):
                y[i] = yi[i]
            if contact and math.isnan(t_lift):
                t_lift = t
            contact = not contact
            switches += 1
            if switches > max_switches:
                return False, math.nan, t_lift, switches, steps
            field(y, contact, p, torque, k1)  # the field jumps: restart
            h = hi * h
            continue
        t += h
        for i in range(4):
            y[i] = y1[i]
            k1[i] = k7[i]  # FSAL
        h *= min(10.0, max(0.2, 0.9 * max(err, 1e-10) ** -0.2))
    return False, math.nan, t_lift, switches, steps


@numba.njit(cache=True, parallel=True)
def run_many(y0, p, torques, horizon, rtol, atol, dtmax, hysteresis, event_tol, max_steps, max_sw):
    """Every torque's run, `prange` over the trajectories."""
    n = torques.size
    climbed = np.zeros(n, dtype=np.bool_)
    t_top = np.full(n, np.nan)
    steps = np.zeros(n, dtype=np.int64)
    for j in numba.prange(n):
        c, tt, _, _, st = run(
            y0, p, torques[j], horizon, rtol, atol, dtmax, hysteresis, event_tol, max_steps, max_sw
        )
        climbed[j], t_top[j], steps[j] = c, tt, st
    return climbed, t_top, steps


def params(groups) -> np.ndarray:
    """The peer's parameter vector of an ndsweep `Groups` (one design)."""
    d = groups.as_dict()
    return np.array([d[k] for k in ("h_r", "b_r", "cx_b", "cy_b", "K", "K_v", "D", "I_mb2")])
