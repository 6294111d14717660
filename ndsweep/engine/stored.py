"""Stored executables: the engine's compiled entry points are traced once per machine, not
once per process.

Tracing and lowering the integrator cost a small job most of its wall time: a warm
`ndsweep torque` spent about 4 of its 4.5 s there before the compiled code even ran (JAX's
persistent compilation cache skips only the compile after the trace). So each entry point
(`StoredJit`) is exported with `jax.export` on its first call for a given key and the
serialised module is written next to JAX's compilation cache; a later process loads it
(about 50 ms). Each device's executable of it is stored beside it as well
(`ndsweep.engine.executables`) and read back directly; where none is stored yet, the
module is lowered and JAX's compilation cache supplies the executable.

The key of a stored module is everything that could change what it computes:
- the entry point's name and its static arguments (the solver and search settings; the
  fields a settings class names in `data_fields`, the solver's tolerances and step cap,
  are not in it: the program takes them as data, so that one compile serves them all);
- the structure, shapes and dtypes of its array arguments;
- the platform (each device runs the same program: a batch's share of one device);
- the runtime: x64, equinox's error mode, the versions of ndsweep and of the packages it
  computes with, and a hash of ndsweep's source (an edited installation never loads a
  module traced from other code).

A program whose arguments hold a type from outside ndsweep (a user's own torque input) is
never stored: its code is not in the source hash. A file that cannot be read is deleted,
with a warning, and the entry point traced again.
Without a compilation cache (`ndsweep.configure(compile_cache=None)`, NDSWEEP_NO_CACHE)
nothing is stored: each process traces, as with a plain `jax.jit`.

Every program takes its array arguments as one flat array per dtype, and gives its results
as one int64 array of their bits (`Packing`, `Packing.words`): a run's groups, torque
input and horizon are some 20 arrays, and its result about 25, and each array put on a
device or fetched from it costs its own transfer (about 10 to 25 microseconds on this
machine's CPU), which for a lone run added up to more than a millisecond a call. Each
device's executable is called directly (`_Loaded.dispatch_on`), on host arrays.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import hashlib
import importlib
import io
import json
import math
import os
import pickle
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import SingleDeviceSharding

from ..atomic import atomic_write_bytes
from ..config import configuration
from ..errors import NdsweepWarning
from ..provenance import source_digest, versions
from . import executables

FORMAT = 3  # of the stored files; another format is traced again
SUFFIX = ".exported"

# Entry point's call key -> its program in this process.
_loaded: dict[tuple, Program] = {}
#: How many times each entry point has been traced in this process, by name.
TRACE_COUNT: collections.Counter[str] = collections.Counter()
_source: list[str] = []  # ndsweep's source hash, computed once per process


def store_dir() -> Path | None:
    """The folder of stored modules (next to the compilation cache), or None when there is
    no compilation cache, when the environment sets NDSWEEP_NO_STORE (every process then
    traces, as before stored executables; the compilation cache still serves), or when
    equinox's checks are host callbacks (EQX_ON_ERROR=raise or breakpoint, for debugging),
    which an exported program cannot hold."""
    conf = configuration()
    if conf is None or conf["compile_cache"] is None or os.environ.get("NDSWEEP_NO_STORE"):
        return None
    if os.environ.get("EQX_ON_ERROR", "raise") not in ("nan", "off"):
        return None
    return Path(conf["compile_cache"]) / "ndsweep-exported"


def runtime() -> dict:
    """What every stored module depends on besides its own arguments."""
    if not _source:
        _source.append(source_digest())
    return {
        "format": FORMAT,
        "versions": versions(),
        "source": _source[0],
        "x64": bool(jax.config.read("jax_enable_x64")),
        "on_error": os.environ.get("EQX_ON_ERROR", "raise"),
        "platform": jax.default_backend(),
    }


# Equinox marks an absent wrapper field with a sentinel that is compared by identity;
# a pickled tree structure must come back with the sentinel itself, not a copy.
_EQX_MISSING: Any
try:
    from equinox._module._flatten import MISSING as _EQX_MISSING
except ImportError:  # another equinox: no such sentinel to keep
    _EQX_MISSING = None


class _TreePickler(pickle.Pickler):
    def persistent_id(self, obj: Any) -> str | None:
        return "eqx-missing" if _EQX_MISSING is not None and obj is _EQX_MISSING else None


class _TreeUnpickler(pickle.Unpickler):
    def persistent_load(self, pid: Any) -> Any:
        if pid == "eqx-missing" and _EQX_MISSING is not None:
            return _EQX_MISSING
        raise pickle.UnpicklingError(f"unknown persistent id {pid!r}")


def _dumps(obj: Any) -> bytes:
    with io.BytesIO() as f:
        _TreePickler(f, protocol=pickle.HIGHEST_PROTOCOL).dump(obj)
        return f.getvalue()


def _loads(data: bytes) -> Any:
    return _TreeUnpickler(io.BytesIO(data)).load()


def _node_types(tree: Any) -> list[type]:
    data = tree.node_data()
    found = [] if data is None else [data[0]]
    for child in tree.children():
        found += _node_types(child)
    return found


def _storable(tree: Any) -> bool:
    """Whether every node of the arguments' structure is a container or one of ndsweep's
    own types: a user's type (a torque input of their own) carries code that ndsweep's
    source hash does not cover, so its programs are traced in each process, never stored."""
    return all(
        t in (tuple, list, dict, type(None)) or t.__module__.startswith("ndsweep.")
        for t in _node_types(tree)
    )


def _as_array(x: Any) -> Any:
    return x if isinstance(x, jax.Array) else np.asarray(x)


def _split(static: dict) -> tuple[dict, dict]:
    """The static arguments without the fields a compiled program takes as data (those a
    settings class names in its `data_fields`, e.g. the solver's tolerances: one compile
    then serves every value), and those fields' values, a float64 array per argument."""
    key, data = {}, {}
    for name, value in static.items():
        fields = getattr(type(value), "data_fields", ())
        if fields:
            values = np.array([getattr(value, f) for f in fields], dtype=np.float64)
            try:  # (the values' bits in the key: 0.0 and -0.0 are equal, not the same)
                value, data[name] = _split_one(value, values.tobytes())
            except TypeError:  # settings that cannot be hashed as they are (array fields)
                value, data[name] = dataclasses.replace(value, **dict.fromkeys(fields)), values
        key[name] = value
    return key, data


