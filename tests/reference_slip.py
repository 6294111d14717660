"""An independent reference, for tests, of the step-climbing cart WITH a spinning front wheel,
Coulomb friction at both tire contacts (stick/slip) and a unilateral corner contact.

SI units, numpy/scipy only, equations of motion derived by hand (no autodiff), integrated with
scipy's `solve_ivp` and its terminal events (one regime per segment, restarted at each event).
It shares no code with `ndsweep`; it uses nothing from `tests.reference` at run time except in
`SlipCart.as_reference` (a convenience to build the no-slip reference's cart for cross-checks).

Geometry (as in shared/MODEL.md)
--------------------------------
Step corner C = origin, x forward, y up, lower floor y = -h, e = r - h.
Front wheel centre F = rho (cos th, sin th), rho = r - c (c > 0: radial tire compression at the
corner; c < 0: a gap between the tire and the corner). The rigid rear wheel's centre slides
frictionlessly at height e, so the platform angle a follows from F alone:
    sin a = (y_F - e)/b,  cos a > 0.
CM  B = F + u(a),  u(a) = (-cx cos a - cy sin a, -cx sin a + cy cos a),  u' = du/da,  u'' = -u.

Generalized coordinates q = (th, c, phi), phi the wheel's absolute spin angle, w = phi_dot
(counter-clockwise positive; rolling forward is w < 0). Integrated state
    y = (th, c, th_dot, c_dot, w) [+ motor work, friction work, damper work].

Hand derivation
---------------
Kinematics (q2 = (th, c), e_r = (cos th, sin th), e_t = (-sin th, cos th)):
    F_dot = -c_dot e_r + rho th_dot e_t = J_F q2_dot,  J_F = [[-rho s, -cos], [rho cos, -s]]
    F_dd  = J_F q2_dd + b_F,  b_F = -2 c_dot th_dot e_t - rho th_dot^2 e_r
    a_dot = y_F_dot/(b cos a) = J_a q2_dot,  J_a = J_F[1]/(b cos a)
    a_dd  = J_a q2_dd + b_a,  b_a = (b_F,y / b + a_dot^2 sin a)/cos a
    B_dot = (J_F + u' J_a) q2_dot = J_B q2_dot,  B_dd = J_B q2_dd + b_B,
    b_B   = b_F + u' b_a - u a_dot^2.
Kinetic energy  T = 1/2 m |B_dot|^2 + 1/2 I a_dot^2 + 1/2 J_w w^2, so the mass matrix is
block-diagonal:  M = diag(m J_B^T J_B + I J_a^T J_a,  J_w), and Lagrange's equations read
    M q_dd = Q - [m J_B^T b_B + I J_a b_a ; 0]  (+ friction forces, below).
Generalized forces Q (the virtual work of each force, divided by dq):
    gravity          -m g dy_B/dq2 = -m g J_B[1]
    corner normal    -F_N on c, F_N = kc c + kd c_dot, only while the corner contact is on
                     (F_N pushes F away from C along e_r and dF/dc = -e_r)
    floor normal     n dy_F/dq2 = n J_F[1], n = kv delta + kd delta_dot, delta = e - y_F,
                     while delta > 0 (n is NOT clamped: as in MODEL.md/tests/reference.py the
                     spring-damper acts, and pulls slightly, whenever delta > 0)
    motor            T (d a - d phi): T J_a on q2, -T on phi
Friction. Each contact k has a slip velocity v_k = A_k q_dot and a tangential force f_k whose
virtual work is f_k A_k dq (so its power is f_k v_k):
    corner: the tread point at C moves with v_F + w k x (C - F) = -c_dot e_r + rho (th_dot - w) e_t,
            v_c = rho (th_dot - w),  A_c = (rho, 0, -rho),  f_c = -F_T
            (virtual work -F_T rho (d th - d phi); F_T > 0 drives the climb: it is the force on
            the tire along -e_t, i.e. forward/up at the base of the step)
    floor:  the tread point at (x_F, -h) moves with x_F_dot + w d, d = r - delta = y_F + h,
            v_f = x_F_dot + w d,  A_f = (-rho sin th, -cos th, d),  f_f = F_x.
    Time derivatives: v_c_dot = A_c q_dd - c_dot (th_dot - w),
                      v_f_dot = A_f q_dd + b_F,x + w y_F_dot.
    Coulomb law, N_k the contact's normal force clamped at 0 (N_c = max(F_N, 0), N_f = max(n, 0)):
      slip (mode "slip+"/"slip-", s = +-1 = sign of v_k):  f_k = -mu_k N_k s, i.e.
            F_T = mu_c N_c s_c,  F_x = -mu_f N_f s_f  (power f_k v_k = -mu N |v| <= 0);
      stick (mode "stick"): v_k stays 0, f_k is a Lagrange multiplier. With the stick set S the
            accelerations and multipliers solve the KKT system
                [ M    -A_S^T ] [q_dd]   [Q + sum_slip A_k^T f_k]
                [ A_S   0     ] [f_S ] = [ -(A_S q_dd - v_S_dot)  ]
            (both contacts may stick together: 2 multipliers; M is positive definite, the rows
            A_c, A_f are independent, so the system is regular thanks to the radial compliance).
Energy: E = T + m g y_B + [1/2 kc c^2 if corner on] + [1/2 kv delta^2 if floor on], and
    dE/dt = T (a_dot - w)  [motor]  - F_T v_c + F_x v_f  [friction]
            - kd c_dot^2 [corner on] - kd delta_dot^2 [floor on]  [dampers],
which `simulate` integrates as three extra states.

Regimes and events (all terminal, one-sided: the direction that leaves the regime)
---------------------------------------------------------------------------------
  top           th - pi/2, decreasing                       -> stop (climbed)
  floor         delta, decreasing while on / increasing while off
  corner        g_c = min(kc c, kc c + kd c_dot) (i.e. on iff c > 0 and F_N > 0; continuous),
                decreasing while on / increasing while off (skipped if corner_unilateral=False)
  stick -> slip mu N_k -+ f_k, decreasing (only for 0 < mu_k < inf)
  slip  -> ?    v_k, crossing 0 against the slip direction (only for 0 < mu_k < inf)
At every event the friction modes are re-chosen consistently (a small enumeration, preferring
sticking): a contact whose velocity is 0 (it was sticking, its slip velocity just reached 0, or
it is fresh with |v| < 1e-12 m/s) may stick if its multiplier is inside the cone, or slip in
direction s if then s v_dot >= 0; a contact that just saturated slips in the direction that
dissipates (s = -sign f_k); a slipping contact with v != 0 keeps slipping. With mu = inf a
contact always sticks while on; when such a contact comes on with v != 0, a plastic impulse
along the tangential constraint(s) of the infinite-mu contacts that are on is applied:
    M dq_dot = A^T L,  A (q_dot + dq_dot) = 0  =>  L = -(A M^-1 A^T)^-1 A q_dot,
and the kinetic energy it removes is counted in `friction_work` (also given alone as
`impulse_work`). With mu = 0 the contact's tangential force is 0 and it has no friction events.

Model points the brief left open (choices made here):
  * When the corner separates with F_N = 0 at c > 0 (the usual case: c_dot < 0 there) the
    corner spring energy 1/2 kc c^2 leaves E discontinuously (and comes back if the contact is
    re-made at c > 0 by F_N rising through 0). That jump is returned as `switch_work` (the sum of
    E_after - E_before over those switches) so that
        E(t_end) - E(0) = motor_work + friction_work + damper_work + switch_work.
  * The floor normal force n is not clamped in the dynamics (only in the friction bound).
  * After a plastic corner impact the radial velocity may change (M couples th and c); if it
    leaves F_N <= 0 the corner is declared off again at once.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from scipy.integrate import solve_ivp

INF = math.inf
V_ZERO = 1e-12  # |v| below this [m/s] counts as "not slipping" for a fresh contact
V_DRIFT = 1e-7  # a sticking contact whose |v| exceeds this (after an impulse) is slipping
MODES = ("stick", "slip+", "slip-", "off")


class SlipCart:
    """The cart's SI parameters (attributes m, b, r, cx, cy, I, jw, kc, kv, kd, g, mu_c, mu_f)."""

    def __init__(self, m, b, r, cx, cy, inertia, kc, kv, kd, jw, mu_c, mu_f, g=9.81):
        self.m, self.b, self.r, self.cx, self.cy, self.I = m, b, r, cx, cy, inertia
        self.kc, self.kv, self.kd, self.jw, self.g = kc, kv, kd, jw, g
        self.mu_c, self.mu_f = float(mu_c), float(mu_f)

    def as_reference(self, pre=0.73, clamp=False):
        """The no-slip model's cart (tests/reference.py), with J_w on the pivoting wheel."""
        from tests.reference import Cart

        return Cart(
            self.m,
            self.b,
            self.r,
            self.cx,
            self.cy,
            self.I,
            self.kc,
            self.kv,
            self.kd,
            pre,
            self.g,
            clamp=clamp,
            jw=self.jw,
        )


