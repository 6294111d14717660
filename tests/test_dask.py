"""Scale-out: a study on every local device and on a Dask cluster (loopback only) gives the
frame of the local executor, bit for bit, and no fault loses or duplicates a row."""

from __future__ import annotations

import json
import os
import signal
import sys

import jax
import numpy as np
import pandas as pd
import pyarrow.dataset as pads
import pyarrow.parquet as pq
import pytest

import ndsweep
from ndsweep.cli import main
from ndsweep.config import configuration, configure
from ndsweep.engine.batch import step_thresholds
from ndsweep.errors import UserError
from ndsweep.study import executors
from ndsweep.study.executors import Chunk, DaskExecutor, WorkerMismatch, _dask_task
from ndsweep.study.io import load, read_metadata
from ndsweep.study.spec import Study, load_study
from ndsweep.study.store import parts_dir
from ndsweep.study.sweep import run_study

from .helpers import CLIMB_STUDY, PAPER_CART, ROOT, one_line_error

#: 24 chunks of 4 points: enough that a fault strikes in the middle of the sweep.
MAP = CLIMB_STUDY.replace("[0.1, 0.2, 0.3]", "{{linspace = [0.1, 0.32, 12]}}").replace(
    "[0.6, 0.95, 1.2]", "{{linspace = [0.6, 1.2, 8]}}"
)
#: Thresholds (the search pool) with points the model cannot compute (no rest state) or
#: flags (a corner that would pull): rows with a status, never a failed task. Its solver
#: and chunks are those of `tests/test_sweep.py`'s failed-points study: one program for both.
THRESHOLDS = """
kind = "min_torque"
title = "dask thresholds"
[base]
cart = "{cart}"
[grid]
h_r = [0.04, 0.25, 0.4]
K = [40, 2000]
[run]
chunk_size = 2
"""


@pytest.fixture(scope="module")
def study_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("dask-studies")
    out = {}
    for name, text in (("map", MAP), ("thresholds", THRESHOLDS)):
        f = d / f"{name}.toml"
        f.write_text(text.format(cart=PAPER_CART))
        out[name] = f
    return out


@pytest.fixture(scope="module")
def local(study_files, tmp_path_factory):
    """Each study's result through the local executor (in this process, its 2 devices)."""
    d = tmp_path_factory.mktemp("dask-local")
    return {k: run_study(f, d / f"{k}.parquet", progress=False) for k, f in study_files.items()}


@pytest.fixture(scope="module")
def cluster():
    """A 2-worker LocalCluster, each worker with this process's 2 devices (so they load the
    programs this process stored)."""
    with DaskExecutor(workers=2, devices=2) as ex:
        yield ex


def same(a: pd.DataFrame, b: pd.DataFrame) -> None:
    pd.testing.assert_frame_equal(a, b, check_exact=True)


def test_the_local_cluster_listens_on_loopback_only(cluster):
    info = cluster.client.scheduler_info()
    assert info["address"].startswith("tcp://127.0.0.1:")
    assert len(info["workers"]) == 2
    assert all(w.startswith("tcp://127.0.0.1:") for w in info["workers"])
    # no dashboard; the scheduler's HTTP routes (health, metrics) on loopback too
    assert cluster._cluster.scheduler.http_server.address == "127.0.0.1"


