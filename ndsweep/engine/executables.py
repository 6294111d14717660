"""Each device's compiled executable of a stored module, stored beside the module.

A stored module (`ndsweep.engine.stored`) spares a warm process the trace, but it still had
to be lowered (about 0.1 to 0.2 s of Python for the integrator's programs) and its
executable looked up in JAX's compilation cache (a key that hashes the whole module) before
its first run, once per device, the devices' lowerings one after the other under Python's
lock. So the executable that a compile gives each device is stored too, in a file of its
own, and a later process reads it back directly: XLA's deserialisation, the devices side
by side.

What is stored is what JAX's compilation cache holds and how it loads it: the serialised
executable (of a fresh compile, or the cache's own bytes where the cache answered the
compile) and the compile options it was compiled or read under (they name its device), with
the wrapper that `jax.experimental.serialize_executable` pickles around it (the arguments'
shardings and the results' structure). Two traps of XLA's CPU client shape this:
- an executable it deserialised cannot be serialised again (its kernels are lost: running
  the copy fails with "Function ... not found"), so an executable the compilation cache
  supplied is stored as the bytes the cache read (`_CacheReads`), or not at all;
- a deserialised executable run in a process that has not made JAX's LAPACK set-up
  crashes (a segmentation fault, jax-ml/jax#28908), even one that calls no LAPACK; the set-up
  is made before any read (`_initialize_lapack`), as JAX makes it when it lowers an
  exported module.

The file's name holds the module's (its key: the program, the package versions, ndsweep's
source), the device, and the machine (`machine_key`: XLA's runtime, the devices' kind, the
XLA flags, the compile options JAX's configuration sets, and the processor, for which XLA
compiled the code); the file holds the digest of the module it was compiled from. A file
that cannot be read, or that is of another module, or whose executable does not take the
module's arguments on the device and give its results, is deleted with a warning and the
program compiled; that process then reads and stores no more executables (a JAX whose
files cannot be read back warns once a process). Where the cache's bytes cannot be had
(another JAX, whose internals differ), nothing is stored and each process compiles as
before. (An executable that JAX's compilation cache supplied is whatever that cache holds:
a compilation cache folder shared by machines with different processors hands out one
machine's code to the other already, with or without these files.)
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import threading
import warnings
import zlib
from pathlib import Path
from typing import Any, ClassVar

import jax

from ..atomic import atomic_write_bytes
from ..errors import NdsweepWarning

SUFFIX = ".xla"
FORMAT = 1  # of the files; another format is compiled again
#: How many executables this process has read from their files (for tests and profiles).
READ: list[int] = [0]
_machine: list[str] = []  # the machine key, computed once per process
_failed = False  # a read failed in this process: no more reads or writes here
_lock = threading.Lock()


def machine_key() -> str:
    """What an executable depends on beyond its module (whose key holds the package
    versions): XLA's runtime and the devices' kind, the XLA flags and the compile options
    that JAX's configuration sets (optimisation level and effort, among them), and the
    processor (XLA compiles for the host's CPU features: an executable from another
    machine that shares this cache folder could use instructions this one lacks)."""
    if not _machine:
        import platform

        cpu = f"{platform.machine()} {platform.processor()}"
        try:  # Linux: the model and its features (x86: model name, flags; Arm: CPU ...)
            with open("/proc/cpuinfo") as f:
                wanted = ("model name", "flags", "Features", "CPU implementer", "CPU part",
                          "CPU architecture", "CPU variant")  # fmt: skip
                cpu += "".join(sorted({x for x in f if x.startswith(wanted)}))
        except OSError:
            pass
        client = jax.devices()[0].client
        try:
            from jax._src import compiler

            options = compiler.get_compile_options(1, 1, backend=client).SerializeAsString()
        except Exception:  # noqa: BLE001 (another JAX: its configuration, as text)
            options = repr(sorted(jax.config.values.items())).encode()
        text = json.dumps(
            [
                client.platform,
                client.platform_version,
                sorted({d.device_kind for d in jax.devices()}),
                os.environ.get("XLA_FLAGS", ""),
                hashlib.sha256(options).hexdigest(),
                cpu,
            ]
        )
        _machine.append(hashlib.sha256(text.encode()).hexdigest()[:16])
    return _machine[0]


def path_for(module: Path, device: Any) -> Path:
    """The file of the executable of the stored module `module` for `device`."""
    return module.with_name(f"{module.stem}-{machine_key()}-d{device.id}{SUFFIX}")


def compile_and_store(lowered: Any, path: Path, module: str) -> Any:
    """`lowered.compile()`, the executable then stored at `path` for the next process
    (atomically), for the module whose digest is `module`. Where it cannot be stored as
    the compilation cache would hold it, or the folder cannot be written (a warning), or
    a read failed in this process, nothing is stored: the next process compiles again."""
    with _CacheReads() as read:
        compiled = lowered.compile()
    if _failed or read.options is None or (read.hit and read.raw is None):
        return compiled
    try:
        executable, in_tree, out_tree = _serialize(compiled, read.raw if read.hit else None)
        item = dict(
            format=FORMAT, module=module, executable=executable, options=read.options,
            in_tree=in_tree, out_tree=out_tree,
        )  # fmt: skip
        data = zlib.compress(pickle.dumps(item, protocol=pickle.HIGHEST_PROTOCOL), 1)
    except MemoryError:
        raise
    except Exception:  # noqa: BLE001 (an executable that cannot be serialised: not stored)
        return compiled
    try:  # (zlib level 1: a fifth of the size, some 10 ms to read back)
        atomic_write_bytes(path, lambda tmp: Path(tmp).write_bytes(data))
    except OSError as e:
        warnings.warn(
            f"cannot store the executable {path} ({e.strerror or e}); the next process "
            "will compile it again",
            NdsweepWarning,
            stacklevel=5,
        )
    return compiled


def read(path: Path, device: Any, module: str, in_avals: Any, out_avals: Any) -> Any:
    """The executable stored at `path` for `device` (a `jax.stages.Compiled`), or None
    where there is none. A file that cannot be read, or whose executable is not of the
    module whose digest is `module`, or does not take arguments of `in_avals` on `device`
    and give results of `out_avals`, is deleted with a warning (where it can be), and this
    process stores and reads no more executables (a JAX whose executables cannot be read
    back warns once a process, not at every program)."""
    global _failed
    if _failed:
        return None
    try:
        item = pickle.loads(zlib.decompress(path.read_bytes()))
        if item.get("format") != FORMAT:
            raise ValueError(f"format {item.get('format')}, expected {FORMAT}")
        if item.get("module") != module:
            raise ValueError("it was compiled from another module")
        compiled = _deserialize(item, device)
        takes = [(a.shape, a.dtype) for a in compiled.in_avals[0]]
        gives = [(a.shape, a.dtype) for a in jax.tree.leaves(compiled.out_info)]
        if (
            takes != [(a.shape, a.dtype) for a in in_avals]
            or gives != [(a.shape, a.dtype) for a in out_avals]
            or any(s.device_set != {device} for s in compiled.input_shardings[0])
        ):
            raise ValueError("it does not take the module's arguments on this device")
    except FileNotFoundError:
        return None
    except MemoryError:
        raise
    except Exception as e:  # noqa: BLE001 (damaged, foreign, or unreadable by this JAX)
        _failed = True
        warnings.warn(
            f"stored executable {path} is unreadable ({type(e).__name__}: {e}); compiling again",
            NdsweepWarning,
            stacklevel=5,
        )
        try:
            path.unlink(missing_ok=True)
        except OSError:  # a read-only cache: it stays
            pass
        return None
    with _lock:
        READ[0] += 1
    return compiled


class _CacheReads:
    """What a compile in this thread asked of JAX's compilation cache: the compile options
    of its lookup (`options`), whether the cache answered it (`hit`: the lookup returned an
    executable), and then the serialised executable it read (`raw`). Found by wrapping the
    cache's two module functions that JAX's compiler calls for them (where this JAX has
    them; otherwise `options` stays None, and nothing is stored)."""

    _local = threading.local()
    _installed: ClassVar[list[bool]] = []

    def __enter__(self) -> _CacheReads:
        self.hit: bool = False
        self.raw: bytes | None = None
        self.options: bytes | None = None
        with _lock:
            self._install()
        self._outer = self._current()
        self._local.current = self
        return self

    def __exit__(self, *exc: Any) -> None:
        self._local.current = self._outer

    @classmethod
    def _current(cls) -> _CacheReads | None:
        return getattr(cls._local, "current", None)

    @classmethod
    def _install(cls) -> None:
        if cls._installed:
            return
        cls._installed.append(True)
        try:
            from jax._src import compilation_cache as cc

            get, extract = cc.get_executable_and_time, cc.extract_executable_and_time
        except (ImportError, AttributeError):
            return

        def get_and_keep(cache_key: str, compile_options: Any, *args: Any, **kw: Any) -> Any:
            found = get(cache_key, compile_options, *args, **kw)
            current = cls._current()
            if current is not None:
                current.options = compile_options.SerializeAsString()
                current.hit = found[0] is not None
            return found

        def extract_and_keep(executable_and_time: bytes) -> tuple[bytes, int]:
            serialized, compile_time = extract(executable_and_time)
            current = cls._current()
            if current is not None:
                current.raw = bytes(serialized)
            return serialized, compile_time

        cc.get_executable_and_time = get_and_keep  # type: ignore[assignment]  # (same call)
        cc.extract_executable_and_time = extract_and_keep


def _pickler(file: Any, raw: bytes | None) -> pickle.Pickler:
    """`jax.experimental.serialize_executable`'s pickler of an executable's wrapper, with
    the executable itself as the bytes `raw` where given (the compilation cache's), or
    serialised as the cache serialises a fresh one."""
    from jax._src.lib import _jax
    from jax._src.lib import xla_client as xc
    from jax.experimental.serialize_executable import _JaxPjrtPickler

    class Pickler(_JaxPjrtPickler):
        def persistent_id(self, obj: Any) -> Any:
            if isinstance(obj, xc.LoadedExecutable | _jax.Executable):
                if raw is not None:
                    return ("exec", raw)
                if hasattr(obj, "serialize"):
                    return ("exec", obj.serialize())
            return super().persistent_id(obj)

    return Pickler(file)


def _serialize(compiled: Any, raw: bytes | None) -> tuple[bytes, Any, Any]:
    """`jax.experimental.serialize_executable.serialize`, the executable as `raw` where
    given."""
    unloaded = getattr(compiled._executable, "_unloaded_executable", None)
    if unloaded is None or compiled._params.const_args:
        raise NotImplementedError("this executable cannot be serialised")
    args_info_flat, in_tree = jax.tree.flatten(compiled.args_info)
    with io.BytesIO() as f:
        _pickler(f, raw).dump((unloaded, args_info_flat, compiled._no_kwargs))
        return f.getvalue(), in_tree, compiled.out_tree


def _initialize_lapack() -> None:
    """JAX's set-up of its CPU LAPACK kernels (their FFI handlers), made when it lowers an
    exported CPU module: without it a deserialised executable crashes when it runs."""
    from jax._src.lax import linalg

    linalg.initialize_lapack()


def _deserialize(item: dict, device: Any) -> Any:
    """`jax.experimental.serialize_executable.deserialize_and_load` on `device`, the
    executable deserialised under its stored compile options, as the compilation cache
    does."""
    from jax._src.lib import xla_client as xc
    from jax.experimental.serialize_executable import _JaxPjrtUnpickler

    _initialize_lapack()
    client = device.client
    options = xc.CompileOptions.ParseFromString(item["options"])

    class Unpickler(_JaxPjrtUnpickler):
        def persistent_load(self, pid: Any) -> Any:
            if pid[0] == "exec":
                return client.deserialize_executable(pid[1], xc.DeviceList((device,)), options)
            return super().persistent_load(pid)

    unloaded, args_info_flat, no_kwargs = Unpickler(
        io.BytesIO(item["executable"]), client, [device]
    ).load()
    args_info = item["in_tree"].unflatten(args_info_flat)
    loaded = unloaded.load()
    return jax.stages.Compiled(loaded, [], args_info, item["out_tree"], no_kwargs=no_kwargs)