# ----------------------------------------------------------------------------- kinematics
def _kin(y, P, h):
    th, c, thd, cd, w = (float(v) for v in y[:5])
    e = P.r - h
    rho = P.r - c
    s, co = math.sin(th), math.cos(th)
    xF, yF = rho * co, rho * s
    JF = np.array([[-rho * s, -co], [rho * co, -s]])
    vF = JF @ np.array([thd, cd])
    bF = np.array([2 * cd * thd * s - rho * thd**2 * co, -2 * cd * thd * co - rho * thd**2 * s])
    sa = (yF - e) / P.b
    if not abs(sa) < 1:
        raise ValueError(f"platform geometry broken: sin a = {sa}")
    ca = math.sqrt(1 - sa * sa)
    Ja = JF[1] / (P.b * ca)
    ad = float(Ja @ np.array([thd, cd]))
    ba = (bF[1] / P.b + ad**2 * sa) / ca
    u = np.array([-P.cx * ca - P.cy * sa, -P.cx * sa + P.cy * ca])
    up = np.array([P.cx * sa - P.cy * ca, -P.cx * ca - P.cy * sa])
    JB = JF + np.outer(up, Ja)
    bB = bF + up * ba - u * ad**2
    d = yF + h
    return dict(
        th=th,
        c=c,
        thd=thd,
        cd=cd,
        w=w,
        rho=rho,
        xF=xF,
        yF=yF,
        vF=vF,
        JF=JF,
        bF=bF,
        sa=sa,
        ca=ca,
        a=math.atan2(sa, ca),
        Ja=Ja,
        ad=ad,
        ba=ba,
        JB=JB,
        bB=bB,
        yB=yF + u[1],
        vB=JB @ np.array([thd, cd]),
        delta=e - yF,
        ddelta=-vF[1],
        d=d,
        A_c=np.array([rho, 0.0, -rho]),
        adot_c=-cd * (thd - w),
        v_c=rho * (thd - w),
        A_f=np.array([JF[0, 0], JF[0, 1], d]),
        adot_f=bF[0] + w * vF[1],
        v_f=vF[0] + w * d,
    )