@functools.lru_cache(maxsize=64)
def _split_one(value: Any, bits: bytes) -> tuple[Any, np.ndarray]:
    """A settings value without its data fields, and their values, whose float64 bytes are
    `bits` (`_split`; cached: a lone run's call made the same copy each time). The array
    is read-only: it is shared by every call with these settings."""
    data = np.frombuffer(bits, dtype=np.float64)
    return dataclasses.replace(value, **dict.fromkeys(type(value).data_fields)), data


def _joined(static: dict, data: dict) -> dict:
    """The static arguments with their data fields put back (traced values, in a trace)."""
    joined = dict(static)
    for name, values in data.items():
        fields = type(static[name]).data_fields
        joined[name] = dataclasses.replace(
            static[name], **{f: values[i] for i, f in enumerate(fields)}
        )
    return joined


class Packing:
    """How a list of arrays of given shapes and dtypes travels as one flat array per dtype
    (in the order of each dtype's first array), each array's entries in turn. Packing and
    unpacking only copy entries, so a program computes the same numbers either way.

    `avals`: each array's (shape, dtype string)."""

    def __init__(self, avals: list[tuple[tuple[int, ...], str]]):
        groups: dict[str, list[int]] = {}
        for i, (_, dtype) in enumerate(avals):
            groups.setdefault(dtype, []).append(i)
        self.avals = [(tuple(shape), dtype) for shape, dtype in avals]
        self.dtypes = [np.dtype(d) for d in groups]
        self.members = list(groups.values())
        # each array's place: (its dtype's flat array, offset, size)
        self.places: list[tuple[int, int, int]] = [(0, 0, 0)] * len(avals)
        for g, members in enumerate(self.members):
            offset = 0
            for i in members:
                size = math.prod(self.avals[i][0])
                self.places[i] = (g, offset, size)
                offset += size
        self.sizes = [sum(self.places[i][2] for i in m) for m in self.members]

    def pack(self, arrays: list, xp: Any = np) -> list:
        """The flat arrays of `arrays` (numpy's on the host, `jax.numpy`'s in a trace)."""
        flats = []
        for dtype, members in zip(self.dtypes, self.members, strict=True):
            parts = [xp.ravel(xp.asarray(arrays[i], dtype=dtype)) for i in members]
            flats.append(parts[0] if len(parts) == 1 else xp.concatenate(parts))
        return flats

    def pack_rows(self, arrays: list) -> list:
        """`pack` of several calls at once (numpy, on the host): each of `arrays` with a
        leading axis of one entry per call; flat array g's row i is `pack` of the calls'
        entry i, bit for bit. (The scalars of a dtype are put in its rows in one numpy
        call, not one each: a lone run's arguments are some 20 scalars.)"""
        n = np.shape(arrays[0])[0] if arrays else 0
        flats = []
        for g, (dtype, members) in enumerate(zip(self.dtypes, self.members, strict=True)):
            scalars = [i for i in members if self.avals[i][0] == ()]
            rows = np.array([arrays[i] for i in scalars], dtype=dtype).T if scalars else None
            if len(scalars) == len(members):
                flats.append(np.ascontiguousarray(rows))
                continue
            flat = np.empty((n, self.sizes[g]), dtype)
            if rows is not None:
                flat[:, [self.places[i][1] for i in scalars]] = rows
            for i in members:
                _, offset, size = self.places[i]
                if self.avals[i][0] != ():
                    flat[:, offset : offset + size] = np.reshape(arrays[i], (n, size))
            flats.append(flat)
        return flats

    def unpack(self, flats: list) -> list:
        """The arrays packed in `flats` (numpy arrays give views of them); flat arrays
        with a leading axis (the packed results of several calls, stacked) give arrays
        with that axis first."""
        lead = tuple(np.shape(flats[0])[:-1]) if flats else ()
        return [
            flats[g][..., offset : offset + size].reshape(lead + shape)
            for (g, offset, size), (shape, _) in zip(self.places, self.avals, strict=True)
        ]

    def words(self, flats: list, xp: Any = np) -> Any:
        """The flat arrays as one int64 array of their bits, so that a program's results
        come back in one transfer, not one per dtype (each costs about 10 microseconds,
        several times over for a lone run). No value goes through arithmetic: a 64-bit
        array is reread as int64; a narrower one is reread as the signed integers of its
        width, then widened (booleans as 0 and 1). Complex results are refused."""
        parts = []
        for flat, dtype in zip(flats, self.dtypes, strict=True):
            if dtype.kind == "c" or dtype.itemsize > 8:
                raise TypeError(f"a program's result of dtype {dtype} cannot be packed")
            if _widened(dtype):
                parts.append(flat.astype(np.int64))  # (exact: every value fits)
            else:
                width = _SIGNED[dtype.itemsize]
                part = flat if dtype == width else _bitcast(flat, width, xp)
                parts.append(part if width == np.int64 else part.astype(np.int64))
        return parts[0] if len(parts) == 1 else xp.concatenate(parts, axis=-1)

    def from_words(self, words: Any, xp: Any = np) -> list:
        """The arrays of `words` (`words`; with a leading axis of several calls, arrays
        with that axis first)."""
        flats, start = [], 0
        for dtype, size in zip(self.dtypes, self.sizes, strict=True):
            part = words[..., start : start + size]
            start += size
            if _widened(dtype):
                flats.append(part.astype(dtype))
            else:
                width = _SIGNED[dtype.itemsize]
                part = part if width == np.int64 else part.astype(width)
                flats.append(part if dtype == width else _bitcast(part, dtype, xp))
        return self.unpack(flats)

    def words_aval(self) -> list[tuple[tuple[int, ...], str]]:
        """The shape and dtype of `words`'s array, as a list (a program's results)."""
        return [((sum(self.sizes),), np.dtype(np.int64).str)]

    def flat_avals(self) -> list[tuple[tuple[int, ...], str]]:
        """The shapes and dtypes of the flat arrays this packing makes."""
        return [((n,), d.str) for n, d in zip(self.sizes, self.dtypes, strict=True)]

    @staticmethod
    def of(arrays: list) -> Packing:
        return Packing([(tuple(np.shape(x)), np.dtype(x.dtype).str) for x in arrays])


