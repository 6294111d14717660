"""Model choice: is the calibrated baseline enough, and if not, which effect is missing?"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd

from .fitting import Fit

# ----------------------------------------------------------------------------- discovery
CONSISTENT_P = 0.01  # baseline p-value above which the data need no new effect


BEATS_BASELINE = 10.0  # information-criterion margin over the baseline


BEATS_RUNNER_UP = 4.0  # and over the runner-up


@dataclasses.dataclass(frozen=True)
class Decision:
    """The verdict of `decide`.

    Attributes:
        named: the effect's name, "none" or "ambiguous".
        criterion: "AICc", or "BIC" where AICc is undefined (too few rows).
        leading: the candidates within reach of the best.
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


def decide(base: Fit, candidates: list[Fit]) -> Decision:
    """Name the missing effect, or say that none is missing, or that the data cannot tell.

    **Arguments:**
        base: the calibrated baseline.
        candidates: one fit per candidate effect (the baseline's parameters plus its own).

    **Returns:** a `Decision`: "none" if the baseline is consistent with the noise
    (p > CONSISTENT_P); the best candidate's name if it beats the baseline by
    BEATS_BASELINE and the runner-up by BEATS_RUNNER_UP in the criterion and predicts
    left-out conditions better than the baseline; else "ambiguous".
    """
    use_aicc = all(math.isfinite(c.aicc) for c in [base, *candidates])
    crit = "AICc" if use_aicc else "BIC"

    def score(f: Fit) -> float:
        return f.aicc if use_aicc else f.bic

    if base.dof > 0 and base.p_value > CONSISTENT_P:
        return Decision(
            "none",
            crit,
            [],
            f"the calibrated baseline is consistent with the noise (chi2 {base.chi2:.1f} on "
            f"{base.dof} dof, p = {base.p_value:.2f})",
        )
    ranked = sorted(candidates, key=score)
    ambiguous = _ambiguity(base, ranked, score, crit)
    if ambiguous is not None:
        return Decision("ambiguous", crit, *ambiguous)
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
