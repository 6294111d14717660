"""Pictures of results and time series. Figures are made without pyplot (no backend, no
display, no global state); each function saves its figure and returns it."""

from __future__ import annotations

from os import PathLike as _PathLike
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from ..atomic import atomic_write_bytes
from ..errors import UserError

PathLike = str | _PathLike


def plot_trajectory(si: pd.DataFrame, path: PathLike, title: str = "") -> Figure:
    """A Fig. 4/5/6-style picture of an SI trajectory (`trajectory_to_si` output):
    compressions, vertical force components, energies, and the friction factor needed."""
    t = si["t_s"]
    fig = Figure(figsize=(11, 7.5))
    ax = fig.subplots(2, 2, sharex=True)
    a = ax[0, 0]
    a.plot(t, 1e3 * si["c_m"], label="radial compression $c$")
    a.plot(t, 1e3 * si["delta_m"].where(si["contact"]), label=r"floor compression $\delta$")
    a.axhline(0, color="0.6", lw=0.6)
    a.set_ylabel("compression [mm]")
    a.set_title("Tire compression (Fig. 5)")
    a = ax[0, 1]
    total = si["Fy_radial_N"] + si["Fy_tangential_N"] + si["Fy_floor_N"]
    a.plot(t, si["Fy_radial_N"], label="radial spring-damper")
    a.plot(t, si["Fy_tangential_N"], label="tangential (torque reaction)")
    a.plot(t, si["Fy_floor_N"], label="floor spring-damper")
    a.plot(t, total, "k", lw=1.2, label="total")
    a.set_ylabel("vertical force [N]")
    a.set_title("Vertical forces at the front wheel (Fig. 6)")
    a = ax[1, 0]
    a.plot(t, si["E_kinetic_J"], label="kinetic")
    a.plot(t, si["E_spring_J"], label="springs")
    a.plot(t, si["E_gravity_J"] - si["E_gravity_J"].iloc[0], label="gravity (from start)")
    a.set_ylabel("energy [J]")
    a.set_xlabel("t [s]")
    a.set_title("Energies (Fig. 4)")
    a = ax[1, 1]
    a.plot(t, si["mu_c"], label=r"$\mu_c = F_T/F_N$")
    a.axhline(1.0, color="0.6", lw=0.6, ls="--")
    a.set_ylim(0, max(2.0, min(10.0, float(si["mu_c"].quantile(0.98)) * 1.1)))
    a.set_ylabel(r"friction factor needed $\mu_c$")
    a.set_xlabel("t [s]")
    a.set_title("Corner friction needed")
    for a in ax.flat:
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
        off = si.index[~si["contact"]]
        if len(off):
            a.axvline(t[off[0]], color="r", lw=0.8, ls=":")
    fig.suptitle(title)
    return _save(fig, path)


#: Axis labels in the paper's symbols.
LABELS = {
    "h_r": "$h/r$",
    "b_r": "$b/r$",
    "cx_b": "$c_x/b$",
    "cy_b": "$c_y/b$",
    "K": "$K = k_c b/(mg)$",
    "K_v": "$K_v = k_v b/(mg)$",
    "D": r"$D = k_d\sqrt{b/g}/m$",
    "I_mb2": "$I/(mb^2)$",
    "Jw_mb2": "$J_w/(mb^2)$",
    "preload_mgb": r"$T_{pre}/(mgb)$",
    "T_mgb": "$T_f/(mgb)$",
    "T_ratio": r"$T_f/T_{static}$",
    "static_torque_mgb": r"$T_{static}/(mgb)$",
    "min_torque_mgb": r"$T_{min}/(mgb)$",
    "max_mu_c": r"max $\mu_c$ needed",
    "mu_corner": r"$\mu$ (corner)",
    "mu_floor": r"$\mu$ (floor)",
    "v0_gb": r"$v_0/\sqrt{gb}$",
    "slip_time_corner": r"time slipping at the corner $t\sqrt{g/b}$",
}


def _fixed_title(meta, used):
    base = dict(meta.get("base", {}))
    for k, v in meta.get("axes", {}).items():  # a one-value axis fixes its group too
        if len(v) == 1:
            base[k] = float(v[0])
    fixed = [
        f"{k}={base[k]:.4g}"
        for k in ("h_r", "b_r", "cx_b", "cy_b", "K", "K_v", "D", "I_mb2", "preload_mgb", "Jw_mb2")
        if k not in used and k in base and base[k] == base[k]
    ]
    return meta.get("title", "") + ("\n" + ", ".join(fixed) if fixed else "")