#: The signed integer type of each width in bytes (`Packing.words`).
_SIGNED = {
    1: np.dtype(np.int8),
    2: np.dtype(np.int16),
    4: np.dtype(np.int32),
    8: np.dtype(np.int64),
}


def _widened(dtype: np.dtype) -> bool:
    """Whether `Packing.words` widens this dtype's values to int64 (booleans and integers
    narrower than 64 bits), rather than rereading their bits."""
    return dtype.kind == "b" or (dtype.kind in "iu" and dtype.itemsize < 8)


def _bitcast(x: Any, dtype: Any, xp: Any) -> Any:
    """`x`'s values reread as `dtype`, of the same width (numpy: a view)."""
    if xp is np:
        return np.asarray(x).view(dtype)
    return jax.lax.bitcast_convert_type(x, dtype)


class StoredJit:
    """`fn` jitted, and exported to the store on its first call for each key.

    Called as `stored(*args, **static)`: `args` are pytrees of arrays (or numbers), `static`
    the hashable arguments it specialises on. It runs on the device its JAX-array
    arguments are on, and on host values on JAX's default device (`each` and `each_entry`
    name a device for each share: `ndsweep.engine.batch` deals a block's shares to them).

    `needs` names the modules `fn` imports lazily (so that loading a stored program does
    not import them); they are imported before `fn` is traced, never during the trace,
    where the arrays a module makes at import would become the trace's values."""

    def __init__(self, name: str, fn: Callable, *, needs: tuple[str, ...] = ()):
        self.name = name
        self.fn = fn
        self.needs = needs

    def _key(self, args: tuple, static: dict) -> tuple[tuple, Any, list]:
        static, data = _split(static)
        leaves, tree = jax.tree.flatten((args, data))
        leaves = [_as_array(x) for x in leaves]
        avals = tuple((x.shape, x.dtype.str) for x in leaves)
        return self._call_key(static, tree, avals), tree, leaves

    def _call_key(self, static: dict, tree: Any, avals: tuple) -> tuple:
        """The key of a call's program in this process (`_loaded`) and in the store
        (`_file`): the static arguments (without their data fields), the structure and
        the shapes and dtypes of the arrays."""
        return (self.name, tuple(sorted(static.items())), tree, avals)

    def path_for(self, *args: Any, **static: Any) -> Path | None:
        """The stored file of the program that a call with these arguments runs (None
        without a store)."""
        return self._file(self._key(args, static)[0])

    def __call__(self, *args: Any, **static: Any) -> Any:
        key, tree, leaves = self._key(args, static)
        return self._run(key, tree, leaves, dict(key[1]))(leaves)

    def _run(self, key: tuple, tree: Any, leaves: list, static: dict) -> Program:
        run = _loaded.get(key)
        if run is None:
            run = self._prepare(key, tree, leaves, static)
            _loaded[key] = run
        return run

    def each(
        self, shares: list[tuple], devices: list, stacked: bool = False, **static: Any
    ) -> Callable[[], Any]:
        """The program on every share of arguments (each a tuple of arrays of the same
        shapes), share i on device i (a device may take several): all dispatched before
        any result is awaited, so the devices compute side by side. Returns a function
        that awaits the results and returns them (numpy leaves), share by share, or with
        `stacked` as one result whose leaves have the shares on a leading axis (unpacked
        once from the stacked packed arrays instead of leaf by leaf)."""
        key, tree, first = self._key(shares[0], static)
        run = self._run(key, tree, first, dict(key[1]))
        data = _split(static)[1]
        flats = []
        for share in shares:
            if share is shares[0]:
                leaves = first
            else:
                leaves = [_as_array(x) for x in jax.tree.leaves((share, data))]
                if tuple((x.shape, x.dtype.str) for x in leaves) != key[3]:
                    raise ValueError("the shares of one call must have the same shapes")
            flats.append(run.packing.pack(leaves))
        return _dispatched(run, flats, devices, stacked)

    def each_entry(self, batched: tuple, devices: list, **static: Any) -> Callable[[], Any]:
        """The program on every entry of the batched arguments `batched` (a tuple of
        pytrees whose leaves all have a leading axis of one entry per device of `devices`:
        entry i is a call's arguments), entry i on device i, all dispatched before any
        result is awaited. Returns a function that awaits the results and returns them as
        one result whose leaves have the entries on a leading axis.

        The numbers are those of a call of each entry by itself, bit for bit (the same
        program, on the same packed arrays), but the arguments are flattened and packed
        once for all entries, not entry by entry: for a few short runs (`ndsweep.engine.
        batch.run_batch` of up to 16) that work cost more than the runs."""
        n = len(devices)
        key_static, data = _split(static)
        batched_leaves, tree = jax.tree.flatten((batched, data))
        count = len(jax.tree.leaves(batched))
        batched_leaves = [np.asarray(x) for x in batched_leaves]
        avals = tuple([(x.shape[1:], x.dtype.str) for x in batched_leaves[:count]]) + tuple(
            [(x.shape, x.dtype.str) for x in batched_leaves[count:]]
        )
        if any(x.shape[:1] != (n,) for x in batched_leaves[:count]):
            raise ValueError(f"every argument needs a leading axis of {n} (one per device)")
        key = self._call_key(key_static, tree, avals)
        run = _loaded.get(key)
        if run is None:
            first = [x[0] for x in batched_leaves[:count]] + batched_leaves[count:]
            run = self._run(key, tree, first, dict(key[1]))
        data_rows = [np.broadcast_to(x, (n, *x.shape)) for x in batched_leaves[count:]]
        rows = run.packing.pack_rows(batched_leaves[:count] + data_rows)
        return _dispatched(run, [[row[i] for row in rows] for i in range(n)], devices, True)

    def _file(self, key: tuple) -> Path | None:
        folder = store_dir()
        name, static, tree, avals = key
        if folder is None or not _storable(tree):
            return None
        types = [f"{t.__module__}.{t.__qualname__}" for t in _node_types(tree)]
        text = json.dumps([name, repr(static), str(tree), types, avals, runtime()], sort_keys=True)
        return folder / f"{name}-{hashlib.sha256(text.encode()).hexdigest()[:32]}{SUFFIX}"

    def _prepare(self, key: tuple, tree: Any, leaves: list, static: dict) -> Program:
        path = self._file(key)
        packing = Packing(list(key[3]))
        if path is None:
            return self._trace(tree, static, packing, None)
        # Another process preparing the same program holds its lock until its first
        # compile has written the compilation cache's entry: this one waits, then loads
        # the module it stored and reads that entry, instead of compiling it again beside
        # it (Dask workers, or two studies, starting on one machine with a cold cache).
        lock = _CompileLock(path)
        try:
            if path.exists():
                loaded = self._load(path, packing)
                if loaded is not None:
                    lock.release()
                    exported, out_tree, out_packing, digest = loaded
                    return _Loaded(
                        exported, packing, out_tree, out_packing, path=path, digest=digest
                    )
            return self._trace(tree, static, packing, path, lock)
        except BaseException:
            lock.release()
            raise

    def _trace(
        self,
        tree: Any,
        static: dict,
        packing: Packing,
        path: Path | None,
        lock: _CompileLock | None = None,
    ) -> Program:
        """Trace the program; with a `path`, export it there, and return it loaded, holding
        `lock` until its first compile."""
        for module in self.needs:
            importlib.import_module(module)
        outs: list = []  # the results' structure and packing, set by the trace

        def flat(*flats: Any) -> list:
            TRACE_COUNT[self.name] += 1  # a Python side effect: once per trace
            args, data = jax.tree.unflatten(tree, packing.unpack(list(flats)))
            out = self.fn(*args, **_joined(static, data))
            out_leaves, out_tree = jax.tree.flatten(out)
            out_leaves = [jnp.asarray(x) for x in out_leaves]
            out_packing = Packing.of(out_leaves)
            outs.append((out_tree, out_packing))
            return [out_packing.words(out_packing.pack(out_leaves, jnp), jnp)]

        jitted = jax.jit(flat)
        if path is None or lock is None:  # no store: a plain jit, traced on its first call
            return _Plain(jitted, packing, outs)
        shapes = [jax.ShapeDtypeStruct(shape, dtype) for shape, dtype in packing.flat_avals()]
        try:
            exported = jax.export.export(jitted)(*shapes)
        except NotImplementedError as e:  # e.g. a host callback: it runs here unstored
            warnings.warn(
                f"cannot store the executable {self.name} ({e}); traced in this process only",
                NdsweepWarning,
                stacklevel=4,
            )
            # (the export's trace set `outs`, and the jit keeps that trace: it is not run
            # again at the first call)
            lock.release()
            return _Plain(jitted, packing, outs)
        out_tree, out_packing = outs[0]
        serialized = bytes(exported.serialize())
        data = _dumps(
            {
                "format": FORMAT,
                "exported": serialized,
                "out": out_tree,
                "out_avals": out_packing.avals,
            }
        )
        try:
            atomic_write_bytes(path, lambda tmp: Path(tmp).write_bytes(data))
        except OSError as e:  # a read-only or full cache: this process still runs it
            warnings.warn(
                f"cannot store the executable {path} ({e.strerror or e}); the next process "
                "will trace it again",
                NdsweepWarning,
                stacklevel=4,
            )
        # The process that stores a module runs it the way a later one will, so that both
        # compile the same program and share the compilation cache's entry; it also
        # compiles it for the other devices of a block side by side. It holds the lock
        # until that first compile.
        digest = _digest(serialized)
        return _Loaded(
            exported, packing, out_tree, out_packing, lock=lock, path=path, digest=digest
        )

    def _load(self, path: Path, packing: Packing) -> tuple | None:
        try:
            item = _loads(path.read_bytes())
            if item.get("format") != FORMAT:
                raise ValueError(f"format {item.get('format')}, expected {FORMAT}")
            exported = jax.export.deserialize(bytearray(item["exported"]))
            out_tree = item["out"]
            out_packing = Packing(item["out_avals"])
            results = _module_avals(exported.out_avals)
            if out_tree.num_leaves != len(out_packing.avals) or out_packing.words_aval() != results:
                raise ValueError("its result structure does not match its module")
            if packing.flat_avals() != _module_avals(exported.in_avals):
                raise ValueError("its arguments do not match its module")
        except FileNotFoundError:
            return None
        except MemoryError:
            raise
        except Exception as e:
            warnings.warn(
                f"stored executable {path} is unreadable ({type(e).__name__}: {e}); "
                "deleted, tracing again",
                NdsweepWarning,
                stacklevel=4,
            )
            try:
                path.unlink(missing_ok=True)
            except OSError:  # a read-only cache: it stays, and is traced past each time
                pass
            return None
        return exported, out_tree, out_packing, _digest(item["exported"])


