"""Calibration and discrepancy discovery against measured thresholds.

A campaign is a table of measured thresholds (see `_data.read_measurements`). The model's
prediction for a row is the minimum step torque (bisection) or the ramp threshold (torque
at the last lift-off), computed by the sweep engine's compiled chunk functions, vmapped
over all (parameter values, row) pairs of a request.

Fits are bounded weighted least squares (scipy's trust-region reflective) in z-units,
z = (simulated - measured)/sd, started from the best point of a coarse grid (the thresholds
are not smooth in every parameter, MODEL.md), with Jacobians from batched forward
differences. Leave-one-condition-out prediction errors use the leverage of the linearised
fit at the optimum (the PRESS residual z_i/(1 - h_ii), exact for a linear model), which
costs no refits; the leverages carry a weak prior on the parameters (see `fit`).
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from scipy import optimize, stats

from ._cart import CART_KEYS, Cart, to_groups
from ._errors import UserError
from ._integrate import SolverSettings
from ._sweep import chunk_function, lane_multiple
from ._thresholds import ramp_horizon
from .effects import EFFECTS, Effect

BLOCK = 16  # lanes per compiled call: one shape, so one compile per input type
STEP_HORIZON_S = 3.0
REL_TOL = 1e-4  # bisection tolerance, of the static torque
#: Solver settings of calibration and discovery: thresholds to ~1e-3 N m, far inside any
#: measurement's sd, at a looser rtol than the studies' default.
FIT_SETTINGS = SolverSettings(rtol=1e-6)
MISS_Z = 50.0  # the residual of a row that does not climb within the bracket
_FIT_KEYS = {k for k, (unit, _) in CART_KEYS.items() if k not in ("gravity",)}
_EFFECT_KEYS = {e.key: e for e in EFFECTS.values()}


# ----------------------------------------------------------------------------- predictions
def _run_blocks(kind_input: str, groups: list, rates: np.ndarray, horizons: np.ndarray, settings):
    fn = chunk_function("min_torque", kind_input, settings, REL_TOL, 1.5)
    out = np.empty(len(groups))
    block = -(-BLOCK // lane_multiple()) * lane_multiple()
    for start in range(0, len(groups), block):
        sl = slice(start, min(start + block, len(groups)))
        g = groups[sl]
        pad = block - len(g)
        g = g + [g[-1]] * pad
        batch = jax.tree.map(lambda *xs: jnp.asarray(np.stack(xs)), *g)
        r = np.concatenate([rates[sl], np.full(pad, rates[sl][-1])])
        h = np.concatenate([horizons[sl], np.full(pad, horizons[sl][-1])])
        res = fn(batch, jnp.zeros(block), jnp.asarray(r), jnp.asarray(h))
        out[sl] = np.asarray(res["min_torque"])[: sl.stop - sl.start]
    return out


def predict(rows: pd.DataFrame, variants: list[dict], settings=FIT_SETTINGS) -> np.ndarray:
    """Simulated commanded thresholds [N m], shape (len(variants), len(rows)): each variant
    (cart key -> value) applied on top of each row's cart. NaN where it did not climb."""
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
        groups = [to_groups(carts[i], heights[i]) for i in idx]
        if kind == "step":
            rate = np.zeros(len(idx))
            hz = np.array([STEP_HORIZON_S / carts[i].time_unit for i in idx])
        else:
            rate = np.array([rates[i] / carts[i].torque_unit * carts[i].time_unit for i in idx])
            hz = np.array([float(ramp_horizon(g, r)) for g, r in zip(groups, rate, strict=True)])
        torque = _run_blocks(kind, groups, rate, hz, settings)
        out[idx] = torque * np.array([carts[i].torque_unit for i in idx])
    return out.reshape(len(variants), len(rows))


# ----------------------------------------------------------------------------- parameters
@dataclasses.dataclass(frozen=True)
class Param:
    """A fitted cart key, in fit coordinates u: log(value/start) for cart parameters,
    the value itself for an effect."""

    key: str
    start: float
    lo: float
    hi: float
    log: bool
    grid: tuple[float, ...]  # in u
    step: float  # forward-difference step in u

    def value(self, u):
        return self.start * math.exp(u) if self.log else float(u)

    def sigma(self, u, su):
        return self.value(u) * su if self.log else su

    @property
    def unit(self):
        return CART_KEYS[self.key][0]


