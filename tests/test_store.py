"""The sweep store's guarantees, by fault injection: a sweep killed at any point (SIGKILL
inside a part's write included), damaged or foreign parts, inputs edited between runs and
concurrent runs on one output each end in a result equal to an uninterrupted run's, with
no row lost or duplicated; and outputs are checked before anything is computed."""

from __future__ import annotations

import json
import os
import pathlib
import random
import shutil
import signal
import subprocess
import sys
import time
import warnings

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

import ndsweep
from ndsweep.cli import main
from ndsweep.study.spec import load_study
from ndsweep.study.store import SweepStore, parts_dir
from ndsweep.study.sweep import _jobs, fingerprint, run_study

from .helpers import CLIMB_STUDY, PAPER_CART, ROOT, SUBPROCESS_ENV, one_line_error

CLIMB = CLIMB_STUDY.format(cart="cart.toml")  # beside its own copy of the cart
STATIC = """
kind = "static"
[base.groups]
b_r = 6.46
cx_b = 0.45
[grid]
h_r = {linspace = [0.05, 0.5, 12]}
[run]
chunk_size = 5
"""


@pytest.fixture
def study_file(tmp_path):
    """The climb study beside its own copy of the paper cart (so a test can edit it)."""
    shutil.copy(PAPER_CART, tmp_path / "cart.toml")
    f = tmp_path / "climb.toml"
    f.write_text(CLIMB)
    return f


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    """The uninterrupted result (in memory), the reference of every test here."""
    d = tmp_path_factory.mktemp("full")
    shutil.copy(PAPER_CART, d / "cart.toml")
    (d / "climb.toml").write_text(CLIMB)
    df = run_study(load_study(d / "climb.toml"), progress=False)
    assert len(df) == 9 and df.climbed.any() and not df.climbed.all()
    return df


def _interrupt_after(study, out, last: int) -> None:
    """Run until chunk `last` is saved, then interrupt (as Ctrl-C would)."""

    def stop(i):
        if i == last:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_study(study, out, progress=False, on_chunk=stop)


def _same(df, full) -> None:
    """Equal to the uninterrupted run: no row lost, duplicated or altered."""
    pd.testing.assert_frame_equal(df.reset_index(drop=True), full)


def _start_run(study_file, out, wait_for):
    """`ndsweep run` in a child process, once the file `wait_for` exists (or it ended)."""
    argv = [sys.executable, "-m", "ndsweep.cli", "run", str(study_file), "--out", str(out)]
    proc = subprocess.Popen(
        argv + ["--no-progress"], env=SUBPROCESS_ENV, cwd=ROOT, stderr=subprocess.PIPE
    )
    deadline = time.time() + 120
    while not wait_for.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.005)
    return proc


def _driver(study_file, out, mode, k, resume=False) -> subprocess.CompletedProcess:
    argv = [sys.executable, "-m", "tests.fault_driver", str(study_file), str(out), mode, str(k)]
    return subprocess.run(
        argv + (["--resume"] if resume else []),
        env=SUBPROCESS_ENV,
        cwd=ROOT,
        capture_output=True,
        text=True,
    )


def test_sigkill_at_random_points_resumes_to_the_uninterrupted_result(study_file, full):
    out = study_file.parent / "r.parquet"
    rng = random.Random(20261215)
    first = rng.randrange(3)
    # killed inside a part's write: half a temporary file on disk, the part never appears
    r = _driver(study_file, out, "in_write", first)
    assert r.returncode == -signal.SIGKILL, r.stderr
    parts = parts_dir(out)
    assert {f.name for f in parts.glob("chunk_*.parquet")} == {
        f"chunk_{i:06d}.parquet" for i in range(first)
    }
    assert list(parts.glob(".chunk_*.tmp")) and not out.exists()
    # killed right after a chunk is saved, while resuming (the killed run's lock is taken over)
    r = _driver(study_file, out, "after_chunk", 2, resume=True)
    assert r.returncode == -signal.SIGKILL, r.stderr
    assert "took over the lock" in r.stderr
    # killed while the result file itself is written: no result file, every part kept
    r = _driver(study_file, out, "in_final", 0, resume=True)
    assert r.returncode == -signal.SIGKILL, r.stderr
    assert not out.exists() and len(list(parts.glob("chunk_*.parquet"))) == 3
    done = []
    with pytest.warns(ndsweep.NdsweepWarning, match="took over the lock"):
        df = run_study(study_file, out, resume=True, progress=False, on_chunk=done.append)
    assert done == []  # nothing computed twice
    _same(df, full)
    _same(pd.read_parquet(out), full)
    assert not parts.exists()


