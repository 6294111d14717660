"""The sweep store: where a run's finished chunks wait until the result file is written,
made so that no interrupted, damaged or concurrent run can lose or mix results.

`OUT.parts/` holds

- `lock`: an OS file lock (`filelock`, flock on POSIX), held for the whole run. A second
  run on the same output is refused at once; the operating system releases the lock of a
  killed run, so a stale lock is simply taken over.
- `owner.json`: who holds the lock (pid, host, start time), for the refusal message, and
  left behind by a killed run, which is how a take-over is recognised and reported.
- `manifest.json`: the fingerprint of every input the result depends on (the study text,
  the resolved cart values, the solver settings, the package versions and a hash of
  ndsweep's own source). `--resume` refuses a run whose fingerprint differs, saying what
  changed.
- `chunk_NNNNNN.parquet`: one file per finished chunk, written atomically, with Parquet
  page checksums, and in its metadata its chunk index, row count, the run's fingerprint
  and a hash of its values. On resume every part is checked before anything is computed;
  a damaged or foreign part is deleted, reported, and computed again.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import secrets
import shutil
import socket
import tempfile
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import filelock
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from ..atomic import atomic_write_bytes, atomic_write_text, fsync_dir
from ..errors import NdsweepWarning, UserError
from ..provenance import source_digest, versions
from .io import COMMON_METADATA, METADATA_KEY, dataset_part, write_parquet

_LOCK, _OWNER, _MANIFEST = "lock", "owner.json", "manifest.json"
FORMAT = 2  # of the store's files; a store of another format is not resumed


def parts_dir(out: Path) -> Path:
    """The folder of an unfinished run's saved chunks."""
    return out.with_name(out.name + ".parts")


def frame_digest(df: pd.DataFrame) -> str:
    """A hash of a frame's column names, dtypes and values (as read back from Parquet)."""
    h = hashlib.sha256(json.dumps([[str(c), str(t)] for c, t in df.dtypes.items()]).encode())
    h.update(pd.util.hash_pandas_object(df, index=False).to_numpy().tobytes())
    return h.hexdigest()


def _describe_change(old: dict, new: dict) -> str | None:
    """What differs between two fingerprints, in words, in a fixed order (None when they
    are equal)."""
    names = {
        "format": "the store's format",
        "study_sha256": "the study file",
        "cart": "the cart",
        "solver": "the solver settings",
        "runtime": "the runtime (precision, backend, failure mode, XLA small-loop option)",
        "versions": "the package versions",
        "source": "ndsweep's source code",
    }
    changes = []
    for key in [*names, *sorted((new.keys() | old.keys()) - names.keys())]:
        a, b = old.get(key), new.get(key)
        if a == b:
            continue
        what = names.get(key, key)
        if isinstance(a, dict) and isinstance(b, dict):
            k = sorted(k for k in b.keys() | a.keys() if a.get(k) != b.get(k))[0]
            changes.append(f"{what} changed ({k}: {a.get(k)!r} -> {b.get(k)!r})")
        elif key in ("study_sha256", "source"):
            changes.append(f"{what} changed")
        else:
            changes.append(f"{what} changed ({a!r} -> {b!r})")
    return ", ".join(changes) or None


