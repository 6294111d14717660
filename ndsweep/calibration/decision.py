"""Model choice: is the calibrated baseline enough, and if not, which effect is missing?"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from .fitting import Fit

# ----------------------------------------------------------------------------- discovery
CONSISTENT_P = 0.01  # baseline p-value above which the data need no new effect


BEATS_BASELINE = 10.0  # information-criterion margin over the baseline


BEATS_RUNNER_UP = 4.0  # and over the runner-up


MAX_PAIRS = 4  # pairs of effects fitted, at most (`rank_pairs`: the best single effect's first)


PAIR_ROWS_PER_PARAM = 3  # a pair is named only from at least this many rows per parameter


@dataclasses.dataclass(frozen=True)
class Decision:
    """The verdict of `decide`.

    Attributes:
        named: the effect's name, a pair's "a+b", "none", "ambiguous" or "unexplained".
        criterion: "AICc", or "BIC" where AICc is undefined (too few rows).
        leading: the models within reach of the best (what a next experiment should tell
            apart; "baseline" among them where no effect beats it clearly).
        reason: one sentence, why.
    """

    named: str
    criterion: str
    leading: list[str]
    reason: str


def trends(rows: pd.DataFrame, z: np.ndarray) -> dict:
    """Where the residuals z disagree: rows beyond 2 sigma, and the trends of z against step
    height (per input), input type and ramp rate."""
    out: dict[str, Any] = dict(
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


def rank_pairs(singles: Sequence[Fit]) -> list[tuple[str, str]]:
    """Every pair of the single effects (in their given order within a pair), in the order
    to fit them: first the pairs with the best single effect (by their partner's chi2: the
    effect that explains most is likely one of the two, and a weak partner's single fit can
    be poor on its own), then the others by the sum of their chi2 (the singles share one
    parameter count, so this is the order of their summed scores)."""
    if not singles:
        return []
    best = min(singles, key=lambda f: f.chi2)
    pairs = [(a, b) for i, a in enumerate(singles) for b in singles[i + 1 :]]
    pairs.sort(key=lambda ab: (best not in ab, ab[0].chi2 + ab[1].chi2))
    return [(a.name, b.name) for a, b in pairs]


#: What an effect that fits a residual pattern would look like, with the unit of its
#: coefficient (measured minus simulated [N m] = coefficient x feature).
PATTERNS = {
    "constant offset": "N m",
    "proportional to torque": "of the torque",
    "growing with step height (per unit h/r)": "N m",
    "rate-dependent (ramp rows, per N m/s of ramp rate)": "s",
    "step rows only": "N m",
    "ramp rows only": "N m",
}


def residual_patterns(rows: pd.DataFrame, f: Fit) -> dict:
    """Which simple pattern the residual of `f` follows, measured - simulated = a x, for
    each feature x of PATTERNS (1, the simulated torque, h/r, the ramp rate, step or ramp
    rows), fitted by weighted least squares with one coefficient a.

    **Returns:** `patterns`, best first: the pattern, its coefficient and unit, the share of
    the chi2 it explains, and the chi2 p-value left after it (on one dof fewer); and
    `hint`, one sentence on the best one (what kind of effect would fit the residual).
    """
    sd = rows.torque_sd_Nm.to_numpy()
    e = -f.z  # (measured - simulated)/sd
    ramp = (rows.input == "ramp").to_numpy()
    h_r = np.array([h / c.wheel_radius for h, c in zip(rows.step_height_m, rows.cart, strict=True)])
    features = dict(
        zip(
            PATTERNS,
            (
                np.ones(len(rows)),
                f.simulated,
                h_r,
                np.where(ramp, np.nan_to_num(rows.ramp_rate_Nm_s.to_numpy()), 0.0),
                (~ramp).astype(float),
                ramp.astype(float),
            ),
            strict=True,
        )
    )
    out: list[dict[str, Any]] = []
    chi2 = float(np.sum(e**2))
    for name, x in features.items():
        xs = x / sd
        if not np.any(xs) or not np.all(np.isfinite(xs)):
            continue
        a = float(np.sum(e * xs) / np.sum(xs**2))
        left = float(np.sum((e - a * xs) ** 2))
        dof = f.dof - 1
        out.append(
            dict(
                pattern=name,
                coefficient=a,
                unit=PATTERNS[name],
                share_of_chi2=(chi2 - left) / chi2 if chi2 > 0 else 0.0,
                p_value_after=float(stats.chi2.sf(left, dof)) if dof > 0 else float("nan"),
            )
        )
    out.sort(key=lambda d: -d["share_of_chi2"])
    hint = "no residual pattern to speak of"
    if out and out[0]["share_of_chi2"] > 0:
        b = out[0]
        side = "above" if b["coefficient"] > 0 else "below"
        fits = (
            "which would bring it to the noise"
            if b["p_value_after"] > CONSISTENT_P
            else "but not to the noise"
        )
        hint = (
            f"the residual of {f.name} follows best the pattern '{b['pattern']}' "
            f"({b['coefficient']:+.3g} {b['unit']}; the data {side} the model): it takes "
            f"{b['share_of_chi2']:.0%} of the chi2, {fits} (p = {b['p_value_after']:.2g} after)"
        )
    return dict(patterns=out, hint=hint)


def _ambiguity(
    base: Fit, ranked: list[Fit], score: Callable[[Fit], float], crit: str
) -> tuple[list[str], str] | None:
    """(leaders, reason) if the best candidate cannot be named, else None."""
    best = ranked[0]
    leaders = [c.name for c in ranked if score(c) - score(best) < BEATS_RUNNER_UP]
    margin_base = score(base) - score(best)
    margin_next = score(ranked[1]) - score(best) if len(ranked) > 1 else math.inf
    if margin_base < BEATS_BASELINE:
        where = (
            f"{-margin_base:.1f} above the baseline's"
            if margin_base < 0
            else f"only {margin_base:.1f} below the baseline's"
        )
        return leaders or [best.name], (
            f"no candidate beats the baseline clearly (the best, {best.name}, has an {crit} "
            f"{where}; naming an effect needs {BEATS_BASELINE:g} below)"
        )
    if margin_next < BEATS_RUNNER_UP:
        return leaders if len(leaders) > 1 else [best.name, ranked[1].name], (
            f"{best.name} leads but not clearly ({crit} margin over {ranked[1].name} "
            f"{margin_next:.1f}, needs {BEATS_RUNNER_UP:g})"
        )
    if not best.gap_cv < base.gap_cv:
        return [best.name], (
            f"{best.name} fits best but predicts left-out conditions no better than the "
            f"baseline (cv error {best.gap_cv:.2f} vs {base.gap_cv:.2f})"
        )
    return None


def _named_pair(
    base: Fit,
    best_single: Fit,
    ranked_pairs: list[Fit],
    score: Callable[[Fit], float],
    crit: str,
) -> str | None:
    """Why the best pair cannot be named, or None if it can: it must beat the best single
    effect as a single effect must beat the baseline, and the next pair as a single effect
    must beat the runner-up."""
    best = ranked_pairs[0]
    if best.n < PAIR_ROWS_PER_PARAM * best.k:
        return (
            f"{best.name} brings the residual to the noise, but {best.n} rows are too few to "
            f"name a pair of effects ({best.k} parameters need {PAIR_ROWS_PER_PARAM * best.k} "
            "rows: with fewer, a pair of the wrong effects fits small campaigns as well)"
        )
    if score(base) - score(best) < BEATS_BASELINE:
        return (
            f"{best.name} brings the residual to the noise but beats the baseline by only "
            f"{score(base) - score(best):.1f} in {crit} (needs {BEATS_BASELINE:g})"
        )
    over_single = score(best_single) - score(best)
    if over_single < BEATS_BASELINE:
        return (
            f"{best.name} brings the residual to the noise but beats the best single effect, "
            f"{best_single.name}, by only {over_single:.1f} in {crit} (needs {BEATS_BASELINE:g})"
        )
    if len(ranked_pairs) > 1 and score(ranked_pairs[1]) - score(best) < BEATS_RUNNER_UP:
        return (
            f"{best.name} leads the pairs but not clearly ({crit} margin over "
            f"{ranked_pairs[1].name} {score(ranked_pairs[1]) - score(best):.1f}, needs "
            f"{BEATS_RUNNER_UP:g})"
        )
    if not best.gap_cv < best_single.gap_cv:
        return (
            f"{best.name} fits best but predicts left-out conditions no better than "
            f"{best_single.name} (cv error {best.gap_cv:.2f} vs {best_single.gap_cv:.2f})"
        )
    return None


def leaders_by_score(
    models: list[Fit], score: Callable[[Fit], float], within: float, at_least: int = 2
) -> list[str]:
    """The names of the models within `within` of the best score (at least `at_least`,
    best first)."""
    ranked = sorted(models, key=score)
    near = [m.name for m in ranked if score(m) - score(ranked[0]) < within]
    return near if len(near) >= at_least else [m.name for m in ranked[:at_least]]


def consistent(f: Fit) -> bool:
    """Whether a fit's residual is at the noise level (chi2 p-value above CONSISTENT_P)."""
    return f.dof > 0 and f.p_value > CONSISTENT_P