def test_sigkill_at_a_random_time(study_file, full):
    """A kill from outside at a random moment after the first chunk is saved (the rest of
    the run takes a fraction of a second: the kill may land in a chunk, in a part's write,
    in the result's write, or after the end), then --resume."""
    out = study_file.parent / "r.parquet"
    first = parts_dir(out) / "chunk_000000.parquet"
    proc = _start_run(study_file, out, first)
    assert first.exists() or out.exists(), proc.stderr.read() if proc.poll() else "no part"
    time.sleep(random.Random().uniform(0.0, 0.3))
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    with warnings.catch_warnings():  # a take-over of the killed run's lock, or not
        warnings.simplefilter("ignore", ndsweep.NdsweepWarning)
        df = run_study(study_file, out, resume=True, progress=False)
    _same(df, full)


def test_damaged_and_foreign_parts_are_recomputed(study_file, full, tmp_path):
    out = tmp_path / "r.parquet"
    study = load_study(study_file)
    _interrupt_after(study, out, 2)  # every part saved, no result yet
    parts = sorted(parts_dir(out).glob("chunk_*.parquet"))
    assert len(parts) == 3
    good0 = parts[0].read_bytes()
    parts[0].write_bytes(good0[: len(good0) // 2])  # truncated
    parts[1].write_bytes(good0)  # chunk 0's part copied over chunk 1's
    data = bytearray(parts[2].read_bytes())
    column = pq.ParquetFile(parts[2]).metadata.row_group(0).column(0)
    data[column.data_page_offset + column.total_compressed_size - 2] ^= 0xFF  # in its values
    parts[2].write_bytes(bytes(data))
    done = []
    with pytest.warns(ndsweep.NdsweepWarning) as caught:
        df = run_study(study, out, resume=True, progress=False, on_chunk=done.append)
    messages = " | ".join(str(w.message) for w in caught)
    assert messages.count("cannot be read") == 2 and "holds chunk 0, not chunk 1" in messages
    assert done == [0, 1, 2], messages
    _same(df, full)


def test_a_part_with_altered_values_is_not_taken(study_file, full, tmp_path):
    """A part that reads back fine (valid Parquet, page checksums rewritten) but whose values
    changed is caught by its values' checksum."""
    import pyarrow as pa

    out = tmp_path / "r.parquet"
    study = load_study(study_file)
    _interrupt_after(study, out, 0)
    part = parts_dir(out) / "chunk_000000.parquet"
    table = pq.read_table(part)
    df = table.to_pandas()
    df.loc[1, "t_top"] = df.loc[1, "t_top"] + 1e-9
    altered = pa.Table.from_pandas(df, preserve_index=False).replace_schema_metadata(
        table.schema.metadata
    )
    pq.write_table(altered, part, write_page_checksum=True)
    done = []
    with pytest.warns(ndsweep.NdsweepWarning, match="values do not match their checksum"):
        resumed = run_study(study, out, resume=True, progress=False, on_chunk=done.append)
    assert done == [0, 1, 2]
    _same(resumed, full)


def test_a_changed_runtime_refuses_resume(study_file, capsys):
    """Parts computed under another precision or backend are not mixed in (here the
    manifest says float32 on a GPU)."""
    out = study_file.parent / "r.parquet"
    _interrupt_after(load_study(study_file), out, 0)
    manifest = parts_dir(out) / "manifest.json"
    old = json.loads(manifest.read_text())
    manifest.write_text(json.dumps({**old, "runtime": {**old["runtime"], "x64": False}}))
    assert main(["run", str(study_file), "--out", str(out), "--resume", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert (
        "the runtime (precision, backend, failure mode, XLA small-loop option) changed "
        "(x64: False -> True)"
    ) in err


def test_a_part_of_another_run_is_not_taken(study_file, full, tmp_path):
    """A part written by a run of the same study with other inputs (here, saved under
    another fingerprint) is foreign even when its chunk index and row count fit."""
    out = tmp_path / "r.parquet"
    study = load_study(study_file)
    _interrupt_after(study, out, 0)
    other = SweepStore(out, {**fingerprint(study), "cart": {"mass": 1.0}}, [4, 4, 1])
    df0 = pd.read_parquet(other.part(0))
    other.save(0, df0)
    done = []
    with pytest.warns(ndsweep.NdsweepWarning, match="belongs to another run"):
        df = run_study(study, out, resume=True, progress=False, on_chunk=done.append)
    assert done == [0, 1, 2]
    _same(df, full)


@pytest.mark.parametrize(
    "edit, needle",
    [
        ("cart", "the cart changed (mass: 20.64 -> 25.0)"),
        ("study", "the study file changed"),
        ("chunks", "the study file changed, the solver settings changed (chunk_size: 4 -> 3)"),
    ],
)
def test_edited_inputs_refuse_resume(study_file, full, capsys, edit, needle):
    out = study_file.parent / "r.parquet"
    _interrupt_after(load_study(study_file), out, 0)
    cart = study_file.parent / "cart.toml"
    original_cart, original_study = cart.read_text(), study_file.read_text()
    if edit == "cart":
        cart.write_text(original_cart.replace("mass = 20.64", "mass = 25.0"))
    elif edit == "study":
        study_file.write_text(original_study.replace("T_ratio = [0.6,", "T_ratio = [0.7,"))
    else:
        study_file.write_text(original_study.replace("chunk_size = 4", "chunk_size = 3"))
    argv = ["run", str(study_file), "--out", str(out), "--resume", "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert one_line_error(err) and needle in err and "--restart" in err, err
    cart.write_text(original_cart)  # put back, the run resumes
    study_file.write_text(original_study)
    _same(run_study(study_file, out, resume=True, progress=False), full)


def test_a_second_run_on_a_live_output_is_refused(study_file, full, capsys):
    out = study_file.parent / "r.parquet"
    owner = parts_dir(out) / "owner.json"
    proc = _start_run(study_file, out, owner)
    try:
        pid = json.loads(owner.read_text())["pid"]
    except (OSError, ValueError):
        pytest.fail(f"the first run never held the lock: {proc.stderr.read()}")
    for flags in ([], ["--resume"], ["--restart"]):
        code = main(["run", str(study_file), "--out", str(out), "--no-progress", *flags])
        err = capsys.readouterr().err
        assert code == 2 and one_line_error(err), err
        assert "live run" in err and f"pid {pid}" in err and "interrupted" not in err, err
    assert proc.wait() == 0, proc.stderr.read()
    _same(pd.read_parquet(out), full)  # the live run was not disturbed


def test_a_lock_held_in_this_process_is_respected(study_file, capsys):
    """Two runs in one process (two file descriptors) exclude each other too."""
    out = study_file.parent / "r.parquet"
    study = load_study(study_file)
    store = SweepStore(out, fingerprint(study), [j[2] - j[1] for j in _jobs(study)])
    with store.open(resume=False, restart=False):
        assert main(["run", str(study_file), "--out", str(out), "--no-progress"]) == 2
        assert f"pid {os.getpid()}" in capsys.readouterr().err
    assert not (parts_dir(out) / "owner.json").exists()  # released cleanly


# ---------------------------------------------------------------- outputs and limits


@pytest.fixture
def static_file(tmp_path):
    f = tmp_path / "static.toml"
    f.write_text(STATIC)
    return f


def _run(static_file, out, *flags):
    return main(["run", str(static_file), "--out", str(out), "--no-progress", *flags])


def test_output_checked_before_computing(static_file, tmp_path, capsys):
    cases = [
        (tmp_path, "is a folder"),
        (tmp_path / "missing" / "r.parquet", "does not exist"),
    ]
    for out, needle in cases:
        assert _run(static_file, out) == 2
        err = capsys.readouterr().err
        assert one_line_error(err) and needle in err, err
    notes = tmp_path / "notes.parquet"
    notes.write_text("my notes")  # not a result: kept unless --force
    assert _run(static_file, notes) == 2
    err = capsys.readouterr().err
    assert "--force" in err and notes.read_text() == "my notes"
    other = tmp_path / "other.parquet"
    pd.DataFrame({"a": [1.0]}).to_parquet(other)
    assert _run(static_file, other) == 2 and "--force" in capsys.readouterr().err
    assert _run(static_file, notes, "--force") == 0
    assert len(pd.read_parquet(notes)) == 12
    # a previous result of this study is overwritten without --force; edited study too
    assert _run(static_file, notes) == 0
    static_file.write_text(STATIC.replace("12]", "13]"))
    assert _run(static_file, notes) == 0 and len(pd.read_parquet(notes)) == 13


def test_dataset_folder_output(static_file, tmp_path, capsys):
    """--out FOLDER/ writes one part per chunk; a previous dataset of the study is replaced
    whole, a leftover of a killed write is cleared, other folders are refused."""
    from ndsweep.study.io import load

    single = tmp_path / "single.parquet"
    assert _run(static_file, single) == 0
    want = load(single)
    out = tmp_path / "ds"
    assert _run(static_file, f"{out}/") == 0
    assert "wrote dataset folder" in capsys.readouterr().out
    parts = sorted(p.name for p in out.glob("part-*.parquet"))
    assert parts == [f"part-{i:06d}.parquet" for i in range(3)]  # 12 points, chunks of 5
    pd.testing.assert_frame_equal(load(out), want, check_exact=True)
    assert load(out).attrs["ndsweep"]["study"] == want.attrs["ndsweep"]["study"]
    # a killed write's temporary folder is cleared; an existing dataset (here named without
    # the slash: an existing folder) of the same study is replaced, edited study included
    stale = tmp_path / ".ds.tmp-deadbeef"
    stale.mkdir()
    (stale / "part-000000.parquet").write_text("half")
    static_file.write_text(STATIC.replace("12]", "7]"))
    assert _run(static_file, out) == 0
    assert not stale.exists() and len(load(out)) == 7
    assert sorted(p.name for p in out.glob("part-*.parquet")) == parts[:2]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".ds")]
    # a folder with other files is refused even with --force; a file is not a folder
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    for args in ([f"{mine}/"], [f"{mine}/", "--force"], [f"{single}/"]):
        assert _run(static_file, *args) == 2
        err = capsys.readouterr().err
        assert one_line_error(err), err
    assert (mine / "notes.txt").read_text() == "keep" and len(list(mine.iterdir())) == 1


def test_unwritable_folder_is_refused(static_file, tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:  # as root, a folder's mode does not stop a write; /proc stops everyone
        for folder in ([locked] if os.geteuid() != 0 else []) + [pathlib.Path("/proc")]:
            assert _run(static_file, folder / "r.parquet") == 2
            err = capsys.readouterr().err
            assert one_line_error(err) and "not writable" in err, err
    finally:
        locked.chmod(0o700)


def run_study_file(study, folder):
    out = folder / "first.parquet"
    run_study(study, out, progress=False)
    return out


@pytest.mark.parametrize("keep", ["all", "none", "some"])
def test_static_study_runs_in_chunks_and_streams_its_result(
    static_file, tmp_path, monkeypatch, keep
):
    # `finish` keeps the chunks it made for the schema for the write while they fit in
    # KEEP_BYTES, and makes the others again: the file is the same either way
    if keep == "some":  # room for the first chunk (5 rows) and the last (2), not more
        first = pq.ParquetFile(run_study_file(static_file, tmp_path)).read_row_group(0)
        monkeypatch.setattr(SweepStore, "KEEP_BYTES", int(first.nbytes * 1.5))
    elif keep == "none":
        monkeypatch.setattr(SweepStore, "KEEP_BYTES", 0)
    import ndsweep.study.sweep as sweep

    made = []  # each chunk's transform for the file, in finish's two passes
    real = sweep._with_si
    monkeypatch.setattr(
        sweep, "_with_si", lambda study, df: made.append(len(df)) or real(study, df)
    )
    out = tmp_path / "r.parquet"
    chunks = []
    df = run_study(static_file, out, progress=False, on_chunk=chunks.append)
    # kept: each chunk made once; none kept: twice; some: the second chunk twice
    assert made == {"all": [5, 5, 2], "none": [5, 5, 2] * 2, "some": [5, 5, 2, 5]}[keep]
    assert chunks == [0, 1, 2]  # 12 points in chunks of 5
    assert pq.ParquetFile(out).metadata.num_row_groups == 3  # one row group per chunk
    written = pq.read_table(out)
    assert written.to_pandas().equals(df) and written.schema.metadata
    assert [pq.ParquetFile(out).metadata.row_group(i).num_rows for i in range(3)] == [5, 5, 2]
    # the closed form, point by point, in grid order
    expected = np.asarray(ndsweep.static_torque(df.h_r.to_numpy(), 6.46, 0.45))
    assert list(df.h_r) == sorted(df.h_r) and len(df) == 12
    assert df.static_torque_mgb.to_numpy() == pytest.approx(expected, rel=1e-14)


def test_grid_size_limit(static_file, tmp_path, capsys):
    big = tmp_path / "big.toml"
    axes = "h_r = {linspace = [0.05, 0.5, 10000]}\ncx_b = {linspace = [0.1, 0.5, 10000]}"
    big.write_text(
        STATIC.replace("cx_b = 0.45\n", "").replace("h_r = {linspace = [0.05, 0.5, 12]}", axes)
    )
    assert _run(big, tmp_path / "big.parquet") == 2
    err = capsys.readouterr().err
    assert one_line_error(err) and "1e+08 points" in err and "--yes" in err, err
    assert not parts_dir(tmp_path / "big.parquet").exists()  # refused before anything
    small = tmp_path / "small.toml"
    small.write_text(STATIC.replace("chunk_size = 5", "chunk_size = 5\nmax_points = 10"))
    assert _run(small, tmp_path / "s.parquet") == 2
    assert "max_points = 10" in capsys.readouterr().err
    assert _run(small, tmp_path / "s.parquet", "--yes") == 0
    assert len(pd.read_parquet(tmp_path / "s.parquet")) == 12


def test_fit_outputs_checked_before_fitting(tmp_path, capsys):
    """calibrate and discover refuse, before any fit, to overwrite their input, a file
    ndsweep did not write, or a folder of other files (--force overrides the last two)."""
    data = tmp_path / "d.csv"
    data.write_text("step_height_m,input,torque_Nm,torque_sd_Nm\n0.008,step,2.7,0.05\n")
    cart = tmp_path / "cart.toml"
    shutil.copy(PAPER_CART, cart)
    notes = tmp_path / "notes.toml"
    notes.write_text("# my own cart\nmass = 3.0\n")
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "thesis.tex").write_text("...")
    fit = ["calibrate", str(data), "--cart", str(cart), "--free", "k_vertical", "--out"]
    cases = [
        (fit + [str(cart)], "is the input"),
        (fit + [str(notes)], "is not a cart written by ndsweep; --force"),
        (fit + [str(folder)], "is a folder"),
        (["discover", str(data), "--cart", str(cart), "--out", str(notes)], "is a file"),
        (["discover", str(data), "--cart", str(cart), "--out", str(folder)], "--force writes"),
    ]
    for argv, needle in cases:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert one_line_error(err) and needle in err, (argv, err)
    assert notes.read_text().startswith("# my own cart")


@pytest.mark.parametrize("mask", [0o077, 0o002, 0o022])
def test_results_honour_the_umask(static_file, tmp_path, mask):
    """A real result and its parts get 0666 less the umask, whatever the umask."""
    out = tmp_path / "r.parquet"
    seen = []
    old = os.umask(mask)
    try:
        run_study(
            static_file,
            out,
            progress=False,
            on_chunk=lambda i: seen.append(
                parts_dir(out).joinpath(f"chunk_{i:06d}.parquet").stat()
            ),
        )
    finally:
        os.umask(old)
    assert out.stat().st_mode & 0o777 == 0o666 & ~mask
    assert all(st.st_mode & 0o777 == 0o666 & ~mask for st in seen) and seen


def test_a_run_starting_while_another_finishes(static_file, tmp_path, monkeypatch):
    """While a run writes its result and removes its parts, a second run on the same output
    is refused (the lock is held to the end); once it has finished, the next run starts
    clean, with nothing of the first left behind."""
    import ndsweep.study.store as store_module

    out = tmp_path / "r.parquet"
    study = load_study(static_file)
    seen = []
    real_rename = os.rename

    def rename(src, dst):  # the finishing run's last step: try a second run right here
        second = SweepStore(out, fingerprint(study), [j[2] - j[1] for j in _jobs(study)])
        with pytest.raises(ndsweep.UserError, match="a live run"):
            with second.open(resume=False, restart=False):
                pass
        seen.append(src)
        real_rename(src, dst)

    monkeypatch.setattr(store_module.os, "rename", rename)
    first = run_study(study, out, progress=False)
    monkeypatch.undo()
    assert seen == [parts_dir(out)]
    assert not parts_dir(out).exists()
    assert not list(tmp_path.glob(".r.parquet*"))  # no temporaries, no renamed folder left
    again = run_study(study, out, progress=False)
    pd.testing.assert_frame_equal(again, first)
