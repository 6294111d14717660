"""Shared fixtures. JAX compiles are the expensive part of this suite, so the compiled
functions are module-level jits (shared by every test in the session) and the costly
results are session fixtures computed once."""

import jax
import pytest

import ndsweep

from .helpers import H_HIGH, H_LOW, PAPER_CART, ROOT

# The suite keeps its compilation cache inside the checkout (git-ignored): a fresh clone,
# like CI's, starts cold, and the user's own cache is left alone.
ndsweep.configure(compile_cache=ROOT / ".jax_cache")
# Strict dtype promotion: no silent mixing of dtypes sneaks into the engine.
jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture(scope="session")
def cart():
    return ndsweep.load_cart(PAPER_CART)


@pytest.fixture(scope="session")
def horizon():
    """The default step horizon, non-dimensional (the one studies and the CLI use)."""
    return ndsweep.DEFAULT_HORIZON


@pytest.fixture(scope="session")
def groups(cart):
    return {h: ndsweep.to_groups(cart, h) for h in (H_LOW, H_HIGH)}


@pytest.fixture(scope="session")
def min_torques(groups):
    """Minimum step torque (non-dimensional Threshold) at both Table II heights."""
    return {h: ndsweep.min_climb_torque_jit(p) for h, p in groups.items()}
