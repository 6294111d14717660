"""Study files: what to sweep, over which grid, with which input and solver settings.

A study is a TOML file (see README, "Study files"):

    kind = "min_torque"          # or "climb_map", "static"
    title = "..."
    [base]                       # a cart (SI) and step height, or the groups directly
    cart = "paper_cart.toml"     # relative to the study file
    step_height = 0.016          # m (an h_r axis overrides it)
    [base.groups]                # without a cart: every group not on an axis
    h_r = 0.2
    ...
    [grid]                       # axes: a list, {linspace = [a, b, n]} or {logspace = [a, b, n]}
    h_r = {linspace = [0.02, 0.5, 25]}
    K = [30, 146, 1000]
    [input]
    type = "step"                # "step", "ramp" or ["step", "ramp"]
    ramp_rate = 0.0045           # T/(m g b) per time unit (or ramp_rate_Nm_s with a cart)
    [solver]
    horizon = 13.6               # non-dimensional (or horizon_s with a cart)
    rtol = 1e-7 ...
    [run]
    chunk_size = 256
    [plot]                       # defaults for `ndsweep plot`
    style = "curves"             # or "map"
    x = "h_r"; hue = "K"
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from ..engine.settings import SolverSettings, ThresholdSettings
from ..errors import UserError
from ..model.cart import Cart, load_cart, to_groups
from ..model.groups import GROUP_NAMES, GROUP_SCHEMA, OPTIONAL_GROUPS, Groups
from ..schema import validate
from .schemas import (
    BASE,
    BASE_GROUPS,
    DEFAULT_MAX_POINTS,
    GRID_SCHEMA,
    INPUT,
    PLOT,
    RUN,
    SOLVER,
    TOP,
)

#: Axes a grid may have: every group, and for climb maps the torque (absolute, or as a
#: ratio of the rigid static torque).
TORQUE_AXES = ("T_mgb", "T_ratio")
AXES = GROUP_NAMES + TORQUE_AXES
#: Axes in SI units (they need a cart): their group, and the kind of quantity.
SI_AXES = {
    "step_height": ("h_r", "length"),
    "approach_speed": ("v0_gb", "velocity"),
    "wheel_inertia": ("Jw_mb2", "inertia"),
}
#: An axis that sets two groups at once: the tire's friction at both contacts.
#: (mu = inf stands for the no-slip model: a corner that cannot slip, a frictionless floor.)
TIED_AXES = {"mu": ("mu_corner", "mu_floor")}


@dataclasses.dataclass(frozen=True)
class Study:
    """A parsed, validated study (see `load_study`).

    Attributes:
        kind: "min_torque", "climb_map" or "static".
        title: the study's title.
        text: the study file's text, kept in the results' metadata.
        base: group name -> value, for every group (NaN where an axis gives it).
        cart: the study's cart, or None for a study given in groups.
        axes: axis name -> 1-D numpy array, in file order.
        inputs: ("step",), ("ramp",) or both.
        ramp_rate: the ramp rate over m g b per time unit, or None.
        settings: integrator settings.
        thresholds: threshold search and horizon settings.
        chunk_size: grid points per compiled call.
        plot: defaults for `ndsweep plot`.
        tied: groups that follow an axis (group -> axis): a `mu` axis sets both the corner's
            and the floor's friction coefficient, and is stored as the `mu_corner` axis.
        path: the study file (resolved), or None for a study built in Python.
        max_points: the largest grid (points times input types) run without `yes`.
    """

    kind: str
    title: str
    text: str
    base: dict[str, float]
    cart: Cart | None
    axes: dict[str, np.ndarray]
    inputs: tuple[str, ...]
    ramp_rate: float | None
    settings: SolverSettings
    thresholds: ThresholdSettings
    chunk_size: int
    plot: dict[str, str]
    tied: dict[str, str] = dataclasses.field(default_factory=dict)
    path: Path | None = None
    max_points: int = DEFAULT_MAX_POINTS

    @property
    def source(self) -> str:
        """Where the study came from, for messages: its file, or its title."""
        return str(self.path) if self.path is not None else self.title

    @property
    def n_points(self) -> int:
        """Grid points per input type."""
        return math.prod(len(v) for v in self.axes.values())  # exact: no int64 overflow

    @property
    def digest(self) -> str:
        """A short hash of the study file's text."""
        return hashlib.sha256(self.text.encode()).hexdigest()[:16]

    @property
    def shape(self) -> tuple[int, ...]:
        """The grid's shape: one length per axis, in file order."""
        return tuple(len(v) for v in self.axes.values())

    def points(self, index: np.ndarray) -> dict[str, np.ndarray]:
        """The axis values at the flat grid indices `index` (C order, last axis fastest),
        without building the whole grid."""
        if not self.axes:
            return {}
        where = np.unravel_index(np.asarray(index), self.shape)
        return {k: v[i] for (k, v), i in zip(self.axes.items(), where, strict=True)}

    def grid(self) -> dict[str, np.ndarray]:
        """The flattened grid: axis -> array of n_points (C order, last axis fastest)."""
        return self.points(np.arange(self.n_points))

    def groups_at(self, points: dict[str, np.ndarray], n: int) -> Groups:
        """The batched groups of `n` grid points with these axis values (`points`)."""
        return Groups(**self.group_columns(points, n))

    def group_columns(self, points: dict[str, np.ndarray], n: int) -> dict[str, np.ndarray]:
        """`groups_at`'s values as numpy columns (group name -> n values)."""
        cols = {}
        for name in GROUP_NAMES:
            source = self.tied.get(name, name)
            if source in points:
                cols[name] = np.asarray(points[source], dtype=float)
                if name != source:  # mu = inf is the no-slip model: a frictionless floor
                    cols[name] = np.where(np.isinf(cols[name]), OPTIONAL_GROUPS[name], cols[name])
            else:
                cols[name] = np.full(n, self.base[name])
        cols["clamp_floor"] = np.full(n, self.base.get("clamp_floor", 0.0))
        return cols

    def check_start(self, block: int = 100_000) -> list[str]:
        """The plausibility of every grid point's start (`ndsweep.model.plausibility`),
        checked block by block: UserError for an impossible one; the doubtful ones'
        warnings, one line each."""
        from ..model.plausibility import check_start, merge, screen

        units = None if self.cart is None else self.cart.units

        def blocks():
            for a in range(0, self.n_points, block):
                index = np.arange(a, min(a + block, self.n_points))
                cols = self.group_columns(self.points(index), index.size)
                yield from check_start(cols, dynamic=self.kind != "static", units=units)

        return screen(merge(blocks()), self.n_points, self.source)


