"""The model's prediction of measured thresholds, through the batched engine: the minimum
step torque (bisection) or the ramp threshold (torque at the last lift-off), vmapped over
all (parameter values, row) pairs of a request."""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..engine.batch import ramp_thresholds, stack, step_thresholds
from ..engine.settings import SolverSettings, ThresholdSettings
from ..errors import UserError
from ..model.cart import to_groups

BLOCK = 16  # designs per compiled call: one shape, so one compile per input type
#: Solver settings of calibration and discovery: thresholds to ~1e-3 N m, far inside any
#: measurement's sd, at a looser rtol than the studies' default.
FIT_SETTINGS = SolverSettings(rtol=1e-6)


def predict(
    rows: pd.DataFrame,
    variants: list[dict[str, float]],
    settings: SolverSettings = FIT_SETTINGS,
    thresholds: ThresholdSettings = ThresholdSettings(),
) -> np.ndarray:
    """Simulated commanded thresholds [N m], shape (len(variants), len(rows)).

    **Arguments:**
        rows: measured rows (`read_measurements`), each with its cart.
        variants: cart key -> value changes, each applied on top of each row's cart.
        settings, thresholds: the engine's settings.

    **Returns:** the thresholds, NaN where a row did not climb.
    """
    carts, heights, kinds, rates = [], [], [], []
    for v in variants:
        for row in rows.itertuples():
            carts.append(row.cart.replace(**v))
            heights.append(row.step_height_m)
            kinds.append(row.input)
            rates.append(row.ramp_rate_Nm_s)
    out = np.full(len(carts), np.nan)
    for kind in ("step", "ramp"):
        idx = [i for i, k in enumerate(kinds) if k == kind]
        if not idx:
            continue
        p = stack([to_groups(carts[i], heights[i]) for i in idx])
        settings_k = settings.for_groups(p)  # the friction model where a row needs it
        if settings_k.friction and np.any(np.asarray(p.Jw_mb2) <= 0):
            raise UserError(
                "rows with corner_friction, floor_friction or approach_speed need the "
                "cart's wheel_inertia > 0 (a massless wheel would spin up at once when it "
                "slips; the paper cart's wheel has about 8e-4 kg m^2)"
            )
        if kind == "step":
            th = step_thresholds(p, settings_k, thresholds, block=BLOCK)
        else:
            rate = np.array([carts[i].units.to_nd(rates[i], "torque_rate") for i in idx])
            th = ramp_thresholds(p, rate, settings_k, thresholds, block=BLOCK)
        out[idx] = np.array(
            [carts[i].units.to_si(t, "torque") for i, t in zip(idx, th.torque, strict=True)]
        )
    return out.reshape(len(variants), len(rows))
