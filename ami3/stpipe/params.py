"""Typed step parameters: one spec drives TOML defaults, validation, ``config show`` and CLI."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

_TYPE_NAMES = {int: "integer", float: "number", bool: "boolean", str: "string", list: "list"}


@dataclass(frozen=True)
class Param:
    """One declared parameter of a step.

    ``kind`` is int, float, bool, str or list; ``item`` the element type of a list.
    ``bounds`` (low, high) are inclusive, either may be None; ``choices`` a set of values.
    ``nullable`` lets the value be None (written as ``""`` in TOML, meaning "unset").
    """

    name: str
    kind: type
    default: Any
    help: str
    bounds: tuple[float | None, float | None] | None = None
    choices: tuple[Any, ...] | None = None
    item: type | None = None
    nullable: bool = False
    _: None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.kind not in _TYPE_NAMES:
            raise TypeError(f"parameter {self.name}: unsupported type {self.kind!r}")
        problem = self.check(self.default)[1]
        if problem:
            raise TypeError(f"parameter {self.name}: bad default: {problem}")

    def rule(self) -> str:
        """The rule a value must follow, in words."""
        text = _TYPE_NAMES[self.kind]
        if self.kind is list and self.item is not None:
            text += f" of {_TYPE_NAMES[self.item]}s"
        if self.choices is not None:
            text += " in {" + ", ".join(repr(c) for c in self.choices) + "}"
        if self.bounds is not None:
            lo, hi = self.bounds
            text += f" in [{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"
        if self.nullable:
            text += ' (or "" for unset)'
        return text

    def _coerce_scalar(self, kind: type, value: Any) -> Any:
        if kind is bool:
            if isinstance(value, bool):
                return value
            raise ValueError
        if kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError
            return value
        if kind is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError
            return float(value)
        if kind is str:
            if not isinstance(value, str):
                raise ValueError
            return value
        raise ValueError

    def check(self, value: Any) -> tuple[Any, str | None]:
        """(coerced value, None) or (None, a message naming the value and the rule)."""
        if self.nullable and (value is None or value == ""):
            return None, None
        try:
            if self.kind is list:
                if not isinstance(value, (list, tuple)):
                    raise ValueError
                out: Any = [self._coerce_scalar(self.item, v) if self.item else v for v in value]
            else:
                out = self._coerce_scalar(self.kind, value)
        except ValueError:
            return None, f"{value!r} is not a valid {self.rule()}"
        if self.kind is float and not math.isfinite(out):
            return None, f"{value!r} is not finite"
        if self.choices is not None and out not in self.choices:
            return None, f"{value!r} is not one of {list(self.choices)}"
        if self.bounds is not None and self.kind in (int, float):
            lo, hi = self.bounds
            if (lo is not None and out < lo) or (hi is not None and out > hi):
                return None, f"{value!r} is outside {self.rule()}"
        return out, None


COMMON_PARAMS: tuple[Param, ...] = (
    Param("skip", bool, False, "skip this step (its input passes through)"),
    Param("save_results", bool, False, "write this step's product"),
    Param("suffix", str, "", "product suffix; empty means the step's default"),
    Param("output_dir", str, "", "folder for products; empty means the pipeline's or '.'"),
    Param("output_file", str, "", "product file name; empty means <input stem>_<suffix>.fits"),
)
