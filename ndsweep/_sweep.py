"""The sweep engine: a study's grid, flattened, cut into chunks, each chunk one jitted,
vmapped call; finished chunks are saved as they come, so an interrupted sweep resumes.

Every chunk has the same size (the last is padded), so a study compiles once however many
chunks it has; `TRACE_COUNT` counts the traces (tests assert it).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from ._errors import UserError
from ._groups import GROUP_NAMES
from ._inputs import TorqueInput
from ._integrate import STATUS_NAMES, simulate_pool
from ._io import write_parquet
from ._static import static_torque
from ._study import DEFAULT_HORIZON, Study, groups_of
from ._thresholds import min_climb_torque, ramp_horizon, ramp_threshold

#: How many times each chunk function has been traced (compiled), by study kind.
TRACE_COUNT = collections.Counter()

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


@functools.cache
def chunk_function(kind: str, input_type: str, settings, rel_tol: float, bracket: float):
    """The jitted, vmapped function that computes one chunk of a study."""

    def one(p, torque, rate, horizon):
        TRACE_COUNT[kind] += 1  # Python side effect: runs once per trace, not per call
        if input_type == "step":
            th = min_climb_torque(p, horizon, settings, rel_tol, bracket)
        else:
            th = ramp_threshold(p, rate, horizon, settings)
        return dict(min_torque=th.torque, lower=th.lower, status=th.status, run=th.run)

    def pool(p, torque, rate, horizon):
        TRACE_COUNT[kind] += 1
        levels = TorqueInput(torque, jnp.zeros_like(torque), jnp.full_like(torque, jnp.inf))
        run = simulate_pool(p, levels, horizon, settings)
        return dict(status=run.status, run=run)

    # Threshold searches run lane by lane (vmap); single runs go through a lane pool, which
    # refills a finished lane with the next run instead of waiting for the slowest.
    batched = jax.vmap(one) if kind == "min_torque" else pool
    devices = jax.devices()
    if len(devices) == 1:
        return jax.jit(batched)
    # Each device (a CPU core) runs its share of the lanes with its own loops, so a slow
    # lane holds up only its own half of the chunk.
    mesh = jax.sharding.Mesh(np.array(devices), ("lanes",))
    spec = jax.sharding.PartitionSpec("lanes")
    return jax.jit(
        jax.shard_map(batched, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
    )


def lane_multiple() -> int:
    """Chunks are padded to a multiple of the number of devices the lanes are split over."""
    return len(jax.devices())


def _horizons(study: Study, p, input_type):
    if study.horizon is not None:
        return np.full(p.h_r.shape, study.horizon)
    if input_type == "ramp":
        return np.asarray(ramp_horizon(p, study.ramp_rate))
    return np.full(p.h_r.shape, DEFAULT_HORIZON)


def _compute_chunk(study: Study, grid: dict, input_type: str, index: np.ndarray):
    """Rows (a DataFrame) for the grid points `index` of one input type."""
    n = index.size
    pad = (
        np.concatenate([index, np.full(study.chunk_size - n, index[-1])])
        if study.kind != "static"
        else index
    )
    p = groups_of(study, grid, pad)
    t_static = np.asarray(static_torque(p.h_r, p.b_r, p.cx_b))
    cols = {name: np.asarray(getattr(p, name))[:n] for name in GROUP_NAMES}
    cols["input"] = np.full(n, input_type)
    cols["static_torque_mgb"] = t_static[:n]
    if study.kind == "static":
        return pd.DataFrame(cols)
    if "T_ratio" in grid:
        torque = grid["T_ratio"][pad] * t_static
        cols["T_ratio"] = grid["T_ratio"][index]
    elif "T_mgb" in grid:
        torque = grid["T_mgb"][pad]
    else:
        torque = np.zeros(pad.size)
    if study.kind == "climb_map":
        cols["T_mgb"] = torque[:n]
    rate = np.full(pad.size, study.ramp_rate if input_type == "ramp" else 0.0)
    if input_type == "ramp":
        cols["ramp_rate_mgb"] = rate[:n]
    fn = chunk_function(study.kind, input_type, study.settings, study.rel_tol, study.bracket)
    out = jax.device_get(
        fn(p, jnp.asarray(torque), jnp.asarray(rate), jnp.asarray(_horizons(study, p, input_type)))
    )
    if study.kind == "min_torque":
        cols["min_torque_mgb"] = out["min_torque"][:n]
        cols["min_torque_lower_mgb"] = out["lower"][:n]
    cols["status"] = np.asarray(STATUS_NAMES, dtype=object)[out["status"][:n]]
    for field in _RUN_FIELDS:
        cols[field] = np.asarray(getattr(out["run"], field))[:n]
    return pd.DataFrame(cols)


def add_dimensional_columns(df: pd.DataFrame, cart) -> pd.DataFrame:
    """SI columns (units in the names) for the study's cart: its mass, wheelbase and g
    are fixed, every other quantity follows from the row's groups."""
    m, b, g = cart.mass, cart.wheelbase, cart.gravity
    tu, su, fu = m * g * b, np.sqrt(b / g), m * g
    r = b / df["b_r"]
    d = {
        "step_height_m": df["h_r"] * r,
        "wheel_radius_m": r,
        "cm_behind_m": df["cx_b"] * b,
        "cm_above_m": df["cy_b"] * b,
        "k_radial_N_m": df["K"] * fu / b,
        "k_vertical_N_m": df["K_v"] * fu / b,
        "damping_N_s_m": df["D"] * m / su,
        "pitch_inertia_kg_m2": df["I_mb2"] * m * b**2,
        "preload_Nm": df["preload_mgb"] * tu,
        "static_torque_Nm": df["static_torque_mgb"] * tu,
    }
    for col, unit, scale in [
        ("min_torque_mgb", "min_torque_Nm", tu),
        ("T_mgb", "torque_Nm", tu),
        ("ramp_rate_mgb", "ramp_rate_Nm_s", tu / su),
        ("t_liftoff", "t_liftoff_s", su),
        ("t_top", "t_top_s", su),
        ("max_compression", "max_compression_m", b),
        ("min_F_N", "min_F_N_N", fu),
    ]:
        if col in df:
            d[unit] = df[col] * scale
    return pd.concat([df, pd.DataFrame(d)], axis=1)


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
            "tol": study.rel_tol,
            "bracket": study.bracket,
            "horizon": study.horizon,
            "chunk_size": study.chunk_size,
        },
        "plot": study.plot,
    }


