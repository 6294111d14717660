"""Atomic, durable file writes: a reader never sees half a file, an interrupted write
leaves the old file (or none), never a truncated one, and a file reported written survives
a power cut (the data and the rename are synced to disk)."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path


def fsync_dir(folder: str | os.PathLike) -> None:
    """Sync a folder's entries (a rename or an unlink in it) to disk."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike, write: Callable[[str], object]) -> None:
    """Call `write(tmp_path)`, sync it, then rename it over `path` (and sync the folder), so
    that readers never see half a file. The file gets the permissions of a file created
    plainly (0666 less the umask)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        # mkstemp makes the file private (0600); a result is as readable as any file the
        # user writes: 0666 less the umask
        os.chmod(tmp, 0o666 & ~umask())
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def umask() -> int:
    """The process's umask: read from /proc where there is one (setting and resetting it,
    the portable way, would leave it 0 for a moment for every other thread)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write `text` to `path` atomically."""
    atomic_write_bytes(path, lambda tmp: Path(tmp).write_text(text))