def test_dask_gives_the_local_frame_and_a_dataset_folder(cluster, local, study_files, tmp_path):
    out = tmp_path / "thresholds"
    df = run_study(study_files["thresholds"], f"{out}/", progress=False, executor=cluster)
    same(df, local["thresholds"])
    assert set(df.status) == {"ok", "no_equilibrium", "corner_separation"}  # bad points: rows
    assert df.attrs["ndsweep"] == local["thresholds"].attrs["ndsweep"]
    # one file per chunk, read alike by pyarrow's dataset and pandas, with the metadata
    parts = sorted(out.glob("part-*.parquet"))
    assert len(parts) == 3 and not parts_dir(out).exists()
    dataset = pads.dataset(out, format="parquet")
    for part in parts:
        assert pq.read_schema(part).metadata == dataset.schema.metadata
    assert read_metadata(out) == local["thresholds"].attrs["ndsweep"]
    same(dataset.to_table().to_pandas(), local["thresholds"])
    same(pd.read_parquet(out), local["thresholds"])
    import duckdb
    import polars as pl

    want = local["thresholds"]
    glob = f"{out}/*.parquet"
    frame = pl.read_parquet(glob)
    assert frame.columns == list(want.columns) and frame.height == len(want)
    np.testing.assert_array_equal(frame["min_torque_Nm"].to_numpy(), want.min_torque_Nm)
    meta = json.dumps(read_metadata(out))
    assert json.loads(pl.read_parquet_metadata(parts[0])["ndsweep"]) == json.loads(meta)
    rows = duckdb.sql(
        f"select value from parquet_kv_metadata('{glob}') where key = 'ndsweep'"
    ).fetchall()
    assert len(rows) == 3 and all(json.loads(v.decode()) == json.loads(meta) for (v,) in rows)
    total = duckdb.sql(f"select count(*), sum(min_torque_Nm) from read_parquet('{glob}')")
    ((n, s),) = total.fetchall()
    assert n == len(want) and s == pytest.approx(want.min_torque_Nm.sum(), rel=1e-12)


def test_a_killed_worker_loses_no_row(cluster, local, study_files, tmp_path):
    pids = cluster.client.run(os.getpid)
    victim = sorted(pids.values())[0]
    killed_at = []

    def kill_one(i):
        if not killed_at:
            os.kill(victim, signal.SIGKILL)
            killed_at.append(i)

    n_chunks = 24
    seen = []
    df = run_study(
        study_files["map"],
        tmp_path / "map.parquet",
        progress=False,
        executor=cluster,
        on_chunk=lambda i: (kill_one(i), seen.append(i)),
    )
    assert killed_at and len(seen) == n_chunks and sorted(seen) == list(range(n_chunks))
    same(df, local["map"])
    cluster.client.wait_for_workers(2, timeout=60)  # the nanny brings a new worker up
    assert victim not in cluster.client.run(os.getpid).values()


def test_resume_under_dask_redoes_only_missing_chunks(cluster, local, study_files, tmp_path):
    out = tmp_path / "map.parquet"

    def stop_after_5(i, seen=[]):  # noqa: B006
        seen.append(i)
        if len(seen) == 5:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_study(study_files["map"], out, progress=False, on_chunk=stop_after_5)
    assert len(list(parts_dir(out).glob("chunk_*.parquet"))) == 5
    redone = []
    df = run_study(
        study_files["map"], out, resume=True, progress=False, executor=cluster,
        on_chunk=redone.append,
    )  # fmt: skip
    assert len(redone) == 24 - 5 and not set(redone) & set(range(5))
    same(df, local["map"])


class FailingStudy(Study):
    """A study whose grid points 8 to 11 (chunk 2) cannot be computed on any Dask worker."""

    def points(self, index):
        from distributed import get_worker

        try:
            get_worker()
        except ValueError:  # in the client (its start checks)
            return super().points(index)
        if 8 in index:
            raise RuntimeError("a deterministic failure")
        return super().points(index)


def test_a_failing_chunk_stops_the_sweep_with_the_others_saved(
    cluster, local, study_files, tmp_path
):
    import dataclasses

    good = load_study(study_files["map"])
    bad = FailingStudy(**{f.name: getattr(good, f.name) for f in dataclasses.fields(Study)})
    out = tmp_path / "map.parquet"
    with pytest.raises(UserError, match="chunk 2 .* failed on Dask: RuntimeError: a determ"):
        run_study(bad, out, progress=False, executor=cluster)
    saved = sorted(p.name for p in parts_dir(out).glob("chunk_*.parquet"))
    assert len(saved) == 23 and "chunk_000002.parquet" not in saved
    redone = []
    same(run_study(good, out, resume=True, progress=False, on_chunk=redone.append), local["map"])
    assert redone == [2]