def _digest(module: bytes) -> str:
    """The digest of a serialised module (its executables' files name it)."""
    return hashlib.sha256(module).hexdigest()


def _module_avals(avals: Any) -> list[tuple[tuple[int, ...], str]]:
    return [(tuple(a.shape), np.dtype(a.dtype).str) for a in avals]


class _CompileLock:
    """An OS file lock (`filelock`: flock on POSIX, released by the OS if its process dies)
    next to a stored module, acquired at once: held by the process that traces, stores
    and first compiles that module, it makes the others wait for the compilation cache's
    entry instead of compiling the same program beside it. It goes without (each process
    then compiles on its own, as before these locks) where no lock file can be made (a
    read-only store) or the filesystem has no locks, where this process already holds the
    path's lock (a second wait would be on itself), and after a wait of `TIMEOUT` seconds
    (with a warning). The lock is shared by the process's threads: whichever thread makes
    the first compile releases it."""

    TIMEOUT = 300.0
    _held: ClassVar[set[str]] = set()  # the paths this process holds

    def __init__(self, path: Path):
        import filelock

        self._lock: Any = None
        self._path = str(path.with_suffix(".lock"))
        if self._path in self._held:
            return
        try:
            lock = filelock.FileLock(self._path, timeout=self.TIMEOUT, thread_local=False)
            lock.acquire()
        except filelock.Timeout:
            warnings.warn(
                f"waited {self.TIMEOUT:.0f} s for another process to compile {path.name}; "
                "compiling it here",
                NdsweepWarning,
                stacklevel=5,
            )
            return
        except Exception:  # noqa: BLE001 (a read-only store, no flock: go without a lock)
            return
        self._lock = lock
        self._held.add(self._path)

    def release(self) -> None:
        lock, self._lock = self._lock, None
        if lock is not None:
            self._held.discard(self._path)
            lock.release()


