"""The sweep engine: a study's grid, flattened, cut into chunks, each chunk one call of the
batched engine (`ndsweep.engine.batch`); finished chunks are saved as they come, so an
interrupted sweep resumes.

Every chunk has the same size (the last is padded), so a study compiles once however many
chunks it has.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
from tqdm.auto import tqdm

from ..engine.batch import ramp_thresholds, run_batch, step_thresholds
from ..engine.integrate import FRICTION_FIELDS
from ..engine.status import STATUS_NAMES
from ..errors import UserError
from ..model.groups import GROUP_NAMES
from ..model.static import static_torque
from .columns import add_dimensional_columns
from .io import write_parquet
from .spec import Study, load_study

_RUN_FIELDS = (
    "climbed",
    "t_liftoff",
    "t_top",
    "n_switches",
    "max_compression",
    "max_mu_c",
    "min_F_N",
    "steps",
    "t_end",
    "energy_stop",
)


def _levels(grid: dict, index: np.ndarray, t_static: np.ndarray) -> np.ndarray:
    """The step level of each point of a climb map (over m g b)."""
    if "T_ratio" in grid:
        return grid["T_ratio"][index] * t_static
    return np.asarray(grid["T_mgb"][index], dtype=float)


def compute_chunk(study: Study, grid: dict, input_type: str, index: np.ndarray) -> pd.DataFrame:
    """Rows (a DataFrame) for the grid points `index` of one input type."""
    p = study.groups_at(grid, index)
    t_static = np.asarray(static_torque(p.h_r, p.b_r, p.cx_b))
    cols: dict[str, Any] = {name: np.asarray(getattr(p, name)) for name in GROUP_NAMES}
    cols["input"] = np.full(index.size, input_type)
    cols["static_torque_mgb"] = t_static
    if study.kind == "static":
        return pd.DataFrame(cols)
    if "T_ratio" in grid:
        cols["T_ratio"] = grid["T_ratio"][index]
    solver, thresholds, block = study.settings, study.thresholds, study.chunk_size
    if study.kind == "climb_map":
        level = _levels(grid, index, t_static)
        cols["T_mgb"] = level
        run = run_batch(p, level, thresholds.step_horizon_for(p), solver, block=block)
        status = run.status
    else:
        if input_type == "ramp":
            rate = np.full(index.size, study.ramp_rate)
            cols["ramp_rate_mgb"] = rate
            th = ramp_thresholds(p, rate, solver, thresholds, block=block)
        else:
            th = step_thresholds(p, solver, thresholds, block=block)
        cols["min_torque_mgb"] = th.torque
        cols["min_torque_lower_mgb"] = th.lower
        status, run = th.status, th.run
    cols["status"] = np.asarray(STATUS_NAMES, dtype=object)[status]
    fields = _RUN_FIELDS + (FRICTION_FIELDS if study.settings.friction else ())
    for field in fields:
        cols[field] = np.asarray(getattr(run, field))
    return pd.DataFrame(cols)


def _meta(study: Study) -> dict:
    return {
        "kind": study.kind,
        "title": study.title,
        "study": study.text,
        "study_digest": study.digest,
        "axes": {k: v.tolist() for k, v in study.axes.items()},
        "base": study.base,
        "inputs": list(study.inputs),
        "cart": study.cart.to_dict() if study.cart else None,
        "solver": {
            **dataclasses.asdict(study.settings),
            "tol": study.thresholds.tol,
            "bracket": study.thresholds.bracket,
            "horizon": study.thresholds.horizon,
            "chunk_size": study.chunk_size,
        },
        "plot": study.plot,
    }


def parts_dir(out: Path) -> Path:
    """The folder of an unfinished run's saved chunks."""
    return out.with_name(out.name + ".parts")


def _jobs(study: Study) -> list[tuple[str, np.ndarray]]:
    """(input type, grid indices) of every chunk, in order."""
    size = study.chunk_size if study.kind != "static" else max(study.n_points, 1)
    return [
        (t, np.arange(a, min(a + size, study.n_points)))
        for t in study.inputs
        for a in range(0, study.n_points, size)
    ]


def _prepare_parts(study: Study, parts: Path, resume: bool, restart: bool) -> None:
    """Check an earlier run's saved chunks against this study, or start afresh."""
    manifest = {
        "study_digest": study.digest,
        "chunk_size": study.chunk_size,
        "n_points": study.n_points,
        "inputs": list(study.inputs),
    }
    if parts.exists():
        old = None
        try:
            old = json.loads((parts / "manifest.json").read_text())
        except (OSError, ValueError):
            pass
        if restart or old is None:
            shutil.rmtree(parts)
        elif not resume:
            raise UserError(
                f"{parts} holds an interrupted run: add --resume to continue "
                f"it or --restart to discard it"
            )
        elif old != manifest:
            raise UserError(
                f"{parts} belongs to a different study or chunk size: use --restart to discard it"
            )
    parts.mkdir(parents=True, exist_ok=True)
    (parts / "manifest.json").write_text(json.dumps(manifest))


def run_study(
    study: Study | str | Path,
    out: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    *,
    restart: bool = False,
    on_chunk: Callable[[int], None] | None = None,
) -> pd.DataFrame:
    """Run a study: every grid point, chunk by chunk.

    **Arguments:**
        study: a `Study`, or the path of a study file.
        out: the result file (Parquet, written atomically at the end, with the study and
            the versions in its metadata); None computes in memory only. Finished chunks
            are kept in `OUT.parts/` until the end.
        resume: continue an interrupted run with the same `out`, redoing only the
            unfinished chunks.
        progress: show a progress bar.
        restart: discard an interrupted run's saved chunks.
        on_chunk: called with the chunk's number after each chunk is saved.

    **Returns:** the results as a pandas DataFrame (the README's schema).

    **Raises:** `UserError` for a bad study file, or saved chunks that do not match.

    Example:
        >>> df = ndsweep.run_study("studies/fig7.toml", out="results/fig7.parquet")
        >>> df.pivot_table(index="h_r", columns="K", values="min_torque_Nm")
    """
    if not isinstance(study, Study):
        study = load_study(study)
    parts = None
    if out is not None:
        out = Path(out)
        parts = parts_dir(out)
        _prepare_parts(study, parts, resume, restart)
    grid = study.grid()
    jobs = _jobs(study)
    files = [None if parts is None else parts / f"chunk_{i:06d}.parquet" for i in range(len(jobs))]
    frames: list[pd.DataFrame | None] = [
        None if f is None or not f.exists() else pd.read_parquet(f) for f in files
    ]
    done_points = sum(j[1].size for j, f in zip(jobs, frames, strict=True) if f is not None)
    total = study.n_points * len(study.inputs)
    with tqdm(
        total=total, unit="pt", disable=not progress, desc=study.title[:30], initial=done_points
    ) as bar:
        for i, (input_type, index) in enumerate(jobs):
            if frames[i] is not None:
                continue
            df = compute_chunk(study, grid, input_type, index)
            f = files[i]
            if f is None:  # in memory, typed as a saved chunk reads back
                frames[i] = pa.Table.from_pandas(df, preserve_index=False).to_pandas()
            else:
                write_parquet(df, f, {"chunk": i})
                frames[i] = pd.read_parquet(f)
            bar.update(index.size)
            if on_chunk is not None:
                on_chunk(i)
    df = pd.concat(frames, ignore_index=True)
    if study.cart is not None:
        df = add_dimensional_columns(df, study.cart)
    if out is not None and parts is not None:
        write_parquet(df, out, _meta(study))
        shutil.rmtree(parts)
    return df
