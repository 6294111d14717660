"""Compare two folders of shipped results (e.g. `make studies` before and after a change)
column by column: which columns are bit-identical, and how far the others moved.

    .venv/bin/python -m benchmarks.compare_results OLD_RESULTS_DIR NEW_RESULTS_DIR
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

STUDIES = (
    "fig2",
    "fig7",
    "table2",
    "design_map",
    "climb_map",
    "friction_map",
    "fig7_friction",
    "approach",
    "demo_run",
)


def _column(name: str, a: pd.Series, b: pd.Series) -> str | None:
    """None if equal bit for bit (NaN equal to NaN), else how they differ."""
    if a.dtype != b.dtype:
        return f"{name}: dtype {a.dtype} vs {b.dtype}"
    if a.dtype.kind not in "fc":
        return None if a.equals(b) else f"{name}: values differ"
    x, y = a.to_numpy(), b.to_numpy()
    same = (x == y) | (np.isnan(x) & np.isnan(y))
    if same.all():
        return None
    with np.errstate(invalid="ignore"):  # inf - inf
        d = np.abs(x - y)[~same]
        rel = d / np.maximum(np.abs(x[~same]), 1e-300)
    return (
        f"{name}: {int((~same).sum())} rows, max abs {np.nanmax(d):.3g}, rel {np.nanmax(rel):.3g}"
    )


def compare(old: Path, new: Path, name: str) -> list[str]:
    a, b = pd.read_parquet(old / f"{name}.parquet"), pd.read_parquet(new / f"{name}.parquet")
    if len(a) != len(b):
        return [f"{len(a)} rows vs {len(b)}"]
    out = []
    if set(a.columns) - set(b.columns):
        out.append(f"columns removed: {sorted(set(a.columns) - set(b.columns))}")
    if set(b.columns) - set(a.columns):
        out.append(f"columns added: {sorted(set(b.columns) - set(a.columns))}")
    common = [c for c in a.columns if c in b.columns]
    if common != [c for c in b.columns if c in a.columns]:
        out.append("column order changed")
    out += [d for c in common if (d := _column(c, a[c], b[c]))]
    paths = (old / f"{name}.parquet", new / f"{name}.parquet")
    meta = [json.loads(pq.read_schema(p).metadata[b"ndsweep"]) for p in paths]
    keys = {k for m in meta for k in m} - {"versions"}
    out += [f"metadata '{k}' differs" for k in sorted(keys) if meta[0].get(k) != meta[1].get(k)]
    return out


def main() -> None:
    old, new = Path(sys.argv[1]), Path(sys.argv[2])
    for name in STUDIES:
        if not (old / f"{name}.parquet").exists() or not (new / f"{name}.parquet").exists():
            print(f"{name}: missing")
            continue
        diffs = compare(old, new, name)
        print(f"{name}: " + ("bit-identical" if not diffs else "; ".join(diffs)))
    report = "discover_table2/report.json"
    if (old / report).exists() and (new / report).exists():
        same = json.loads((old / report).read_text()) == json.loads((new / report).read_text())
        print(f"{report}: " + ("identical" if same else "differs"))


if __name__ == "__main__":
    main()
