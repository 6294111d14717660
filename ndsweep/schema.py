"""Typed, declarative schemas of ndsweep's files (pydantic v2, strict).

Every key of a cart, study or data file is declared once, as a `Key`: its type, unit,
physical range, default and meaning. From the declarations come

- the pydantic models that validate the files (`schema`, `validate`): strict types (a
  boolean is `true` or `false`, a count a positive integer, a number never a string or a
  boolean), finite numbers unless a key says that `inf` means something, ranges;
- one-line errors naming the file, the table, the key, the value and what was expected;
- the README's file reference (`reference_table`; tests/test_schema.py checks that the
  README holds exactly these tables).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, create_model

from .errors import UserError

#: Marks a key that must be given.
REQUIRED: Any = ...


def _fmt(x: float) -> str:
    return f"{x:g}"


@dataclasses.dataclass(frozen=True)
class Range:
    """A physical range of a number: [lo, hi], either end open, and whether +inf is a
    meaningful value (a friction coefficient's "cannot slip")."""

    lo: float = -math.inf
    hi: float = math.inf
    open_lo: bool = False
    open_hi: bool = False
    inf: bool = False

    @property
    def text(self) -> str:
        """The range as a message says it: "> 0", "in (0, 1]", "> 0 or inf", "finite"."""
        lo, hi = self.lo, self.hi
        if lo == -math.inf and hi == math.inf:
            s = "finite"
        elif hi == math.inf:
            s = f"{'>' if self.open_lo else '>='} {_fmt(lo)}"
        elif lo == -math.inf:
            s = f"{'<' if self.open_hi else '<='} {_fmt(hi)}"
        else:
            s = (
                f"in {'(' if self.open_lo else '['}{_fmt(lo)}, "
                f"{_fmt(hi)}{')' if self.open_hi else ']'}"
            )
        return s + (" or inf" if self.inf else "")

    def ok(self, values: Any) -> np.ndarray:
        """Which of `values` lie in the range (NaN never does)."""
        v = np.asarray(values, dtype=float)
        with np.errstate(invalid="ignore"):
            infinite = self.inf & (v == math.inf)
            low = v > self.lo if self.open_lo else v >= self.lo
            high = (v < self.hi if self.open_hi else v <= self.hi) | infinite
            return (np.isfinite(v) | infinite) & low & high

    def annotation(self) -> Any:
        """The pydantic type of a number in this range."""
        lo = self.lo if self.lo > -math.inf else None
        hi = self.hi if self.hi < math.inf else None

        def not_nan(v: float) -> float:
            if math.isnan(v):
                raise ValueError("NaN is not a number here")
            return v

        field = Field(
            allow_inf_nan=self.inf,
            gt=lo if self.open_lo else None,
            ge=None if self.open_lo else lo,
            lt=hi if self.open_hi else None,
            le=None if self.open_hi else hi,
        )
        return Annotated[float, field, AfterValidator(not_nan)]


ANY = Range()
POSITIVE = Range(lo=0.0, open_lo=True)
NON_NEGATIVE = Range(lo=0.0)
UNIT_INTERVAL = Range(lo=0.0, hi=1.0, open_lo=True, open_hi=True)


@dataclasses.dataclass(frozen=True)
class Key:
    """One key of a file: its type (`kind`), meaning, unit, range, default.

    kind: "number", "integer" (a positive count unless `range` says otherwise), "flag"
    (true or false), "text", "choice" (one of `choices`), "choices" (one of them or a list
    of them), "table" (a TOML table, checked elsewhere).
    """

    kind: str
    meaning: str
    unit: str = "-"
    range: Range = ANY
    default: Any = REQUIRED
    choices: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.kind == "integer" and self.range == ANY:  # a count, unless said otherwise
            object.__setattr__(self, "range", POSITIVE)

    @property
    def expected(self) -> str:
        """What a valid value is, in words."""
        unit = f" [{self.unit}]" if self.unit not in ("-", "") else ""
        if self.kind == "number":
            return f"a number {self.range.text}{unit}"
        if self.kind == "integer":
            return (
                f"an integer {self.range.text}" if self.range != POSITIVE else "a positive integer"
            )
        if self.kind == "flag":
            return "true or false"
        if self.kind == "choice":
            return "one of " + ", ".join(f"'{c}'" for c in self.choices)
        if self.kind == "choices":
            return "one of " + ", ".join(f"'{c}'" for c in self.choices) + ", or a list of them"
        if self.kind == "table":
            return "a table"
        return "text"

    def annotation(self) -> Any:
        if self.kind == "number":
            return self.range.annotation()
        if self.kind == "integer":
            lo = 1 if self.range == POSITIVE else int(self.range.lo)
            hi = None if self.range.hi == math.inf else int(self.range.hi)
            return Annotated[int, Field(ge=lo, le=hi)]
        if self.kind == "flag":
            return bool
        if self.kind == "choice":
            return Literal[self.choices]  # type: ignore[valid-type, name-defined]
        if self.kind == "choices":
            one = Literal[self.choices]  # type: ignore[valid-type, name-defined]
            return one | Annotated[list[one], Field(min_length=1)]  # type: ignore[valid-type, name-defined]
        if self.kind == "table":
            return dict
        return str


class Schema(BaseModel):
    """A file's table: strict types, no unknown keys, immutable."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)
    __keys__: dict[str, Key] = {}
    __where__: str = ""  # the table, as messages name it ("[solver]"; "" for a whole file)
    __noun__: str = "key"  # what its keys are called ("cart key")
    __blank__: bool = False  # a missing key is a blank cell (a data file's row)


def schema(
    name: str,
    keys: Mapping[str, Key],
    where: str = "",
    noun: str = "key",
    check: Callable[[Any], Any] | None = None,
    blank: bool = False,
) -> type[Schema]:
    """A pydantic model of the table `where` with these keys, called `noun`s in messages
    (`check`, if given, validates the whole table, for rules between keys: it raises
    ValueError with the message)."""
    fields: dict[str, Any] = {
        k: (key.annotation() if key.default is not None else key.annotation() | None, key.default)
        for k, key in keys.items()
    }
    validators = {}
    if check is not None:
        from pydantic import model_validator

        validators["check"] = model_validator(mode="after")(lambda self: check(self) or self)
    model = create_model(
        name,
        __base__=Schema,
        __validators__=validators,  # type: ignore[arg-type]
        **fields,
    )
    model.__keys__ = dict(keys)
    model.__where__ = where
    model.__noun__ = noun
    model.__blank__ = blank
    return model


def _value(v: Any) -> str:
    return repr(v) if not isinstance(v, dict) else "a table"


def check(model: type[Schema], data: Any, where: str | None = None) -> Any:
    """`data` validated by `model`, or UserError with `describe`'s line (`where` names
    the table, if not the model's own, e.g. a data file's row)."""
    if not isinstance(data, dict):
        raise UserError(f"{where or model.__where__ or 'the file'} must be a table")
    try:
        return model(**data)
    except ValidationError as err:
        raise UserError(describe(model, err, where)) from None


def validate(model: type[Schema], data: Any, source: str, where: str | None = None) -> Any:
    """`data` validated by `model`, or UserError: one line with the file (`source`), the
    table, the key, the value and what was expected."""
    try:
        return check(model, data, where)
    except UserError as err:
        raise UserError(f"{source}: {err}") from None


def describe(model: type[Schema], err: ValidationError, where: str | None = None) -> str:
    """The first error of a validation, in one line."""
    e = err.errors(include_url=False)[0]
    keys, noun = model.__keys__, model.__noun__
    table = model.__where__ if where is None else where
    inside = f" in {table.rstrip(',')}" if table else ""
    prefix = f"{table} " if table else ""
    loc = e["loc"]
    key = str(loc[0]) if loc else None
    if e["type"] == "extra_forbidden":
        return f"unknown {noun} '{key}'{inside} (known: {', '.join(keys)})"
    if key is None or key not in keys:  # a rule between keys
        return str(e["msg"]).removeprefix("Value error, ")
    if e["type"] == "missing" and model.__blank__:
        return f"{prefix}{noun} '{key}' is blank (expected {keys[key].expected})"
    if e["type"] == "missing":
        return f"missing {noun} '{key}'{inside} ({keys[key].expected})"
    return f"{prefix}{noun} '{key}' = {_value(e['input'])}: expected {keys[key].expected}"


def reference_table(keys: Mapping[str, Key], key_header: str = "key") -> str:
    """The Markdown reference table of these keys (the README's file reference)."""

    def default(key: Key) -> str:
        if key.default is REQUIRED:
            return "required"
        if key.default is None:
            return "–"
        if isinstance(key.default, bool):
            return "true" if key.default else "false"
        if isinstance(key.default, str):
            return f'"{key.default}"'
        if isinstance(key.default, float) and math.isinf(key.default):
            return "inf"
        return f"{key.default:g}" if isinstance(key.default, float) else str(key.default)

    rows = [
        f"| {key_header} | type | unit | range | default | meaning |",
        "|---|---|---|---|---|---|",
    ]
    for name, key in keys.items():
        if key.kind == "number":
            kind, rng = "number", key.range.text
        elif key.kind == "integer":
            kind, rng = "integer", key.range.text if key.range != POSITIVE else ">= 1"
        elif key.kind in ("choice", "choices"):
            kind, rng = "text", " / ".join(f"`{c}`" for c in key.choices)
            if key.kind == "choices":
                kind = "text or list"
        else:
            kind, rng = {"flag": "boolean"}.get(key.kind, key.kind), ""
        unit = key.unit if key.unit not in ("", "-") else "–"
        rows.append(f"| `{name}` | {kind} | {unit} | {rng} | {default(key)} | {key.meaning} |")
    return "\n".join(rows)