def make_param(cart: Cart, key: str) -> Param:
    if key in _EFFECT_KEYS:
        e: Effect = _EFFECT_KEYS[key]
        span = e.bounds[1] - e.bounds[0]
        return Param(key, e.neutral, *e.bounds, False, e.grid, 0.02 * span)
    if key not in _FIT_KEYS:
        raise UserError(
            f"--free: '{key}' is not a cart key (known: {', '.join(sorted(_FIT_KEYS))})"
        )
    v0 = float(getattr(cart, key))
    if not v0 > 0:
        raise UserError(f"--free: '{key}' is {v0} in the cart; only positive keys can be fitted")
    g = tuple(np.log(np.geomspace(0.4, 2.5, 5)))
    # a wide difference step: k_v moves thresholds little, and bisection quantises them
    return Param(key, v0, math.log(0.2), math.log(5.0), True, g, 0.25)


@dataclasses.dataclass
class Fit:
    """A calibrated model: parameter values with 1-sigma uncertainties, residuals, scores."""

    name: str  # "baseline" or the effect's name
    params: list[Param]
    u: np.ndarray
    sigma_u: np.ndarray
    simulated: np.ndarray
    z: np.ndarray
    z_cv: np.ndarray
    chi2: float
    n: int

    @property
    def k(self):
        return len(self.params)

    @property
    def dof(self):
        return self.n - self.k

    @property
    def values(self):
        return {p.key: p.value(u) for p, u in zip(self.params, self.u, strict=True)}

    @property
    def sigmas(self):
        return {
            p.key: p.sigma(u, s) for p, u, s in zip(self.params, self.u, self.sigma_u, strict=True)
        }

    @property
    def aicc(self):
        d = self.n - self.k - 1
        return self.chi2 + 2 * self.k + (2 * self.k * (self.k + 1) / d if d > 0 else math.inf)

    @property
    def bic(self):
        return self.chi2 + self.k * math.log(self.n)

    @property
    def gap(self):
        return float(np.sqrt(np.mean(self.z**2)))

    @property
    def gap_cv(self):
        return float(np.sqrt(np.mean(self.z_cv**2)))

    @property
    def p_value(self):
        return float(stats.chi2.sf(self.chi2, self.dof)) if self.dof > 0 else float("nan")

    def as_dict(self):
        return dict(
            name=self.name,
            parameters={
                p.key: dict(value=self.values[p.key], sigma=self.sigmas[p.key], unit=p.unit)
                for p in self.params
            },
            chi2=self.chi2,
            dof=self.dof,
            p_value=self.p_value,
            aicc=self.aicc,
            bic=self.bic,
            gap=self.gap,
            cv_error=self.gap_cv,
        )


def _z(rows, sim):
    z = (sim - rows.torque_Nm.to_numpy()) / rows.torque_sd_Nm.to_numpy()
    return np.where(np.isfinite(z), z, MISS_Z)


