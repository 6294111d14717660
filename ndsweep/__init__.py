"""ndsweep: JAX-accelerated dynamics of a wheeled robot climbing a small step on a
deformable tire (the elastic-wheel model of "Dynamics of Step-climbing with Deformable
Wheels", docs/model.md), with event-based floor contact, thresholds, parametric sweeps and
calibration against measurements.

The package is layered: `ndsweep.model` (groups, carts and units, effects, physics),
`ndsweep.engine` (integration, thresholds, batching), `ndsweep.study` (study files, sweeps,
Parquet, plots), `ndsweep.calibration` (data, fits, discovery, reports) and `ndsweep.cli`.
This module re-exports the public API, lazily: `import ndsweep` loads no JAX and changes
no global state. The first use of a public name loads its layer, which applies
`ndsweep.configure()`'s defaults first, unless you have called it already.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from .config import configure as configure
from .errors import NdsweepWarning as NdsweepWarning
from .errors import UserError as UserError

__version__ = "0.1.0"

#: Public name -> the module that defines it.
_EXPORTS = {
    # model
    "Cart": "model.cart",
    "load_cart": "model.cart",
    "to_groups": "model.cart",
    "from_groups": "model.cart",
    "CART_KEYS": "model.cart",
    "Units": "model.units",
    "Groups": "model.groups",
    "GROUP_NAMES": "model.groups",
    "EFFECTS": "model.effects",
    "Effect": "model.effects",
    "TorqueInput": "model.inputs",
    "step_input": "model.inputs",
    "ramp_input": "model.inputs",
    "start_angle": "model.static",
    "static_torque": "model.static",
    "static_torque_along_climb": "model.static",
    "rigid_min_friction": "model.static",
    "check_start": "model.plausibility",
    # engine
    "SolverSettings": "engine.settings",
    "ThresholdSettings": "engine.settings",
    "DEFAULT_HORIZON": "engine.settings",
    "Status": "engine.status",
    "STATUS_NAMES": "engine.status",
    "RunResult": "engine.results",
    "Extremes": "engine.results",
    "simulate": "engine.integrate",
    "simulate_jit": "engine.jitted",
    "Threshold": "engine.results",
    "min_climb_torque": "engine.thresholds",
    "min_climb_torque_jit": "engine.jitted",
    "ramp_threshold": "engine.thresholds",
    "ramp_threshold_jit": "engine.jitted",
    "step_thresholds": "engine.batch",
    "ramp_thresholds": "engine.batch",
    "run_batch": "engine.batch",
    "stack": "engine.batch",
    "trajectory": "engine.trajectory",
    "trajectory_to_si": "engine.trajectory",
    # study
    "Study": "study.spec",
    "load_study": "study.spec",
    "run_study": "study.sweep",
    "DaskExecutor": "study.executors",
    "LocalExecutor": "study.executors",
    "load": "study.io",
    "read_metadata": "study.io",
    "plot_result": "study.plot",
    "plot_trajectory": "study.plot",
    # calibration
    "read_measurements": "calibration.data",
    "calibrate": "calibration.discover",
    "discover": "calibration.discover",
    "CalibrationReport": "calibration.discover",
    "DiscoveryReport": "calibration.discover",
    "Fit": "calibration.fitting",
    "plan_experiments": "calibration.plan",
}
__all__ = ["configure", "UserError", "NdsweepWarning", *_EXPORTS]


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'ndsweep' has no attribute {name!r}")
    # (loading a layer applies `configure()`'s defaults first, unless it was called)
    value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)


if TYPE_CHECKING:  # the same names, for type checkers and editors
    from .calibration.data import read_measurements as read_measurements
    from .calibration.discover import CalibrationReport as CalibrationReport
    from .calibration.discover import DiscoveryReport as DiscoveryReport
    from .calibration.discover import calibrate as calibrate
    from .calibration.discover import discover as discover
    from .calibration.fitting import Fit as Fit
    from .calibration.plan import plan_experiments as plan_experiments
    from .engine.batch import ramp_thresholds as ramp_thresholds
    from .engine.batch import run_batch as run_batch
    from .engine.batch import stack as stack
    from .engine.batch import step_thresholds as step_thresholds
    from .engine.integrate import simulate as simulate
    from .engine.jitted import min_climb_torque_jit as min_climb_torque_jit
    from .engine.jitted import ramp_threshold_jit as ramp_threshold_jit
    from .engine.jitted import simulate_jit as simulate_jit
    from .engine.results import Extremes as Extremes
    from .engine.results import RunResult as RunResult
    from .engine.results import Threshold as Threshold
    from .engine.settings import DEFAULT_HORIZON as DEFAULT_HORIZON
    from .engine.settings import SolverSettings as SolverSettings
    from .engine.settings import ThresholdSettings as ThresholdSettings
    from .engine.status import STATUS_NAMES as STATUS_NAMES
    from .engine.status import Status as Status
    from .engine.thresholds import min_climb_torque as min_climb_torque
    from .engine.thresholds import ramp_threshold as ramp_threshold
    from .engine.trajectory import trajectory as trajectory
    from .engine.trajectory import trajectory_to_si as trajectory_to_si
    from .model.cart import CART_KEYS as CART_KEYS
    from .model.cart import Cart as Cart
    from .model.cart import from_groups as from_groups
    from .model.cart import load_cart as load_cart
    from .model.cart import to_groups as to_groups
    from .model.effects import EFFECTS as EFFECTS
    from .model.effects import Effect as Effect
    from .model.groups import GROUP_NAMES as GROUP_NAMES
    from .model.groups import Groups as Groups
    from .model.inputs import TorqueInput as TorqueInput
    from .model.inputs import ramp_input as ramp_input
    from .model.inputs import step_input as step_input
    from .model.plausibility import check_start as check_start
    from .model.static import rigid_min_friction as rigid_min_friction
    from .model.static import start_angle as start_angle
    from .model.static import static_torque as static_torque
    from .model.static import static_torque_along_climb as static_torque_along_climb
    from .model.units import Units as Units
    from .study.executors import DaskExecutor as DaskExecutor
    from .study.executors import LocalExecutor as LocalExecutor
    from .study.io import load as load
    from .study.io import read_metadata as read_metadata
    from .study.plot import plot_result as plot_result
    from .study.plot import plot_trajectory as plot_trajectory
    from .study.spec import Study as Study
    from .study.spec import load_study as load_study
    from .study.sweep import run_study as run_study
