"""Outputs of `ndsweep calibrate` and `ndsweep discover`: fitted cart files, report.json,
report.md and the before/after pictures. Every file is written atomically."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ._cart import CART_KEYS, OPTIONAL_DEFAULTS, Cart
from ._io import atomic_write_bytes
from .effects import EFFECTS

_KEY_EFFECT = {e.key: e.name for e in EFFECTS.values()}


def _write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, lambda tmp: Path(tmp).write_text(text))


def cart_toml(cart: Cart, fitted: dict, header: list[str]) -> str:
    """A cart file: every key, the fitted ones with their 1-sigma uncertainty as a comment."""
    lines = [f"# {h}" for h in header]
    if cart.name:
        lines.append(f"name = {json.dumps(cart.name)}")
    for key, (unit, meaning) in CART_KEYS.items():
        v = getattr(cart, key)
        if key in OPTIONAL_DEFAULTS and v == OPTIONAL_DEFAULTS[key] and key not in fitted:
            continue
        line = f"{key} = {v!r}"
        if key in fitted:
            sigma = fitted[key]
            effect = f"effect {_KEY_EFFECT[key]}, " if key in _KEY_EFFECT else ""
            line += f"  # {effect}fitted: {v:.6g} +- {sigma:.2g} {unit} (1 sigma)"
        else:
            line += f"  # {unit}, {meaning}"
        lines.append(line)
    return "\n".join(lines) + "\n"


def write_cart(path, cart: Cart, fitted: dict, header: list[str]) -> None:
    _write_text(Path(path), cart_toml(cart, fitted, header))


def _fmt_params(c):
    return ", ".join(
        f"{k} = {v['value']:.4g} ± {v['sigma']:.2g} {v['unit']}" for k, v in c["parameters"].items()
    )


def report_markdown(rep: dict, data_name: str) -> str:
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


def plot_before_after(rep: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = rep["rows"]
    fig, (ax, az) = plt.subplots(1, 2, figsize=(11, 4.2))
    styles = {}
    for r in rows:
        cond = r["input"] if r["ramp_rate_Nm_s"] is None else f"ramp {r['ramp_rate_Nm_s']:g} N m/s"
        styles.setdefault(cond, f"C{len(styles)}")
    for cond, color in styles.items():
        sel = [
            r
            for r in rows
            if (
                r["input"] if r["ramp_rate_Nm_s"] is None else f"ramp {r['ramp_rate_Nm_s']:g} N m/s"
            )
            == cond
        ]
        sel.sort(key=lambda r: r["step_height_m"])
        h = np.array([r["step_height_m"] for r in sel]) * 1e3
        ax.errorbar(
            h,
            [r["measured_Nm"] for r in sel],
            yerr=[r["sd_Nm"] for r in sel],
            fmt="o",
            color=color,
            label=f"{cond}: measured",
        )
        ax.plot(h, [r["baseline_Nm"] for r in sel], "--", color=color, label=f"{cond}: baseline")
        ax.plot(h, [r["augmented_Nm"] for r in sel], "-", color=color, label=f"{cond}: augmented")
    ax.set_xlabel("step height h [mm]")
    ax.set_ylabel("threshold torque [N m]")
    ax.legend(fontsize=7)
    ax.set_title("measured vs simulated")
    x = np.arange(len(rows))
    az.bar(
        x - 0.2, [r["z_before"] for r in rows], 0.4, label=f"baseline (RMS {rep['gap_before']:.2f})"
    )
    az.bar(
        x + 0.2, [r["z_after"] for r in rows], 0.4, label=f"augmented (RMS {rep['gap_after']:.2f})"
    )
    az.axhline(0, color="k", lw=0.8)
    for s in (-2, 2):
        az.axhline(s, color="gray", lw=0.6, ls=":")
    az.set_xticks(x, [r["label"] for r in rows], rotation=60, ha="right", fontsize=7)
    az.set_ylabel("z = (simulated - measured) / sd")
    az.legend(fontsize=8)
    az.set_title(f"residuals; named effect: {rep['named_effect']}")
    fig.suptitle(title)
    fig.tight_layout()
    atomic_write_bytes(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)


def _clean(x):
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (float, np.floating)):
        x = float(x)
        return x if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def write_report(out_dir, rep: dict, data_name: str) -> None:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _write_text(out_dir / "report.json", json.dumps(_clean(rep), indent=2) + "\n")
    _write_text(out_dir / "report.md", report_markdown(rep, data_name))
    plot_before_after(rep, out_dir / "before_after.png", f"ndsweep discover: {data_name}")