def _axis_spec(name: str, spec: Any, source: str) -> tuple[str, list, int]:
    """An axis's form ("list", "linspace" or "logspace"), its arguments and its length,
    checked without building it."""
    where = f"{source}: grid axis '{name}'"
    if isinstance(spec, list):
        if not spec:
            raise UserError(f"{where} is empty")
        return "list", spec, len(spec)
    if not isinstance(spec, dict):
        raise UserError(f"{where}: expected a list or a linspace/logspace table, got {spec!r}")
    if len(spec) != 1 or next(iter(spec)) not in ("linspace", "logspace"):
        raise UserError(
            f"{where}: expected a list, {{linspace = [a, b, n]}} or {{logspace = [a, b, n]}}"
        )
    ((how, args),) = spec.items()
    if (
        not isinstance(args, list)
        or len(args) != 3
        or not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in args)
        or not isinstance(args[2], int)
    ):
        raise UserError(
            f"{where}: {how} needs [start, stop, count] (two numbers and an integer), got {args!r}"
        )
    if args[2] < 1:
        raise UserError(f"{where} is empty ({how} count {args[2]})")
    if not all(math.isfinite(a) for a in args[:2]):
        raise UserError(f"{where}: {how} bounds must be finite, got {args[:2]!r}")
    if how == "logspace" and (args[0] <= 0 or args[1] <= 0):
        raise UserError(f"{where}: logspace bounds must be positive")
    return how, args, args[2]


