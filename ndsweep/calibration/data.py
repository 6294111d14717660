"""Measured-data files: one row per experimental condition (CSV or Parquet).

Columns: `step_height_m`, `input` (`step` or `ramp`), `ramp_rate_Nm_s` (ramp rows),
`preload_Nm` (default: the cart's), `torque_Nm` (the commanded torque at which it climbed:
the step level, or for a ramp the torque at the last lift-off before the top),
`torque_sd_Nm` (1 sigma; default from the command line), optional `label`, and optional
cart-key columns (e.g. `mass`) that override the cart for that row.
"""

from __future__ import annotations

import dataclasses
import io
import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from ..errors import NdsweepWarning, UserError
from ..model.cart import CART_KEYS, CART_SCHEMA, Cart, check_step_height, load_cart
from ..schema import NON_NEGATIVE, POSITIVE, Key, schema, validate

#: The columns of a measured-data file (`ndsweep.schema`; the README's table is this one).
DATA_SCHEMA: dict[str, Key] = {
    "step_height_m": Key("number", "step height h (0 < h < r)", "m", POSITIVE),
    "input": Key("choice", "the input", choices=("step", "ramp")),
    "ramp_rate_Nm_s": Key("number", "ramp rows: the ramp rate", "N m/s", POSITIVE, None),
    "preload_Nm": Key("number", "the preload (default: the cart's)", "N m", NON_NEGATIVE, None),
    "torque_Nm": Key(
        "number",
        "the commanded torque at which it climbed: the step level, or for a ramp the torque "
        "at the last lift-off before the top",
        "N m",
        POSITIVE,
    ),
    "torque_sd_Nm": Key(
        "number", "its 1-sigma uncertainty (rows without one take --sd)", "N m", POSITIVE, None
    ),
    "label": Key("text", "a name of the condition", default=None),
}
REQUIRED = tuple(k for k, key in DATA_SCHEMA.items() if key.default is not None)
OPTIONAL = tuple(k for k in DATA_SCHEMA if k not in REQUIRED)
_TEXT = ("input", "label")
#: A row: the columns above, and any numeric cart key (it overrides the cart for the row).
_ROW = schema(
    "DataRow",
    {
        **DATA_SCHEMA,
        **{
            k: dataclasses.replace(CART_SCHEMA[k], default=None)
            for k in CART_KEYS
            if k not in DATA_SCHEMA
        },
    },
    noun="column",
    blank=True,
)
_SEPARATORS = {";": "semicolons", "\t": "tabs", "|": "bars"}


def _read_table(path: Path) -> pd.DataFrame:
    try:
        if path.suffix.lower() in (".parquet", ".pq"):
            # a null is blank; a NaN stays a value (and is refused as not a number)
            table = pq.read_table(path)
            df = pd.DataFrame(
                {
                    c: pd.Series(table.column(c).to_pylist(), dtype=object)
                    for c in table.column_names
                }
            )
        elif path.suffix.lower() == ".csv":
            # Only an empty cell is blank: "nan", "NA" or "null" are not numbers, not gaps.
            # A line starting with "#" is a comment; a "#" inside a cell is text.
            lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
            text = "".join(line for line in lines if not line.lstrip().startswith("#"))
            df = pd.read_csv(io.StringIO(text), dtype=str, skipinitialspace=True, na_filter=False)
        else:
            raise UserError(f"{path}: measured data must be .csv or .parquet")
    except FileNotFoundError:
        raise UserError(f"data file not found: {path}") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, OSError, ValueError) as err:
        if isinstance(err, UserError):
            raise
        raise UserError(f"{path}: cannot be read ({str(err).splitlines()[0]})") from None
    df.columns = [str(c).strip() for c in df.columns]
    if path.suffix.lower() == ".csv" and len(df.columns) == 1:
        for sep, name in _SEPARATORS.items():
            if sep in df.columns[0]:
                raise UserError(
                    f"{path}: one column '{df.columns[0][:40]}': the file looks separated by "
                    f"{name}; ndsweep reads comma-separated CSV with a decimal point"
                )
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
    """Text columns stripped, every other column a finite float or blank (NaN); every
    value that is not a finite number is named (up to five, and how many more)."""
    out = pd.DataFrame(index=range(len(df)))
    bad: list[tuple[int, str]] = []
    for col in df.columns:
        if col in _TEXT:  # blank cells are ""
            out[col] = df[col].fillna("").astype(str).str.strip().to_numpy()
            continue
        raw = df[col].to_numpy(dtype=object)
        num = np.full(len(raw), np.nan)
        for i, r in enumerate(raw):
            blank = r is None or (isinstance(r, str) and r.strip() == "")
            if blank:
                continue
            if isinstance(r, bool):
                bad.append((i, f"{r!r} (row {i + 1}, column '{col}')"))
                continue
            try:
                v = float(r)
            except (TypeError, ValueError):
                v = math.nan
            if not math.isfinite(v):
                bad.append((i, f"{str(r)!r} (row {i + 1}, column '{col}')"))
            num[i] = v
        out[col] = num
    if bad:
        bad = sorted(bad, key=lambda b: b[0])  # row by row
        more = f" and {len(bad) - 5} more" if len(bad) > 5 else ""
        raise UserError(f"{src}: not a finite number: {', '.join(b for _, b in bad[:5])}{more}")
    return out