def fit(
    rows: pd.DataFrame,
    cart: Cart,
    keys: list[str],
    name="baseline",
    settings=FIT_SETTINGS,
    around: Fit | None = None,
):
    """Bounded weighted least squares of the cart keys `keys` to the rows' thresholds."""
    params = [make_param(cart, k) for k in keys]
    n = len(rows)
    if n < len(params):
        raise UserError(
            f"fewer data rows ({n}) than free parameters ({len(params)}: {', '.join(keys)})"
        )

    def variant(u):
        return {p.key: p.value(x) for p, x in zip(params, u, strict=True)}

    def residuals(us):
        return [_z(rows, s) for s in predict(rows, [variant(u) for u in us], settings)]

    # Coarse grid first, over every parameter; given `around` (a fit of some of them), its
    # fitted values join their grids. (A narrower grid around them is not enough: the
    # thresholds have several local minima in k_v.)
    fixed = {} if around is None else dict(zip(around.values, around.u, strict=True))
    axes = [tuple(p.grid) + ((fixed[p.key],) if p.key in fixed else ()) for p in params]
    grid = [np.array(u) for u in itertools.product(*axes)]
    zs = residuals(grid)
    order = np.argsort([np.sum(z**2) for z in zs])
    lo = np.array([p.lo for p in params])
    hi = np.array([p.hi for p in params])
    steps = np.array([p.step for p in params])
    cache = {}

    def evaluate(u):
        """z at u and the forward-difference Jacobian there, in one batch."""
        key = tuple(np.round(u, 12))
        if key not in cache:
            h = np.where(u + steps <= hi, steps, -steps)  # backward at the upper bound
            pts = [u] + [u + np.eye(len(u))[i] * h[i] for i in range(len(u))]
            z0, *cols = residuals(pts)
            cache[key] = (
                z0,
                np.column_stack([(c - z0) / hi_ for c, hi_ in zip(cols, h, strict=True)]),
            )
        return cache[key]

    def fun(u):
        return evaluate(u)[0]

    def jac(u):
        return evaluate(u)[1]

    def solve(u0, nfev):
        return optimize.least_squares(
            fun,
            np.clip(u0, lo, hi),
            jac=jac,
            bounds=(lo, hi),
            x_scale=steps,
            max_nfev=nfev,
            method="trf",
        )

    sol = solve(grid[order[0]], 10)
    # The thresholds are rugged in the first parameter (k_v, MODEL.md): scan it on a finer
    # line through the fit, the others held, and polish again from a clearly better point.
    if params[0].log:
        line = [sol.x.copy() for _ in range(9)]
        for u, d in zip(line, np.log(np.geomspace(0.4, 2.5, 9)), strict=True):
            u[0] = np.clip(sol.x[0] + d, lo[0], hi[0])
        chi2_line = [float(np.sum(z**2)) for z in residuals(line)]
        j = int(np.argmin(chi2_line))
        if chi2_line[j] < float(np.sum(sol.fun**2)) - 0.5:
            again = solve(line[j], 8)
            if np.sum(again.fun**2) < np.sum(sol.fun**2):
                sol = again
    u = sol.x
    z = fun(u)
    J = jac(u)
    jtj = J.T @ J
    cov = np.linalg.pinv(jtj)
    chi2 = float(np.sum(z**2))
    dof = n - len(params)
    scale = max(1.0, chi2 / dof) if dof > 0 else 1.0  # widen by the misfit, never narrow
    sigma_u = np.sqrt(np.maximum(np.diag(cov), 0.0) * scale)
    # Leverages for the leave-one-out errors, with a weak prior (a quarter of each
    # parameter's bounds as 1 sigma): a parameter that one row alone determines (k_v often
    # is) would otherwise give that row a leverage of 1 and an infinite PRESS residual.
    prior = np.diag(1.0 / (0.25 * (hi - lo)) ** 2)
    lev = np.clip(np.einsum("ij,jk,ik->i", J, np.linalg.inv(jtj + prior), J), 0.0, 0.999)
    sim = rows.torque_Nm.to_numpy() + z * rows.torque_sd_Nm.to_numpy()
    return Fit(name, params, u, sigma_u, sim, z, z / (1.0 - lev), chi2, n)


# ----------------------------------------------------------------------------- discovery
CONSISTENT_P = 0.01  # baseline p-value above which the data need no new effect
BEATS_BASELINE = 10.0  # information-criterion margin over the baseline
BEATS_RUNNER_UP = 4.0  # and over the runner-up


def trends(rows: pd.DataFrame, z: np.ndarray) -> dict:
    """Where the residuals z disagree: rows beyond 2 sigma, and the trends of z against step
    height (per input), input type and ramp rate."""
    out = dict(
        rows_beyond_2sd=[
            dict(label=lb, z=float(zi)) for lb, zi in zip(rows.label, z, strict=True) if abs(zi) > 2
        ],
        mean_z_by_input={k: float(np.mean(z[rows.input == k])) for k in rows.input.unique()},
        slope_z_per_mm={},
    )
    for k in rows.input.unique():
        m = (rows.input == k).to_numpy()
        h = rows.step_height_m.to_numpy()[m] * 1e3
        if m.sum() >= 2 and np.ptp(h) > 0:
            out["slope_z_per_mm"][k] = float(np.polyfit(h, z[m], 1)[0])
    ramp = (rows.input == "ramp").to_numpy()
    rates = rows.ramp_rate_Nm_s.to_numpy()[ramp]
    if ramp.sum() >= 2 and np.ptp(rates) > 0:
        out["slope_z_per_Nm_s_ramp"] = float(np.polyfit(rates, z[ramp], 1)[0])
    return out