def _axis_values(name: str, spec: Any, source: str) -> np.ndarray:
    where = f"{source}: grid axis '{name}'"
    how, args, n = _axis_spec(name, spec, source)
    if how == "list":
        vals = args
    elif how == "linspace":
        vals = np.linspace(args[0], args[1], n).tolist()
    else:
        vals = np.geomspace(args[0], args[1], n).tolist()
    for v in vals:
        bad = isinstance(v, bool) or not isinstance(v, (int, float))
        if bad or not (math.isfinite(v) or (name in ("mu_corner", "mu") and v == math.inf)):
            raise UserError(f"{where}: {v!r} is not a finite number")
    return np.asarray(vals, dtype=float)


def check_size(n_points: int, max_points: int, source: str) -> None:
    """Refuse a grid larger than `max_points` (UserError)."""
    if n_points > max_points:
        raise UserError(
            f"{source}: the grid has {n_points:.3g} points, more than max_points = "
            f"{max_points:.3g} ([run] max_points, default {DEFAULT_MAX_POINTS:.0e}); raise it, "
            "or pass --yes (yes=True) to run it anyway"
        )


def check_group_values(name: str, values: object, source: str) -> None:
    """Raise UserError for group values outside the model's validity (`GROUP_SCHEMA`;
    the torque axes must be positive)."""
    key = GROUP_SCHEMA.get(name) or GRID_SCHEMA[name]
    v = np.asarray(values, dtype=float)
    bad = ~key.range.ok(v)
    if np.any(bad):
        what = "group" if name in GROUP_SCHEMA else "grid axis"
        raise UserError(
            f"{source}: {what} '{name}' = {v[bad].ravel()[0]:g}: expected a number "
            f"{key.range.text} ({key.meaning})"
        )


def check_friction_inertia(groups: dict, settings: SolverSettings, source: str) -> None:
    """The friction model needs a wheel with spin inertia: a massless wheel would spin up
    at once the moment it slips (UserError otherwise)."""
    jw = np.asarray(groups.get("Jw_mb2", OPTIONAL_GROUPS["Jw_mb2"]), dtype=float)
    if settings.friction and np.any(~(jw > 0)):
        raise UserError(
            f"{source}: wheel_inertia (group Jw_mb2) must be > 0 with friction or an approach "
            f"speed, got {jw[~(jw > 0)].ravel()[0]:g} (a massless wheel would spin up at once "
            "when it slips; the paper cart's wheel has about 8e-4 kg m^2)"
        )


def _read_toml(path: Path) -> tuple[str, dict]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(f"study file not found: {path}") from None
    except UnicodeDecodeError as err:
        raise UserError(
            f"{path}: not a text file in UTF-8 ({err.reason} at byte {err.start})"
        ) from None
    try:
        return text, tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise UserError(f"{path}: not valid TOML ({err})") from None


def _parse_grid(
    grid_t: dict, n_inputs: int, max_points: int | None, source: str
) -> dict[str, np.ndarray]:
    """[grid]: the axes (SI axes stay under their own names), the grid's size checked
    against `max_points` (None: no limit) before any axis is built."""
    for name in grid_t:
        if name not in AXES and name not in SI_AXES and name not in TIED_AXES:
            raise UserError(
                f"{source}: unknown grid axis '{name}' (known: {', '.join(AXES)}, "
                f"{', '.join(SI_AXES)}, {', '.join(TIED_AXES)})"
            )
    size = math.prod(_axis_spec(name, spec, source)[2] for name, spec in grid_t.items())
    if max_points is not None:
        check_size(size * n_inputs, max_points, source)
    axes = {name: _axis_values(name, spec, source) for name, spec in grid_t.items()}
    for name, values in axes.items():  # SI axes, under their own names, in SI units
        if name in GRID_SCHEMA:
            key = GRID_SCHEMA[name]
            bad = ~key.range.ok(values)
            if np.any(bad):
                unit = f" [{key.unit}]" if key.unit != "-" else ""
                raise UserError(
                    f"{source}: grid axis '{name}' = {values[bad][0]:g}: expected a number "
                    f"{key.range.text}{unit}"
                )
    return axes


