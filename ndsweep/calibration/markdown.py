"""report.md of `ndsweep discover`."""

from __future__ import annotations


def _fmt_params(c):
    return ", ".join(
        f"{k} = {v['value']:.4g} ± {v['sigma']:.2g} {v['unit']}" for k, v in c["parameters"].items()
    )


def _remaining(rep: dict) -> list[str]:
    """What the best model leaves: rows beyond 2 sd, and the residual's pattern."""
    r = rep.get("remaining")
    if not r:
        return []
    rows = (
        ", ".join(f"{x['label']} (z = {x['z']:+.1f})" for x in r["rows_beyond_2sd"])
        or "none beyond 2 sd"
    )
    out = ["", f"## What {r['model']} leaves", "", f"Rows: {rows}. Pattern: {r['hint']}."]
    if rep["named_effect"] == "unexplained":
        out += [
            "",
            "| residual pattern | coefficient | share of chi2 | p after |",
            "|---|---|---|---|",
        ]
        out += [
            f"| {p['pattern']} | {p['coefficient']:+.3g} {p['unit']} | "
            f"{p['share_of_chi2']:.0%} | {p['p_value_after']:.2g} |"
            for p in r["patterns"]
        ]
    return out


def _next_experiments(rep: dict) -> list[str]:
    """The proposed measurements, the best in a sentence."""
    from .plan import condition_text, describe

    ex = rep.get("next_experiments") or []
    if not ex:
        return []
    names = rep["leaders"]
    out = [
        "",
        "## Next experiment",
        "",
        f"To tell {', '.join(names)} apart: **{describe(ex[0])}**.",
        "",
        "| condition | " + " | ".join(f"{n} (N m)" for n in names) + " | separation (sd) |",
        "|---|" + "---|" * len(names) + "---|",
    ]
    for e in ex:
        cond = condition_text(e)
        preds = " | ".join(
            f"{e['predicted'][n]['torque_Nm']:.3f} ± {e['predicted'][n]['spread_Nm']:.3f}"
            for n in names
        )
        out.append(f"| {cond} | {preds} | {e['separation_sd']:.1f} |")
    return out


def report_markdown(rep: dict, data_name: str) -> str:
    """report.md: the verdict, the baseline and where it disagrees, the candidates, and the
    measured and simulated thresholds row by row (`rep` as report.json holds it)."""
    b = rep["baseline"]
    out = [
        f"# ndsweep discover: {data_name}",
        "",
        f"**Named effect: `{rep['named_effect']}`.** {rep['reason']}.",
        "",
        f"Gap (RMS of z = (simulated - measured)/sd over {len(rep['rows'])} rows): "
        f"{rep['gap_before']:.2f} before, {rep['gap_after']:.2f} after; leave-one-condition-out: "
        f"{rep['gap_before_cv']:.2f} before, {rep['gap_after_cv']:.2f} after.",
        "",
        *(
            [
                f"**{rep['duplicate_rows']} row(s) of the data are exact copies of another**; "
                "each counts as a measurement of its own.",
                "",
            ]
            if rep.get("duplicate_rows")
            else []
        ),
        "## Baseline",
        "",
        f"Calibrated: {_fmt_params(b)}; chi2 {b['chi2']:.2f} on {b['dof']} dof "
        f"(p = {b['p_value']:.3g}).",
        "",
    ]
    d = b["disagreement"]
    if d["rows_beyond_2sd"]:
        out.append(
            "Rows beyond 2 sd: "
            + ", ".join(f"{r['label']} (z = {r['z']:+.1f})" for r in d["rows_beyond_2sd"])
            + "."
        )
    else:
        out.append("No row is beyond 2 sd.")
    out.append(
        "Mean z by input: "
        + ", ".join(f"{k} {v:+.2f}" for k, v in d["mean_z_by_input"].items())
        + "; slope of z per mm of step height: "
        + (", ".join(f"{k} {v:+.3f}" for k, v in d["slope_z_per_mm"].items()) or "n/a")
        + (
            f"; slope of z per N m/s of ramp rate: {d['slope_z_per_Nm_s_ramp']:+.3f}"
            if "slope_z_per_Nm_s_ramp" in d
            else ""
        )
        + "."
    )
    out += [
        "",
        "## Candidates",
        "",
        f"| effect | fitted parameters (1 sigma) | chi2 | {rep['criterion']} | CV error | gap |",
        "|---|---|---|---|---|---|",
    ]
    key = "aicc" if rep["criterion"] == "AICc" else "bic"
    for c in [b, *rep["candidates"], *rep.get("pairs", [])]:
        score = c[key]
        out.append(
            f"| {c['name']} | {_fmt_params(c)} | {c['chi2']:.2f} | "
            f"{score:.2f} | {c['cv_error']:.2f} | {c['gap']:.2f} |"
        )
    out += _remaining(rep) + _next_experiments(rep)
    out += [
        "",
        "## Measured and simulated",
        "",
        "| condition | measured (N m) | sd | baseline (N m) | z before "
        "| augmented (N m) | z after |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rep["rows"]:
        out.append(
            f"| {r['label']} | {r['measured_Nm']:.3f} | {r['sd_Nm']:.3f} | "
            f"{r['baseline_Nm']:.3f} | {r['z_before']:+.2f} | {r['augmented_Nm']:.3f} | "
            f"{r['z_after']:+.2f} |"
        )
    out += ["", "![before and after](before_after.png)", ""]
    return "\n".join(out)


def plan_markdown(rep: dict, data_name: str) -> str:
    """plan.md of `ndsweep plan`: the verdict and the proposed experiments."""
    out = [
        f"# ndsweep plan: {data_name}",
        "",
        f"Verdict on the data: `{rep['named_effect']}`. {rep['reason']}.",
    ]
    out += _next_experiments(rep) or ["", "No condition of the search is plausible."]
    return "\n".join(out) + "\n"
