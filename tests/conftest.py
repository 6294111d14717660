"""Shared fixtures. JAX compiles are the expensive part of this suite, so the compiled
functions are module-level jits (shared by every test in the session) and the costly
results are session fixtures computed once."""

import os
from pathlib import Path

import jax
import pytest

import ndsweep

from .helpers import H_HIGH, H_LOW, PAPER_CART, ROOT

# The suite keeps its compilation cache inside the checkout (git-ignored): a fresh clone,
# like CI's, starts cold, and the user's own cache is left alone. `make test` runs it on
# pytest-xdist workers, one per core (`-n auto --dist loadfile`): each worker's sweeps
# then use one device, so that the workers do not share the cores (while one compiles, on
# one core, the other computes). The process still has a CPU device per core, for the
# tests that split a block over two; results are the same, bit for bit, either way.
_WORKER = os.environ.get("PYTEST_XDIST_WORKER")
ndsweep.configure(
    compile_cache=ROOT / ".jax_cache",
    cpu_devices=os.cpu_count() or 1,
    devices=1 if _WORKER else None,
)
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


# Linux caps the memory mappings of one process (`vm.max_map_count`, 65530 here), and XLA's
# CPU backend maps memory for every executable it keeps (about 20 mappings each). The whole
# suite in one process compiles enough programs to reach that cap, and the next compile
# then fails inside XLA, where the C++ exception crashes the process (a segfault in the
# unwinder). So after each test, once the process holds more than half the cap, the
# compiled programs are released (on a clean clone one test added at most 13,200
# mappings, not counting fixtures of wider scope); the next test that needs one loads it
# again from the stored modules and the compilation cache. The peak is printed at the end.
_MAPS = Path("/proc/self/maps")
_MAX_MAPS = Path("/proc/sys/vm/max_map_count")
_peak = {"maps": 0, "growth": 0, "releases": 0}


def _mappings() -> int:
    with _MAPS.open("rb") as f:
        return sum(1 for _ in f)


@pytest.fixture(autouse=True)
def _release_compiled_near_the_mapping_cap():
    if not (_MAPS.exists() and _MAX_MAPS.exists()):
        yield
        return
    before = _mappings()
    yield
    count = _mappings()
    _peak["maps"] = max(_peak["maps"], count)
    _peak["growth"] = max(_peak["growth"], count - before)
    if count > int(_MAX_MAPS.read_text()) // 2:
        from ndsweep.engine import stored

        stored.clear(stored=False)
        jax.clear_caches()
        _peak["releases"] += 1


def pytest_sessionfinish(session):
    # a pytest-xdist worker hands its counts to the controller, which prints them
    out = getattr(session.config, "workeroutput", None)
    if out is not None:
        out["mappings"] = dict(_peak)


@pytest.hookimpl(optionalhook=True)  # a pytest-xdist hook
def pytest_testnodedown(node, error):
    seen = getattr(node, "workeroutput", {}).get("mappings")
    if seen:
        _peak["maps"] = max(_peak["maps"], seen["maps"])
        _peak["growth"] = max(_peak["growth"], seen["growth"])
        _peak["releases"] += seen["releases"]


def pytest_terminal_summary(terminalreporter):
    if _peak["maps"]:
        terminalreporter.write_line(
            f"memory mappings: peak {_peak['maps']} after a test (in one process), at most "
            f"{_peak['growth']} added by one test (cap {int(_MAX_MAPS.read_text())}); "
            f"compiled programs released {_peak['releases']} times"
        )
