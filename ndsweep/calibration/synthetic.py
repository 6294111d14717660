"""Synthetic campaigns: measured-data tables made by the model itself with one effect
switched on, plus noise, to test that discovery finds what was hidden."""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..engine.settings import SolverSettings
from ..model.cart import Cart
from ..model.effects import EFFECTS
from .predict import FIT_SETTINGS, predict

HEIGHTS_R = (0.05, 0.12, 0.2, 0.3)  # step heights over the wheel radius
RAMP_RATES = (1.0, 3.0)  # N m/s


def synthetic_campaign(
    cart: Cart,
    effect: str | None,
    seed: int,
    sd: float = 0.04,
    value: float | None = None,
    heights_r: tuple[float, ...] = HEIGHTS_R,
    rates: tuple[float, ...] = RAMP_RATES,
    settings: SolverSettings = FIT_SETTINGS,
) -> tuple[pd.DataFrame, dict]:
    """A measured-data table made by the model with one effect switched on (None: none),
    at `value` or at a value drawn from the effect's realistic range, plus noise of sd
    [N m]. Returns (table in the data-file format, the truth as a dict)."""
    rng = np.random.default_rng(seed)
    truth = {}
    if effect is not None:
        e = EFFECTS[effect]
        truth[e.key] = float(rng.uniform(*e.typical)) if value is None else float(value)
    table = []
    for hr in heights_r:
        h = hr * cart.wheel_radius
        table.append(dict(step_height_m=h, input="step", ramp_rate_Nm_s=np.nan))
        for rate in rates:
            table.append(dict(step_height_m=h, input="ramp", ramp_rate_Nm_s=rate))
    df = pd.DataFrame(table)
    df["torque_sd_Nm"] = sd
    df["label"] = [
        f"{1e3 * r.step_height_m:.1f} mm {r.input}"
        + ("" if r.input == "step" else f" {r.ramp_rate_Nm_s:g} N m/s")
        for r in df.itertuples()
    ]
    rows = df.assign(preload_Nm=cart.preload, cart=[cart] * len(df), torque_Nm=0.0)
    clean = predict(rows, [truth], settings)[0]
    df["torque_Nm"] = clean + rng.normal(0.0, sd, len(df))
    return df, dict(effect=effect or "none", **truth)
