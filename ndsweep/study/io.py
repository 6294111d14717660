"""Parquet files: atomic writes with ndsweep's metadata, and loading them back."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from ..atomic import atomic_write_bytes
from ..errors import UserError
from ..provenance import versions

METADATA_KEY = b"ndsweep"


def write_parquet(df: pd.DataFrame, path: str | Path, meta: dict, **options: Any) -> None:
    """Write `df` to `path` atomically, with `meta` (JSON) plus versions in the metadata;
    `options` go to `pyarrow.parquet.write_table`."""
    table = pa.Table.from_pandas(df, preserve_index=False)
    info = {"versions": versions(), **meta}
    table = table.replace_schema_metadata(
        {**(table.schema.metadata or {}), METADATA_KEY: json.dumps(info).encode()}
    )
    atomic_write_bytes(path, lambda tmp: pq.write_table(table, tmp, **options))


def read_metadata(path: str | Path) -> dict:
    """ndsweep's metadata of a result file (UserError if it is not ndsweep's)."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"result file not found: {path}")
    try:
        schema = pq.read_schema(path)
    except Exception:
        raise UserError(f"{path}: not a Parquet file") from None
    raw = (schema.metadata or {}).get(METADATA_KEY)
    if raw is None:
        raise UserError(f"{path}: not an ndsweep result (no ndsweep metadata)")
    return json.loads(raw)


def load(path: str | Path) -> pd.DataFrame:
    """Load an ndsweep result as a pandas DataFrame; its metadata is in `df.attrs`."""
    meta = read_metadata(path)
    df = pd.read_parquet(path)
    df.attrs["ndsweep"] = meta
    return df
