"""Physical plausibility of a design's starting state, checked before any integration
(docs/model.md, "Plausibility of the start").

Each check is a closed form in the groups (numpy, vectorised over a grid):

- the floor compression at rest, delta_0 = (1 - c_x/b) m g / k_v, against the radius;
- the corner compression under the preload, c_0 = F_N/k_c with the rigid start's corner
  force F_N = (T_pre/r) (1 - h/r)/sqrt(h/r (2 - h/r)) (no other contact takes horizontal
  force, so the corner's resultant is vertical);
- the preload against the rigid static torque (a preload at or above it climbs before the
  input starts);
- the centre of mass against the wheels (ahead of the front wheel the cart tips forward);
- the static torque against the cart's weight times its radius;
- groups outside the range the model is meant for.

An impossible start (`level` "impossible") is refused; a doubtful one runs with a warning
that is kept in the result's metadata. With a cart, messages name the cart keys in SI, so
that a unit mistake shows as what it is ("mass 20640 kg? ...").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from typing import Any

import numpy as np

from ..errors import UserError
from .units import Units

#: A compression (of the radius) at which the model's geometry fails, and one past which
#: the small-deflection tire of the model is doubtful.
COMPRESSION_IMPOSSIBLE, COMPRESSION_DOUBTFUL = 1.0, 0.25
#: The range each group is meant for (doubtful outside): the paper's cart and designs of
#: its kind, with a wide margin.
INTENDED = {
    "h_r": (0.005, 0.9, "the contact geometry is meant for steps well below the radius"),
    "b_r": (2.5, 200.0, "wheels of the radius close to the wheelbase"),
    "I_mb2": (1e-3, 2.0, "a pitch inertia unlike any cart's"),
    "Jw_mb2": (0.0, 0.05, "a wheel spin inertia close to the cart's pitch inertia"),
    "mu_corner": (0.05, 5.0, "a friction coefficient unlike a tire's"),
    "mu_floor": (0.0, 5.0, "a friction coefficient unlike a tire's"),
    "v0_gb": (0.0, 2.0, "an approach speed far above walking pace for the cart's size"),
}


@dataclasses.dataclass(frozen=True)
class Finding:
    """One failed check: how bad (`level`), on how many of the designs, and what it means
    (for the first design that fails it)."""

    level: str  # "impossible" or "doubtful"
    count: int
    message: str
    code: str = ""  # which check: findings of one check on several blocks merge on it


def floor_compression(h_r: Any, b_r: Any, cx_b: Any, K_v: Any) -> np.ndarray:
    """The floor compression at rest without torque, over r: the front axle's share of the
    weight, (1 - c_x/b) m g, on the floor spring."""
    return np.asarray((1.0 - np.asarray(cx_b)) / np.asarray(K_v) * np.asarray(b_r))


def corner_compression(h_r: Any, b_r: Any, K: Any, preload_mgb: Any) -> np.ndarray:
    """The corner compression at rest under the preload, over r, of the rigid start: the
    corner's resultant is vertical, so F_N = (T/r) (1 - h/r)/sqrt(h/r (2 - h/r))."""
    h_r, b_r = np.asarray(h_r, dtype=float), np.asarray(b_r, dtype=float)
    s = np.sqrt(h_r * (2.0 - h_r))
    return np.asarray(preload_mgb * b_r**2 * (1.0 - h_r) / (np.maximum(s, 1e-300) * K))


