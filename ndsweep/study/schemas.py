"""The schemas of a study file's tables (`ndsweep.schema`): every key's type, unit, range
and default; `ndsweep.study.spec` validates each table with them, and the README's study
reference is made of these tables."""

from __future__ import annotations

import dataclasses
from typing import Any

from ..engine.settings import SolverSettings, ThresholdSettings
from ..model.cart import CART_SCHEMA
from ..model.groups import GROUP_SCHEMA
from ..schema import ANY, NON_NEGATIVE, POSITIVE, UNIT_INTERVAL, Key, Range, schema

KINDS = ("min_torque", "climb_map", "static")
DEFAULT_CHUNK_SIZE = 256
#: A grid with more points (times input types) is refused unless the user says so.
DEFAULT_MAX_POINTS = 10_000_000

TOP_SCHEMA = {
    "kind": Key(
        "choice",
        "min_torque: the least climbing torque at every point; climb_map: climbed or not at "
        "every (design, torque); static: the rigid static torque only",
        choices=KINDS,
    ),
    "title": Key("text", "the study's title (default: the file's name)", default=None),
    "description": Key("text", "free text", default=None),
    **{
        t: Key("table", what, default=None)
        for t, what in (
            ("base", "the design: a cart and a step height, or the groups"),
            ("grid", "the axes"),
            ("input", "the torque input"),
            ("solver", "integrator and threshold settings"),
            ("run", "chunking and limits"),
            ("plot", "defaults of `ndsweep plot`"),
        )
    },
}
BASE_SCHEMA = {
    "cart": Key("text", "cart file (TOML, SI units), relative to the study file", default=None),
    "step_height": Key(
        "number", "step height h (not needed with an h_r or step_height axis)", "m", POSITIVE, None
    ),
    "groups": Key("table", "without a cart: every group that is not an axis", default=None),
    "clamp_floor": Key(
        "flag", "clamp the floor spring-damper force at zero (it cannot pull)", default=False
    ),
}
#: [base.groups]: every group, optional here (which are needed depends on the axes).
BASE_GROUPS_SCHEMA = {k: dataclasses.replace(key, default=None) for k, key in GROUP_SCHEMA.items()}
INPUT_SCHEMA = {
    "type": Key(
        "choices",
        "the input: a step from the preload, or a ramp; both give an `input` column",
        choices=("step", "ramp"),
        default="step",
    ),
    "ramp_rate": Key("number", "ramp rate T/(m g b) per time unit sqrt(b/g)", "-", POSITIVE, None),
    "ramp_rate_Nm_s": Key("number", "ramp rate, with a cart", "N m/s", POSITIVE, None),
}

_SOLVER_TEXT: dict[str, tuple[str, str, Range]] = {
    "rtol": ("relative tolerance of the adaptive step", "-", UNIT_INTERVAL),
    "atol": ("absolute tolerance (on the non-dimensional state)", "-", POSITIVE),
    "max_steps": ("step budget of one regime (between two contact switches)", "-", POSITIVE),
    "chunk_steps": ("steps per diffrax solve (lanes of a batch wait at most this)", "-", POSITIVE),
    "max_switches": ("contact switches allowed before a run is abandoned", "-", POSITIVE),
    "dtmax_fraction": (
        "step cap, as a fraction of the shortest natural period",
        "-",
        Range(0.0, 1.0, open_lo=True),
    ),
    "event_tol": ("tolerance of event times (on t, and on lengths in b)", "-", POSITIVE),
    "contact_hysteresis": ("contacts switch this far past zero (in b); > event_tol", "-", POSITIVE),
    "energy_stop": ("end a run once its energy proves it cannot climb", "-", ANY),
    "energy_margin": ("margin of the energy stop, over m g b", "-", NON_NEGATIVE),
    "contact": (
        "contact model (the friction model is chosen by itself for any point with a finite "
        "corner friction, a floor friction or an approach speed)",
        "-",
        ANY,
    ),
    "drive_friction": ("the friction model evaluates the drive's friction", "-", ANY),
}
_KIND = {int: "integer", bool: "flag", float: "number", str: "choice"}


def _solver_key(field: dataclasses.Field) -> Key:
    meaning, unit, rng = _SOLVER_TEXT[field.name]
    kind = _KIND[type(field.default)]
    choices = ("rolling", "friction") if field.name == "contact" else ()
    return Key(kind, meaning, unit, rng, field.default, choices)


