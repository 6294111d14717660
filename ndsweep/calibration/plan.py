"""The next experiment: where the leading models' predictions lie furthest apart.

When the data cannot decide between models, every leader is a fitted cart a sweep away.
`plan_experiments` predicts each leader's threshold at every condition a lab can set (step
height, step or ramp input, ramp rate, preload, and payload if the data vary the mass),
at its fitted parameters and at draws from their uncertainty, in one batched engine call,
and ranks the conditions by how far apart the leaders' predictions are, in units of the
measurement's sd with the models' own uncertainty added:

    separation(i, j) = |m_i - m_j| / sqrt(sd^2 + s_i^2 + s_j^2),

m the prediction at the fitted values and s the spread over the draws. A condition's
score is its smallest separation over the pairs of leaders: a measurement there tells each
leader from every other. Conditions with a doubtful starting state
(`ndsweep.model.plausibility`), or where a leader does not climb, are left out.
"""

from __future__ import annotations

import itertools
import math
import warnings
from collections.abc import Sequence

import numpy as np
import pandas as pd

from ..engine.settings import SolverSettings
from ..model.cart import CART_KEYS, Cart, to_groups
from ..model.plausibility import check_start
from .fitting import Fit
from .predict import FIT_SETTINGS, Condition, thresholds_of

HEIGHTS_R = tuple(np.round(np.linspace(0.04, 0.36, 9), 3))  # step heights over r
RAMP_RATES = (0.5, 1.0, 2.0, 4.0)  # N m/s, joined by the data's own
DRAWS = 8  # parameter draws per leader
PAYLOAD = 1.25  # a heavier payload to try, times the heaviest mass in the data
TOP = 5  # conditions reported


def experiment_settings(c: Condition, base: Cart) -> dict:
    """A condition as the settings of a proposed experiment (the keys of `plan_experiments`'
    dicts): step height, input, ramp rate (None for a step), preload, and the mass where it
    differs from `base`'s."""
    out = dict(
        step_height_m=c.step_height_m,
        input=c.input,
        ramp_rate_Nm_s=None if c.input == "step" else c.ramp_rate_Nm_s,
        preload_Nm=c.cart.preload,
    )
    if c.cart.mass != base.mass:
        out["mass"] = c.cart.mass
    return out


def candidate_conditions(rows: pd.DataFrame, cart: Cart) -> list[Condition]:
    """The conditions a lab can set: step heights (a grid over h/r and the data's own),
    a step or a ramp (at the data's rates and a grid), the data's preloads and the
    cart's, and, where the data vary the mass, those masses and a heavier payload; only
    those with a plausible starting state. A cart key that every row sets alike (a column
    of the data) holds for every condition."""
    # what every row shares (a cart-key column such as approach_speed) holds for the plan too
    shared = {}
    for k in CART_KEYS:
        values = {float(getattr(c, k)) for c in rows.cart}
        if k not in ("preload", "mass") and len(values) == 1:
            shared[k] = values.pop()
    cart = cart.replace(**shared)
    r = cart.wheel_radius
    heights = sorted({round(float(h) * r, 6) for h in HEIGHTS_R} | set(rows.step_height_m))
    rates = sorted(set(RAMP_RATES) | {float(x) for x in rows.ramp_rate_Nm_s if x > 0})
    preloads = sorted({cart.preload, *(float(c.preload) for c in rows.cart)})
    masses = sorted({float(c.mass) for c in rows.cart})
    if len(masses) > 1:
        masses.append(PAYLOAD * masses[-1])
    inputs = [("step", math.nan)] + [("ramp", x) for x in rates]
    out = []
    for h, (kind, rate), pre, m in itertools.product(heights, inputs, preloads, masses):
        c = cart.replace(preload=pre, mass=m)
        if h >= r or check_start(to_groups(c, h).as_dict(), units=c.units):
            continue
        out.append(Condition(c, h, kind, rate))
    return out