def decide(base: Fit, candidates: list[Fit]):
    """(named effect or 'none' or 'ambiguous', criterion, leading candidate names, reason)."""
    use_aicc = all(math.isfinite(c.aicc) for c in [base, *candidates])
    crit = "AICc" if use_aicc else "BIC"

    def score(f):
        return f.aicc if use_aicc else f.bic

    if base.dof > 0 and base.p_value > CONSISTENT_P:
        return (
            "none",
            crit,
            [],
            (
                f"the calibrated baseline is consistent with the noise (chi2 {base.chi2:.1f} on "
                f"{base.dof} dof, p = {base.p_value:.2f})"
            ),
        )
    ranked = sorted(candidates, key=score)
    best = ranked[0]
    leaders = [c.name for c in ranked if score(c) - score(best) < BEATS_RUNNER_UP]
    margin_base = score(base) - score(best)
    margin_next = score(ranked[1]) - score(best) if len(ranked) > 1 else math.inf
    if margin_base < BEATS_BASELINE:
        return (
            "ambiguous",
            crit,
            leaders or [best.name],
            (
                f"no candidate beats the baseline clearly (the best, {best.name}, has an {crit} "
                + (
                    f"{-margin_base:.1f} above the baseline's"
                    if margin_base < 0
                    else f"only {margin_base:.1f} below the baseline's"
                )
                + f"; naming an effect needs {BEATS_BASELINE:g} below)"
            ),
        )
    if margin_next < BEATS_RUNNER_UP:
        return (
            "ambiguous",
            crit,
            leaders if len(leaders) > 1 else [best.name, ranked[1].name],
            (
                f"{best.name} leads but not clearly ({crit} margin over {ranked[1].name} "
                f"{margin_next:.1f}, needs {BEATS_RUNNER_UP:g})"
            ),
        )
    if not best.gap_cv < base.gap_cv:
        return (
            "ambiguous",
            crit,
            [best.name],
            (
                f"{best.name} fits best but predicts left-out conditions no better than the "
                f"baseline (cv error {best.gap_cv:.2f} vs {base.gap_cv:.2f})"
            ),
        )
    return (
        best.name,
        crit,
        [best.name],
        (
            f"{best.name} beats the baseline by {margin_base:.1f} and {ranked[1].name} by "
            f"{margin_next:.1f} in {crit}, and predicts left-out conditions better than the "
            f"baseline (cv error {best.gap_cv:.2f} vs {base.gap_cv:.2f})"
        ),
    )


def discover(rows, cart, free=("k_vertical",), effects=None, settings=FIT_SETTINGS, log=None):
    """Calibrate the baseline, fit every candidate effect, decide, and report (a dict)."""
    effects = list(EFFECTS) if effects is None else list(effects)
    if len(rows) < len(free) + 1:
        raise UserError(
            f"fewer data rows ({len(rows)}) than the free parameters of a candidate "
            f"({len(free) + 1}: {', '.join(free)} and the effect's)"
        )
    say = log or (lambda *_: None)
    say("calibrating the baseline")
    base = fit(rows, cart, list(free), "baseline", settings)
    cands = []
    for name in effects:
        say(f"fitting {name}")
        cands.append(fit(rows, cart, [*free, EFFECTS[name].key], name, settings, around=base))
    named, crit, leaders, reason = decide(base, cands)
    after = next((c for c in cands if c.name == named), base)
    return (
        dict(
            named_effect=named,
            reason=reason,
            criterion=crit,
            leading=leaders,
            gap_before=base.gap,
            gap_after=after.gap,
            gap_before_cv=base.gap_cv,
            gap_after_cv=after.gap_cv,
            baseline=dict(**base.as_dict(), disagreement=trends(rows, base.z)),
            candidates=[c.as_dict() for c in cands],
            rows=[
                dict(
                    label=r.label,
                    step_height_m=r.step_height_m,
                    input=r.input,
                    ramp_rate_Nm_s=None if math.isnan(r.ramp_rate_Nm_s) else r.ramp_rate_Nm_s,
                    measured_Nm=r.torque_Nm,
                    sd_Nm=r.torque_sd_Nm,
                    baseline_Nm=float(sb),
                    augmented_Nm=float(sa),
                    z_before=float(zb),
                    z_after=float(za),
                )
                for r, sb, sa, zb, za in zip(
                    rows.itertuples(), base.simulated, after.simulated, base.z, after.z, strict=True
                )
            ],
        ),
        base,
        after,
    )


# ----------------------------------------------------------------------------- synthetic data
HEIGHTS_R = (0.05, 0.12, 0.2, 0.3)  # step heights over the wheel radius
RAMP_RATES = (1.0, 3.0)  # N m/s


def synthetic_campaign(
    cart: Cart,
    effect: str | None,
    seed: int,
    sd: float = 0.04,
    value: float | None = None,
    heights_r=HEIGHTS_R,
    rates=RAMP_RATES,
    settings=FIT_SETTINGS,
):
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