_T = ThresholdSettings()
SOLVER_SCHEMA: dict[str, Key] = {
    "horizon": Key(
        "number",
        "simulated time after the input starts, over sqrt(b/g) (default: 13.6 for a step, "
        "3 s on the paper's cart; a ramp until it passes 1.5x the static torque, plus settling)",
        "-",
        POSITIVE,
        None,
    ),
    "horizon_s": Key("number", "simulated time, with a cart", "s", POSITIVE, None),
    "tol": Key("number", "bisection tolerance, of the static torque", "-", UNIT_INTERVAL, _T.tol),
    "bracket": Key(
        "number",
        "the search's bracket: preload to this times the static torque",
        "-",
        Range(1.0, open_lo=True),
        _T.bracket,
    ),
    "clamp_floor": BASE_SCHEMA["clamp_floor"],
    **{f.name: _solver_key(f) for f in dataclasses.fields(SolverSettings)},
}
#: The grid axes besides the groups (which take `GROUP_SCHEMA`'s ranges): the torque axes
#: of climb maps, the SI axes (with a cart) and the tied friction axis.
GRID_SCHEMA = {
    "T_mgb": Key("number", "climb maps: the step level T/(m g b)", "-", POSITIVE),
    "T_ratio": Key("number", "climb maps: the step level over the static torque", "-", POSITIVE),
    "step_height": Key("number", "with a cart: the step height (< r); becomes h_r", "m", POSITIVE),
    "approach_speed": dataclasses.replace(
        CART_SCHEMA["approach_speed"], meaning="with a cart: the approach speed; becomes v0_gb"
    ),
    "wheel_inertia": dataclasses.replace(
        CART_SCHEMA["wheel_inertia"],
        meaning="with a cart: the wheel's spin inertia; becomes Jw_mb2",
    ),
    "mu": Key(
        "number",
        "the friction coefficient at corner and floor together (inf: the no-slip model, with "
        "a frictionless floor); stored as mu_corner",
        "-",
        Range(0.0, open_lo=True, inf=True),
    ),
}
RUN_SCHEMA = {
    "chunk_size": Key(
        "integer",
        "grid points per compiled call and per saved part (memory stays flat in the grid size)",
        range=Range(1, 1_000_000),
        default=DEFAULT_CHUNK_SIZE,
    ),
    "max_points": Key(
        "integer",
        "a larger grid (points times input types) is refused unless `--yes`",
        default=DEFAULT_MAX_POINTS,
    ),
}
PLOT_SCHEMA = {
    "style": Key(
        "choice", "two axes: curves or a filled map", choices=("curves", "map"), default=None
    ),
    "x": Key("text", "the axis on x", default=None),
    "y": Key("text", "the value (curves) or the second axis (maps)", default=None),
    "hue": Key("text", "curves: one per value of this axis", default=None),
    "facet": Key("text", "curves: one panel per value of this axis", default=None),
}


def _solver_rules(s: Any) -> None:
    if not s.event_tol < s.contact_hysteresis:
        raise ValueError(
            f"[solver] event_tol ({s.event_tol:g}) must be less than contact_hysteresis "
            f"({s.contact_hysteresis:g}): a contact switch must land past the event's tolerance"
        )


TOP = schema("Study", TOP_SCHEMA, noun="key")
BASE = schema("Base", BASE_SCHEMA, where="[base]")
BASE_GROUPS = schema("BaseGroups", BASE_GROUPS_SCHEMA, where="[base.groups]", noun="group")
INPUT = schema("Input", INPUT_SCHEMA, where="[input]")
SOLVER = schema("Solver", SOLVER_SCHEMA, where="[solver]", check=_solver_rules)
RUN = schema("Run", RUN_SCHEMA, where="[run]")
PLOT = schema("Plot", PLOT_SCHEMA, where="[plot]")
#: Every table of a study file, in the README's order.
TABLES = {
    "the study file": TOP_SCHEMA,
    "[base]": BASE_SCHEMA,
    "[base.groups]": GROUP_SCHEMA,
    "[grid]": {k: dataclasses.replace(key, default=None) for k, key in GRID_SCHEMA.items()},
    "[input]": INPUT_SCHEMA,
    "[solver]": SOLVER_SCHEMA,
    "[run]": RUN_SCHEMA,
    "[plot]": PLOT_SCHEMA,
}
