"""The SI columns of a study's results (units in the names), converted by the cart's
`Units`: its mass, wheelbase and g are fixed, every other quantity follows from the row's
groups."""

from __future__ import annotations

import pandas as pd

from ..model.cart import CART_GROUPS, Cart

#: Group columns that get an SI twin: (group, SI column, cart key whose kind it is).
_GROUP_SI = (
    ("cx_b", "cm_behind_m", "cm_behind"),
    ("cy_b", "cm_above_m", "cm_above"),
    ("K", "k_radial_N_m", "k_radial"),
    ("K_v", "k_vertical_N_m", "k_vertical"),
    ("D", "damping_N_s_m", "damping"),
    ("I_mb2", "pitch_inertia_kg_m2", "pitch_inertia"),
    ("Jw_mb2", "wheel_inertia_kg_m2", "wheel_inertia"),
    ("preload_mgb", "preload_Nm", "preload"),
    ("v0_gb", "approach_speed_m_s", "approach_speed"),
)
#: Result columns that get an SI twin, where present: (column, SI column, kind).
_RESULT_SI = (
    ("min_torque_mgb", "min_torque_Nm", "torque"),
    ("T_mgb", "torque_Nm", "torque"),
    ("ramp_rate_mgb", "ramp_rate_Nm_s", "torque_rate"),
    ("t_liftoff", "t_liftoff_s", "time"),
    ("t_top", "t_top_s", "time"),
    ("max_compression", "max_compression_m", "length"),
    ("min_F_N", "min_F_N_N", "force"),
    # the friction model's outputs
    ("slip_time_corner", "slip_time_corner_s", "time"),
    ("slip_time_floor", "slip_time_floor_s", "time"),
    ("slip_distance_corner", "slip_distance_corner_m", "length"),
    ("slip_distance_floor", "slip_distance_floor_m", "length"),
    ("max_slip_speed", "max_slip_speed_m_s", "velocity"),
    ("slip_work", "slip_work_J", "energy"),
)


def add_dimensional_columns(df: pd.DataFrame, cart: Cart) -> pd.DataFrame:
    """`df` with SI columns for the study's cart appended (see the README's schema)."""
    u = cart.units
    r = cart.wheelbase / df["b_r"]
    d = {"step_height_m": df["h_r"] * r, "wheel_radius_m": r}
    for group, si, key in _GROUP_SI:
        d[si] = u.to_si(df[group], CART_GROUPS[key][1])
    d["static_torque_Nm"] = u.to_si(df["static_torque_mgb"], "torque")
    for col, si, kind in _RESULT_SI:
        if col in df:
            d[si] = u.to_si(df[col], kind)
    return pd.concat([df, pd.DataFrame(d)], axis=1)