class SweepStore:
    """The saved chunks of one run on `out` (see the module's doc)."""

    #: The most bytes of transformed chunks `finish` keeps between its two passes.
    KEEP_BYTES = 64 * 2**20

    def __init__(self, out: Path, fingerprint: dict, rows: list[int]):
        self.out = Path(out)
        self.dir = parts_dir(self.out)
        self.fingerprint = {"format": FORMAT, **fingerprint}
        self.digest = hashlib.sha256(
            json.dumps(self.fingerprint, sort_keys=True).encode()
        ).hexdigest()[:16]
        self.rows = rows  # the row count of every chunk
        self._lock: filelock.BaseFileLock | None = None

    def part(self, i: int) -> Path:
        return self.dir / f"chunk_{i:06d}.parquet"

    # ------------------------------------------------------------------ lock

    def _read_owner(self) -> dict | None:
        try:
            return json.loads((self.dir / _OWNER).read_text())
        except (OSError, ValueError):
            return None

    def _acquire(self) -> None:
        for attempt in range(3):  # the folder may vanish under us as a finishing run ends
            self.dir.mkdir(parents=True, exist_ok=True)
            lock = filelock.FileLock(str(self.dir / _LOCK), timeout=0)
            try:
                lock.acquire()
                break
            except filelock.Timeout:
                owner = self._read_owner() or {}
                who = f"pid {owner.get('pid', '?')} on {owner.get('host', '?')}"
                since = f", started {owner['started']}" if "started" in owner else ""
                raise UserError(
                    f"{self.out}: a live run ({who}{since}) is writing this result; wait for "
                    "it to finish, or give another --out"
                ) from None
            except FileNotFoundError:
                if attempt == 2:
                    raise
        self._lock = lock
        stale = self._read_owner()
        if stale is not None:  # its owner file is there, but the OS has released its lock
            warnings.warn(
                f"{self.dir}: took over the lock of an earlier run that ended without "
                f"finishing (pid {stale.get('pid')}, started {stale.get('started')})",
                NdsweepWarning,
                stacklevel=3,
            )
        owner = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": datetime.datetime.now().isoformat(timespec="seconds"),
        }
        atomic_write_text(self.dir / _OWNER, json.dumps(owner))

    def release(self) -> None:
        """Let go of the lock (the owner file goes with it: a clean end leaves no stale
        lock behind)."""
        if self._lock is not None:
            (self.dir / _OWNER).unlink(missing_ok=True)
            self._lock.release()
            self._lock = None

    # ------------------------------------------------------------------ manifest

    def _clear(self) -> None:
        """Delete every saved chunk (and the manifest), keeping the lock we hold."""
        for f in self.dir.iterdir():
            if f.name not in (_LOCK, _OWNER):
                shutil.rmtree(f) if f.is_dir() else f.unlink()

    def _check_manifest(self, resume: bool, restart: bool) -> None:
        chunks = sorted(self.dir.glob("chunk_*.parquet"))
        path = self.dir / _MANIFEST
        old = None
        if path.exists():
            try:
                old = json.loads(path.read_text())
            except (OSError, ValueError):
                old = None
        if restart or not chunks:  # nothing saved that could be lost
            self._clear()
        elif not resume:
            raise UserError(
                f"{self.dir} holds an interrupted run ({len(chunks)} chunks saved): add "
                "--resume to continue it or --restart to discard it"
            )
        elif old is None:
            raise UserError(
                f"{self.dir}: its manifest is missing or unreadable, so its saved chunks "
                "cannot be checked against this run; --restart discards them"
            )
        else:
            change = _describe_change(old, self.fingerprint)
            if change is not None:
                raise UserError(
                    f"{self.dir}: cannot resume: {change} since the interrupted run; "
                    "--restart discards its saved chunks"
                )
        atomic_write_text(path, json.dumps(self.fingerprint, sort_keys=True))

    # ------------------------------------------------------------------ parts

    def _verify(self, i: int) -> bool:
        """Whether the saved chunk `i` is there, whole and this run's; a damaged or foreign
        one is deleted, with a warning."""
        f = self.part(i)
        if not f.exists():
            return False
        try:
            table = pq.read_table(f, page_checksum_verification=True)
            meta = json.loads((table.schema.metadata or {})[METADATA_KEY])
            df = table.to_pandas()
            problem = None
            if meta.get("chunk") != i:
                problem = f"it holds chunk {meta.get('chunk')}, not chunk {i}"
            elif meta.get("run") != self.digest:
                problem = "it belongs to another run"
            elif len(df) != meta.get("rows") or len(df) != self.rows[i]:
                problem = f"it has {len(df)} rows, not {self.rows[i]}"
            elif frame_digest(df) != meta.get("values_sha256"):
                problem = "its values do not match their checksum"
        except Exception as err:  # truncated, not Parquet, bad page checksum, no metadata
            problem = f"it cannot be read ({type(err).__name__})"
        if problem is None:
            return True
        warnings.warn(
            f"{f}: damaged or foreign part ({problem}); it will be computed again",
            NdsweepWarning,
            stacklevel=4,
        )
        f.unlink()
        return False

    def save(self, i: int, df: pd.DataFrame) -> None:
        """Save chunk `i` atomically (`df` as it reads back from Parquet, so that its
        checksum is that of what a resume reads)."""
        meta = {"chunk": i, "rows": len(df), "run": self.digest, "values_sha256": frame_digest(df)}
        write_parquet(df, self.part(i), meta, write_page_checksum=True)

    @contextmanager
    def open(self, resume: bool, restart: bool) -> Iterator[list[bool]]:
        """Lock the output, check the saved run against this one, and yield which chunks
        are saved (verified). The lock is held until the block ends."""
        self._acquire()
        try:
            self._check_manifest(resume, restart)
            for tmp in self.dir.glob(".chunk_*.tmp"):  # a write cut short by a kill
                tmp.unlink()
            for tmp in self.out.parent.glob(f".{self.out.name}.*.tmp"):  # the result's
                tmp.unlink(missing_ok=True)
            for pattern in (f".{self.out.name}.tmp-*", f".{self.out.name}.old-*"):  # a dataset's
                for tmp in self.out.parent.glob(pattern):
                    shutil.rmtree(tmp, ignore_errors=True)
            for old in self.out.parent.glob(f".{self.dir.name}.done-*"):  # a finished run's
                shutil.rmtree(old, ignore_errors=True)
            yield [self._verify(i) for i in range(len(self.rows))]
        finally:
            self.release()

    def finish(
        self,
        meta: dict,
        transform: Callable[[pd.DataFrame], pd.DataFrame],
        folder: bool = False,
    ) -> None:
        """Write the result from the saved chunks, one row group per chunk (so memory
        stays that of a chunk), each through `transform`: one file, or with `folder` a
        dataset folder of one file per chunk; then remove the saved chunks. The saved
        chunks go only once the result is on disk."""
        info = json.dumps({"versions": versions(), **meta}).encode()
        # The chunks made for the schema are kept for the write while they fit in
        # KEEP_BYTES (a small study's finish read and transformed each chunk twice: 0.12 s
        # of a 16k-point map's 3 s); past that, each is made again when it is written.
        kept: dict[int, pa.Table] = {}
        room = self.KEEP_BYTES

        def chunk(i: int) -> pa.Table:
            if i in kept:
                return kept.pop(i)
            df = transform(pq.read_table(self.part(i)).to_pandas())
            return pa.Table.from_pandas(df, preserve_index=False)

        def for_schema(i: int) -> pa.Schema:
            nonlocal room
            table = chunk(i)
            if table.nbytes <= room:
                room -= table.nbytes
                kept[i] = table
            return table.schema

        # Chunks of different input types have different columns (a ramp's rate): the
        # file's schema is their union, a column missing from a chunk is null there.
        schema = _union_schema([for_schema(i) for i in range(len(self.rows))])
        schema = schema.with_metadata({**(schema.metadata or {}), METADATA_KEY: info})

        def conformed(i: int) -> pa.Table:
            table = chunk(i)
            columns = [
                table.column(f.name) if f.name in table.column_names
                else pa.nulls(table.num_rows, f.type)
                for f in schema
            ]  # fmt: skip
            return pa.Table.from_arrays(columns, names=schema.names).cast(schema)

        def write(tmp: str) -> None:
            with pq.ParquetWriter(tmp, schema) as writer:
                for i in range(len(self.rows)):
                    writer.write_table(conformed(i))

        if folder:
            self._write_dataset(schema, conformed)
        else:
            atomic_write_bytes(self.out, write)  # durable before the parts go
        # The folder is renamed away in one step, lock included, while the lock is held:
        # a run starting now finds no folder (and makes its own), never half of this one.
        done = self.dir.with_name(f".{self.dir.name}.done-{os.getpid()}-{secrets.token_hex(4)}")
        os.rename(self.dir, done)
        fsync_dir(done.parent)
        if self._lock is not None:
            self._lock.release()
            self._lock = None
        shutil.rmtree(done, ignore_errors=True)

    def _write_dataset(self, schema: pa.Schema, table: Callable[[int], pa.Table]) -> None:
        """The result as a dataset folder (`part-NNNNNN.parquet`, one per chunk, each with
        the whole metadata, and `_common_metadata`), made beside `out` and renamed into
        place, so that a reader never sees half a dataset."""
        tmp = self.out.with_name(f".{self.out.name}.tmp-{secrets.token_hex(4)}")
        tmp.mkdir()
        try:
            for i in range(len(self.rows)):
                pq.write_table(table(i), tmp / dataset_part(i))
            pq.write_metadata(schema, tmp / COMMON_METADATA)
            for path in tmp.iterdir():  # durable before the folder is renamed into place
                with open(path, "rb+") as f:
                    os.fsync(f.fileno())
            fsync_dir(tmp)
            old = None
            if self.out.exists():  # a previous result of this study, checked before
                old = self.out.with_name(f".{self.out.name}.old-{secrets.token_hex(4)}")
                os.rename(self.out, old)
            os.rename(tmp, self.out)
            fsync_dir(self.out.parent)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def _union_schema(schemas: list[pa.Schema]) -> pa.Schema:
    """The union of the chunks' schemas: the first chunk's columns in its order, and each
    column first seen in a later chunk right after the column before it there (so a ramp's
    rate stands where a ramp-only study has it)."""
    fields = list(schemas[0])
    for sch in schemas[1:]:
        names = [f.name for f in fields]
        for j, field in enumerate(sch):
            if field.name in names:
                continue
            after = sch[j - 1].name if j > 0 else None
            at = names.index(after) + 1 if after in names else len(names)
            fields.insert(at, field)
            names.insert(at, field.name)
    return pa.unify_schemas([pa.schema(fields), *schemas], promote_options="permissive")