def _first(mask: Any) -> int:
    return int(np.flatnonzero(mask)[0])


def _check_rows(out: pd.DataFrame, src: str) -> None:
    """Every row against the row schema: types, ranges, required columns not blank."""
    for i, row in enumerate(out.to_dict("records")):
        given = {
            k: v for k, v in row.items() if not (isinstance(v, float) and math.isnan(v)) and v != ""
        }
        validate(_ROW, given, src, where=f"row {i + 1},")


def _warn_duplicates(out: pd.DataFrame, src: str) -> int:
    """Warn about exact duplicate rows (every column equal); returns how many there are."""
    dup = out.duplicated(keep=False)
    if not dup.any():
        return 0
    first = out[dup].groupby(list(out.columns), dropna=False, sort=False)
    groups = [[int(i) + 1 for i in g.index] for _, g in first]
    n = int(out.duplicated(keep="first").sum())
    shown = "; ".join(" = ".join(f"row {i}" for i in g) for g in groups[:3])
    warnings.warn(
        f"{src}: {n} exact duplicate row(s) ({shown}): each counts as an independent "
        "measurement; remove the copies if they were pasted twice",
        NdsweepWarning,
        stacklevel=3,
    )
    return n


def _fill_and_check(out: pd.DataFrame, src: str, cart: Cart, default_sd: float | None) -> None:
    """Ramp rates, sds and preloads, row by row."""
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
    if "preload_Nm" not in out:
        out["preload_Nm"] = np.nan
    out["preload_Nm"] = out["preload_Nm"].fillna(cart.preload)
    auto = [f"{1e3 * h:.2f} mm {k}" for h, k in zip(out.step_height_m, out.input, strict=True)]
    if "label" not in out:
        out["label"] = auto
    else:  # a blank label is the automatic one
        out["label"] = [lab or a for lab, a in zip(out["label"], auto, strict=True)]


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
    step rows) and a `cart` column holding each row's Cart (the overrides applied);
    `attrs["duplicate_rows"]` counts the exact duplicate rows (an `NdsweepWarning` names
    them).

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
    _check_rows(out, src)
    duplicates = _warn_duplicates(out, src)
    _fill_and_check(out, src, cart, default_sd)
    out["cart"] = _row_carts(out, src, cart)
    out.attrs["duplicate_rows"] = duplicates
    out.attrs["warnings"] = _check_starts(out, src)
    return out


def _check_starts(out: pd.DataFrame, src: str) -> list[str]:
    """Every row's start (`ndsweep.model.plausibility`): UserError for an impossible one,
    a warning (and its line) for each doubtful kind."""
    from ..model.cart import to_groups
    from ..model.plausibility import check_start, screen

    notes: dict[str, str] = {}
    for i, (c, h) in enumerate(zip(out["cart"], out["step_height_m"], strict=True)):
        findings = check_start(to_groups(c, float(h)).as_dict(), units=c.units)
        for f, line in zip(findings, screen(findings, 1, f"{src}: row {i + 1}"), strict=True):
            notes.setdefault(f.code, f"row {i + 1}: {line}")
    for line in notes.values():
        warnings.warn(f"{src}: doubtful starting state, {line}", NdsweepWarning, stacklevel=3)
    return list(notes.values())
