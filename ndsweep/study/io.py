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


#: A dataset folder's schema file (the union schema with ndsweep's metadata, no rows;
#: pyarrow's name for it).
COMMON_METADATA = "_common_metadata"


def dataset_part(i: int) -> str:
    """The file name of a dataset folder's chunk `i`."""
    return f"part-{i:06d}.parquet"


def result_files(path: str | Path) -> list[Path]:
    """The Parquet files of a result: the file itself, or a dataset folder's parts in
    chunk order (by number: a millionth chunk has seven digits)."""
    path = Path(path)
    if not path.is_dir():
        return [path]
    parts = [(f.name[len("part-") : -len(".parquet")], f) for f in path.glob("part-*.parquet")]
    return [f for n, f in sorted((int(n), f) for n, f in parts if n.isdigit())]


def read_metadata(path: str | Path) -> dict:
    """ndsweep's metadata of a result file or dataset folder (UserError if it is not
    ndsweep's)."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"result file not found: {path}")
    source = path / COMMON_METADATA if path.is_dir() else path
    if path.is_dir() and not source.exists():
        raise UserError(f"{path}: a folder that is not an ndsweep dataset (no {source.name})")
    try:
        schema = pq.read_schema(source)
    except Exception:
        raise UserError(f"{source}: not a Parquet file") from None
    raw = (schema.metadata or {}).get(METADATA_KEY)
    if raw is None:
        raise UserError(f"{path}: not an ndsweep result (no ndsweep metadata)")
    return json.loads(raw)


def load(path: str | Path) -> pd.DataFrame:
    """Load an ndsweep result (a file, or a dataset folder, its parts in order) as a pandas
    DataFrame; its metadata is in `df.attrs`."""
    meta = read_metadata(path)
    path = Path(path)
    if path.is_dir():
        tables = [pq.read_table(f) for f in result_files(path)]
        df = pa.concat_tables(tables).to_pandas()
    else:
        df = pd.read_parquet(path)
    df.attrs["ndsweep"] = meta
    return df
