"""Measured-data files: one row per experimental condition (CSV or Parquet).

Columns: `step_height_m`, `input` (`step` or `ramp`), `ramp_rate_Nm_s` (ramp rows),
`preload_Nm` (default: the cart's), `torque_Nm` (the commanded torque at which it climbed:
the step level, or for a ramp the torque at the last lift-off before the top),
`torque_sd_Nm` (1 sigma; default from the command line), optional `label`, and optional
cart-key columns (e.g. `mass`) that override the cart for that row.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..errors import UserError
from ..model.cart import CART_KEYS, Cart, check_step_height, load_cart

REQUIRED = ("step_height_m", "input", "torque_Nm")
OPTIONAL = ("ramp_rate_Nm_s", "preload_Nm", "torque_sd_Nm", "label")
_TEXT = ("input", "label")


def _read_table(path: Path) -> pd.DataFrame:
    try:
        if path.suffix.lower() in (".parquet", ".pq"):
            df = pd.read_parquet(path)
        elif path.suffix.lower() == ".csv":
            df = pd.read_csv(path, dtype=str, skipinitialspace=True, comment="#")
        else:
            raise UserError(f"{path}: measured data must be .csv or .parquet")
    except FileNotFoundError:
        raise UserError(f"data file not found: {path}") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, OSError, ValueError) as err:
        if isinstance(err, UserError):
            raise
        raise UserError(f"{path}: cannot be read ({str(err).splitlines()[0]})") from None
    df.columns = [str(c).strip() for c in df.columns]
    return df


def _check_columns(df: pd.DataFrame, src: str) -> None:
    known = set(REQUIRED) | set(OPTIONAL) | set(CART_KEYS)
    for col in df.columns:
        if col not in known:
            raise UserError(
                f"{src}: unknown column '{col}' (known: {', '.join((*REQUIRED, *OPTIONAL))}, "
                "or a cart key)"
            )
    for col in REQUIRED:
        if col not in df.columns:
            raise UserError(f"{src}: missing column '{col}'")
    if len(df) == 0:
        raise UserError(f"{src}: no rows")


def _typed(df: pd.DataFrame, src: str) -> pd.DataFrame:
    """Text columns stripped, every other column a finite float or blank (NaN)."""
    out = pd.DataFrame(index=range(len(df)))
    for col in df.columns:
        if col in _TEXT:
            out[col] = df[col].astype(str).str.strip().to_numpy()
            continue
        raw = df[col].to_numpy()
        num = pd.to_numeric(pd.Series(raw), errors="coerce").to_numpy(dtype=float)
        for i, (r, v) in enumerate(zip(raw, num, strict=True)):
            blank = r is None or (isinstance(r, float) and math.isnan(r)) or str(r).strip() == ""
            if math.isnan(v) and not blank:
                raise UserError(f"{src}: row {i + 1}, column '{col}': '{r}' is not a number")
            if math.isinf(v):
                raise UserError(f"{src}: row {i + 1}, column '{col}': must be finite")
        out[col] = num
    return out


def _first(mask: Any) -> int:
    return int(np.flatnonzero(mask)[0])


def _fill_and_check(out: pd.DataFrame, src: str, cart: Cart, default_sd: float | None) -> None:
    """Inputs, required values, ramp rates, sds and preloads, row by row."""
    bad = ~out["input"].isin(["step", "ramp"])
    if bad.any():
        i = _first(bad)
        raise UserError(
            f"{src}: row {i + 1}: unknown input '{out['input'][i]}' (use 'step' or 'ramp')"
        )
    for col in ("step_height_m", "torque_Nm"):
        if out[col].isna().any():
            raise UserError(f"{src}: row {_first(out[col].isna()) + 1}: '{col}' is empty")
    if "ramp_rate_Nm_s" not in out:
        out["ramp_rate_Nm_s"] = np.nan
    ramp = out["input"] == "ramp"
    bad = ramp & ~(out["ramp_rate_Nm_s"] > 0)
    if bad.any():
        raise UserError(
            f"{src}: row {_first(bad) + 1}: a ramp row needs a positive 'ramp_rate_Nm_s'"
        )
    out.loc[~ramp, "ramp_rate_Nm_s"] = np.nan
    if "torque_sd_Nm" not in out:
        out["torque_sd_Nm"] = np.nan
    if out["torque_sd_Nm"].isna().any():
        if default_sd is None:
            i = _first(out["torque_sd_Nm"].isna())
            raise UserError(
                f"{src}: row {i + 1} has no 'torque_sd_Nm'; give one, or a default sd "
                "(--sd, or sd=)"
            )
        out["torque_sd_Nm"] = out["torque_sd_Nm"].fillna(default_sd)
    bad = ~(out["torque_sd_Nm"] > 0)
    if bad.any():
        i = _first(bad)
        raise UserError(
            f"{src}: row {i + 1}: 'torque_sd_Nm' must be positive, got {out['torque_sd_Nm'][i]:g}"
        )
    if "preload_Nm" not in out:
        out["preload_Nm"] = np.nan
    out["preload_Nm"] = out["preload_Nm"].fillna(cart.preload)
    if "label" not in out:
        out["label"] = [
            f"{1e3 * h:.2f} mm {k}" for h, k in zip(out.step_height_m, out.input, strict=True)
        ]


def _row_carts(out: pd.DataFrame, src: str, cart: Cart) -> list[Cart]:
    """Each row's cart: `cart` with the row's cart-key columns and preload applied."""
    carts = []
    for i in range(len(out)):
        changes = {k: float(out[k][i]) for k in CART_KEYS if k in out and not np.isnan(out[k][i])}
        changes["preload"] = float(out["preload_Nm"][i])
        try:
            c = cart.replace(**changes)
            check_step_height(c, float(out["step_height_m"][i]))
        except UserError as err:
            raise UserError(f"{src}: row {i + 1}: {err}") from None
        carts.append(c)
    return carts


def read_measurements(
    path: str | Path, cart: Cart | str | Path, default_sd: float | None = None
) -> pd.DataFrame:
    """Read and validate a measured-data file (CSV or Parquet) against `cart`.

    **Arguments:**
        path: the data file (columns: see the module docstring and the README).
        cart: the cart of the experiments (or its file); a row's cart-key columns override
            it.
        default_sd: the torque sd [N m] of rows without `torque_sd_Nm`.

    **Returns:** a DataFrame with every column filled in (sd, preload, ramp rate: NaN on
    step rows) and a `cart` column holding each row's Cart (the overrides applied).

    **Raises:** `UserError` naming the file, row and column of the first problem.

    Example:
        >>> rows = ndsweep.read_measurements("studies/data/table2.csv", cart)
        >>> rows[["label", "torque_Nm", "torque_sd_Nm"]]
    """
    if not isinstance(cart, Cart):
        cart = load_cart(cart)
    path = Path(path)
    src = str(path)
    df = _read_table(path)
    _check_columns(df, src)
    out = _typed(df, src)
    _fill_and_check(out, src, cart, default_sd)
    out["cart"] = _row_carts(out, src, cart)
    return out