def _mass(k, P):
    M = np.zeros((3, 3))
    M[:2, :2] = P.m * k["JB"].T @ k["JB"] + P.I * np.outer(k["Ja"], k["Ja"])
    M[2, 2] = P.jw
    return M


def _sign(mode):
    return 1.0 if mode == "slip+" else -1.0


def _solve(y, P, h, torque, cm, fm):
    """Accelerations and contact forces for the corner / floor modes (cm, fm)."""
    if cm not in MODES or fm not in MODES:
        raise ValueError(f"bad modes {cm!r}, {fm!r}")
    k = _kin(y, P, h)
    M = _mass(k, P)
    Q = np.zeros(3)
    Q[:2] = -P.m * P.g * k["JB"][1] + torque * k["Ja"]
    Q[:2] -= P.m * k["JB"].T @ k["bB"] + P.I * k["Ja"] * k["ba"]
    Q[2] = -torque
    F_N = 0.0
    n = 0.0
    if cm != "off":
        F_N = P.kc * k["c"] + P.kd * k["cd"]
        Q[1] -= F_N
    if fm != "off":
        n = P.kv * k["delta"] + P.kd * k["ddelta"]
        Q[:2] += n * k["JF"][1]
    N = {"c": max(F_N, 0.0), "f": max(n, 0.0)}
    mu = {"c": P.mu_c, "f": P.mu_f}
    A = {"c": k["A_c"], "f": k["A_f"]}
    adot = {"c": k["adot_c"], "f": k["adot_f"]}
    f = {"c": 0.0, "f": 0.0}
    stick = []
    for key, mode in (("c", cm), ("f", fm)):
        if mode == "off":
            continue
        if mode == "stick":
            stick.append(key)
        else:
            if mu[key] == INF:
                raise ValueError("a contact with mu = inf cannot slip")
            f[key] = -mu[key] * N[key] * _sign(mode) if mu[key] > 0 else 0.0
            Q += f[key] * A[key]
    ns = len(stick)
    K = np.zeros((3 + ns, 3 + ns))
    rhs = np.zeros(3 + ns)
    K[:3, :3] = M
    rhs[:3] = Q
    for i, key in enumerate(stick):
        K[:3, 3 + i] = -A[key]
        K[3 + i, :3] = A[key]
        rhs[3 + i] = -adot[key]
    sol = np.linalg.solve(K, rhs)
    qdd = sol[:3]
    for i, key in enumerate(stick):
        f[key] = sol[3 + i]
    return dict(
        k=k,
        qdd=qdd,
        F_N=F_N,
        n=n,
        N_c=N["c"],
        N_f=N["f"],
        F_T=-f["c"],
        F_x=f["f"],
        f_c=f["c"],
        f_f=f["f"],
        v_c=k["v_c"],
        v_f=k["v_f"],
        vd_c=float(A["c"] @ qdd + adot["c"]),
        vd_f=float(A["f"] @ qdd + adot["f"]),
    )


