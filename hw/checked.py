"""Ranges of configuration fields, declared beside the field and checked on construction.

A field's range is part of its type: ``cell_m: Annotated[float, Gt(0.0)] = 0.005``.
A frozen dataclass that derives from :class:`Checked` checks every such field when it
is constructed, from code as from a configuration file, and raises one
:class:`~tofcell.hw.errors.ConfigError` naming the field, its value and its range.
``Optional`` fields are checked only when set. The configuration loader
(:mod:`tofcell.app.config`) reads the plain types; the ranges travel with the class.
"""

from __future__ import annotations

import math
import types
import typing
from dataclasses import dataclass, fields
from functools import cache
from typing import Any

from tofcell.hw.errors import ConfigError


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
