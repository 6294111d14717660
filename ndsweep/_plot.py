"""Pictures. Headless (Agg): nothing here needs a display."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402

from ._io import atomic_write_bytes  # noqa: E402


def plot_trajectory(si: pd.DataFrame, path, title: str = "") -> None:
    """A Fig. 4/5/6-style picture of an SI trajectory (`trajectory_to_si` output):
    compressions, vertical force components, energies, and the friction factor needed."""
    t = si["t_s"]
    fig, ax = plt.subplots(2, 2, figsize=(11, 7.5), sharex=True)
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
    fig.tight_layout()
    atomic_write_bytes(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