def _draws(f: Fit, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """The fitted point and n draws of the parameters from their (linearised) covariance,
    kept inside the fit's bounds."""
    lo = np.array([p.lo for p in f.params])
    hi = np.array([p.hi for p in f.params])
    cov = f.cov_u if f.cov_u.shape == (f.k, f.k) else np.diag(f.sigma_u**2)
    z = rng.multivariate_normal(np.zeros(f.k), cov, size=n, method="eigh")
    return [f.u, *(np.clip(f.u + zi, lo, hi) for zi in z)]


def _variant(f: Fit, u: np.ndarray) -> dict[str, float]:
    return {p.key: p.value(x) for p, x in zip(f.params, u, strict=True)}


def plan_experiments(
    rows: pd.DataFrame,
    cart: Cart,
    leaders: Sequence[Fit],
    settings: SolverSettings = FIT_SETTINGS,
    sd: float | None = None,
    draws: int = DRAWS,
    top: int = TOP,
    seed: int = 0,
) -> list[dict]:
    """The `top` conditions that best tell the `leaders` apart, best first: the best of
    each (input type, step height), so that the list offers different experiments, not
    one step at five ramp rates.

    **Arguments:**
        rows: the measured rows (`read_measurements`): their conditions join the grid.
        cart: the cart of the experiments (each leader's fitted values go on top).
        leaders: the fits to tell apart (at least two).
        settings: the engine's settings.
        sd: the sd [N m] of the new measurement (default: the median of the data's).
        draws, seed: parameter draws per leader, and their random seed (fixed: the plan is
            deterministic).

    **Returns:** one dict per condition: its settings (`step_height_m`, `input`,
    `ramp_rate_Nm_s`, `preload_Nm`, and `mass` if not the cart's), `predicted` (per leader:
    `torque_Nm` at the fitted values and `spread_Nm` over the draws), `separation_sd`
    (the smallest over pairs of leaders), `pair` (the two leaders closest there) and
    `sd_Nm` (the measurement sd assumed).
    """
    if len(leaders) < 2:
        raise ValueError("plan_experiments needs at least two leaders")
    sd = float(np.median(rows.torque_sd_Nm)) if sd is None else sd
    conds = candidate_conditions(rows, cart)
    rng = np.random.default_rng(seed)
    points = [_draws(f, draws, rng) for f in leaders]
    batch = [
        Condition(c.cart.replace(**_variant(f, u)), c.step_height_m, c.input, c.ramp_rate_Nm_s)
        for f, us in zip(leaders, points, strict=True)
        for u in us
        for c in conds
    ]
    sims = thresholds_of(batch, settings).reshape(len(leaders), draws + 1, len(conds))
    nominal = sims[:, 0, :]
    with warnings.catch_warnings():  # a condition where no draw climbs: NaN, left out below
        warnings.simplefilter("ignore", RuntimeWarning)
        spread = np.nanstd(sims[:, 1:, :], axis=1)
    usable = np.all(np.isfinite(nominal), axis=0) & np.all(
        np.sum(np.isfinite(sims[:, 1:, :]), axis=1) * 2 >= draws, axis=0
    )
    scores = np.full(len(conds), -np.inf)
    closest: list[tuple[int, int]] = [(0, 1)] * len(conds)
    for j in np.flatnonzero(usable):
        seps = {
            (a, b): abs(nominal[a, j] - nominal[b, j])
            / math.sqrt(sd**2 + spread[a, j] ** 2 + spread[b, j] ** 2)
            for a, b in itertools.combinations(range(len(leaders)), 2)
        }
        closest[j] = min(seps, key=lambda k: seps[k])
        scores[j] = seps[closest[j]]
    order: list[int] = []
    seen: set[tuple[str, float]] = set()
    for j in np.argsort(-scores, kind="stable"):  # the best of each (input, step height)
        key = (conds[j].input, conds[j].step_height_m)
        if usable[j] and key not in seen and len(order) < top:
            seen.add(key)
            order.append(int(j))
    return [
        dict(
            **experiment_settings(conds[j], cart),
            predicted={
                f.name: dict(torque_Nm=float(nominal[i, j]), spread_Nm=float(spread[i, j]))
                for i, f in enumerate(leaders)
            },
            separation_sd=float(scores[j]),
            pair=[leaders[closest[j][0]].name, leaders[closest[j][1]].name],
            sd_Nm=sd,
        )
        for j in order
    ]


def condition_text(e: dict) -> str:
    """A proposed experiment's settings in words, e.g. "a ramp input at 2 N m/s at 3.0 mm,
    preload 0.73 N m"."""
    what = (
        "a step input" if e["input"] == "step" else f"a ramp input at {e['ramp_rate_Nm_s']:g} N m/s"
    )
    extra = f", mass {e['mass']:.3g} kg" if "mass" in e else ""
    extra += f", preload {e['preload_Nm']:.3g} N m" if e["preload_Nm"] else ""
    return f"{what} at {1e3 * e['step_height_m']:.1f} mm{extra}"


def describe(e: dict) -> str:
    """One sentence for a proposed experiment, e.g. "measure a step input at 4.0 mm:
    drivetrain_friction predicts 1.86 N m, drivetrain_efficiency 1.72 N m, 4.7 sd apart"."""
    preds = [f"{name} {p['torque_Nm']:.2f} N m" for name, p in e["predicted"].items()]
    preds[0] = preds[0].replace(" ", " predicts ", 1)
    return (
        f"measure {condition_text(e)}: {', '.join(preds)}; the closest two "
        f"({' and '.join(e['pair'])}) {e['separation_sd']:.1f} sd apart"
    )
