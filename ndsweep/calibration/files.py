"""Files written by `ndsweep calibrate` and `ndsweep discover`: fitted cart files (TOML),
report.json, report.md and before_after.png. Every file is written atomically."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..model.cart import CART_KEYS, OPTIONAL_DEFAULTS, Cart
from ..model.effects import EFFECT_BY_KEY
from ..study.io import atomic_write_bytes
from .discover import DiscoveryReport
from .figures import plot_before_after
from .markdown import report_markdown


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
            effect = f"effect {EFFECT_BY_KEY[key].name}, " if key in EFFECT_BY_KEY else ""
            line += f"  # {effect}fitted: {v:.6g} +- {sigma:.2g} {unit} (1 sigma)"
        else:
            line += f"  # {unit}, {meaning}"
        lines.append(line)
    return "\n".join(lines) + "\n"


def write_cart(path: str | Path, cart: Cart, fitted: dict, header: list[str]) -> None:
    _write_text(Path(path), cart_toml(cart, fitted, header))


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


def write_report(out_dir: str | Path, report: DiscoveryReport, data_name: str) -> None:
    """report.json, report.md and before_after.png of a discovery, in `out_dir`."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rep = report.to_dict()
    _write_text(out_dir / "report.json", json.dumps(_clean(rep), indent=2) + "\n")
    _write_text(out_dir / "report.md", report_markdown(rep, data_name))
    plot_before_after(rep, out_dir / "before_after.png", f"ndsweep discover: {data_name}")