def parts_dir(out: Path) -> Path:
    return out.with_name(out.name + ".parts")


def run_study(
    study: Study,
    out,
    resume: bool = False,
    restart: bool = False,
    progress: bool = True,
    on_chunk=None,
) -> pd.DataFrame:
    """Run a study and write its results to `out` (Parquet, atomically).

    Finished chunks are kept in `OUT.parts/` until the end; with `resume` a rerun skips
    them. `on_chunk(i)` is called after chunk i is saved (tests use it to interrupt).
    """
    out = Path(out)
    parts = parts_dir(out)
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

    grid = study.grid()
    size = study.chunk_size if study.kind != "static" else max(study.n_points, 1)
    jobs = [
        (t, np.arange(a, min(a + size, study.n_points)))
        for t in study.inputs
        for a in range(0, study.n_points, size)
    ]
    files = [parts / f"chunk_{i:06d}.parquet" for i in range(len(jobs))]
    done = [f.exists() for f in files]
    total = study.n_points * len(study.inputs)
    with tqdm(
        total=total,
        unit="pt",
        disable=not progress,
        desc=study.title[:30],
        initial=sum(j[1].size for j, d in zip(jobs, done, strict=True) if d),
    ) as bar:
        for i, ((input_type, index), f) in enumerate(zip(jobs, files, strict=True)):
            if done[i]:
                continue
            df = _compute_chunk(study, grid, input_type, index)
            write_parquet(df, f, {"chunk": i})
            bar.update(index.size)
            if on_chunk is not None:
                on_chunk(i)
    df = pd.concat([pd.read_parquet(f) for f in files], ignore_index=True)
    if study.cart is not None:
        df = add_dimensional_columns(df, study.cart)
    write_parquet(df, out, _meta(study))
    shutil.rmtree(parts)
    return df