def _first(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def _fmt(x: Any) -> str:
    return f"{float(x):.6g}"


def check_start(
    groups: dict[str, Any], dynamic: bool = True, units: Units | None = None
) -> list[Finding]:
    """The plausibility findings of designs (group name -> values, broadcastable).

    **Arguments:**
        groups: the groups (arrays over the designs of a grid, or scalars).
        dynamic: the designs are integrated (the static rigid model needs only the
            geometry and the centre of mass).
        units: the cart's units, for messages in SI (None: in groups).

    **Returns:** the failed checks, impossible ones first.
    """
    g = {k: np.asarray(v, dtype=float) for k, v in groups.items()}
    shape = np.broadcast_shapes(*(v.shape for v in g.values()))
    g = {k: np.broadcast_to(v, shape).ravel() for k, v in g.items()}
    out: list[Finding] = []

    def add(level: str, mask: np.ndarray, text: Any, code: str) -> None:
        mask = np.asarray(mask, dtype=bool)
        if mask.any():
            out.append(Finding(level, int(mask.sum()), text(_first(mask)), f"{level}:{code}"))

    h_r, b_r, cx_b = g["h_r"], g["b_r"], g["cx_b"]
    s = np.sqrt(h_r * (2.0 - h_r))
    t_static = s * (1.0 - cx_b) / b_r / (1.0 + s / b_r)  # over m g b (`static_torque`)

    def si(value: Any, kind: str, unit: str) -> str:
        if units is None:
            return _fmt(value)
        return f"{_fmt(units.to_si(value, kind))} {unit}"

    add(
        "impossible",
        cx_b < 0.0,
        lambda i: (
            f"the centre of mass lies ahead of the front wheel (cx_b = {_fmt(cx_b[i])}"
            f"{'' if units is None else ', cm_behind = ' + si(cx_b[i], 'length', 'm')}): the "
            "rear wheel would lift and the cart tip forward"
        ),
        "centre_of_mass",
    )
    # T_static / (m g r) = t_static b_r; above 1 the lever arms cannot balance the weight
    add(
        "doubtful",
        t_static * b_r > 1.0,
        lambda i: (
            f"the static torque ({si(t_static[i], 'torque', 'N m')}) exceeds the "
            f"cart's weight times its wheel radius ({si(1.0 / b_r[i], 'torque', 'N m')})"
        ),
        "static_torque",
    )
    if not dynamic:
        return _ordered(out)
    K, K_v, pre = g["K"], g["K_v"], g["preload_mgb"]
    sink = floor_compression(h_r, b_r, cx_b, K_v)
    corner = corner_compression(h_r, b_r, K, pre)

    def compression(i: int, what: Any, where: str, key: str) -> str:
        if units is None:
            cause = f"is {key} = {_fmt(g[key][i])} right?"
        else:
            cart_key = {"K_v": "k_vertical", "K": "k_radial"}[key]
            stiffness = units.to_si(g[key][i], "stiffness")
            cause = (
                f"mass {_fmt(units.mass)} kg or {cart_key} {_fmt(stiffness)} N/m in the wrong unit?"
            )
        return (
            f"the tire would start compressed to {100 * what:.0f} % of its radius {where}: {cause}"
        )

    for level, bound in (
        ("impossible", COMPRESSION_IMPOSSIBLE),
        ("doubtful", COMPRESSION_DOUBTFUL),
    ):
        low = COMPRESSION_IMPOSSIBLE if level == "doubtful" else np.inf
        add(
            level,
            (sink >= bound) & (sink < low),
            lambda i: compression(i, sink[i], "on the floor", "K_v"),
            "floor_compression",
        )
        add(
            level,
            (corner >= bound) & (corner < low),
            lambda i: compression(i, corner[i], "at the corner under the preload", "K"),
            "corner_compression",
        )
    add(
        "impossible",
        pre >= t_static,
        lambda i: (
            f"the preload ({si(pre[i], 'torque', 'N m')}) is at or above the rigid "
            f"static torque ({si(t_static[i], 'torque', 'N m')}): the cart would climb before "
            "the input starts; is the preload in N m?"
        ),
        "preload",
    )
    for name, (lo, hi, why) in INTENDED.items():
        if name in g:
            v = g[name]
            add(
                "doubtful",
                ((v < lo) | (v > hi)) & np.isfinite(v),
                lambda i, v=v, name=name, lo=lo, hi=hi, why=why: (
                    f"{name} = {_fmt(v[i])} lies "
                    f"outside [{lo:g}, {hi:g}], the range the model is meant for ({why})"
                ),
                f"range:{name}",
            )
    return _ordered(out)


def _ordered(findings: list[Finding]) -> list[Finding]:
    return sorted(findings, key=lambda f: f.level != "impossible")


def merge(findings: Iterable[Finding]) -> list[Finding]:
    """Findings of the same check (of several blocks of a grid) as one, their counts
    added; impossible ones first."""
    merged: dict[str, Finding] = {}
    for f in findings:
        old = merged.get(f.code)
        merged[f.code] = f if old is None else dataclasses.replace(old, count=old.count + f.count)
    return _ordered(list(merged.values()))


def screen(findings: list[Finding], total: int, where: str) -> list[str]:
    """Refuse an impossible start (UserError naming `where`); the lines of the doubtful
    findings (`describe`), in order."""
    lines = describe(findings, total)
    for f, line in zip(findings, lines, strict=True):
        if f.level == "impossible":
            raise UserError(f"{where}: impossible starting state: {line}")
    return lines


def describe(findings: list[Finding], total: int) -> list[str]:
    """One line per finding, with how many of `total` designs it concerns."""
    lines = []
    for f in findings:
        share = "" if total == 1 else f" ({f.count} of {total} points; the first)"
        lines.append(f"{f.message}{share}")
    return lines
