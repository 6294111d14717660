"""Shared fixtures. JAX compiles are the expensive part of this suite, so the compiled
functions are module-level jits (shared by every test in the session) and the costly
results are session fixtures computed once."""

import os
from pathlib import Path

# The suite keeps its compilation cache inside the checkout (git-ignored): a fresh clone,
# like CI's, starts cold, and the user's own cache is left alone.
os.environ.setdefault("NDSWEEP_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".jax_cache"))

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import ndsweep  # noqa: E402

jax.config.update("jax_numpy_dtype_promotion", "standard")

ROOT = Path(__file__).resolve().parents[1]
PAPER_CART = ROOT / "studies" / "paper_cart.toml"
H_LOW, H_HIGH = 0.00842, 0.016  # Table II step heights [m]
STEP_HORIZON_S = 3.0


@pytest.fixture(scope="session")
def cart():
    return ndsweep.load_cart(PAPER_CART)


@pytest.fixture(scope="session")
def horizon(cart):
    """The default step horizon (3 s), non-dimensional."""
    return STEP_HORIZON_S / cart.time_unit


@pytest.fixture(scope="session")
def groups(cart):
    return {h: ndsweep.to_groups(cart, h) for h in (H_LOW, H_HIGH)}


@pytest.fixture(scope="session")
def min_torques(groups, horizon):
    """Minimum step torque (non-dimensional Threshold) at both Table II heights."""
    return {h: ndsweep.min_climb_torque_jit(p, horizon) for h, p in groups.items()}


def stack(items):
    """Stack a list of equal pytrees into one batched pytree."""
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *items)
