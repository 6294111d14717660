"""Settings of the integrator and of the threshold searches (hashable, so that jit
specialises on them once; the solver's tolerances and the search's tolerance and bracket
go into a program as data)."""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import TYPE_CHECKING, Any, ClassVar

if TYPE_CHECKING:  # this module stays light: the CLI reads its defaults before JAX loads
    from jax import Array
    from jax.typing import ArrayLike

    from ..model.groups import Groups

from ..defaults import DEFAULT_HORIZON, DEFAULT_RTOL, DEFAULT_TOL

__all__ = ["DEFAULT_HORIZON", "SolverSettings", "ThresholdSettings", "halvings", "power_of_two"]


@dataclasses.dataclass(frozen=True)
class SolverSettings:
    """Solver settings (hashable). A compiled program specialises on all of them but the
    tolerances and the step cap (`data_fields`), which it takes as data: one compile
    serves every rtol, atol and dtmax_fraction, to the same numbers as a program compiled
    with them as constants.

    Attributes:
        rtol, atol: tolerances of the adaptive Tsit5 step (on the non-dimensional state).
        max_steps: step budget of one regime (between two floor-contact switches).
        chunk_steps: steps per diffrax solve; the run is a loop of such solves, so that the
            lanes of a batch wait for each other at most this many steps. The steps taken
            do not depend on it; the energy stop and the step limit are checked at chunk
            ends (docs/model.md, "Chunked solves").
        max_switches: floor-contact switches allowed before the run is abandoned.
        dtmax_fraction: step cap as a fraction of the shortest natural period
            2 pi / sqrt(max(K, K_v)), so that a bounce cannot hide inside one step.
        event_tol: tolerance of the root-find of event times (on t, and on delta in b).
        contact_hysteresis: the floor contact switches at |delta| = this (in b), not at
            exactly 0, so that round-off cannot put a restart on the wrong side; it must
            exceed event_tol and round-off, and is far below anything physical.
        energy_stop: end a run early, as not climbed, once it provably cannot climb: its
            energy (non-increasing while the torque is constant) is below the lowest
            potential on a line theta = const that it would have to cross (see
            `ndsweep.engine.energy_stop.barrier`). Only for step inputs (and ramps past their
            cap); with a motor lag, a bound on the energy takes its place
            (`ndsweep.engine.energy_stop.cannot_climb`).
        energy_margin: how far below that barrier the energy must be (over m g b), to
            cover the integration error in the energy and the barrier's minimisation.
        contact: the contact model: "rolling" (the corner cannot slip, the floor is
            frictionless, the run starts at rest against the corner: the paper's model) or
            "friction" (docs/model.md, "Contacts with friction": Coulomb friction at both
            contacts, the wheel's spin a degree of freedom, a unilateral corner, an approach
            speed). Studies, the CLI and `discover` choose "friction" for designs that need
            it (`ndsweep.model.groups.needs_friction_model`). The energy stop is not
            rigorous there (the drive can pump energy into a slipping wheel), so the
            friction model never uses it.
        drive_friction: the friction model evaluates the drive's Coulomb friction (its
            hold torque costs about a fifth of a run); `for_groups` turns it off where no
            design has any. (The rolling model always evaluates it.)
    """

    #: The fields a compiled program takes as data, not as constants: one compile serves
    #: every tolerance and step cap (`ndsweep.engine.stored`). They stand as None in the
    #: key and as traced values in the trace, so `__post_init__` must not check them.
    data_fields: ClassVar[tuple[str, ...]] = ("rtol", "atol", "dtmax_fraction")

    rtol: float = DEFAULT_RTOL
    atol: float = 1e-9
    max_steps: int = 20_000
    chunk_steps: int = 16
    max_switches: int = 200
    dtmax_fraction: float = 0.1
    event_tol: float = 1e-13
    contact_hysteresis: float = 1e-11
    energy_stop: bool = True
    energy_margin: float = 1e-6
    contact: str = "rolling"
    drive_friction: bool = True

    def __post_init__(self):
        if not isinstance(self.contact, str) or self.contact not in ("rolling", "friction"):
            raise ValueError(f"contact must be 'rolling' or 'friction', got {self.contact!r}")

    @property
    def friction(self) -> bool:
        """Whether runs use the friction model."""
        return self.contact == "friction"

    def for_groups(self, groups: object) -> SolverSettings:
        """These settings, with the contact model the designs `groups` need (the friction
        model, without the energy stop, if any design has friction or an approach speed)."""
        import numpy as np

        from ..model.groups import needs_friction_model

        if self.friction or not needs_friction_model(groups):
            return self
        value = groups.get("friction_mgb") if isinstance(groups, dict) else None
        if value is None:
            value = getattr(groups, "friction_mgb", 1.0)
        with_friction = bool(np.any(np.asarray(value, dtype=float) != 0))
        return dataclasses.replace(
            self, contact="friction", energy_stop=False, drive_friction=with_friction
        )


