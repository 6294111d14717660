"""Shared helpers and constants of the test suite (test modules import from here, never
from each other)."""

from __future__ import annotations

import pathlib

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAPER_CART = ROOT / "studies" / "paper_cart.toml"
H_LOW, H_HIGH = 0.00842, 0.016  # Table II step heights [m]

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


def toml(d: dict) -> str:
    """A cart file's text with the keys of `d`."""
    return "\n".join(f"{k} = {v!r}" if isinstance(v, str) else f"{k} = {v}" for k, v in d.items())


def ref_cart(cart, clamp: bool = False):
    """The independent numpy reference's cart for an ndsweep Cart."""
    from . import reference as ref

    return ref.Cart.of(cart, clamp=clamp)


def stack(items):
    """Stack a list of equal pytrees into one batched pytree."""
    import jax

    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *items)


def one_line_error(err: str) -> bool:
    """True if stderr holds exactly one line, an ndsweep error, and no traceback."""
    lines = err.strip().splitlines()
    return len(lines) == 1 and lines[0].startswith("ndsweep") and "Traceback" not in err
