"""Files written by `ndsweep calibrate` and `ndsweep discover`: fitted cart files (TOML),
report.json, report.md and before_after.png. Every file is written atomically."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..atomic import atomic_write_text
from ..model.cart import CART_KEYS, OPTIONAL_DEFAULTS, Cart
from ..model.effects import EFFECT_BY_KEY
from .figures import plot_before_after
from .markdown import report_markdown

if TYPE_CHECKING:
    from .discover import DiscoveryReport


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
            effect = f"effect {EFFECT_BY_KEY[key].name}, " if key in EFFECT_BY_KEY else ""
            line += f"  # {effect}fitted: {v:.6g} +- {sigma:.2g} {unit} (1 sigma)"
        else:
            line += f"  # {unit}, {meaning}"
        lines.append(line)
    return "\n".join(lines) + "\n"


def write_cart(path: str | Path, cart: Cart, fitted: dict, header: list[str]) -> None:
    """Write `cart` as a cart file (`cart_toml`), atomically."""
    atomic_write_text(Path(path), cart_toml(cart, fitted, header))


def _clean(x: object) -> object:
    """`x` as plain JSON data: numpy scalars as Python numbers, non-finite floats as null."""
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


def write_discovery(
    out_dir: str | Path, report: DiscoveryReport, data_name: str, origin: str
) -> None:
    """Everything `ndsweep discover` writes, in `out_dir`: report.json, report.md,
    before_after.png, cart_baseline.toml and cart_augmented.toml (with the fitted values and
    their 1-sigma uncertainties; `origin` says where they came from in the carts' header)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rep = report.to_dict()
    atomic_write_text(out_dir / "report.json", json.dumps(_clean(rep), indent=2) + "\n")
    atomic_write_text(out_dir / "report.md", report_markdown(rep, data_name))
    plot_before_after(rep, out_dir / "before_after.png", f"ndsweep discover: {data_name}")
    base, after = report.baseline_fit, report.augmented_fit
    header = [f"Calibrated baseline by {origin}."]
    write_cart(out_dir / "cart_baseline.toml", report.baseline_cart, base.sigmas, header)
    header = [f"Augmented by {origin}: named effect {report.named_effect} ({report.reason})."]
    write_cart(out_dir / "cart_augmented.toml", report.augmented_cart, after.sigmas, header)


def write_plan(out_dir: str | Path, report: DiscoveryReport, data_name: str) -> None:
    """What `ndsweep plan` writes in `out_dir`: plan.json (the verdict, the leaders and the
    proposed experiments) and plan.md."""
    from .markdown import plan_markdown

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rep = report.to_dict()
    keep = ("named_effect", "reason", "criterion", "leaders", "next_experiments")
    plan = {k: rep[k] for k in keep}
    plan["models"] = {
        c["name"]: c
        for c in [rep["baseline"], *rep["candidates"], *rep["pairs"]]
        if c["name"] in rep["leaders"]
    }
    atomic_write_text(out_dir / "plan.json", json.dumps(_clean(plan), indent=2) + "\n")
    atomic_write_text(out_dir / "plan.md", plan_markdown(rep, data_name))
