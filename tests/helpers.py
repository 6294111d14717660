"""Shared helpers and constants of the test suite (test modules import from here, never
from each other)."""

from __future__ import annotations

import dataclasses
import os
import pathlib

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAPER_CART = ROOT / "studies" / "paper_cart.toml"
#: The environment of a command the suite runs in a process of its own: the suite's
#: compilation cache (never the user's), and this checkout on the path.
SUBPROCESS_ENV = {
    **os.environ,
    "NDSWEEP_CACHE_DIR": str(ROOT / ".jax_cache"),
    "PYTHONPATH": str(ROOT),
}
H_LOW, H_HIGH = 0.00842, 0.016  # Table II step heights [m]
#: A small climb map of the paper's cart (9 points, 3 chunks), `cart` to be filled in.
CLIMB_STUDY = """
kind = "climb_map"
title = "test climb map"
[base]
cart = "{cart}"
[grid]
h_r = [0.1, 0.2, 0.3]
T_ratio = [0.6, 0.95, 1.2]
[solver]
horizon_s = 3.0
[run]
chunk_size = 4
"""

#: The paper's cart (Table I), as cart keys.
GOOD = dict(
    mass=20.64,
    wheelbase=0.477,
    wheel_radius=0.0738,
    cm_behind=0.215,
    cm_above=0.25,
    pitch_inertia=1.24,
    k_radial=61974.5,
    k_vertical=105000.0,
    damping=200.0,
    preload=0.73,
)


def search_span(p, search) -> np.ndarray:
    """The rolling step search's bracket, top minus base, of each design of the batched
    groups `p` (over m g b): `search.bracket` times the static torque, less the preload.
    A full search's final spacing is this over 2**search.iterations."""
    from ndsweep.model.static import static_torque

    t_static = np.asarray(static_torque(p.h_r, p.b_r, p.cx_b))
    return search.bracket * t_static - np.asarray(p.preload_mgb)


def toml(d: dict) -> str:
    """A cart file's text with the keys of `d`."""
    return "\n".join(f"{k} = {v!r}" if isinstance(v, str) else f"{k} = {v}" for k, v in d.items())


def ref_cart(cart, clamp: bool = False):
    """The independent numpy reference's cart for an ndsweep Cart."""
    from . import reference as ref

    return ref.Cart.of(cart, clamp=clamp)


def one_line_error(err: str) -> bool:
    """True if stderr holds exactly one line, an ndsweep error, and no traceback."""
    lines = err.strip().splitlines()
    return len(lines) == 1 and lines[0].startswith("ndsweep") and "Traceback" not in err


def assert_png(path, figsize, dpi: int = 110) -> None:
    """`path` is a PNG of the figure size (inches) at `dpi`, with something drawn on it (a
    blank or one-colour image fails)."""
    from matplotlib import image

    img = image.imread(path)
    assert img.shape[:2] == (round(figsize[1] * dpi), round(figsize[0] * dpi)), img.shape
    colours = np.unique((img[..., :3] * 255).astype(np.uint8).reshape(-1, 3), axis=0)
    assert len(colours) > 50, len(colours)


def data_lines(ax, marker=None):
    """The lines of an Axes that hold data (legend proxies have none), optionally only those
    with the given marker."""
    return [
        ln
        for ln in ax.get_lines()
        if len(ln.get_xdata()) and (marker is None or ln.get_marker() == marker)
    ]


def assert_same_run(a, b, label: object = "") -> None:
    """Every field of two `RunResult`s equal, bit for bit (NaN equal to NaN)."""
    for f in dataclasses.fields(a):
        np.testing.assert_array_equal(
            getattr(a, f.name), getattr(b, f.name), err_msg=f"{label} {f.name}"
        )