def _base_from_cart(
    base_t: Any, axes: dict, path: Path, source: str
) -> tuple[dict[str, float], Cart, dict[str, np.ndarray]]:
    """[base] with a cart: its groups at the step height; a step_height axis becomes h_r."""
    cart = load_cart((path.parent / base_t.cart).resolve())
    if base_t.groups is not None:
        raise UserError(f"{source}: [base] has both 'cart' and 'groups'; give one")
    h = base_t.step_height
    if h is None:
        if "h_r" not in axes and "step_height" not in axes:
            raise UserError(f"{source}: [base] needs 'step_height' (or an h_r or step_height axis)")
        h = 0.5 * cart.wheel_radius  # placeholder: every point takes h_r from the axis
    try:
        base = to_groups(cart, float(h)).as_dict()
    except UserError as err:
        raise UserError(f"{source}: [base] {err}") from None
    axes = {**axes}
    for name in ("approach_speed", "wheel_inertia"):  # SI, with a cart: a group axis
        group, kind = SI_AXES[name]
        if name in axes:
            if group in axes:
                raise UserError(f"{source}: grid has both {name} and {group}; give one")
            axes[group] = cart.units.to_nd(axes.pop(name), kind)
    if "step_height" in axes:  # metres, with a cart: an h_r axis
        if "h_r" in axes:
            raise UserError(f"{source}: grid has both step_height and h_r; give one")
        high = axes["step_height"] >= cart.wheel_radius
        if np.any(high):
            raise UserError(
                f"{source}: grid axis 'step_height' = {axes['step_height'][high][0]:g} m is not "
                f"below the wheel radius ({cart.wheel_radius:g} m): the model holds for h < r"
            )
        # as the last axis (whatever its place in the file), over the wheel radius
        axes["h_r"] = axes.pop("step_height") / cart.wheel_radius
    return base, cart, axes


def _base_from_groups(base_t: Any, axes: dict, kind: str, source: str) -> dict[str, float]:
    """[base.groups]: every group not on an axis (an effect not named is off)."""
    if base_t.groups is None:
        raise UserError(f"{source}: [base] needs 'cart' or a [base.groups] table")
    groups_t = validate(BASE_GROUPS, base_t.groups, source)
    given = groups_t.model_fields_set
    for name, (group, _) in SI_AXES.items():
        if name in axes:
            raise UserError(f"{source}: a {name} axis needs a cart; use {group}")
    needed = ("h_r", "b_r", "cx_b") if kind == "static" else GROUP_NAMES
    base = {}
    for name in GROUP_NAMES:
        if name in given:
            base[name] = float(getattr(groups_t, name))
        elif name in OPTIONAL_GROUPS and name not in axes:
            base[name] = OPTIONAL_GROUPS[name]
        elif name not in axes and name in needed:
            raise UserError(f"{source}: group '{name}' is neither in [base.groups] nor a grid axis")
        else:
            base[name] = float("nan")
    return base


def _check_axes(kind: str, base: dict, axes: dict, source: str) -> None:
    for name, v in {**base, **axes}.items():
        if name in axes or not math.isnan(v):
            check_group_values(name, axes.get(name, v), source)
    torque_axes = [a for a in axes if a in TORQUE_AXES]
    if kind == "climb_map" and len(torque_axes) != 1:
        raise UserError(f"{source}: a climb_map needs exactly one torque axis (T_mgb or T_ratio)")
    if kind != "climb_map" and torque_axes:
        raise UserError(
            f"{source}: grid axis '{torque_axes[0]}' only makes sense in a climb_map study"
        )


def _parse_input(
    input_t: Any, kind: str, cart: Cart | None, source: str
) -> tuple[tuple[str, ...], float | None]:
    """[input]: the input types and the non-dimensional ramp rate (None without ramps)."""
    types = (input_t.type,) if isinstance(input_t.type, str) else tuple(input_t.type)
    if len(set(types)) != len(types):
        raise UserError(f"{source}: [input] type lists an input twice: {list(types)!r}")
    if kind == "climb_map" and "ramp" in types:
        raise UserError(f"{source}: a climb_map applies step inputs; use min_torque for ramps")
    if "ramp" not in types:
        return types, None
    if input_t.ramp_rate is not None:
        return types, input_t.ramp_rate
    if input_t.ramp_rate_Nm_s is not None:
        if cart is None:
            raise UserError(f"{source}: ramp_rate_Nm_s needs a cart; give ramp_rate")
        return types, cart.units.to_nd(input_t.ramp_rate_Nm_s, "torque_rate")
    raise UserError(f"{source}: a ramp input needs [input] ramp_rate")