def accelerations(y, P, h, torque, corner_mode, floor_mode):
    """(th_dd, c_dd, w_dot), F_N, F_T, n, F_x for the given contact modes.

    corner_mode, floor_mode in {"stick", "slip+", "slip-", "off"}; "slip+" means the slip
    velocity (v_c = rho (th_dot - w), v_f = x_F_dot + w d) is positive. A mode other than "off"
    means the contact acts whatever the sign of its normal force: F_N = kc c + kd c_dot and the
    floor's n = kv delta + kd delta_dot are returned unclamped (0 when off); the friction bound uses
    max(., 0). F_T > 0 drives the climb; F_x is along +x on the tire.
    """
    r = _solve(y, P, h, torque, corner_mode, floor_mode)
    return r["qdd"].copy(), r["F_N"], r["F_T"], r["n"], r["F_x"]


def energy(y, P, h, corner_on, floor_on):
    """Kinetic + potential energy [J] (no motor work): 1/2 m|B_dot|^2 + 1/2 I a_dot^2
    + 1/2 J_w w^2 + m g y_B + [1/2 kc c^2 if corner_on] + [1/2 kv delta^2 if floor_on]."""
    k = _kin(y, P, h)
    E = 0.5 * P.m * k["vB"] @ k["vB"] + 0.5 * P.I * k["ad"] ** 2 + 0.5 * P.jw * k["w"] ** 2
    E += P.m * P.g * k["yB"]
    if corner_on:
        E += 0.5 * P.kc * k["c"] ** 2
    if floor_on:
        E += 0.5 * P.kv * k["delta"] ** 2
    return float(E)


def _powers(r, P, torque, cm, fm):
    k = r["k"]
    motor = torque * (k["ad"] - k["w"])
    fric = r["f_c"] * r["v_c"] + r["f_f"] * r["v_f"]
    damp = 0.0
    if cm != "off":
        damp -= P.kd * k["cd"] ** 2
    if fm != "off":
        damp -= P.kd * k["ddelta"] ** 2
    return motor, fric, damp


def _corner_gap(y, P):
    """min(kc c, F_N): > 0 iff the unilateral corner contact is (or would be) on."""
    return min(P.kc * y[1], P.kc * y[1] + P.kd * y[3])


def _delta(y, P, h):
    return (P.r - h) - (P.r - y[1]) * math.sin(y[0])


# ----------------------------------------------------------------------------- modes
def _candidates(on, mu, prev, v, why):
    """Candidate friction modes of one contact; why in {None, 'fresh', 'zero', 'slip+', 'slip-'}."""
    if not on:
        return ["off"], False
    if mu == 0:  # no tangential force: the label only follows the slip direction
        if prev in ("slip+", "slip-") and why != "fresh":
            return [prev], False
        return [("slip+" if v >= 0 else "slip-")], False
    if mu == INF:
        return ["stick"], False
    if why in ("slip+", "slip-"):
        return [why], False
    sv = "slip+" if v > 0 else "slip-"
    if why == "zero":
        return ["stick", "slip+", "slip-"], True
    if why == "fresh" or prev in ("off", None):
        return (["stick", "slip+", "slip-"], True) if abs(v) < V_ZERO else ([sv], False)
    if prev == "stick":
        return (["stick", "slip+", "slip-"], True) if abs(v) < V_DRIFT else ([sv], False)
    return [prev], False


