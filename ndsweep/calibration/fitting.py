"""Bounded weighted least squares of cart parameters to measured thresholds.

Fits are in z-units, z = (simulated - measured)/sd, by scipy's trust-region reflective
method, started from the best point of a coarse grid (the thresholds are not smooth in
every parameter, docs/model.md), ranked on coarse thresholds (`predict.COARSE_HALVINGS`),
with Jacobians from batched forward differences.
Leave-one-condition-out prediction errors use the leverage of the linearised fit at the
optimum (the PRESS residual z_i/(1 - h_ii), exact for a linear model), which costs no
refits; the leverages carry a weak prior on the parameters.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Sequence

import numpy as np
import pandas as pd
from scipy import optimize, stats

from ..engine.settings import SolverSettings
from ..errors import UserError
from ..model.cart import Cart
from .lockstep import Ask, EngineAsk
from .params import Param, make_param
from .predict import FIT_SETTINGS, conditions

#: The polish's evaluations of z, at most: a single effect's (and the baseline's), and a
#: pair's, which starts from the best of points built from three fits already polished
#: (`_Problem.pair_grid`); its last three evaluations had moved chi2 by at most 0.1 in the
#: campaigns measured.
NFEV = 10
PAIR_NFEV = 7
#: A polish ends once an accepted step lowers chi2 by less than this fraction of it
#: (scipy's ftol; it bounds the last step's gain, not the distance to the minimum): 0.013
#: at the noise level of a 16-row campaign (chi2 ~ 13), far below the margins of every
#: decision (4 and 10 in the criterion); a fit far from the noise stops on a larger last
#: gain (0.4 at chi2 400, 4 at chi2 4000, where a model misses by tens of sd per row).
#: (scipy's default, 1e-8, let fits spend up to five more Jacobians moving chi2 by 0.1.)
FTOL = 1e-3

MISS_Z = 50.0  # the residual of a row that does not climb within the bracket
#: A point's step searches start around the thresholds of the nearest point already known
#: if it lies within this many difference steps (scaled by each parameter's step): a
#: forward difference's neighbours, an optimiser's trial points. Their thresholds lie
#: within a few bisection spacings of each other, where a guess saves half the runs; a
#: start grid's points lie further apart, where it would save none.
HINT_STEPS = 3.0
#: The guess is carried to first order with the Jacobian of the point nearest the known one
#: whose Jacobian is known, if it lies within this many steps of it: the last iterate, for
#: the new iterate's difference neighbours (an optimiser's step is a few difference steps).
JAC_HINT_STEPS = 10.0


@dataclasses.dataclass(frozen=True, eq=False)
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
    cov_u: np.ndarray = dataclasses.field(repr=False, default_factory=lambda: np.zeros((0, 0)))

    @property
    def k(self) -> int:
        """Number of fitted parameters."""
        return len(self.params)

    @property
    def dof(self) -> int:
        """Degrees of freedom: rows minus parameters."""
        return self.n - self.k

    @property
    def values(self) -> dict[str, float]:
        """Fitted value of each cart key [SI]."""
        return {p.key: p.value(u) for p, u in zip(self.params, self.u, strict=True)}

    @property
    def sigmas(self) -> dict[str, float]:
        """1-sigma uncertainty of each fitted value [SI] (widened by the misfit)."""
        return {
            p.key: p.sigma(u, s) for p, u, s in zip(self.params, self.u, self.sigma_u, strict=True)
        }

    @property
    def aicc(self) -> float:
        """Akaike's criterion with the small-sample correction (inf if undefined)."""
        d = self.n - self.k - 1
        return self.chi2 + 2 * self.k + (2 * self.k * (self.k + 1) / d if d > 0 else math.inf)

    @property
    def bic(self) -> float:
        """The Bayesian information criterion."""
        return self.chi2 + self.k * math.log(self.n)

    @property
    def gap(self) -> float:
        """RMS of z = (simulated - measured)/sd."""
        return float(np.sqrt(np.mean(self.z**2)))

    @property
    def gap_cv(self) -> float:
        """RMS of the leave-one-condition-out prediction errors, in z-units."""
        return float(np.sqrt(np.mean(self.z_cv**2)))

    @property
    def p_value(self) -> float:
        """Probability of a chi2 at least this large if the model were right (NaN at 0 dof)."""
        return float(stats.chi2.sf(self.chi2, self.dof)) if self.dof > 0 else float("nan")

    def as_dict(self) -> dict:
        """The fit as report.json writes it."""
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


