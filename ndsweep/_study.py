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

import numpy as np

from ._cart import Cart, load_cart, to_groups
from ._errors import UserError
from ._groups import EFFECT_NEUTRAL, GROUP_NAMES, Groups
from ._integrate import SolverSettings

KINDS = ("min_torque", "climb_map", "static")
#: Axes a grid may have: every group, and for climb maps the torque (absolute, or as a
#: ratio of the rigid static torque).
TORQUE_AXES = ("T_mgb", "T_ratio")
AXES = GROUP_NAMES + TORQUE_AXES
_TOP_KEYS = {"kind", "title", "description", "base", "grid", "input", "solver", "run", "plot"}
_SOLVER_KEYS = {
    "horizon",
    "horizon_s",
    "rtol",
    "atol",
    "max_steps",
    "max_switches",
    "chunk_steps",
    "dtmax_fraction",
    "tol",
    "bracket",
    "clamp_floor",
    "energy_stop",
    "energy_margin",
}
_INPUT_KEYS = {"type", "ramp_rate", "ramp_rate_Nm_s"}
_RUN_KEYS = {"chunk_size"}
_PLOT_KEYS = {"style", "x", "y", "hue"}
DEFAULT_HORIZON = 13.6  # non-dimensional: 3 s on the paper's cart