def _dispatched(run: Program, flats: list[list], devices: list, stacked: bool) -> Callable:
    """Dispatch `run` on each packed argument list of `flats`, list i on device i, before
    any is awaited; returns the function that awaits them (`StoredJit.each`)."""
    if isinstance(run, _Loaded):
        run.load_on(devices)
    outs = [run.dispatch_on(f, device) for f, device in zip(flats, devices, strict=True)]
    if not stacked:
        return lambda: [run.results(out) for out in outs]

    def collect() -> Any:
        got = [np.asarray(out) for (out,) in outs]
        words = np.stack(got)  # (a copy: the results are the caller's to write)
        out_tree, out_packing = run.outputs()
        return out_tree.unflatten(out_packing.from_words(words))

    return collect


class Program:
    """A program of this process, called on the packed arrays of its arguments
    (`dispatch`, which returns its packed results, a list of one int64 array
    (`Packing.words`), on their device, not awaited) and unpacked (`results`: numpy
    leaves in the results' structure)."""

    packing: Packing

    def dispatch(self, flats: list) -> list:
        raise NotImplementedError

    def dispatch_on(self, flats: list, device: Any) -> list:
        """`dispatch` of host arrays on `device`."""
        return self.dispatch(jax.device_put(flats, device))

    def outputs(self) -> tuple[Any, Packing]:
        """The results' structure and packing (known once the program has been traced)."""
        raise NotImplementedError

    def dispatch_host(self, flats: list) -> list:
        """`dispatch` of host arrays, wherever the results come from (they are fetched)."""
        return self.dispatch(flats)

    def results(self, flats: list) -> Any:
        out_tree, out_packing = self.outputs()
        (words,) = flats
        return out_tree.unflatten(out_packing.from_words(np.asarray(words)))

    def __call__(self, leaves: list) -> Any:
        if not any(isinstance(x, jax.Array) for x in leaves):  # host values: numpy packs
            return self.results(self.dispatch_host(self.packing.pack(leaves)))
        # JAX arrays are packed where they are (the program runs on their device), and
        # values traced by a caller's own jit are given back traced
        flats = self.dispatch(self.packing.pack(leaves, jnp))
        if not any(isinstance(x, jax.core.Tracer) for x in leaves):
            return self.results(flats)
        out_tree, out_packing = self.outputs()
        (words,) = flats
        return out_tree.unflatten(out_packing.from_words(words, jnp))