def test_a_worker_of_another_version_is_refused(cluster, study_files, monkeypatch):
    ours = ndsweep.__version__
    monkeypatch.setattr(ndsweep, "__version__", "9.9.9")  # this client only
    with pytest.raises(UserError) as err:
        with DaskExecutor(client=cluster.client):
            pass
    msg = str(err.value)
    assert f"runs ndsweep {ours}" in msg and "client runs ndsweep 9.9.9" in msg
    assert "Dask worker tcp://127.0.0.1:" in msg
    # a task reaching a worker that differs (one that joined later) refuses to run there,
    # and the sweep stops with the same line
    study = load_study(study_files["map"])
    with pytest.raises(UserError, match=f"runs ndsweep {ours} .*client runs ndsweep 9.9.9"):
        list(cluster.map(study, [Chunk(0, "step", 0, 4)]))
    other = executors.identity()
    monkeypatch.undo()
    with pytest.raises(WorkerMismatch, match="client runs ndsweep 9.9.9"):
        _dask_task(study, "step", 0, 4, other)
    assert cluster.client.run(lambda: 1)  # the shared cluster is still up


def test_cli_dask_run_and_its_bad_input(cluster, study_files, local, tmp_path, capsys, monkeypatch):
    out = tmp_path / "map"
    args = ["run", str(study_files["map"]), "--no-progress", "--out", f"{out}/"]
    address = cluster.client.scheduler.address  # a running scheduler, as on a cluster
    assert main([*args, "--executor", "dask", "--scheduler", address]) == 0
    assert "wrote dataset folder" in capsys.readouterr().out
    same(load(out), local["map"])
    bad = [
        (["--workers", "2"], "--executor dask"),
        (["--executor", "dask", "--scheduler", "tcp://127.0.0.1:9", "--timeout", "1"], "reach"),
        (["--executor", "dask", "--workers", "0"], "positive whole number"),
        (["--executor", "dask", "--timeout", "0"], "must be positive"),
        (["--devices", "two"], "positive whole number"),
        (["--executor", "dask", "--scheduler", "tcp://127.0.0.1:9", "--devices", "2"],
         "NDSWEEP_DEVICES"),
        (["--executor", "dask", "--tls-cert", "c.pem"], "--tls-cert goes with"),
        (["--executor", "dask", "--scheduler", "tls://127.0.0.1:9", "--tls-cert", "no.pem"],
         "no such file"),
    ]  # fmt: skip
    before = sorted(p.name for p in out.iterdir())
    for extra, needle in bad:
        assert main([*args, "--restart", *extra]) == 2, extra
        err = capsys.readouterr().err
        assert one_line_error(err) and needle in err, (extra, err)
    monkeypatch.setitem(sys.modules, "distributed", None)  # the extra is not installed
    fresh = tmp_path / "fresh"
    assert main([*args[:-1], f"{fresh}/", "--executor", "dask"]) == 2
    err = capsys.readouterr().err
    assert one_line_error(err) and "pip install 'ndsweep[dask]'" in err
    assert not fresh.exists() and not parts_dir(fresh).exists()  # refused before anything
    assert sorted(p.name for p in out.iterdir()) == before  # nothing written is lost
    same(load(out), local["map"])


def test_one_device_gives_the_frame_of_two(study_files, local, tmp_path):
    """A climb map over 1 of this process's 2 devices and over both: the same rows, bit for bit
    (chunks of 64: each device's share is whole vectors, 32 or 64 lanes, the first the share
    of tests/test_sweep.py's pool test; chunks of 4: design by design in the unbatched
    program, dealt to the devices in turn, the same program on either); and the friction
    model's thresholds (the model whose round-off grows fastest) of 12 designs dealt to 2
    devices (a block of 144, 6 designs in each device's share of 72) and all on 1 device (a
    block of 72): one compiled share size, that of tests/test_shipped_results.py's
    friction_map and fig7_friction points (chunks of 66, rounded up to whole vectors), so
    the friction search is compiled once for all of them, and each design's threshold must
    not depend on the device, nor on the designs beside it."""
    f = tmp_path / "map64.toml"
    f.write_text(study_files["map"].read_text().replace("chunk_size = 4", "chunk_size = 64"))
    study = load_study(ROOT / "studies" / "fig7_friction.toml")
    index = np.arange(0, study.n_points, 11)  # 12 designs: mu_c 0.8, 1.2, inf; h/r ...
    p = study.groups_at(study.points(index), index.size)
    applied = configuration()
    assert applied is not None
    try:
        # (the suite's own setting may be one device: a worker of `make test` on each core)
        configure(**{**applied, "devices": 2})
        assert len(ndsweep.config.sweep_devices()) == 2
        friction_two = step_thresholds(p, study.settings, study.thresholds, block=144)
        two = run_study(f, None, progress=False)
        configure(**{**applied, "devices": 1})
        assert len(ndsweep.config.sweep_devices()) == 1
        one = run_study(f, None, progress=False)
        tiny = run_study(study_files["map"], None, progress=False)  # chunks of 4: one device
        friction_one = step_thresholds(p, study.settings, study.thresholds, block=72)
    finally:
        configure(**applied)
    same(one, two)
    same(tiny, local["map"])
    assert np.isfinite(two.t_end).all()
    for a, b in zip(jax.tree.leaves(friction_one), jax.tree.leaves(friction_two), strict=True):
        assert np.array_equal(a, b, equal_nan=True)
    assert np.isfinite(friction_two.torque).sum() >= 6  # thresholds, not only failures


