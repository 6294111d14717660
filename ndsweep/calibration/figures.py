"""The before/after picture of `ndsweep discover` (made without pyplot: no global state)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ..atomic import atomic_write_bytes


def _condition(r: dict) -> str:
    return r["input"] if r["ramp_rate_Nm_s"] is None else f"ramp {r['ramp_rate_Nm_s']:g} N m/s"


def plot_before_after(rep: dict, path: Path, title: str) -> Figure:
    """Measured against simulated thresholds, and the residuals before and after."""
    rows = rep["rows"]
    fig = Figure(figsize=(11, 4.2))
    ax, az = fig.subplots(1, 2)
    styles: dict[str, str] = {}
    for r in rows:
        styles.setdefault(_condition(r), f"C{len(styles)}")
    for cond, color in styles.items():
        sel = [r for r in rows if _condition(r) == cond]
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
    return fig