def _save(fig: Figure, path: PathLike) -> Figure:
    fig.tight_layout()
    atomic_write_bytes(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    return fig


def plot_curves(
    df: pd.DataFrame,
    meta: dict,
    x: str,
    hue: str | None,
    y: str,
    path: PathLike,
    facet: str | None = None,
) -> Figure:
    """Curves of y against x, one per hue value, with the static torque dashed; one panel
    per value of `facet` (sharing the y axis), if given."""
    panels = [(None, df)] if facet is None else list(df.groupby(facet, sort=True))[::-1]
    fig = Figure(figsize=(6.0 * len(panels) if facet else 7.5, 5))
    axes = fig.subplots(1, len(panels), squeeze=False, sharey=True)[0]
    for ax, (fv, sub) in zip(axes, panels, strict=True):
        _draw_curves(ax, sub, x, hue, y)
        if facet is not None:
            name = LABELS.get(facet, facet)
            no_slip = " (no slip)" if isinstance(fv, (float, np.floating)) and np.isinf(fv) else ""
            ax.set_title(f"{name} = {fv:g}{no_slip}", fontsize=10)
    fixed = _fixed_title(meta, {x, hue, facet})
    if facet is None:
        axes[0].set_title(fixed, fontsize=9)
    else:
        fig.suptitle(fixed, fontsize=9)
    return _save(fig, path)


def _draw_curves(ax: Any, df: pd.DataFrame, x: str, hue: str | None, y: str) -> None:
    groups = [(None, df)] if hue is None else list(df.groupby(hue, sort=True))
    inputs = sorted(df["input"].unique()) if "input" in df else [None]
    for i, (hv, sub) in enumerate(groups):
        color = f"C{i % 10}"
        for inp in inputs:
            s = sub if inp is None else sub[sub["input"] == inp]
            s = s.sort_values(x)
            label = (f"{hue} = {hv:g}" if hue else "") + (f" ({inp})" if len(inputs) > 1 else "")
            ls = "-" if inp in (None, "step") else "-."
            ax.plot(s[x], s[y], ls, marker="o", ms=3, color=color, label=label or None)
            bad = s[s["status"] != "ok"] if "status" in s else s.iloc[:0]
            if len(bad):
                ax.plot(bad[x], bad[y], "x", color="k", ms=6)
        if y != "static_torque_mgb" and hue in ("h_r", "b_r", "cx_b"):
            s = sub.drop_duplicates(x).sort_values(x)
            ax.plot(s[x], s["static_torque_mgb"], "--", color=color, lw=1, alpha=0.7)
    if y != "static_torque_mgb":
        if hue not in ("h_r", "b_r", "cx_b"):  # the static torque is the same for every hue
            s = df.drop_duplicates(x).sort_values(x)
            ax.plot(s[x], s["static_torque_mgb"], "--", color="k", lw=1.2)
        ax.plot([], [], "--", color="k", lw=1.2, label="static (rigid)")
    if "status" in df and (df["status"] != "ok").any():
        ax.plot([], [], "x", color="k", label="status not ok")
    ax.set_xlabel(LABELS.get(x, x))
    ax.set_ylabel(LABELS.get(y, y))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def plot_maps(
    df: pd.DataFrame, meta: dict, x: str, y: str, fields: list[str], path: PathLike
) -> Figure:
    """Filled contour maps with labelled contours, one panel per field."""
    fig = Figure(figsize=(6.2 * len(fields), 5))
    axes = fig.subplots(1, len(fields), squeeze=False)
    xs, ys = np.sort(df[x].unique()), np.sort(df[y].unique())
    for ax, field in zip(axes[0], fields, strict=True):
        z = df.pivot_table(index=y, columns=x, values=field, aggfunc="first")
        z = z.reindex(index=ys, columns=xs).to_numpy(dtype=float)
        label = LABELS.get(field, field)
        if field == "max_mu_c":  # peaks of mu_c span decades: show them on a log scale
            z = np.log10(np.where(z > 0, z, np.nan))
            label = r"$\log_{10}$ " + label
        finite = np.isfinite(z)
        if finite.sum() < 4:
            ax.text(0.5, 0.5, f"too few finite values of {field}", transform=ax.transAxes)
            continue
        lo, hi = np.nanpercentile(z[finite], [1, 99])
        levels = np.linspace(lo, hi, 12)
        cs = ax.contourf(xs, ys, np.clip(z, lo, hi), levels=levels, cmap="viridis", extend="both")
        lines = ax.contour(xs, ys, z, levels=levels[::2], colors="w", linewidths=0.7)
        ax.clabel(lines, fmt="%.3g", fontsize=7)
        fig.colorbar(cs, ax=ax, label=label)
        if "status" in df:
            bad = df[df["status"] != "ok"]
            if len(bad):
                ax.plot(bad[x], bad[y], "x", color="r", ms=4, label="status not ok")
                ax.legend(fontsize=7, loc="upper left")
        ax.set_xlabel(LABELS.get(x, x))
        ax.set_ylabel(LABELS.get(y, y))
        if y in ("K", "K_v", "D") and ys.min() > 0 and ys.max() / ys.min() > 20:
            ax.set_yscale("log")
        ax.set_title(label, fontsize=10)
    fig.suptitle(_fixed_title(meta, {x, y}), fontsize=9)
    return _save(fig, path)


def plot_climb_map(df: pd.DataFrame, meta: dict, x: str, y: str, path: PathLike) -> Figure:
    """Where the cart climbs on (x, torque), coloured by the time to the top."""
    fig = Figure(figsize=(7.5, 5))
    ax = fig.subplots()
    xs, ys = np.sort(df[x].unique()), np.sort(df[y].unique())
    top = df.pivot_table(index=y, columns=x, values="t_top", aggfunc="first")
    top = top.reindex(index=ys, columns=xs).to_numpy(dtype=float)
    climbed = np.isfinite(top)
    ax.pcolormesh(
        xs, ys, np.where(climbed, np.nan, 1.0), cmap="Greys", vmin=0, vmax=3, shading="nearest"
    )
    mesh = ax.pcolormesh(
        xs, ys, np.where(climbed, top, np.nan), cmap="viridis_r", shading="nearest"
    )
    fig.colorbar(mesh, ax=ax, label=r"time to the top $t\sqrt{g/b}$ (grey: did not climb)")
    bad = df[df["status"] != "ok"]
    if len(bad):
        ax.plot(bad[x], bad[y], "x", color="r", ms=3, label="status not ok")
    if y == "T_ratio":
        ax.axhline(1.0, color="w", ls="--", lw=1, label="static torque")
    elif y == "T_mgb" and x != "T_mgb":
        s = df.drop_duplicates(x).sort_values(x)
        ax.plot(s[x], s["static_torque_mgb"], "w--", lw=1, label="static torque")
    ax.legend(fontsize=8, loc="upper left")
    ax.set_xlabel(LABELS.get(x, x))
    ax.set_ylabel(LABELS.get(y, y))
    ax.set_title(_fixed_title(meta, {x, y}), fontsize=9)
    return _save(fig, path)


def plot_result(
    df: pd.DataFrame,
    meta: dict,
    path: PathLike,
    x: str | None = None,
    y: str | None = None,
    hue: str | None = None,
) -> Figure:
    """The right picture for a study's results (see `ndsweep plot --help`)."""
    kind = meta["kind"]
    axes = [a for a, v in meta["axes"].items() if len(v) > 1]
    defaults = meta.get("plot", {})
    x = x or defaults.get("x") or (axes[0] if axes else None)
    if x is None:
        raise UserError("the result has no varying axis to plot against")
    for name, v in (("--x", x), ("--y", y), ("--hue", hue)):
        if v is not None and v not in df.columns:
            raise UserError(f"{name} {v}: no such column")
    style = defaults.get("style", "map" if kind == "climb_map" else "curves")
    if kind == "climb_map":
        torque_axis = "T_ratio" if "T_ratio" in meta["axes"] else "T_mgb"
        return plot_climb_map(df, meta, x, y or torque_axis, path)
    if style == "map" and hue is None:
        y2 = y or defaults.get("y") or next((a for a in axes if a != x), None)
        if y2 is None:
            raise UserError("a map needs two varying axes (--x and --y)")
        fields = ["min_torque_mgb", "max_mu_c"] if kind == "min_torque" else ["static_torque_mgb"]
        if kind == "min_torque" and "slip_time_corner" in df:  # the friction model
            fields = ["min_torque_mgb", "slip_time_corner"]
        return plot_maps(df, meta, x, y2, fields, path)
    facet = defaults.get("facet")
    hue = hue or defaults.get("hue") or next((a for a in axes if a not in (x, facet)), None)
    value = y or ("min_torque_mgb" if kind == "min_torque" else "static_torque_mgb")
    others = [a for a in axes if a not in (x, hue, facet)]
    if others:
        raise UserError(
            f"axes {', '.join(others)} also vary: choose --x and --hue, or run a "
            f"study that fixes them"
        )
    return plot_curves(df, meta, x, hue, value, path, facet=facet)