def test_lost_scheduler_keeps_the_saved_parts_and_resume_finishes(local, study_files, tmp_path):
    out = tmp_path / "map.parquet"
    with DaskExecutor(workers=1, devices=2) as ex:

        def lose_scheduler(i, seen=[]):  # noqa: B006
            seen.append(i)
            if len(seen) == 3:
                ex._cluster.sync(ex._cluster.scheduler.close)

        with pytest.raises(UserError, match="lost the Dask scheduler.*--resume"):
            run_study(study_files["map"], out, progress=False, executor=ex, on_chunk=lose_scheduler)
    saved = len(list(parts_dir(out).glob("chunk_*.parquet")))
    assert 3 <= saved < 24
    redone = []
    df = run_study(study_files["map"], out, resume=True, progress=False, on_chunk=redone.append)
    assert len(redone) == 24 - saved
    same(df, local["map"])


def _self_signed(folder):
    """A CA-less self-signed certificate for 127.0.0.1 (its own CA), made with openssl."""
    import shutil
    import subprocess

    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    cert, key = folder / "cert.pem", folder / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
         "-keyout", str(key), "-out", str(cert), "-subj", "/CN=127.0.0.1",
         "-addext", "subjectAltName=IP:127.0.0.1"],
        check=True, capture_output=True,
    )  # fmt: skip
    return cert, key


def test_a_tls_scheduler(study_files, local, tmp_path, capsys):
    """A scheduler that requires TLS: the run with the CLI's TLS files gives the local
    frame; without them, one line and exit 2."""
    import distributed
    from distributed.security import Security

    cert, key = _self_signed(tmp_path)
    files = dict(tls_ca_file=str(cert), require_encryption=True)
    roles = ("scheduler", "worker", "client")
    security = Security(
        **files,
        **{f"tls_{r}_cert": str(cert) for r in roles},
        **{f"tls_{r}_key": str(key) for r in roles},
    )
    with distributed.LocalCluster(
        n_workers=1, processes=False, protocol="tls", host="127.0.0.1",
        dashboard_address=None, security=security,
    ) as tls_cluster:  # fmt: skip
        address = tls_cluster.scheduler_address
        assert address.startswith("tls://127.0.0.1:")
        out = tmp_path / "map.parquet"
        args = ["run", str(study_files["map"]), "--no-progress", "--out", str(out)]
        dask = ["--executor", "dask", "--scheduler", address, "--timeout", "5"]
        tls = ["--tls-ca-file", str(cert), "--tls-cert", str(cert), "--tls-key", str(key)]
        assert main([*args, *dask, *tls]) == 0
        same(load(out), local["map"])
        assert main([*args, *dask]) == 2  # no TLS files: refused by the scheduler
        err = capsys.readouterr().err
        assert one_line_error(err) and address in err, err


@pytest.mark.parametrize("text", ["0", "two", "-1", "1.5"])
def test_a_bad_ndsweep_devices_is_one_line(text, monkeypatch):
    """NDSWEEP_DEVICES (how a worker is told its devices) is checked like a CLI option."""
    from ndsweep.config import _env_devices

    monkeypatch.setenv("NDSWEEP_DEVICES", text)
    with pytest.raises(UserError, match=f"NDSWEEP_DEVICES='{text}': expected a positive integer"):
        _env_devices()
    monkeypatch.setenv("NDSWEEP_DEVICES", "3")
    assert _env_devices() == 3