@dataclasses.dataclass(frozen=True)
class ThresholdSettings:
    """How thresholds are searched, and how long a run is simulated
    (docs/model.md, "Thresholds").

    Attributes:
        tol: the bisection's tolerance on the minimum step torque, relative to the rigid
            static torque.
        bracket: the bisection searches between the preload and `bracket` times the static
            torque. (A compiled search takes `tol` and `bracket` as data.)
        horizon: simulated time (non-dimensional) of every run; None for the rule below.
        step_horizon: the horizon of a step input when `horizon` is None.
        ramp_overshoot, ramp_settle: the horizon of a ramp input when `horizon` is None:
            long enough for the ramp to pass `ramp_overshoot` times the static torque, plus
            `ramp_settle`.
    """

    #: The fields a compiled search takes as data (see `SolverSettings.data_fields`): one
    #: compile serves every tolerance and bracket. The halvings they give are counted
    #: exactly, the same on the host and in a trace (`halvings`).
    data_fields: ClassVar[tuple[str, ...]] = ("tol", "bracket")

    tol: float = DEFAULT_TOL
    bracket: float = 1.5
    horizon: float | None = None
    step_horizon: float = DEFAULT_HORIZON
    ramp_overshoot: float = 1.5
    ramp_settle: float = 10.0

    def search(self) -> ThresholdSettings:
        """Only what a compiled search uses (tolerance and bracket, which it takes as data):
        the horizon is passed to it as data too, so one compile serves every search. Each
        compiled search's entry point calls it, so it checks them: a compiled search would
        not fail on a zero, negative or NaN value, it would search wrongly."""
        for name in ("tol", "bracket"):
            value = getattr(self, name)
            ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
            if not ok or not 0 < float(value) < math.inf:
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        return ThresholdSettings(tol=self.tol, bracket=self.bracket)

    @property
    def iterations(self) -> Any:
        """Halvings needed to shrink the bracket to `tol` (an int; in a trace, where `tol`
        and `bracket` are traced, an int32 array of the same value)."""
        return halvings(self.bracket / self.tol)

    def step_horizon_for(self, p: Groups) -> Array:
        """The horizon of a step input (array shaped like the groups; numpy unless the
        groups are being traced)."""
        from ..model.static import array_module

        xp = array_module(p.h_r)
        h = self.step_horizon if self.horizon is None else self.horizon
        return xp.full(xp.shape(p.h_r), h, dtype=xp.float64)

    def ramp_horizon_for(self, p: Groups, rate: ArrayLike) -> Array:
        """The horizon of a ramp input T_pre + rate t (array shaped like the groups; numpy
        unless the groups or the rate are being traced)."""
        from ..model.static import array_module, static_torque

        xp = array_module(p.h_r, p.b_r, p.cx_b, p.preload_mgb, rate)
        if self.horizon is not None:
            return xp.full(xp.shape(p.h_r), self.horizon, dtype=xp.float64)
        t_static = static_torque(p.h_r, p.b_r, p.cx_b)
        preload = xp.asarray(p.preload_mgb, dtype=xp.float64)
        return (self.ramp_overshoot * t_static - preload) / xp.asarray(rate) + self.ramp_settle


def halvings(ratio: Any) -> Any:
    """The least number of halvings, at least 1, that shrink a span to 1/`ratio` of itself
    or less: max(1, ceil(log2(ratio))), counted exactly from the float's exponent (a
    logarithm rounds: log2 of 2**k (1 + 2**-52) is k in float64, one halving short), so a
    traced ratio gives the count the host gives. A Python or numpy number gives an int, a JAX
    array (a traced one) an int32 array."""
    if isinstance(ratio, numbers.Real):
        mantissa, exponent = math.frexp(float(ratio))
        return max(1, exponent - 1 if mantissa == 0.5 else exponent)
    import jax.numpy as jnp

    fraction, power = jnp.frexp(ratio)
    return jnp.maximum(1, jnp.where(fraction == 0.5, power - 1, power)).astype(jnp.int32)


def power_of_two(k: Any) -> Any:
    """2.0**k, exactly, for an int (a float) or an int array (a float64 array: `ldexp`,
    not a power that a backend may compute through logarithms)."""
    if isinstance(k, numbers.Integral):
        return 2.0 ** int(k)
    import jax.numpy as jnp

    return jnp.ldexp(jnp.float64(1.0), k)
