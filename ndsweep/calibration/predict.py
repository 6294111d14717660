"""The model's prediction of measured thresholds, through the batched engine: the minimum
step torque (bisection) or the ramp threshold (torque at the last lift-off), vmapped over
all (parameter values, row) pairs of a request."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
import pandas as pd

from ..engine.batch import ramp_thresholds_later, step_thresholds_later
from ..engine.settings import SolverSettings, ThresholdSettings
from ..errors import UserError
from ..model.cart import Cart, batch_groups, group_values

#: Designs per compiled call: one shape (128 per device on two), so one compile per input
#: type, and large enough that each device's lane pool refills its lanes from a queue of
#: designs instead of waiting for the slowest of a few (a fit's round of 100 to 300
#: designs took 1.3x as long in blocks of 16).
BLOCK = 256
#: Solver settings of calibration and discovery: thresholds to ~1e-3 N m, far inside any
#: measurement's sd, at a looser rtol than the studies' default and twice its step cap
#: (dtmax_fraction 0.2: a contact phase, half the stiffer spring's period, still spans
#: 2.5 capped steps). The runs are cap-bound, so the wider cap takes about a fifth off a
#: discovery run; against a cap four times finer the thresholds are the same, to one
#: bisection spacing at designs whose climb is not monotone and to 6e-7 N m on ramps
#: (docs/model.md, "Discovery's solver settings", with the measurement).
FIT_SETTINGS = SolverSettings(rtol=1e-6, dtmax_fraction=0.2)
#: A coarse step search (what ranks a fit's start grid) stops this many halvings before
#: the full one. It tests the same levels as the full search's first ones, so its final
#: bracket holds the full search's threshold; that bracket is 2**5 = 32 of the full
#: search's spacings wide, and its midpoint is within 16 of them (1.46e-3 of the static
#: torque, a fifth of the 0.03 N m sd of a 16 mm step measured on the paper cart).
#: A discovery run's start grids (a third of its conditions) cost about half as much.
COARSE_HALVINGS = 5


def coarse_search(thresholds: ThresholdSettings) -> ThresholdSettings:
    """The coarse version of `thresholds`: COARSE_HALVINGS fewer halvings of the same
    bracket (at least one)."""
    halvings = max(1, thresholds.iterations - COARSE_HALVINGS)
    return dataclasses.replace(thresholds, tol=thresholds.bracket / 2.0**halvings)


@dataclasses.dataclass(frozen=True)
class Condition:
    """One experiment to predict: a cart at a step height [m] under a step or ramp input
    (ramp_rate [N m/s], NaN for a step)."""

    cart: Cart
    step_height_m: float
    input: str
    ramp_rate_Nm_s: float = math.nan


def conditions(rows: pd.DataFrame, variants: Sequence[dict[str, float]]) -> list[Condition]:
    """Every (variant, row) pair as a `Condition`, variant by variant: each variant's cart
    key changes applied on top of each row's cart."""
    return [
        Condition(row.cart.replace(**v), row.step_height_m, row.input, row.ramp_rate_Nm_s)
        for v in variants
        for row in rows.itertuples()
    ]


def _coarsely(c: Condition, groups: dict[str, float], settings: SolverSettings) -> bool:
    # (the friction model is searched in full: its coarse program would be one more
    # compile of the friction model, about two minutes on this machine)
    return c.input == "step" and not settings.for_groups(groups).friction


def searched_coarsely(c: Condition, settings: SolverSettings = FIT_SETTINGS) -> bool:
    """Whether `thresholds_of` searches condition `c` coarsely when asked to: a step input
    on the rolling model (a ramp's threshold comes from one run, the same either way)."""
    return _coarsely(c, group_values(c.cart, c.step_height_m), settings)


def thresholds_of(
    conds: Sequence[Condition],
    settings: SolverSettings = FIT_SETTINGS,
    thresholds: ThresholdSettings = ThresholdSettings(),
    hints: Sequence[float] | np.ndarray | None = None,
    coarse: Sequence[bool] | np.ndarray | None = None,
) -> np.ndarray:
    """The simulated commanded threshold [N m] of every condition, NaN where it did not
    climb: one batched search per input type and contact model (each condition runs the
    model it needs, `SolverSettings.for_groups`, whatever else is in the batch). `hints`
    [N m] (NaN: none), a guess of each condition's threshold, starts its step search
    around it (`ndsweep.engine.batch.step_thresholds`, `hint`: the same result where
    climbing is monotone in the torque, from fewer runs). Where `coarse` is true, a step
    condition's search stops COARSE_HALVINGS halvings early and gives the midpoint of its
    last bracket (rolling model only; a ramp's threshold, from one run, is the same either
    way, and so is the friction model's, searched in full)."""
    out = np.full(len(conds), np.nan)
    if hints is not None and len(hints) != len(conds):
        raise ValueError(f"{len(hints)} hints for {len(conds)} conditions")
    if coarse is not None and len(coarse) != len(conds):
        raise ValueError(f"{len(coarse)} coarse flags for {len(conds)} conditions")
    groups = [group_values(c.cart, c.step_height_m) for c in conds]
    batches: dict[tuple[str, SolverSettings, bool], list[int]] = {}
    for i, (c, g) in enumerate(zip(conds, groups, strict=True)):
        # each design's own contact model: a rolling design never runs the friction model
        # because a batch-mate needs it
        rough = coarse is not None and bool(coarse[i]) and _coarsely(c, g, settings)
        batches.setdefault((c.input, settings.for_groups(g), rough), []).append(i)
    stacked = {}
    for key, idx in batches.items():  # every check before any work is dispatched
        p = batch_groups([groups[i] for i in idx])
        if key[1].friction and np.any(np.asarray(p.Jw_mb2) <= 0):
            raise UserError(
                "rows with corner_friction, floor_friction or approach_speed need the "
                "cart's wheel_inertia > 0 (a massless wheel would spin up at once when it "
                "slips; the paper cart's wheel has about 8e-4 kg m^2)"
            )
        stacked[key] = p
    pending = []
    for (kind, settings_k, rough), idx in batches.items():
        p = stacked[kind, settings_k, rough]
        # every batch is dispatched before any is awaited: they queue on the devices
        if kind == "step":
            hint = None
            if hints is not None:
                hint = np.array([conds[i].cart.units.to_nd(hints[i], "torque") for i in idx])
            search = coarse_search(thresholds) if rough else thresholds
            later = step_thresholds_later(p, settings_k, search, block=BLOCK, hint=hint)
        else:
            rate = np.array(
                [conds[i].cart.units.to_nd(conds[i].ramp_rate_Nm_s, "torque_rate") for i in idx]
            )
            later = ramp_thresholds_later(p, rate, settings_k, thresholds, block=BLOCK)
        pending.append((idx, later, rough))
    for idx, later, rough in pending:
        th = later()
        torque = 0.5 * (th.lower + th.torque) if rough else th.torque
        out[idx] = np.array(
            [conds[i].cart.units.to_si(t, "torque") for i, t in zip(idx, torque, strict=True)]
        )
    return out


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
    sims = thresholds_of(conditions(rows, variants), settings, thresholds)
    return sims.reshape(len(variants), len(rows))