def _choose_modes(t, y, P, h, torque_fn, corner_on, floor_on, prev, why):
    """Consistent (corner_mode, floor_mode); prev = previous modes, why = per-contact reasons."""
    T = torque_fn(t)
    k = _kin(y, P, h)
    cc, zc = _candidates(corner_on, P.mu_c, prev[0], k["v_c"], why[0])
    cf, zf = _candidates(floor_on, P.mu_f, prev[1], k["v_f"], why[1])
    combos = sorted(itertools.product(cc, cf), key=lambda mf: -sum(m == "stick" for m in mf))
    for cm, fm in combos:
        r = _solve(y, P, h, T, cm, fm)
        ok = True
        for mode, zero, mu, N, f, vd in (
            (cm, zc, P.mu_c, r["N_c"], r["f_c"], r["vd_c"]),
            (fm, zf, P.mu_f, r["N_f"], r["f_f"], r["vd_f"]),
        ):
            if mode == "stick" and mu < INF:
                ok &= abs(f) <= mu * N * (1 + 1e-9) + 1e-12
            elif mode in ("slip+", "slip-") and zero:
                ok &= _sign(mode) * vd >= -1e-12
        if ok:
            return (cm, fm), True
    # no consistent combination (a Painleve-like case): slip against the all-stick forces
    cm0 = "stick" if len(cc) > 1 else cc[0]
    fm0 = "stick" if len(cf) > 1 else cf[0]
    r = _solve(y, P, h, T, cm0, fm0)
    cm = ("slip+" if r["f_c"] < 0 else "slip-") if len(cc) > 1 else cc[0]
    fm = ("slip+" if r["f_f"] < 0 else "slip-") if len(cf) > 1 else cf[0]
    return (cm, fm), False


def _impulse(y, P, h, keys):
    """Plastic tangential impulse making v_k = 0 for the contacts in keys; returns new y."""
    k = _kin(y, P, h)
    M = _mass(k, P)
    A = np.array([k["A_c"] if key == "c" else k["A_f"] for key in keys])
    qd = np.array([k["thd"], k["cd"], k["w"]])
    Minv_At = np.linalg.solve(M, A.T)
    L = -np.linalg.solve(A @ Minv_At, A @ qd)
    qd = qd + Minv_At @ L
    y = np.array(y, dtype=float)
    y[2], y[3], y[4] = qd
    return y


# ----------------------------------------------------------------------------- simulate
class _Dense:
    def __init__(self, segs):
        self.segs = segs  # (t0, t1, OdeSolution or None, y_const)

    def __call__(self, t, full=False):
        t = float(t)
        for t0, t1, s, yc in self.segs:
            if t <= t1:
                yy = s(min(max(t, t0), t1)) if s is not None else yc
                break
        else:
            t0, t1, s, yc = self.segs[-1]
            if t > t1 + 1e-12:
                raise ValueError(f"t = {t} beyond the end {t1}")
            yy = s(t1) if s is not None else yc
        return np.array(yy if full else yy[:5])


