"""Time series of one run (what the paper's Figs. 4-6 plot; docs/model.md, "Regimes and events").

The same segment step as `simulate` runs here from Python, one compiled call per segment,
with the accepted steps saved; derived quantities are then evaluated at every saved state.
The start, the segment step and the run's summary are stored programs (`ndsweep.engine.
stored`), so a warm `ndsweep simulate` neither traces the integrator nor imports it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from ..model.energy import gravity_energy, kinetic_energy, spring_energy
from ..model.geometry import centre_of_mass, floor_penetration, platform_angle
from ..model.groups import Groups
from ..model.inputs import applied_torque
from ..model.physics import accelerations, corner_forces, floor_force
from ..model.units import Units
from ..types import Scalar
from .batch import _slice, pad
from .results import RunResult
from .settings import SolverSettings
from .stored import StoredJit

#: Non-dimensional trajectory columns and (kind of quantity, SI column name).
TRAJECTORY_COLUMNS = {
    "t": ("time", "t_s"),
    "theta": ("angle", "theta_rad"),
    "c": ("length", "c_m"),
    "delta": ("length", "delta_m"),
    "contact": ("none", "contact"),
    "alpha": ("angle", "alpha_rad"),
    "torque": ("torque", "torque_Nm"),
    "F_N": ("force", "F_N_N"),
    "F_T": ("force", "F_T_N"),
    "mu_c": ("none", "mu_c"),
    "Fy_radial": ("force", "Fy_radial_N"),
    "Fy_tangential": ("force", "Fy_tangential_N"),
    "Fy_floor": ("force", "Fy_floor_N"),
    "E_kinetic": ("energy", "E_kinetic_J"),
    "E_spring": ("energy", "E_spring_J"),
    "E_gravity": ("energy", "E_gravity_J"),
    "x_B": ("length", "x_B_m"),
    "y_B": ("length", "y_B_m"),
}
#: The friction model's extra columns (docs/model.md, "Contacts with friction").
FRICTION_COLUMNS = {
    "omega": ("angular_rate", "omega_rad_s"),
    "corner_mode": ("none", "corner_mode"),
    "floor_mode": ("none", "floor_mode"),
    "F_x": ("force", "F_x_N"),
    "v_corner": ("velocity", "v_corner_m_s"),
    "v_floor": ("velocity", "v_floor_m_s"),
}
#: Names of the corner and floor modes in the columns `corner_mode` and `floor_mode`.
CORNER_MODE_NAMES = ("stick", "slip+", "slip-", "off")
FLOOR_MODE_NAMES = ("stick", "slip+", "slip-")


def _start(p, torque_input, settings):
    from .integrate import initial_state

    return initial_state(p, torque_input, settings)


def _segment(state, p, torque_input, horizon, settings):
    from .integrate import advance

    return advance(state, p, torque_input, horizon, settings, save_steps=True)


def _summary(state, p):
    from .integrate import final_result

    return final_result(state, p)


#: The stored programs of a time series: its start state, one segment (a chunk of the run,
#: its accepted steps saved) and the run's summary. The states travel as numpy arrays of
#: fixed types, so every segment, the first one too, runs the one program.
_PROGRAMS = {
    name: StoredJit(f"trajectory_{name}", fn, needs=("ndsweep.engine.integrate",))
    for name, fn in (("start", _start), ("segment", _segment), ("summary", _summary))
}


def _columns(t, y, contact, p, torque, corner, floor, energies):
    """The `TRAJECTORY_COLUMNS` of one state, given its corner forces (F_N, F_T, mu_c),
    vertical floor force and energies (kinetic, spring, gravity)."""
    q, theta = y[:2], y[0]
    fn, ft, mu = corner
    b = centre_of_mass(q, p)
    return dict(
        t=t,
        theta=theta,
        c=y[1],
        delta=floor_penetration(q, p),
        contact=contact.astype(jnp.float64),
        alpha=platform_angle(q, p),
        torque=torque,
        F_N=fn,
        F_T=ft,
        mu_c=mu,
        Fy_radial=fn * jnp.sin(theta),
        Fy_tangential=-ft * jnp.cos(theta),
        Fy_floor=floor,
        E_kinetic=energies[0],
        E_spring=energies[1],
        E_gravity=energies[2],
        x_B=b[0],
        y_B=b[1],
    )


def _derived(t, y, contact, p, torque_input):
    def one(t, y, contact):
        q, qd = y[:2], y[2:]
        torque = applied_torque(p, torque_input, t)
        theta_ddot = accelerations(t, y, p, torque, contact)[0]
        fn, ft, mu = corner_forces(y, torque, p, theta_ddot)
        energies = (kinetic_energy(y, p), spring_energy(y, p, contact), gravity_energy(y, p))
        return _columns(
            t, y, contact, p, torque, (fn, ft, mu), floor_force(q, qd, p, contact), energies
        )

    return jax.vmap(one)(t, y, contact)


def _derived_friction(t, y, contact, corner, floor_mode, p, torque_input):
    from ..model.contact import CORNER_OFF, contact_dynamics, contact_energy

    def one(t, y, contact, corner, floor_mode):
        torque = applied_torque(p, torque_input, t)
        dyn = contact_dynamics(y, p, torque, contact, corner, floor_mode)
        on = corner != CORNER_OFF
        e_total = contact_energy(y, p, contact, on)
        e_gravity = gravity_energy(y, p)
        e_kinetic = contact_energy(y, p, False, False) - e_gravity
        mu = jnp.where(dyn.F_N > 0, dyn.F_T / jnp.where(dyn.F_N > 0, dyn.F_N, 1.0), 0.0)
        energies = (e_kinetic, e_total - e_kinetic - e_gravity, e_gravity)
        return dict(
            **_columns(t, y, contact, p, torque, (dyn.F_N, dyn.F_T, mu), dyn.n, energies),
            omega=y[4],
            corner_mode=corner.astype(jnp.float64),
            floor_mode=floor_mode.astype(jnp.float64),
            F_x=dyn.F_x,
            v_corner=dyn.v_c,
            v_floor=dyn.v_f,
        )

    return jax.vmap(one)(t, y, contact, corner, floor_mode)


def _derived_rows(t, y, contact, corner, floor_mode, p, torque_input, *, friction):
    if friction:
        return _derived_friction(t, y, contact, corner, floor_mode, p, torque_input)
    return _derived(t, y, contact, p, torque_input)


#: The derived columns at every saved state, a stored program too (it was traced in every
#: process: about 0.4 s of a warm `ndsweep simulate`), run on blocks of `_ROWS` rows, the
#: last one padded: one program serves every length of series, and a row's numbers do not
#: depend on the series' length (XLA's program for another number of rows may round
#: differently: the last bit of E_kinetic in 11 of 533 rows, between batches of 533 and 256).
_DERIVED = StoredJit("trajectory_derived", _derived_rows, needs=("ndsweep.model.contact",))
_ROWS = 256


def _derived_columns(
    t: np.ndarray,
    y: np.ndarray,
    flags: np.ndarray,
    p: Groups,
    torque_input: Callable,
    friction: bool,
) -> dict:
    """`_derived_rows` of the rows (t, y, flags: contact, corner and floor modes), in blocks
    of `_ROWS`, the last padded with copies of the last row (`batch.pad`), which are
    dropped again."""
    n = t.size
    if n == 0:  # no rows: one block of zeros computes the columns' shapes, then none is kept
        t, y, flags = np.zeros(1), np.zeros((1, y.shape[1])), np.zeros((1, 3), np.int64)
    rows = (t, y, flags[:, 0].astype(bool), flags[:, 1].astype(np.int32),
            flags[:, 2].astype(np.int32))  # fmt: skip
    size = -(-t.size // _ROWS) * _ROWS
    rows = pad(rows, size)
    parts = [
        _DERIVED(*_slice(rows, i, i + _ROWS), p, torque_input, friction=friction)
        for i in range(0, size, _ROWS)
    ]
    return {c: np.concatenate([np.asarray(part[c]) for part in parts])[:n] for c in parts[0]}


def trajectory(
    p: Groups,
    torque_input: Callable,
    horizon: Scalar,
    settings: SolverSettings = SolverSettings(),
    *,
    to_horizon: bool = True,
) -> tuple[pd.DataFrame, RunResult]:
    """Integrate one design and return its time series (non-dimensional columns, see
    `TRAJECTORY_COLUMNS`) with the run's summary. At a floor-contact switch the series has
    two rows at the same time, the end of one regime and the start of the next.

    With `to_horizon` (the default) a run that provably cannot climb still goes on to the
    horizon (`settings.energy_stop` is turned off), so the series shows the whole motion.
    """
    if to_horizon:
        settings = dataclasses.replace(settings, energy_stop=False)
    until = np.asarray(horizon, dtype=np.float64)  # one program for floats and arrays
    state = _PROGRAMS["start"](p, torque_input, settings=settings)
    ts, ys, flags = [], [], []
    while not bool(state.done):
        contact = (bool(state.contact), int(state.corner), int(state.floor_mode))
        state, ((t_steps, y_steps), _) = _PROGRAMS["segment"](
            state, p, torque_input, until, settings=settings
        )
        t_end = float(state.t)  # the chunk's end as the run sees it (event time or last step)
        t_all = np.append(np.asarray(t_steps), t_end)
        y_all = np.vstack([np.asarray(y_steps), np.asarray(state.y)[None]])
        keep = np.isfinite(t_all) & (t_all <= t_end)
        t_all, y_all = t_all[keep], y_all[keep]
        _, first = np.unique(t_all[::-1], return_index=True)  # keep the end point's row
        first = np.sort(t_all.size - 1 - first)
        ts.append(t_all[first])
        ys.append(y_all[first])
        flags.append(np.tile(np.array(contact, dtype=np.int64), (first.size, 1)))
    if not ts:  # no equilibrium: nothing was integrated
        ts, ys = [np.zeros(1)], [np.asarray(state.y)[None]]
        flags = [np.array([[1, int(state.corner), int(state.floor_mode)]])]
    t_cat, y_cat, f_all = (np.concatenate(a) for a in (ts, ys, flags))
    friction = bool(settings.friction)
    cols = _derived_columns(t_cat, y_cat, f_all, p, torque_input, friction)
    names = {**TRAJECTORY_COLUMNS, **FRICTION_COLUMNS} if friction else TRAJECTORY_COLUMNS
    df = pd.DataFrame({k: cols[k] for k in names})
    df["contact"] = df["contact"].astype(bool)
    return df, _PROGRAMS["summary"](state, p)


def trajectory_to_si(df: pd.DataFrame, units: Units, t_offset: float = 0.0) -> pd.DataFrame:
    """A non-dimensional trajectory in SI units (column names carry the units).

    **Arguments:**
        df: the output of `trajectory`.
        units: the cart's units (`cart.units`).
        t_offset: shifts time [s], e.g. 3.0 to match the paper's plots (step at 3 s).
    """
    out = pd.DataFrame()
    for col, (kind, si_name) in {**TRAJECTORY_COLUMNS, **FRICTION_COLUMNS}.items():
        if col in df:
            out[si_name] = units.to_si(df[col], kind)
    out["t_s"] += t_offset
    return out
