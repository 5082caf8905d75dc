"""Typed settings: the one loader of TOML tables into dataclasses, and field ranges.

:func:`from_mapping` builds a dataclass from a mapping (a TOML table): every key must
be a field, nested tables become nested dataclasses, arrays tuples, values are
type-checked against the annotations, and every error names the file and the dotted
key. The cell's configuration (:mod:`tofcell.app.config`) and the simulator's
scenario files (:mod:`tofcell.hw.sim.scenario`) both load through it.

A field's range is part of its type: ``cell_m: Annotated[float, Gt(0.0)] = 0.005``.
A frozen dataclass that derives from :class:`Checked` checks every such field when it
is constructed, from code as from a file, and raises one
:class:`~tofcell.hw.errors.ConfigError` naming the field, its value and its range.
``Optional`` fields are checked only when set.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, fields
from functools import cache
from typing import Any, TypeVar

from tofcell.hw.errors import ConfigError

T = TypeVar("T")


@dataclass(frozen=True)
class Range:
    """``lo <= value <= hi`` (either end open with ``lo_open``/``hi_open``, or absent)."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def holds(self, value: float) -> bool:
        if isinstance(value, float) and not math.isfinite(value):
            return False
        if self.lo is not None and (value <= self.lo if self.lo_open else value < self.lo):
            return False
        return not (self.hi is not None and (value >= self.hi if self.hi_open else value > self.hi))

    def __str__(self) -> str:
        if self.lo is not None and self.hi is not None:
            left = "(" if self.lo_open else "["
            right = ")" if self.hi_open else "]"
            return f"in {left}{self.lo:g}, {self.hi:g}{right}"
        if self.lo is not None:
            return f"{'>' if self.lo_open else '>='} {self.lo:g}"
        if self.hi is not None:
            return f"{'<' if self.hi_open else '<='} {self.hi:g}"
        return "finite"


def Gt(lo: float) -> Range:
    """``value > lo``."""
    return Range(lo=lo, lo_open=True)


def Ge(lo: float) -> Range:
    """``value >= lo``."""
    return Range(lo=lo)


def Between(lo: float, hi: float) -> Range:
    """``lo <= value <= hi``."""
    return Range(lo=lo, hi=hi)


#: a share or ratio of counts: 0..1
SHARE = Range(0.0, 1.0)


@cache
def field_ranges(cls: type) -> dict[str, Range]:
    """The :class:`Range` of each field of a dataclass that declares one."""
    hints = typing.get_type_hints(cls, include_extras=True)
    out: dict[str, Range] = {}
    for f in fields(cls):
        tp = hints[f.name]
        if typing.get_origin(tp) in (typing.Union, types.UnionType):  # Optional[...]
            inner = [a for a in typing.get_args(tp) if a is not type(None)]
            tp = inner[0] if len(inner) == 1 else tp
        if typing.get_origin(tp) is typing.Annotated:
            for meta in tp.__metadata__:
                if isinstance(meta, Range):
                    out[f.name] = meta
    return out


class Checked:
    """Mixin of a frozen configuration dataclass: its fields' :class:`Range` s are
    checked on construction. A subclass with checks across fields extends
    ``__post_init__`` and calls ``super().__post_init__()`` first."""

    def __post_init__(self) -> None:
        for name, rng in field_ranges(typing.cast(type, type(self))).items():
            value: Any = getattr(self, name)
            if value is not None and not rng.holds(value):
                raise ConfigError(f"{name} = {value!r}: need {rng}")


# -- loading ---------------------------------------------------------------------------


def from_mapping(cls: type[T], data: Mapping[str, Any], where: str, prefix: str = "") -> T:
    """A dataclass ``cls`` from a mapping (a TOML table): every key must be a field of
    ``cls``; nested dataclasses from nested tables; the values type-checked against the
    annotations. ``where`` (a file name) and the dotted key start every error message."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: {prefix.rstrip('.') or 'the file'} must be a table")
    hints = type_hints(typing.cast(type, cls))
    names = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in hints:
            raise ConfigError(
                f"{where}: unknown key {prefix + key!r} (known in this table: {', '.join(names)})"
            )
        kwargs[key] = _value(hints[key], value, where, prefix + key)
    try:
        return cls(**kwargs)
    except ConfigError as e:
        raise ConfigError(f"{where}: {prefix.rstrip('.') or 'configuration'}: {e}") from None


def _value(tp: Any, value: Any, where: str, key: str) -> Any:
    """``value`` checked (and converted: int to float, list to tuple) against ``tp``."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return _value(args[0], value, where, key)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return from_mapping(tp, value, where, key + ".")
    if origin is typing.Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise ConfigError(
                f"{where}: {key} = {value!r}: use one of {', '.join(map(repr, choices))}"
            )
        return value
    if origin is tuple:
        args = list(typing.get_args(tp))
        if not isinstance(value, list):
            raise ConfigError(f"{where}: {key} must be an array")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_value(args[0], v, where, f"{key}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{where}: {key} must hold {len(args)} values, got {len(value)}")
        return tuple(
            _value(a, v, where, f"{key}[{i}]")
            for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: {key} = {value!r}: need true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: {key} = {value!r}: need a whole number")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: {key} = {value!r}: need a number")
        if not math.isfinite(value):
            raise ConfigError(f"{where}: {key} = {value!r}: need a finite number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: {key} = {value!r}: need a string")
        return value
    raise ConfigError(f"{where}: {key}: a value of type {tp} cannot be set from a file")


@cache
def type_hints(cls: type) -> dict[str, Any]:
    """The field types of a dataclass, ranges stripped (cached)."""
    return typing.get_type_hints(cls)