def _z(rows: pd.DataFrame, sim: np.ndarray) -> np.ndarray:
    """z of every row; a row that did not climb counts as MISS_Z."""
    z = (sim - rows.torque_Nm.to_numpy()) / rows.torque_sd_Nm.to_numpy()
    return np.where(np.isfinite(z), z, MISS_Z)


class _Problem:
    """The residuals of a fit, cached by point, and their forward-difference Jacobians,
    made only where the optimiser asks for one (a trial point it rejects needs none)."""

    def __init__(self, rows: pd.DataFrame, params: list[Param], ask: Ask):
        self.rows, self.params, self.ask = rows, params, ask
        self.lo = np.array([p.lo for p in params])
        self.hi = np.array([p.hi for p in params])
        self.steps = np.array([p.step for p in params])
        self._z: dict[tuple, np.ndarray] = {}
        self._z_coarse: dict[tuple, np.ndarray] = {}  # z from coarse thresholds (start grids)
        self._jac: dict[tuple, np.ndarray] = {}
        self._jac_ok: dict[tuple, np.ndarray] = {}  # the rows where every point climbed

    def variant(self, u: np.ndarray) -> dict[str, float]:
        return {p.key: p.value(x) for p, x in zip(self.params, u, strict=True)}

    @staticmethod
    def _key(u: np.ndarray) -> tuple:
        return tuple(np.round(u, 12))

    def _hints(self, u: np.ndarray) -> np.ndarray:
        """A guess of each row's threshold [N m] at u, from the nearest point known, k
        (within HINT_STEPS steps; NaN where there is none, or where k's row did not
        climb): to first order, z(k) + J (u - k), with the Jacobian J of the point nearest
        k that has one (within JAC_HINT_STEPS of k), in the rows where every point J was
        made from climbed; z(k) in the others, and where no Jacobian is near. (The
        Jacobian changes little from one iterate to the next: in a pair campaign the
        first-order guesses fall a median 2.3 bisection spacings from the threshold,
        against 17 for z(k).) With no full point within HINT_STEPS, the nearest coarse one
        (a start grid's) within them gives its coarse thresholds, zeroth order."""
        k, dist = self._nearest(list(self._z), u)
        if dist <= HINT_STEPS:
            z_k = self._z[k]
            z = z_k
            if self._jac:
                at, far = self._nearest(list(self._jac), np.array(k))
                if far <= JAC_HINT_STEPS:
                    z = np.where(self._jac_ok[at], z_k + self._jac[at] @ (u - np.array(k)), z_k)
        else:
            k, dist = self._nearest(list(self._z_coarse), u)
            if dist > HINT_STEPS:
                return np.full(len(self.rows), np.nan)
            z_k = z = self._z_coarse[k]
        sim = self.rows.torque_Nm.to_numpy() + z * self.rows.torque_sd_Nm.to_numpy()
        return np.where(z_k == MISS_Z, np.nan, sim)

    def _nearest(self, points: list[tuple], u: np.ndarray) -> tuple[tuple, float]:
        """The point of `points` (keys of the caches) nearest u, and its distance in
        difference steps (infinite where there is none)."""
        if not points:
            return (), math.inf
        dist = np.sqrt(np.sum(((np.array(points) - u) / self.steps) ** 2, axis=1))
        j = int(np.argmin(dist))
        return points[j], float(dist[j])

    def residuals(self, us: list[np.ndarray], coarse: bool = False) -> list[np.ndarray]:
        """z at each point of `us`, those not known yet in one batch (each row's step
        search starting around the nearest known point's threshold, `_hints`). `coarse`:
        z from coarse thresholds will do (full ones where known; for ranking a grid)."""
        cache = self._z_coarse if coarse else self._z

        def known(key: tuple) -> bool:
            return key in self._z or key in cache

        new = list({self._key(u): u for u in us if not known(self._key(u))}.items())
        if new:
            hints = np.concatenate([self._hints(u) for _, u in new])
            conds = conditions(self.rows, [self.variant(u) for _, u in new])
            sims = self.ask(conds, hints, np.full(len(conds), coarse))
            for (key, _), s in zip(new, sims.reshape(len(new), len(self.rows)), strict=True):
                cache[key] = _z(self.rows, s)
        return [self._z[k] if k in self._z else cache[k] for k in map(self._key, us)]

    def z(self, u: np.ndarray) -> np.ndarray:
        return self.residuals([u])[0]

    def jacobian(self, u: np.ndarray) -> np.ndarray:
        """The forward-difference Jacobian of z at u (backward at an upper bound)."""
        key = self._key(u)
        if key not in self._jac:
            h = np.where(u + self.steps <= self.hi, self.steps, -self.steps)
            pts = [u + np.eye(len(u))[i] * h[i] for i in range(len(u))]
            z0, *cols = self.residuals([u, *pts])
            jac = np.column_stack([(c - z0) / hi_ for c, hi_ in zip(cols, h, strict=True)])
            self._jac_ok[key] = np.all(np.column_stack([z0, *cols]) != MISS_Z, axis=1)
            self._jac[key] = jac
        return self._jac[key]

    def evaluate(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """z at u and the Jacobian there."""
        return self.z(u), self.jacobian(u)

    def inside(self, u0: np.ndarray) -> np.ndarray:
        """Where `solve` starts from u0. A start on a bound (an effect at its neutral value
        is one; so is a fit that ended there, a hair inside) moves one difference step
        inside: where the gradient points out of the bounds, the trust region scales a
        variable's steps by its distance to the bound, so from (almost) on it, it barely
        moves (a weak motor lag stayed at 0 through all ten evaluations). `fit` keeps the
        start where the fit ends no better."""
        near = 1e-6 * (self.hi - self.lo)
        x0 = np.clip(u0, self.lo, self.hi)
        x0 = np.where(x0 - self.lo < near, self.lo + self.steps, x0)
        return np.where(self.hi - x0 < near, self.hi - self.steps, x0)

    def solve(self, u0: np.ndarray, nfev: int) -> optimize.OptimizeResult:
        return optimize.least_squares(
            self.z,
            self.inside(u0),
            jac=lambda u, *_: self.jacobian(u),
            bounds=(self.lo, self.hi),
            x_scale=self.steps,
            max_nfev=nfev,
            ftol=FTOL,
            method="trf",
        )

    def grid_start(self, around: Sequence[Fit]) -> np.ndarray:
        """The best point of the coarse grid over every parameter; the values of the
        earlier fits `around` (fits of some of the parameters) join their grids. (A
        narrower grid around them is not enough: the thresholds have several local minima
        in k_v.) A pair of effects fitted singly before starts from `pair_grid` instead.
        The grid is ranked on coarse thresholds (full ones where known): its points lie
        many sd apart in chi2, and each coarse threshold is within a fifth of an sd or so
        (`predict.COARSE_HALVINGS`); the chosen start, and where `solve` starts from it,
        then get full ones, in one request, each guessed from the start's coarse ones."""
        fitted: dict[str, list[float]] = {}
        for f in around:
            for key, u in zip(f.values, f.u, strict=True):
                fitted.setdefault(key, []).append(float(u))
        if self.is_pair(around):
            grid = self.pair_grid(around)
        else:
            axes = [tuple(p.grid) + tuple(fitted.get(p.key, ())) for p in self.params]
            grid = [np.array(u) for u in itertools.product(*axes)]
        zs = self.residuals(grid, coarse=True)
        start = grid[int(np.argmin([np.sum(z**2) for z in zs]))]  # (ties: the first)
        self.residuals([self.inside(start), start])
        return start

    def is_pair(self, around: Sequence[Fit]) -> bool:
        """Whether this fit is a pair of effects that `around` fitted singly (it starts
        from `pair_grid`)."""
        fitted = {key for f in around for key in f.values}
        effects = [p for p in self.params if p.effect]
        return len(effects) >= 2 and all(p.key in fitted for p in effects)

    def pair_grid(self, around: Sequence[Fit]) -> list[np.ndarray]:
        """The starts of a pair of effects: every earlier fit's own point (the parameters
        it did not fit at their neutral values: the baseline's and the single effects'
        optima, which the run's memo already holds), and both effects on, each at its
        single fit's value and half-way to it from neutral (a single effect absorbs part of
        its partner's), with the other parameters (k_v) at each single fit's values: 8
        new points for two singles, where every combination of the earlier fits' values
        was 27 and cost a quarter of the pair stage."""

        def at(f: Fit) -> dict[str, float]:
            return dict(zip(f.values, (float(u) for u in f.u), strict=True))

        points = [[at(f).get(p.key, p.neutral_u) for p in self.params] for f in around]
        singles = [at(f) for f in around if any(p.effect for p in f.params)]
        on = {
            p.key: [
                u for s in singles if p.key in s for u in (0.5 * (p.neutral_u + s[p.key]), s[p.key])
            ]
            for p in self.params
            if p.effect
        }
        for s in singles:
            axes = [on[p.key] if p.effect else [s.get(p.key, p.neutral_u)] for p in self.params]
            points += [list(u) for u in itertools.product(*axes)]
        unique = {self._key(np.array(u)): np.array(u) for u in points}
        return list(unique.values())

    def refine_first(self, sol: optimize.OptimizeResult) -> optimize.OptimizeResult:
        """The thresholds are rugged in the first parameter (k_v, docs/model.md): scan it on
        a finer line through the fit, the others held, and polish again from a clearly
        better point."""
        if not self.params[0].log:
            return sol
        line = [sol.x.copy() for _ in range(9)]
        for u, d in zip(line, np.log(np.geomspace(0.4, 2.5, 9)), strict=True):
            u[0] = np.clip(sol.x[0] + d, self.lo[0], self.hi[0])
        chi2_line = [float(np.sum(z**2)) for z in self.residuals(line)]
        j = int(np.argmin(chi2_line))
        if chi2_line[j] < float(np.sum(sol.fun**2)) - 0.5:
            again = self.solve(line[j], 8)
            if np.sum(again.fun**2) < np.sum(sol.fun**2):
                return again
        return sol

    def result(self, u: np.ndarray, name: str) -> Fit:
        """The fit at u: uncertainties from the Jacobian, widened by the misfit (never
        narrowed), and the leave-one-out residuals."""
        z, J = self.evaluate(u)
        n, k = len(self.rows), len(self.params)
        jtj = J.T @ J
        chi2 = float(np.sum(z**2))
        scale = max(1.0, chi2 / (n - k)) if n > k else 1.0
        sigma_u = np.sqrt(np.maximum(np.diag(np.linalg.pinv(jtj)), 0.0) * scale)
        # Leverages with a weak prior (a quarter of each parameter's bounds as 1 sigma): a
        # parameter that one row alone determines (k_v often is) would otherwise give that
        # row a leverage of 1 and an infinite PRESS residual.
        prior = np.diag(1.0 / (0.25 * (self.hi - self.lo)) ** 2)
        lev = np.clip(np.einsum("ij,jk,ik->i", J, np.linalg.inv(jtj + prior), J), 0.0, 0.999)
        rows = self.rows
        sim = rows.torque_Nm.to_numpy() + z * rows.torque_sd_Nm.to_numpy()
        cov = np.linalg.pinv(jtj) * scale
        return Fit(name, self.params, u, sigma_u, sim, z, z / (1.0 - lev), chi2, n, cov)


def fit(
    rows: pd.DataFrame,
    cart: Cart,
    keys: list[str],
    name: str = "baseline",
    settings: SolverSettings = FIT_SETTINGS,
    around: Fit | Sequence[Fit] = (),
    ask: Ask | None = None,
) -> Fit:
    """Bounded weighted least squares of the cart keys `keys` to the rows' thresholds.

    **Arguments:**
        rows: measured rows (`read_measurements`).
        cart: the cart the parameters start from.
        keys: the cart keys to free (an effect's key frees that effect).
        name: the fit's name in reports.
        settings: the engine's settings.
        around: earlier fits of some of `keys`, whose values join the starting grid (for
            a pair of effects each fitted singly in `around`: `_Problem.pair_grid`).
        ask: where thresholds come from (a `Lockstep`'s, to batch this fit with others,
            or a `Memo`; default: the engine, directly).

    **Returns:** a `Fit`.
    """
    params = [make_param(cart, k) for k in keys]
    if len(rows) < len(params):
        raise UserError(
            f"fewer data rows ({len(rows)}) than free parameters ({len(params)}: {', '.join(keys)})"
        )
    if ask is None:
        ask = EngineAsk(settings)
    problem = _Problem(rows, params, ask)
    earlier = [around] if isinstance(around, Fit) else around
    start = problem.grid_start(earlier)
    if problem.is_pair(earlier):
        # a pair of effects fitted singly before: its starts hold the k_v of three fits
        # that each scanned k_v's line
        sol = problem.solve(start, PAIR_NFEV)
    else:
        sol = problem.refine_first(problem.solve(start, NFEV))
    # (the solve starts inside the bounds; an effect that is absent is best at the start)
    best = sol.x if np.sum(sol.fun**2) <= np.sum(problem.z(start) ** 2) else start
    return problem.result(best, name)
