"""Scale-out on Dask, on this machine: a 1e5-point climb map in one process (the local
executor, both cores as two JAX devices) against a 2-worker LocalCluster (one device
each), after checking that both give the same frame; the Dask path's overhead per chunk
(many cheap chunks of a static study); and each worker's memory over the map's chunks.
Adds the rows under "scale" in results/benchmarks.json.

    .venv/bin/python -m benchmarks.bench_scale
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import ndsweep

ROOT = Path(__file__).resolve().parents[1]
CART = ROOT / "studies" / "paper_cart.toml"

MAP = """
kind = "climb_map"
title = "scale-out map"
[base]
cart = "{cart}"
[grid]
h_r = {{linspace = [0.04, 0.44, {n_h}]}}
T_ratio = {{linspace = [0.5, 1.1, 1000]}}
[solver]
horizon_s = 3.0
[run]
chunk_size = 4096
max_points = 200000
"""

STATIC = """
kind = "static"
title = "overhead"
[base.groups]
b_r = 6.46
cx_b = 0.45
[grid]
h_r = {{linspace = [0.04, 0.44, {n}]}}
[run]
chunk_size = 50
"""


def _rss() -> int:
    import psutil

    return psutil.Process().memory_info().rss


def main() -> dict:
    import pandas as pd

    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        small, big = d / "small.toml", d / "map.toml"
        small.write_text(MAP.format(cart=CART, n_h=5))  # warms the same program
        big.write_text(MAP.format(cart=CART, n_h=100))
        static = d / "static.toml"
        static.write_text(STATIC.format(n=200 * 50))
        ndsweep.run_study(small, progress=False)
        ndsweep.run_study(static, progress=False)
        t = time.perf_counter()
        local = ndsweep.run_study(big, d / "local.parquet", progress=False)
        t_local = time.perf_counter() - t
        t = time.perf_counter()
        ndsweep.run_study(static, d / "s-local.parquet", progress=False)
        t_static_local = time.perf_counter() - t
        t = time.perf_counter()
        with ndsweep.DaskExecutor(workers=2) as ex:
            t_start = time.perf_counter() - t
            ndsweep.run_study(small, progress=False, executor=ex)  # each worker loads it
            ndsweep.run_study(static, progress=False, executor=ex)
            t = time.perf_counter()  # the same output as the local side: one file
            dask = ndsweep.run_study(big, d / "dask.parquet", progress=False, executor=ex)
            t_dask = time.perf_counter() - t
            t = time.perf_counter()
            ndsweep.run_study(static, d / "s-dask.parquet", progress=False, executor=ex)
            t_static_dask = time.perf_counter() - t
            mem: list[dict] = []  # in a run of its own: sampling costs a round trip a chunk

            def sample(i: int) -> None:
                mem.append(ex.client.run(_rss))

            ndsweep.run_study(big, f"{d / 'mem'}/", progress=False, executor=ex, on_chunk=sample)
        pd.testing.assert_frame_equal(local, dask, check_exact=True)  # before any figure
        n_chunks, n_static = -(-len(local) // 4096), 200
        per_worker = {w: [m[w] for m in mem if w in m] for w in mem[0]}
        out = {
            "points": len(local),
            "chunks": n_chunks,
            "same_frame": True,
            "climbed_fraction": float(local.climbed.mean()),
            "one_process_s": t_local,
            "local_cluster_2_workers_s": t_dask,
            "cluster_start_s": t_start,
            "speedup": t_local / t_dask,
            "static_chunks": n_static,
            "static_local_s": t_static_local,
            "static_dask_s": t_static_dask,
            "dask_overhead_ms_per_chunk": 1e3 * (t_static_dask - t_static_local) / n_static,
            "worker_rss_mb": {
                w: {"first": v[0] / 2**20, "last": v[-1] / 2**20, "max": max(v) / 2**20}
                for w, v in per_worker.items()
            },
            "cores": os.cpu_count(),
        }
    path = ROOT / "results" / "benchmarks.json"
    data = json.loads(path.read_text()) if path.exists() else {}
    data["scale"] = out
    path.write_text(json.dumps(data, indent=2) + "\n")
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
