"""What a result or a stored executable depends on besides its inputs: the versions of
ndsweep and of the packages it computes with, and a hash of ndsweep's own source (an
edited installation is a different version even when the version number did not change).
Light: no JAX."""

from __future__ import annotations

import functools
import hashlib
from importlib import metadata as _md
from pathlib import Path

#: The packages whose versions a result records.
PACKAGES = (
    "ndsweep",
    "jax",
    "jaxlib",
    "diffrax",
    "equinox",
    "optimistix",
    "numpy",
    "pandas",
    "pyarrow",
)


@functools.cache
def versions() -> dict[str, str]:
    """Versions of the packages that produce a result ("unknown" for one not installed)."""
    out = {}
    for name in PACKAGES:
        try:
            out[name] = _md.version(name)
        except _md.PackageNotFoundError:
            out[name] = "unknown"
    return dict(out)


def source_digest() -> str:
    """A hash of ndsweep's own source files (read each time: a test may edit them)."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        h.update(f.relative_to(root).as_posix().encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]