@dataclasses.dataclass(frozen=True)
class Study:
    """A parsed, validated study."""

    kind: str
    title: str
    text: str  # the study file's text, kept in the results' metadata
    base: dict  # group name -> value (every group)
    cart: Cart | None
    axes: dict  # axis name -> 1-D numpy array, in file order
    inputs: tuple  # ("step",), ("ramp",) or both
    ramp_rate: float | None  # non-dimensional
    horizon: float | None  # non-dimensional; None: default per input
    settings: SolverSettings
    rel_tol: float
    bracket: float
    chunk_size: int
    plot: dict
    source: str

    @property
    def n_points(self) -> int:
        """Grid points per input type."""
        return int(np.prod([len(v) for v in self.axes.values()])) if self.axes else 1

    @property
    def digest(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()[:16]

    def grid(self) -> dict:
        """The flattened grid: axis -> array of n_points (C order, last axis fastest)."""
        if not self.axes:
            return {}
        mesh = np.meshgrid(*self.axes.values(), indexing="ij")
        return {k: m.ravel() for k, m in zip(self.axes, mesh, strict=True)}


def _axis_values(name, spec, source):
    where = f"{source}: grid axis '{name}'"
    if isinstance(spec, list):
        if not spec:
            raise UserError(f"{where} is empty")
        vals = spec
    elif isinstance(spec, dict):
        if len(spec) != 1 or next(iter(spec)) not in ("linspace", "logspace"):
            raise UserError(
                f"{where}: expected a list, {{linspace = [a, b, n]}} or {{logspace = [a, b, n]}}"
            )
        ((how, args),) = spec.items()
        if (
            not isinstance(args, list)
            or len(args) != 3
            or not all(isinstance(a, (int, float)) for a in args)
            or not float(args[2]).is_integer()
        ):
            raise UserError(f"{where}: {how} needs [start, stop, count]")
        n = int(args[2])
        if n < 1:
            raise UserError(f"{where} is empty ({how} count {n})")
        if how == "linspace":
            vals = np.linspace(args[0], args[1], n).tolist()
        else:
            if args[0] <= 0 or args[1] <= 0:
                raise UserError(f"{where}: logspace bounds must be positive")
            vals = np.geomspace(args[0], args[1], n).tolist()
    else:
        raise UserError(f"{where}: expected a list or a linspace/logspace table")
    for v in vals:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise UserError(f"{where}: {v!r} is not a finite number")
    return np.asarray(vals, dtype=float)


def _check_unknown(table, allowed, what, source):
    for key in table:
        if key not in allowed:
            raise UserError(
                f"{source}: unknown key '{key}' in {what} (known: {', '.join(sorted(allowed))})"
            )


def check_group_values(name, values, source):
    """Raise UserError for group values outside the model's validity."""
    v = np.asarray(values, dtype=float)
    where = f"{source}: {name}"
    if name == "h_r" and np.any((v <= 0) | (v >= 1)):
        raise UserError(
            f"{where} must lie in (0, 1): the model holds only for 0 < h < r "
            f"(got {v[(v <= 0) | (v >= 1)][0]:g})"
        )
    if name == "b_r" and np.any(v <= 2):
        raise UserError(f"{where} must exceed 2 (wheels of radius r, b > 2r), got {v[v <= 2][0]:g}")
    if name in ("K", "K_v", "I_mb2") and np.any(v <= 0):
        raise UserError(f"{where} must be positive, got {v[v <= 0][0]:g}")
    if name == "efficiency" and np.any((v <= 0) | (v > 1)):
        raise UserError(f"{where} must lie in (0, 1], got {v[(v <= 0) | (v > 1)][0]:g}")
    if name in ("D", "preload_mgb", "friction_mgb", "stiffening", "lag") and np.any(v < 0):
        raise UserError(f"{where} must be >= 0, got {v[v < 0][0]:g}")
    if name == "cx_b" and np.any(v >= 1):
        raise UserError(f"{where} must be < 1 (centre of mass ahead of the rear wheel)")
    if name in TORQUE_AXES and np.any(v <= 0):
        raise UserError(f"{where} must be positive")


def load_study(path: str | Path) -> Study:
    """Read and validate a study file (UserError naming the problem if it is wrong)."""
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise UserError(f"study file not found: {path}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise UserError(f"{source}: not valid TOML ({err})") from None
    _check_unknown(data, _TOP_KEYS, "the study", source)
    kind = data.get("kind")
    if kind not in KINDS:
        raise UserError(f"{source}: 'kind' must be one of {', '.join(KINDS)}, got {kind!r}")

    # base: a cart and step height, or groups
    base_t = data.get("base", {})
    _check_unknown(base_t, {"cart", "step_height", "groups", "clamp_floor"}, "[base]", source)
    grid_t = data.get("grid", {})
    axes = {name: _axis_values(name, spec, source) for name, spec in grid_t.items() if name in AXES}
    for name in grid_t:
        if name not in AXES and name != "step_height":
            raise UserError(
                f"{source}: unknown grid axis '{name}' (known: {', '.join(AXES)}, step_height)"
            )
    cart = None
    base = {}
    if "cart" in base_t:
        cart = load_cart((path.parent / base_t["cart"]).resolve())
        if "groups" in base_t:
            raise UserError(f"{source}: [base] has both 'cart' and 'groups'; give one")
        h = base_t.get("step_height")
        if h is None:
            if "h_r" not in axes and "step_height" not in grid_t:
                raise UserError(
                    f"{source}: [base] needs 'step_height' (or an h_r or step_height axis)"
                )
            h = 0.5 * cart.wheel_radius  # placeholder: every point takes h_r from the axis
        if not isinstance(h, (int, float)):
            raise UserError(f"{source}: [base] step_height must be a number")
        base = to_groups(cart, float(h)).as_dict()
        if "step_height" in grid_t:  # metres, with a cart: an h_r axis
            if "h_r" in grid_t:
                raise UserError(f"{source}: grid has both step_height and h_r; give one")
            axes = {
                ("h_r" if k == "step_height" else k): v
                for k, v in {
                    **axes,
                    "step_height": _axis_values("step_height", grid_t["step_height"], source),
                }.items()
            }
            axes["h_r"] = axes["h_r"] / cart.wheel_radius
    else:
        groups_t = base_t.get("groups")
        if groups_t is None:
            raise UserError(f"{source}: [base] needs 'cart' or a [base.groups] table")
        _check_unknown(groups_t, set(GROUP_NAMES), "[base.groups]", source)
        if "step_height" in grid_t:
            raise UserError(f"{source}: a step_height axis needs a cart; use h_r")
        needed = ("h_r", "b_r", "cx_b") if kind == "static" else GROUP_NAMES
        for name in GROUP_NAMES:
            if name in groups_t:
                v = groups_t[name]
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise UserError(f"{source}: [base.groups] {name} must be a number")
                base[name] = float(v)
            elif name in EFFECT_NEUTRAL and name not in axes:
                base[name] = EFFECT_NEUTRAL[name]  # an effect not named is off
            elif name not in axes and name in needed:
                raise UserError(
                    f"{source}: group '{name}' is neither in [base.groups] nor a grid axis"
                )
            else:
                base[name] = float("nan")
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

    # input
    input_t = data.get("input", {})
    _check_unknown(input_t, _INPUT_KEYS, "[input]", source)
    types = input_t.get("type", "step")
    types = (types,) if isinstance(types, str) else tuple(types)
    if not types or any(t not in ("step", "ramp") for t in types):
        raise UserError(f"{source}: [input] type must be 'step', 'ramp' or a list of them")
    if kind == "climb_map" and "ramp" in types:
        raise UserError(f"{source}: a climb_map applies step inputs; use min_torque for ramps")
    rate = None
    if "ramp" in types:
        if "ramp_rate" in input_t:
            rate = float(input_t["ramp_rate"])
        elif "ramp_rate_Nm_s" in input_t:
            if cart is None:
                raise UserError(f"{source}: ramp_rate_Nm_s needs a cart; give ramp_rate")
            rate = float(input_t["ramp_rate_Nm_s"]) * cart.time_unit / cart.torque_unit
        else:
            raise UserError(f"{source}: a ramp input needs [input] ramp_rate")
        if not rate > 0:
            raise UserError(f"{source}: [input] ramp rate must be positive")

    # solver
    solver_t = dict(data.get("solver", {}))
    _check_unknown(solver_t, _SOLVER_KEYS, "[solver]", source)
    horizon = solver_t.pop("horizon", None)
    if "horizon_s" in solver_t:
        if cart is None:
            raise UserError(f"{source}: horizon_s needs a cart; give horizon")
        horizon = solver_t.pop("horizon_s") / cart.time_unit
    if horizon is not None and not horizon > 0:
        raise UserError(f"{source}: [solver] horizon must be positive")
    rel_tol = float(solver_t.pop("tol", 1e-4))
    bracket = float(solver_t.pop("bracket", 1.5))
    if base_t.get("clamp_floor") or solver_t.pop("clamp_floor", False):
        base["clamp_floor"] = 1.0
    try:
        settings = SolverSettings(**solver_t)
    except TypeError as err:
        raise UserError(f"{source}: [solver] {err}") from None
    if not (0 < rel_tol < 1) or bracket <= 1:
        raise UserError(f"{source}: [solver] needs 0 < tol < 1 and bracket > 1")

    run_t = data.get("run", {})
    _check_unknown(run_t, _RUN_KEYS, "[run]", source)
    chunk = run_t.get("chunk_size", 256)
    if not isinstance(chunk, int) or chunk < 1:
        raise UserError(f"{source}: [run] chunk_size must be a positive integer")
    plot_t = data.get("plot", {})
    _check_unknown(plot_t, _PLOT_KEYS, "[plot]", source)
    for key in ("x", "y", "hue"):
        if key in plot_t and plot_t[key] not in axes:
            raise UserError(f"{source}: [plot] {key} = '{plot_t[key]}' is not a grid axis")
    study = Study(
        kind=kind,
        title=str(data.get("title", path.stem)),
        text=text,
        base=base,
        cart=cart,
        axes=axes,
        inputs=types,
        ramp_rate=rate,
        horizon=horizon,
        settings=settings,
        rel_tol=rel_tol,
        bracket=bracket,
        chunk_size=chunk,
        plot=dict(plot_t),
        source=source,
    )
    if study.n_points == 0:
        raise UserError(f"{source}: the grid is empty")
    return study


def groups_of(study: Study, grid: dict, index: np.ndarray) -> Groups:
    """The batched groups of the grid points `index` (numpy arrays)."""
    cols = {}
    for name in GROUP_NAMES:
        if name in grid:
            cols[name] = np.asarray(grid[name][index], dtype=float)
        else:
            cols[name] = np.full(index.size, study.base[name])
    cols["clamp_floor"] = np.full(index.size, study.base.get("clamp_floor", 0.0))
    return Groups(**cols)
