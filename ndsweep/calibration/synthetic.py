"""Synthetic campaigns: measured-data tables made by the model itself with one effect (or a
pair, "a+b") switched on, plus noise, to test that discovery finds what was hidden."""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..engine.settings import SolverSettings
from ..model.cart import Cart
from ..model.effects import EFFECTS
from .predict import FIT_SETTINGS, Condition, predict, thresholds_of

HEIGHTS_R = (0.05, 0.12, 0.2, 0.3)  # step heights over the wheel radius
RAMP_RATES = (1.0, 3.0)  # N m/s

#: A small campaign: three heights, a step and a 1 N m/s ramp each (6 rows).
SMALL = dict(heights_r=(0.08, 0.16, 0.28), rates=(1.0,))
#: The spin inertia [kg m^2] of the paper's wheel, for campaigns of the friction model.
PAPER_WHEEL_INERTIA = 8e-4
#: (magnitude, seed) of a weak effect whose SMALL campaign of the paper cart at sd 0.03 N m
#: is ambiguous: the lab loop's start (`make bench-discover`, tests/test_plan.py). Found by
#: trying magnitudes: a little weaker and the baseline is consistent with the noise, a
#: little stronger and the effect is named at once. corner_slip's campaign has the paper
#: wheel's spin inertia.
WEAK = {
    "drivetrain_friction": (0.12, 11),
    "drivetrain_efficiency": (0.97, 11),
    "motor_lag": (0.022, 13),
    "tire_stiffening": (12.5, 11),
    "corner_slip": (2.5, 11),
}


def _label(h: float, kind: str, rate: float) -> str:
    """A row's label: "8.4 mm step", "8.4 mm ramp 1 N m/s"."""
    return f"{1e3 * h:.1f} mm {kind}" + ("" if kind == "step" else f" {rate:g} N m/s")


def synthetic_campaign(
    cart: Cart,
    effect: str | None,
    seed: int,
    sd: float = 0.04,
    value: float | dict[str, float] | None = None,
    heights_r: tuple[float, ...] = HEIGHTS_R,
    rates: tuple[float, ...] = RAMP_RATES,
    settings: SolverSettings = FIT_SETTINGS,
) -> tuple[pd.DataFrame, dict]:
    """A measured-data table made by the model with one effect switched on (None: none; a
    pair "a+b": both), at `value` (a number, or a dict by effect name) or at a value drawn
    from the effect's realistic range, plus noise of sd [N m]. Returns (table in the
    data-file format, the truth as a dict of cart keys). Conditions that do not climb
    within the bracket are left out (they have no threshold to measure)."""
    rng = np.random.default_rng(seed)
    truth = {}
    for name in [] if effect is None else effect.split("+"):
        e = EFFECTS[name]
        given = value.get(name) if isinstance(value, dict) else value
        truth[e.key] = float(rng.uniform(*e.typical)) if given is None else float(given)
    table = []
    for hr in heights_r:
        h = hr * cart.wheel_radius
        table.append(dict(step_height_m=h, input="step", ramp_rate_Nm_s=np.nan))
        for rate in rates:
            table.append(dict(step_height_m=h, input="ramp", ramp_rate_Nm_s=rate))
    df = pd.DataFrame(table)
    df["torque_sd_Nm"] = sd
    df["label"] = [_label(r.step_height_m, r.input, r.ramp_rate_Nm_s) for r in df.itertuples()]
    rows = df.assign(preload_Nm=cart.preload, cart=[cart] * len(df), torque_Nm=0.0)
    clean = predict(rows, [truth], settings)[0]
    df["torque_Nm"] = clean + rng.normal(0.0, sd, len(df))
    # a condition that does not climb within the bracket has no threshold to measure
    df = df[np.isfinite(clean)].reset_index(drop=True)
    return df, dict(effect=effect or "none", **truth)


def measure(
    cart: Cart,
    truth: dict,
    experiment: dict,
    rng: np.random.Generator,
    sd: float,
    settings: SolverSettings = FIT_SETTINGS,
) -> dict:
    """ "Measure" a proposed experiment (a dict of `plan_experiments`: step height, input,
    ramp rate, preload, mass) with the model and the hidden `truth` (cart keys), plus noise
    of sd [N m]: a row of the data-file format."""
    rate = experiment["ramp_rate_Nm_s"]
    changes = {k: v for k, v in truth.items() if k != "effect"}
    changes["preload"] = experiment["preload_Nm"]
    if "mass" in experiment:
        changes["mass"] = experiment["mass"]
    cond = Condition(
        cart.replace(**changes),
        experiment["step_height_m"],
        experiment["input"],
        np.nan if rate is None else rate,
    )
    clean = float(thresholds_of([cond], settings)[0])
    row = dict(
        step_height_m=cond.step_height_m,
        input=cond.input,
        ramp_rate_Nm_s=cond.ramp_rate_Nm_s,
        preload_Nm=experiment["preload_Nm"],
        torque_Nm=clean + float(rng.normal(0.0, sd)),
        torque_sd_Nm=sd,
        label=_label(cond.step_height_m, cond.input, cond.ramp_rate_Nm_s) + " (planned)",
    )
    if "mass" in experiment:
        row["mass"] = experiment["mass"]
    return row
