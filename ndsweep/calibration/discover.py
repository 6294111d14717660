"""Calibration and discrepancy discovery against measured thresholds: the public entry
points `calibrate` and `discover`, and their typed reports."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import pandas as pd

from ..engine.settings import SolverSettings
from ..errors import UserError
from ..model.cart import Cart, load_cart
from ..model.effects import EFFECTS, get_effect
from .data import read_measurements
from .decision import MAX_PAIRS, needs_pairs, rank_pairs, residual_patterns, trends
from .decision import decide as _decide
from .fitting import Fit, fit
from .lockstep import Ask, Lockstep, Memo
from .params import make_param
from .predict import FIT_SETTINGS


def _inputs(
    data: str | Path | pd.DataFrame,
    cart: Cart | str | Path,
    free: Sequence[str],
    sd: float | None,
) -> tuple[pd.DataFrame, Cart]:
    """(validated rows, cart) from paths or ready objects; bad free keys are named first."""
    if not isinstance(cart, Cart):
        cart = load_cart(cart)
    for k in free:
        make_param(cart, k)
    if not isinstance(data, pd.DataFrame):
        data = read_measurements(data, cart, sd)
    return data, cart


def _names(names: str | Sequence[str]) -> list[str]:
    """A list of names from a list, or from one comma-separated string."""
    if isinstance(names, str):
        names = names.split(",")
    return [n.strip() for n in names if n.strip()]


def _row_table(rows: pd.DataFrame, base: Fit, after: Fit) -> list[dict]:
    return [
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
    ]


@dataclasses.dataclass(frozen=True)
class CalibrationReport:
    """What `calibrate` found.

    Attributes:
        cart: the fitted cart (the free keys at their fitted values).
        fit: the fit (values, 1-sigma uncertainties, residuals, scores).
        rows: one dict per measured row: label, measured_Nm, sd_Nm, simulated_Nm, z.
        duplicate_rows: how many rows are exact copies of another (each counted as a
            measurement of its own).
        warnings: the doubtful starting states of rows (`ndsweep.model.plausibility`).
    """

    cart: Cart
    fit: Fit
    rows: list[dict]
    duplicate_rows: int = 0
    warnings: list[str] = dataclasses.field(default_factory=list)

    def to_dict(self) -> dict:
        """The report as plain JSON-able data."""
        return dict(
            fit=self.fit.as_dict(),
            rows=self.rows,
            duplicate_rows=self.duplicate_rows,
            warnings=self.warnings,
            cart=self.cart.to_dict(),
        )

    def write(self, path: str | Path, header: Sequence[str] = ()) -> None:
        """Write the fitted cart file (the fitted keys with their 1-sigma uncertainties as
        comments), as `ndsweep calibrate --out` does; `header` lines go on top."""
        from .files import write_cart

        f = self.fit
        lines = [
            *header,
            f"fitted to {f.n} rows; chi2 {f.chi2:.2f} on {f.dof} dof; RMS z {f.gap:.2f}.",
        ]
        write_cart(path, self.cart, f.sigmas, lines)


@dataclasses.dataclass(frozen=True)
class DiscoveryReport:
    """What `discover` found: the fields of report.json, and the fits behind them.

    Attributes:
        named_effect: the missing effect's name, a pair's "a+b", "none", "ambiguous" or
            "unexplained".
        reason: why, in one sentence.
        criterion: "AICc" or "BIC".
        leading: the models within reach of the best.
        leaders: the models the next experiments tell apart (the leading ones, at most
            three, or those asked for; empty where no plan was made).
        next_experiments: the conditions that best tell the leaders apart, best first
            (`ndsweep.calibration.plan.plan_experiments`); empty unless ambiguous or
            unexplained.
        remaining: where the model of the verdict (the named one, the baseline for
            "none", else the best by the criterion) still disagrees: its name, the rows
            beyond 2 sd, the trends of z, and the residual patterns ranked by how much of
            its chi2 each explains (`residual_patterns`), with `hint`, what kind of effect
            would fit them.
        gap_before, gap_after: RMS of z = (simulated - measured)/sd, baseline and augmented.
        gap_before_cv, gap_after_cv: the same for leave-one-condition-out predictions.
        baseline: the baseline fit, with where it disagrees (`disagreement`).
        candidates: one fit per candidate effect.
        pairs: one fit per pair of effects tried (where no single effect brings the
            residual to the noise; the pairs ranked by their single effects' scores, at
            most MAX_PAIRS).
        rows: measured, baseline and augmented thresholds and z, row by row.
        duplicate_rows: how many rows are exact copies of another (each counted as a
            measurement of its own).
        warnings: the doubtful starting states of rows (`ndsweep.model.plausibility`).
        baseline_fit, augmented_fit: the fits themselves (the augmented one is the named
            effect's, or the baseline).
        cart: the cart the fits started from.
    """

    named_effect: str
    reason: str
    criterion: str
    leading: list[str]
    gap_before: float
    gap_after: float
    gap_before_cv: float
    gap_after_cv: float
    baseline: dict
    candidates: list[dict]
    pairs: list[dict]
    leaders: list[str]
    next_experiments: list[dict]
    remaining: dict
    rows: list[dict]
    duplicate_rows: int
    warnings: list[str]
    baseline_fit: Fit = dataclasses.field(repr=False)
    augmented_fit: Fit = dataclasses.field(repr=False)
    cart: Cart = dataclasses.field(repr=False)

    def to_dict(self) -> dict:
        """The fields of report.json."""
        skip = {"baseline_fit", "augmented_fit", "cart"}
        return {
            f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in skip
        }

    def write(
        self, out_dir: str | Path, data_name: str = "data", origin: str = "ndsweep.discover"
    ) -> None:
        """Write what `ndsweep discover --out` writes: report.json, report.md,
        before_after.png, cart_baseline.toml and cart_augmented.toml, in `out_dir`."""
        from .files import write_discovery

        write_discovery(out_dir, self, data_name, origin)

    @property
    def baseline_cart(self) -> Cart:
        """The cart with the baseline's fitted values."""
        return self.cart.replace(**self.baseline_fit.values)

    @property
    def augmented_cart(self) -> Cart:
        """The cart with the augmented model's fitted values (the named effect switched on)."""
        return self.cart.replace(**self.augmented_fit.values)


def calibrate(
    data: str | Path | pd.DataFrame,
    cart: Cart | str | Path,
    free: str | Sequence[str],
    sd: float | None = None,
    settings: SolverSettings = FIT_SETTINGS,
) -> CalibrationReport:
    """Fit cart parameters to measured thresholds (bounded weighted least squares).

    **Arguments:**
        data: a measured-data file (CSV or Parquet), or rows from `read_measurements`.
        cart: the cart (or its file) the fit starts from.
        free: the cart keys to fit, e.g. ["k_vertical"].
        sd: torque sd [N m] for rows without one.
        settings: the engine's settings.

    **Returns:** a `CalibrationReport`.

    Example:
        >>> rep = ndsweep.calibrate("studies/data/table2.csv", "studies/paper_cart.toml",
        ...                         ["k_vertical"])
        >>> rep.fit.values, rep.fit.sigmas
    """
    free = _names(free)
    rows, cart = _inputs(data, cart, free, sd)
    f = fit(rows, cart, list(free), "baseline", settings)
    table = [
        dict(label=r.label, measured_Nm=r.torque_Nm, sd_Nm=r.torque_sd_Nm, simulated_Nm=s, z=z)
        for r, s, z in zip(rows.itertuples(), f.simulated, f.z, strict=True)
    ]
    return CalibrationReport(
        cart=cart.replace(**f.values),
        fit=f,
        rows=table,
        duplicate_rows=rows.attrs.get("duplicate_rows", 0),
        warnings=rows.attrs.get("warnings", []),
    )


def _fitter(
    rows: pd.DataFrame,
    cart: Cart,
    keys: list[str],
    name: str,
    settings: SolverSettings,
    around: Sequence[Fit],
) -> Callable[[Ask], Fit]:
    return lambda ask: fit(rows, cart, keys, name, settings, around, ask)


def _model_name(name: str, effects: list[str]) -> str:
    """A model's name as the report spells it (a pair in library order), or UserError."""
    parts = name.split("+")
    if name != "baseline" and not (len(parts) <= 2 and all(n in effects for n in parts)):
        raise UserError(
            f"--leaders: '{name}' is not a model of this run (the baseline, an effect of "
            f"{', '.join(effects)}, or a pair of them, 'a+b')"
        )
    return "+".join(sorted(parts, key=effects.index)) if len(parts) == 2 else name


def _by_score(fits: Sequence[Fit]) -> list[Fit]:
    use_aicc = all(math.isfinite(f.aicc) for f in fits)
    return sorted(fits, key=lambda f: f.aicc if use_aicc else f.bic)


def _leaders(verdict_leading: list[str], models: dict[str, Fit]) -> list[Fit]:
    """The fits a next experiment should tell apart: the verdict's leading models (at
    most three), completed to two by the next best."""
    out = [models[n] for n in verdict_leading if n in models][:3]
    for f in _by_score(list(models.values())):
        if len(out) >= 2:
            break
        if f not in out:
            out.append(f)
    return out


def discover(
    data: str | Path | pd.DataFrame,
    cart: Cart | str | Path,
    free: str | Sequence[str] = ("k_vertical",),
    effects: str | Sequence[str] | None = None,
    sd: float | None = None,
    settings: SolverSettings = FIT_SETTINGS,
    log: Callable[[str], None] | None = None,
    plan: bool | None = None,
    leaders: str | Sequence[str] | None = None,
) -> DiscoveryReport:
    """Calibrate the baseline, fit every candidate effect (and pairs of them where no single
    one is enough), name the missing one, and where the data cannot decide, propose the
    next experiments.

    **Arguments:**
        data: a measured-data file (CSV or Parquet), or rows from `read_measurements`.
        cart: the cart (or its file) the fits start from.
        free: the cart keys the baseline fits (each candidate fits them too).
        effects: the candidate effects (default: the whole library, `ndsweep.EFFECTS`).
        sd: torque sd [N m] for rows without one.
        settings: the engine's settings.
        log: called with a line of progress before each stage.
        plan: propose next experiments (`next_experiments`): None where the verdict is
            ambiguous or unexplained, True always (between the verdict's model and the
            runner-up where it named one), False never.
        leaders: the models the plan tells apart (names: "baseline", effects of the
            library, or fitted pairs "a+b"), instead of the verdict's leading ones; implies
            `plan`.

    **Returns:** a `DiscoveryReport`.

    The candidates' fits run side by side (`Lockstep`): each of their requests for
    thresholds joins one batched request per round, and one `Memo` serves every fit of the
    run, so a condition asked for twice is computed once.

    Example:
        >>> rep = ndsweep.discover("studies/data/table2.csv", "studies/paper_cart.toml")
        >>> rep.named_effect, rep.gap_before, rep.gap_after
    """
    free = _names(free)
    rows, cart = _inputs(data, cart, free, sd)
    effects = list(EFFECTS) if effects is None else [get_effect(e).name for e in _names(effects)]
    if not effects:
        raise UserError("discover needs at least one candidate effect")
    if len(rows) < len(free) + 1:
        raise UserError(
            f"fewer data rows ({len(rows)}) than the free parameters of a candidate "
            f"({len(free) + 1}: {', '.join(free)} and the effect's)"
        )
    say = log or (lambda _: None)
    if "corner_slip" in effects and not cart.wheel_inertia > 0:
        effects.remove("corner_slip")
        say("corner_slip left out: it needs the wheel's spin inertia (cart key wheel_inertia)")
        if not effects:
            raise UserError("corner_slip needs the cart's wheel_inertia > 0")
    wanted = None if leaders is None else [_model_name(n, effects) for n in _names(leaders)]
    if wanted is not None and len(wanted) < 2:
        raise UserError("--leaders: name at least two models to tell apart")
    say("calibrating the baseline")
    memo = Memo(settings)  # every fit below shares what the others computed
    base = fit(rows, cart, list(free), "baseline", settings, ask=memo)
    lock: Lockstep[Fit] = Lockstep(settings, ask=memo)
    say(f"fitting {len(effects)} effects side by side: {', '.join(effects)}")
    tasks = [_fitter(rows, cart, [*free, EFFECTS[n].key], n, settings, [base]) for n in effects]
    cands = lock.run(tasks)
    pairs: list[Fit] = []
    # a pair needs rows for AICc: n > k + 1 with k = free + 2
    if needs_pairs(base, cands) and len(rows) > len(free) + 3:
        tried = rank_pairs(cands)[:MAX_PAIRS]
        if tried:
            say(f"no single effect is enough; fitting {len(tried)} pairs side by side")
            singles = {c.name: c for c in cands}
            pairs = lock.run(
                [
                    _fitter(
                        rows,
                        cart,
                        [*free, EFFECTS[a].key, EFFECTS[b].key],
                        f"{a}+{b}",
                        settings,
                        [base, singles[a], singles[b]],
                    )
                    for a, b in tried
                ]
            )
    verdict = _decide(base, cands, pairs)
    models = {f.name: f for f in [base, *cands, *pairs]}
    after = models.get(verdict.named, base)
    undecided = verdict.named in ("ambiguous", "unexplained")
    chosen: list[Fit] = []
    experiments: list[dict] = []
    if plan or wanted or (plan is None and undecided):
        from .plan import plan_experiments

        chosen = _leaders(verdict.leading if undecided else [verdict.named], models)
        if verdict.named == "none":
            chosen = _leaders(["baseline"], models)
        if wanted:
            missing = [n for n in wanted if n not in models]
            if missing:
                raise UserError(
                    f"--leaders: {', '.join(missing)} not fitted (a pair is fitted only "
                    f"where no single effect reaches the noise; fitted: {', '.join(models)})"
                )
            chosen = [models[n] for n in wanted]
        say(f"planning the next experiment: {' vs '.join(f.name for f in chosen)}")
        experiments = plan_experiments(rows, cart, chosen, settings)
    best = _by_score(list(models.values()))[0] if undecided else after
    remaining = dict(
        model=best.name,
        **trends(rows, best.z),
        **residual_patterns(rows, best),
    )
    return DiscoveryReport(
        named_effect=verdict.named,
        reason=verdict.reason,
        criterion=verdict.criterion,
        leading=verdict.leading,
        gap_before=base.gap,
        gap_after=after.gap,
        gap_before_cv=base.gap_cv,
        gap_after_cv=after.gap_cv,
        baseline=dict(**base.as_dict(), disagreement=trends(rows, base.z)),
        candidates=[c.as_dict() for c in cands],
        pairs=[c.as_dict() for c in pairs],
        leaders=[f.name for f in chosen],
        next_experiments=experiments,
        remaining=remaining,
        rows=_row_table(rows, base, after),
        duplicate_rows=rows.attrs.get("duplicate_rows", 0),
        warnings=rows.attrs.get("warnings", []),
        baseline_fit=base,
        augmented_fit=after,
        cart=cart,
    )