def fingerprint_versions() -> dict:
    """The versions a result depends on, and a hash of ndsweep's source."""
    return {"versions": versions(), "source": source_digest()}


def _writable_folder(out: Path, parent: Path) -> None:
    if not parent.is_dir():
        raise UserError(f"{out}: its folder {parent} does not exist")
    try:  # by trying: permissions, a read-only file system, root's exemptions
        with tempfile.TemporaryFile(dir=parent):
            pass
    except OSError as err:
        raise UserError(
            f"{out}: its folder {parent} is not writable ({err.strerror or err})"
        ) from None


def check_output(
    out: Path,
    is_previous: bool | None,
    force: bool,
    what: str = "a previous result of this study",
    folder: bool = False,
) -> None:
    """Check an output's path before anything is computed: its folder exists and is
    writable, it is not a folder (or, with `folder`, it is a dataset folder, new or
    ndsweep's), and an existing output is overwritten only if it is `what` (`is_previous`;
    None when `out` does not exist) or with `force`."""
    out = Path(out)
    if folder:
        if out.exists() and not out.is_dir():
            raise UserError(f"{out}: is a file; a dataset output names a folder")
        if out.is_dir() and any(out.iterdir()) and not (out / COMMON_METADATA).exists():
            raise UserError(
                f"{out}: is a folder with other files in it, not an ndsweep dataset; give "
                "a new folder, or a file name ending in .parquet"
            )
    elif out.is_dir():
        raise UserError(
            f"{out}: is a folder; give a file name, e.g. {out / 'result.parquet'}, or end "
            "the name with / for a dataset folder"
        )
    _writable_folder(out, out.parent if str(out.parent) else Path("."))
    if out.exists() and not is_previous and not force:
        if folder and not any(out.iterdir()):
            return  # an empty folder
        raise UserError(f"{out}: exists and is not {what}; --force overwrites it")


def check_output_folder(out: Path, marker: str, force: bool) -> None:
    """Check an output folder before anything is computed: not a file, its parent exists
    and is writable, and an existing folder holds a previous output (`marker` in it) or is
    empty, unless `force`."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: is a file; --out names a folder here")
    if out.is_dir():
        _writable_folder(out, out)
        if any(out.iterdir()) and not (out / marker).exists() and not force:
            raise UserError(
                f"{out}: is a folder with other files in it (no {marker}); --force writes "
                "into it anyway"
            )
    else:
        _writable_folder(out, out.parent if str(out.parent) else Path("."))