def _parse_solver(
    solver_t: Any, cart: Cart | None, source: str
) -> tuple[SolverSettings, ThresholdSettings]:
    """[solver]: (integrator settings, threshold settings)."""
    horizon = solver_t.horizon
    if solver_t.horizon_s is not None:
        if cart is None:
            raise UserError(f"{source}: horizon_s needs a cart; give horizon")
        horizon = cart.units.to_nd(solver_t.horizon_s, "time")
    thresholds = ThresholdSettings(tol=solver_t.tol, bracket=solver_t.bracket, horizon=horizon)
    settings = SolverSettings(
        **{f.name: getattr(solver_t, f.name) for f in dataclasses.fields(SolverSettings)}
    )
    return settings, thresholds


def _parse_plot(plot_t: Any, axes: dict, source: str) -> dict[str, str]:
    given = {k: getattr(plot_t, k) for k in plot_t.model_fields_set}
    plot = {  # a tied axis is stored under its lead group (mu -> mu_corner)
        k: (TIED_AXES[v][0] if k != "style" and v in TIED_AXES else v) for k, v in given.items()
    }
    for key in ("x", "y", "hue", "facet"):
        if key in plot and plot[key] not in axes:
            raise UserError(f"{source}: [plot] {key} = '{plot[key]}' is not a grid axis")
    return plot


def load_study(path: str | Path, yes: bool = False) -> Study:
    """Read and validate a study file (TOML; see the README, "Study files"), table by
    table against its schema (`ndsweep.study.schemas`).

    **Arguments:**
        path: the study file; a cart it names is found relative to it.
        yes: accept a grid larger than its `[run] max_points` (refused otherwise, before
            any axis is built).

    **Returns:** a `Study`.

    **Raises:** `UserError` naming the file, the table, the key, the value and what was
    expected.

    Example:
        >>> study = ndsweep.load_study("studies/fig7.toml")
        >>> study.n_points
        44
    """
    path = Path(path)
    source = str(path)
    text, data = _read_toml(path)
    top = validate(TOP, data, source)
    kind = top.kind
    base_t = validate(BASE, top.base or {}, source)
    input_t = validate(INPUT, top.input or {}, source)
    run_t = validate(RUN, top.run or {}, source)
    n_inputs = 1 if isinstance(input_t.type, str) else len(input_t.type)
    axes = _parse_grid(top.grid or {}, n_inputs, None if yes else run_t.max_points, source)
    tied: dict[str, str] = {}
    for name, (lead, follower) in TIED_AXES.items():
        if name in axes:
            if lead in axes or follower in axes:
                raise UserError(f"{source}: grid has '{name}' and {lead} or {follower}; give one")
            axes = {(lead if k == name else k): v for k, v in axes.items()}
            tied[follower] = lead
    if base_t.cart is not None:
        base, cart, axes = _base_from_cart(base_t, axes, path, source)
    else:
        base, cart = _base_from_groups(base_t, axes, kind, source), None
    for follower in tied:
        base[follower] = float("nan")
    _check_axes(kind, base, axes, source)
    types, rate = _parse_input(input_t, kind, cart, source)
    solver_t = validate(SOLVER, top.solver or {}, source)
    settings, thresholds = _parse_solver(solver_t, cart, source)
    if base_t.clamp_floor or solver_t.clamp_floor:
        base["clamp_floor"] = 1.0
    if kind != "static":
        grid_groups = {
            **base,
            **axes,
            **{f: np.nan_to_num(axes[lead], posinf=0.0) for f, lead in tied.items()},
        }
        settings = settings.for_groups(grid_groups)
        check_friction_inertia(grid_groups, settings, source)
    return Study(
        kind=kind,
        title=top.title if top.title is not None else path.stem,
        text=text,
        base=base,
        cart=cart,
        axes=axes,
        inputs=types,
        ramp_rate=rate,
        settings=settings,
        thresholds=thresholds,
        chunk_size=run_t.chunk_size,
        max_points=run_t.max_points,
        path=path.resolve(),
        plot=_parse_plot(validate(PLOT, top.plot or {}, source), axes, source),
        tied=tied,
    )