def simulate(
    P,
    h,
    torque_fn,
    y0,
    t_end,
    rtol=1e-10,
    atol=1e-12,
    max_events=500,
    corner_unilateral=True,
    max_step=1e-3,
    method="DOP853",
):
    """Integrate from y0 = (th, c, th_dot, c_dot, w) [SI] at t = 0 to t_end (or the top).

    Contacts at t = 0: floor on iff delta > 0; corner on iff c > 0 and F_N > 0 (always on if
    corner_unilateral is False, which turns the corner into a bilateral spring-damper as in
    tests/reference.py); friction modes: stick where the slip velocity is 0 (|v| < 1e-12 m/s)
    and the multiplier is inside the cone, else slip (the enumeration of _choose_modes).

    Returns dict(t_top, t_end, y_end, events=[(t, kind)], motor_work, friction_work,
    damper_work, switch_work, impulse_work, modes=[(t, corner_mode, floor_mode)], sol,
    energy_error). sol(t) -> y (5 states) on [0, t_end]; sol(t, full=True) adds the three work
    integrals. At an event instant with a plastic impact sol gives the state before it (but an
    impact at t = 0 is already applied in sol(0)). max_step (default 1e-3 s) bounds the steps so
    that a short bounce or slip reversal cannot hide inside one step.
    The balance E(t_end) - E(0) = motor + friction + damper + switch works holds; energy_error
    is its residual.
    """
    y = np.zeros(8)
    y[:5] = np.asarray(y0, dtype=float)[:5]
    y_start = y[:5].copy()
    t = 0.0
    floor_on = _delta(y, P, h) > 0
    corner_on = (not corner_unilateral) or _corner_gap(y, P) > 0
    events, segs, modes_log = [], [], []
    switch_work = impulse_work = 0.0

    def impact_if_needed(t, y, corner_on, floor_on, fresh):
        """Impulse for the infinite-mu contacts that are on when one of them is fresh."""
        nonlocal impulse_work
        k = _kin(y, P, h)
        keys = []
        if corner_on and P.mu_c == INF:
            keys.append("c")
        if floor_on and P.mu_f == INF:
            keys.append("f")
        vs = {"c": k["v_c"], "f": k["v_f"]}
        if not any(key in fresh and abs(vs[key]) >= V_ZERO for key in keys):
            return y
        E0 = energy(y, P, h, corner_on, floor_on)
        y = y.copy()
        y = _impulse(y, P, h, keys)
        dE = energy(y, P, h, corner_on, floor_on) - E0
        impulse_work += dE
        y[6] += dE
        events.append((t, "impact " + "+".join("corner" if q == "c" else "floor" for q in keys)))
        return y

    def settle(t, y, corner_on, floor_on, prev, why, fresh):
        nonlocal switch_work
        y = impact_if_needed(t, y, corner_on, floor_on, fresh)
        if corner_unilateral and corner_on and P.kc * y[1] + P.kd * y[3] <= 0:
            corner_on = False  # an impact that reversed the radial velocity
            switch_work += -0.5 * P.kc * y[1] ** 2
            events.append((t, "corner off (after impact)"))
        modes, ok = _choose_modes(t, y, P, h, torque_fn, corner_on, floor_on, prev, why)
        if not ok:
            events.append((t, "warning: no consistent friction modes"))
        for name, old, new in (("corner", prev[0], modes[0]), ("floor", prev[1], modes[1])):
            if old is not None and old != new and "off" not in (old, new):
                events.append((t, f"{name} {old}->{new}"))
        return y, corner_on, modes

    prev = ("off" if not corner_on else None, "off" if not floor_on else None)
    y, corner_on, modes = settle(t, y, corner_on, floor_on, prev, ("fresh", "fresh"), {"c", "f"})
    modes_log.append((t, *modes))
    t_top = None
    last_fired, repeats = None, 0
    n_events = 0
    while True:
        cm, fm = modes

        def rhs(tt, Y, cm=cm, fm=fm):
            T = torque_fn(tt)
            r = _solve(Y, P, h, T, cm, fm)
            pm, pf, pd = _powers(r, P, T, cm, fm)
            return np.array([Y[2], Y[3], *r["qdd"], pm, pf, pd])

        evs, kinds = [], []

        def add(fun, direction, kind, evs=evs, kinds=kinds):
            fun.terminal, fun.direction = True, direction
            evs.append(fun)
            kinds.append(kind)

        add(lambda tt, Y: Y[0] - math.pi / 2, -1, "top")
        add(lambda tt, Y: _delta(Y, P, h), -1 if fm != "off" else 1, "floor")
        if corner_unilateral:
            add(lambda tt, Y: _corner_gap(Y, P), -1 if cm != "off" else 1, "corner")
        for key, mode, mu in (("c", cm, P.mu_c), ("f", fm, P.mu_f)):
            if mode == "off" or not (0 < mu < INF):
                continue
            if mode == "stick":
                for s in (1.0, -1.0):

                    def cone(tt, Y, key=key, s=s, mu=mu, cm=cm, fm=fm):
                        r = _solve(Y, P, h, torque_fn(tt), cm, fm)
                        N = r["N_c"] if key == "c" else r["N_f"]
                        f = r["f_c"] if key == "c" else r["f_f"]
                        return mu * N - s * f

                    # saturating with s f > 0: slip with v of sign -s (f = -mu N sign v)
                    add(cone, -1, (key, "slip-" if s > 0 else "slip+"))
            else:
                sg = _sign(mode)
                vel = (
                    (lambda tt, Y: _kin(Y, P, h)["v_c"])
                    if key == "c"
                    else (lambda tt, Y: _kin(Y, P, h)["v_f"])
                )
                add(vel, -1 if sg > 0 else 1, (key, "zero"))

        sol = solve_ivp(
            rhs,
            (t, t_end),
            y,
            method=method,
            events=evs,
            rtol=rtol,
            atol=atol,
            dense_output=True,
            max_step=max_step,
        )
        if sol.t[-1] > t:
            segs.append((t, sol.t[-1], sol.sol, None))
        if sol.status == -1:
            raise RuntimeError(sol.message)
        t_new, y_new = float(sol.t[-1]), sol.y[:, -1].copy()
        if sol.status == 0:
            t, y = t_new, y_new
            break
        fired = [
            kinds[i]
            for i, te in enumerate(sol.t_events)
            if te.size and abs(te[0] - t_new) <= 1e-14 * max(1.0, abs(t_new))
        ]
        if not fired:  # pragma: no cover - scipy should always report the terminal event
            raise RuntimeError("terminal stop without a reported event")
        # guard: the same event firing again and again at one instant means a regime that
        # leaves itself at once (a modelling inconsistency); stop loudly instead of looping
        repeats = repeats + 1 if (fired == last_fired and t_new - t <= 1e-12) else 0
        last_fired = fired
        if repeats > 5:
            raise RuntimeError(f"event {fired} repeats at t = {t_new}")
        t, y = t_new, y_new
        n_events += 1
        if "top" in fired:
            t_top = float(t)
            events.append((t, "top"))
            break
        why = [None, None]
        fresh = set()
        new_corner, new_floor = corner_on, floor_on
        for kind in fired:
            if kind == "floor":
                new_floor = not floor_on
                events.append((t, "floor on" if new_floor else "floor off"))
                if new_floor:
                    why[1] = "fresh"
                    fresh.add("f")
            elif kind == "corner":
                new_corner = not corner_on
                sw = (0.5 if new_corner else -0.5) * P.kc * max(y[1], 0.0) ** 2
                switch_work += sw
                events.append((t, "corner on" if new_corner else "corner off"))
                if new_corner:
                    why[0] = "fresh"
                    fresh.add("c")
            else:
                key, what = kind
                why[0 if key == "c" else 1] = what
        prev = (cm if new_corner else "off", fm if new_floor else "off")
        if corner_on and not new_corner:
            why[0] = None
        if floor_on and not new_floor:
            why[1] = None
        corner_on, floor_on = new_corner, new_floor
        y, corner_on, modes = settle(t, y, corner_on, floor_on, prev, why, fresh)
        modes_log.append((t, *modes))
        if n_events >= max_events:
            events.append((t, "max_events"))
            break
    if not segs:
        segs.append((0.0, t, None, y.copy()))
    dense = _Dense(segs)
    E0 = energy(y_start, P, h, *_contacts_at_start(y_start, P, h, corner_unilateral))
    E1 = energy(y, P, h, modes[0] != "off", modes[1] != "off")
    balance = E1 - E0 - y[5] - y[6] - y[7] - switch_work
    return dict(
        t_top=t_top,
        t_end=float(t),
        y_end=y[:5].copy(),
        events=events,
        motor_work=float(y[5]),
        friction_work=float(y[6]),
        damper_work=float(y[7]),
        switch_work=switch_work,
        impulse_work=impulse_work,
        modes=modes_log,
        sol=dense,
        energy_error=float(balance),
        corner_on=modes[0] != "off",
        floor_on=modes[1] != "off",
    )


def _contacts_at_start(y0, P, h, corner_unilateral):
    y0 = np.asarray(y0, dtype=float)
    return ((not corner_unilateral) or _corner_gap(y0, P) > 0), _delta(y0, P, h) > 0
