"""ndsweep: JAX-accelerated dynamics of a wheeled robot climbing a small step on a
deformable tire (the elastic-wheel model of "Dynamics of Step-climbing with Deformable
Wheels"), with event-based floor contact, thresholds and parametric sweeps."""

import os

# Equinox's runtime checks (inside diffrax) become NaN, not host callbacks: failure is data
# (a NaN state is a row with status "nonfinite"), and executables without host callbacks
# can be kept in JAX's persistent compilation cache. Must precede the first equinox import.
os.environ.setdefault("EQX_ON_ERROR", "nan")
# One XLA CPU device per core, so that a sweep's chunk runs its lanes on every core (the
# sweep shards chunks over the devices). Only takes effect if jax is not initialised yet.
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "")
        + f" --xla_force_host_platform_device_count={os.cpu_count() or 1}"
    ).strip()

import jax  # noqa: E402

# 64-bit floats everywhere: thresholds are found to 1e-4 of the static torque and events
# to 1e-9 of the wheelbase.
jax.config.update("jax_enable_x64", True)


def _enable_compilation_cache():
    """JAX's persistent compilation cache, on by default in the user's cache folder, so a
    second run of a study does not pay the compile again. NDSWEEP_CACHE_DIR moves it;
    NDSWEEP_NO_CACHE=1 turns it off."""
    if os.environ.get("NDSWEEP_NO_CACHE"):
        return
    path = os.environ.get("NDSWEEP_CACHE_DIR")
    if not path:
        import platformdirs

        path = os.path.join(platformdirs.user_cache_dir("ndsweep"), "jax")
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


_enable_compilation_cache()

from ._cart import Cart as Cart  # noqa: E402
from ._cart import from_groups as from_groups  # noqa: E402
from ._cart import load_cart as load_cart  # noqa: E402
from ._cart import to_groups as to_groups  # noqa: E402
from ._errors import UserError as UserError  # noqa: E402
from ._groups import GROUP_NAMES as GROUP_NAMES  # noqa: E402
from ._groups import Groups as Groups  # noqa: E402
from ._inputs import TorqueInput as TorqueInput  # noqa: E402
from ._inputs import ramp_input as ramp_input  # noqa: E402
from ._inputs import step_input as step_input  # noqa: E402
from ._integrate import STATUS_NAMES as STATUS_NAMES  # noqa: E402
from ._integrate import RunResult as RunResult  # noqa: E402
from ._integrate import SolverSettings as SolverSettings  # noqa: E402
from ._integrate import Status as Status  # noqa: E402
from ._integrate import simulate as simulate  # noqa: E402
from ._integrate import simulate_jit as simulate_jit  # noqa: E402
from ._io import load as load  # noqa: E402
from ._io import read_metadata as read_metadata  # noqa: E402
from ._static import start_angle as start_angle  # noqa: E402
from ._static import static_torque as static_torque  # noqa: E402
from ._static import static_torque_along_climb as static_torque_along_climb  # noqa: E402
from ._thresholds import Threshold as Threshold  # noqa: E402
from ._thresholds import min_climb_torque as min_climb_torque  # noqa: E402
from ._thresholds import min_climb_torque_jit as min_climb_torque_jit  # noqa: E402
from ._thresholds import ramp_horizon as ramp_horizon  # noqa: E402
from ._thresholds import ramp_threshold as ramp_threshold  # noqa: E402
from ._thresholds import ramp_threshold_jit as ramp_threshold_jit  # noqa: E402
from ._trajectory import trajectory as trajectory  # noqa: E402
from ._trajectory import trajectory_to_si as trajectory_to_si  # noqa: E402

__version__ = "0.1.0"