class _Plain(Program):
    """A program traced in this process only (no store): a plain jit of the packed
    function, whose first call traces it and sets its results' structure."""

    def __init__(self, jitted: Callable, packing: Packing, outs: list):
        self.jitted = jitted
        self.packing = packing
        self.outs = outs

    def dispatch(self, flats: list) -> list:
        return self.jitted(*flats)

    def outputs(self) -> tuple[Any, Packing]:
        return self.outs[0]


class _Loaded(Program):
    """A stored program loaded in this process: its module, and once per device it runs on
    (`load_on`) its executable, read from its stored file or compiled (in fact read from
    the compilation cache; `_compile`), each device's executable called directly on host
    arrays (`dispatch_on`). Called on JAX arrays (`dispatch`), it goes through its jitted
    module, which compiles once more per device."""

    def __init__(
        self,
        exported: Any,
        packing: Packing,
        out_tree: Any,
        out_packing: Packing,
        lock: _CompileLock | None = None,
        path: Path | None = None,
        digest: str = "",
    ):
        self.call = jax.jit(exported.call)
        self.path = path  # the stored module's file (its executables lie beside it)
        self.digest = digest  # the module's (`_digest`), which its executables' files hold
        self.out_avals = exported.out_avals
        # Just exported by this process, `lock` held (`_CompileLock`): its first compile is
        # a real one, which writes the compilation cache's entry; the other devices, and
        # other processes, then read it. The lock is released once that compile is made.
        self.lock = lock
        self.fresh = lock is not None
        self.packing = packing
        self.out_tree = out_tree
        self.out_packing = out_packing
        self.in_avals = exported.in_avals
        # device id -> the program compiled for it (`load_on`), called on host arrays,
        # which it puts on its device itself
        self.compiled: dict[int, Any] = {}

    def dispatch(self, flats: list) -> list:
        if self.lock is None:
            return self.call(*flats)
        try:  # the first call compiles (dispatching does; the run itself is not awaited)
            return self.call(*flats)
        finally:
            self._unlock()

    def outputs(self) -> tuple[Any, Packing]:
        return self.out_tree, self.out_packing

    def dispatch_on(self, flats: list, device: Any) -> list:
        compiled = self.compiled.get(device.id)
        if compiled is None:
            return super().dispatch_on(flats, device)
        return compiled(*flats)

    def dispatch_host(self, flats: list) -> list:
        # on JAX's default device (as a jitted call on host values), with the executable
        # that `each` uses there: through the jit it would compile (in fact read from the
        # cache) a second one, 0.3 s
        device = getattr(jax.config, "jax_default_device", None)  # (a context of the caller)
        if not isinstance(device, jax.Device):
            device = jax.devices()[0] if device is None else jax.devices(device)[0]
        self.load_on([device])
        return self.dispatch_on(flats, device)

    def load_on(self, devices: list) -> None:
        """Get the executables of the devices of `devices` not done yet (`compiled`,
        `_compile`), side by side where there are two or more, except that a program just
        stored here is first compiled for one alone, under its lock (the compile that
        writes the compilation cache's entry, which the others then read): reading an
        executable takes 0.2 to 0.5 s a device here, most of it outside Python's lock, and
        a block split over two devices would otherwise wait for one read after the other.
        Each device's program is then called directly (`dispatch_on`), by `StoredJit.each`
        and by a call on host values alike: one executable per device serves both."""
        new = list({d.id: d for d in devices if d.id not in self.compiled}.values())
        if new and self.fresh:
            try:  # just stored here: the first compile alone (under the lock, if held)
                self._compile(new[0])
            finally:
                self._unlock()
            new = new[1:]
        self.fresh = False
        if len(new) == 1:
            self._compile(new[0])
        elif new:
            with ThreadPoolExecutor(len(new)) as pool:
                for future in [pool.submit(self._compile, d) for d in new]:
                    future.result()

    def _unlock(self) -> None:
        if self.lock is not None:
            self.lock.release()
            self.lock = None

    def _compile(self, device: Any) -> None:
        """The executable for `device`: read from its file where one is stored
        (`ndsweep.engine.executables`), or compiled (the compilation cache answers, if it
        holds it) and stored."""
        stored = None if self.path is None else executables.path_for(self.path, device)
        compiled = None
        if stored is not None:
            compiled = executables.read(
                stored, device, self.digest, self.in_avals, self.out_avals
            )  # fmt: skip
        if compiled is None:
            lowered = self.call.lower(
                *(
                    jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=SingleDeviceSharding(device))
                    for a in self.in_avals
                )
            )
            if stored is None:
                compiled = lowered.compile()
            else:
                compiled = executables.compile_and_store(lowered, stored, self.digest)
        self.compiled[device.id] = compiled


def clear(name: str | None = None, stored: bool = True) -> None:
    """Forget the entry point `name` (None: all) in this process, and with `stored` its
    stored modules too, so that its next call traces again."""
    for key in [k for k in _loaded if name is None or k[0] == name]:
        del _loaded[key]
    folder = store_dir()
    if stored and folder is not None and folder.is_dir():
        for suffix in (SUFFIX, executables.SUFFIX):
            for f in folder.glob(f"{name or '*'}-*{suffix}"):
                f.unlink(missing_ok=True)