def needs_pairs(base: Fit, singles: list[Fit]) -> bool:
    """Whether pairs of effects should be fitted: the baseline leaves a significant
    residual, and so does every single effect."""
    return not consistent(base) and not any(consistent(c) for c in singles)


def decide(base: Fit, candidates: list[Fit], pairs: Sequence[Fit] = ()) -> Decision:
    """Name the missing effect (or pair of effects), or say that none is missing, that the
    data cannot tell, or that nothing in the library explains them.

    **Arguments:**
        base: the calibrated baseline.
        candidates: one fit per candidate effect (the baseline's parameters plus its own).
        pairs: fits of pairs of effects ("a+b"), made when every single effect leaves a
            significant residual (`needs_pairs`).

    **Returns:** a `Decision`:
    - "none" if the baseline is consistent with the noise (p > CONSISTENT_P);
    - where some single effect is consistent: the best one's name if it beats the
      baseline by BEATS_BASELINE and the runner-up by BEATS_RUNNER_UP in the criterion and
      predicts left-out conditions better than the baseline; else "ambiguous";
    - where none is, but a pair is: the best pair's "a+b" if the data have at least
      PAIR_ROWS_PER_PARAM rows per parameter of the pair, and it beats the best single
      effect by BEATS_BASELINE and the next pair by BEATS_RUNNER_UP and predicts left-out
      conditions better than the best single effect; else "ambiguous";
    - "unexplained" where no model, single or pair, brings the residual to the noise (the
      pairs tried: at most MAX_PAIRS; "ambiguous" where the rows are too few for any).
    `leading` names the models a next experiment should tell apart, best first (the
    baseline among them where no effect beats it clearly).
    """
    models = [base, *candidates, *pairs]
    use_aicc = all(math.isfinite(c.aicc) for c in models)
    crit = "AICc" if use_aicc else "BIC"

    def score(f: Fit) -> float:
        return f.aicc if use_aicc else f.bic

    if consistent(base):
        return Decision(
            "none",
            crit,
            [],
            f"the calibrated baseline is consistent with the noise (chi2 {base.chi2:.1f} on "
            f"{base.dof} dof, p = {base.p_value:.2f})",
        )
    if base.dof <= 0 or any(consistent(c) for c in candidates):
        ranked = sorted(candidates, key=score)
        ambiguous = _ambiguity(base, ranked, score, crit)
        if ambiguous is not None:
            leaders, reason = ambiguous
            if score(base) - score(ranked[0]) < BEATS_BASELINE:  # the baseline is in reach
                ahead = score(base) < score(ranked[0])
                leaders = ["baseline", *leaders] if ahead else [*leaders, "baseline"]
            return Decision("ambiguous", crit, leaders, reason)
        best = ranked[0]
        over = f"beats the baseline by {score(base) - score(best):.1f}"
        if len(ranked) > 1:
            over += f" and {ranked[1].name} by {score(ranked[1]) - score(best):.1f}"
        return Decision(
            best.name,
            crit,
            [best.name],
            f"{best.name} {over} in {crit}, and predicts left-out conditions better than the "
            f"baseline (cv error {best.gap_cv:.2f} vs {base.gap_cv:.2f})",
        )
    best_single = min(candidates, key=score)
    fitted = [*candidates, *pairs]
    good_pairs = sorted((p for p in pairs if consistent(p)), key=score)
    if not pairs and len(candidates) >= 2:
        return Decision(
            "ambiguous",
            crit,
            leaders_by_score([base, *candidates], score, BEATS_RUNNER_UP),
            f"no single effect brings the residual to the noise, and {base.n} rows are too "
            "few to fit a pair of effects",
        )
    if not good_pairs:
        best = min(fitted, key=score)
        n = len(candidates)
        tried = f"{n} single effect(s) and {len(pairs)} pair(s)" + (
            f" of {n * (n - 1) // 2} (those with the best single effect first)"
            if len(pairs) < n * (n - 1) // 2
            else ""
        )
        return Decision(
            "unexplained",
            crit,
            leaders_by_score([base, *fitted], score, BEATS_RUNNER_UP),
            f"no model brings the residual to the noise: of {tried}, the best, {best.name}, "
            f"leaves chi2 {best.chi2:.1f} on {best.dof} dof (p = {best.p_value:.2g}; "
            f"the noise level needs p > {CONSISTENT_P:g})",
        )
    ranked_pairs = sorted(pairs, key=score)
    why_not = _named_pair(base, best_single, ranked_pairs, score, crit)
    best = ranked_pairs[0]
    if why_not is not None:
        return Decision("ambiguous", crit, leaders_by_score(fitted, score, BEATS_BASELINE), why_not)
    return Decision(
        best.name,
        crit,
        [best.name],
        f"no single effect brings the residual to the noise (the best, {best_single.name}, "
        f"leaves p = {best_single.p_value:.2g}); {best.name} does (p = {best.p_value:.2f}), "
        f"beats {best_single.name} by {score(best_single) - score(best):.1f} in {crit}"
        + (
            f" and {ranked_pairs[1].name} by {score(ranked_pairs[1]) - score(best):.1f}"
            if len(ranked_pairs) > 1
            else ""
        )
        + f", and predicts left-out conditions better (cv error {best.gap_cv:.2f} vs "
        f"{best_single.gap_cv:.2f})",
    )
