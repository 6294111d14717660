"""report.md of `ndsweep discover`."""

from __future__ import annotations


def _fmt_params(c):
    return ", ".join(
        f"{k} = {v['value']:.4g} ± {v['sigma']:.2g} {v['unit']}" for k, v in c["parameters"].items()
    )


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
    for c in [b, *rep["candidates"]]:
        score = c[key]
        out.append(
            f"| {c['name']} | {_fmt_params(c)} | {c['chi2']:.2f} | "
            f"{score:.2f} | {c['cv_error']:.2f} | {c['gap']:.2f} |"
        )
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
