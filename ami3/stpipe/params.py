"""Typed step parameters: one spec drives TOML defaults, validation, ``config show`` and CLI."""

from __future__ import annotations

import difflib
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

_TYPE_NAMES = {int: "integer", float: "number", bool: "boolean", str: "string", list: "list"}


@dataclass(frozen=True)
class Param:
    """One declared parameter of a step.

    ``kind`` is int, float, bool, str or list; ``item`` the element type of a list.
    ``bounds`` (low, high) are inclusive, either may be None; ``choices`` a set of values
    (of each element, for a list); ``sizes`` the lengths a list may have. ``nullable``
    lets the value be None (written as ``""`` in TOML, meaning "unset"). ``validator`` is
    a further test of the coerced value: it returns a message saying what is wrong, or
    None. Every check of a value lives here, so ``config validate`` and ``run`` agree.
    """

    name: str
    kind: type
    default: Any
    help: str
    bounds: tuple[float | None, float | None] | None = None
    choices: tuple[Any, ...] | None = None
    item: type | None = None
    nullable: bool = False
    sizes: tuple[int, ...] | None = None
    validator: Callable[[Any], str | None] | None = field(default=None, repr=False, compare=False)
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
        if self.sizes is not None:
            text += " of length " + " or ".join(map(str, self.sizes))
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
        if self.sizes is not None and len(out) not in self.sizes:
            sizes = " or ".join(map(str, self.sizes))
            return None, f"{value!r} has {len(out)} elements, not {sizes}"
        if self.choices is not None:
            bad = [v for v in (out if self.kind is list else [out]) if v not in self.choices]
            if bad:
                return None, unknown_value(bad[0], self.choices)
        if self.bounds is not None and self.kind in (int, float):
            lo, hi = self.bounds
            if (lo is not None and out < lo) or (hi is not None and out > hi):
                return None, f"{value!r} is outside {self.rule()}"
        problem = self.validator(out) if self.validator is not None else None
        return (None, problem) if problem else (out, None)


def did_you_mean(word: Any, valid: Iterable[Any]) -> str:
    """The nearest of ``valid`` to ``word`` (a case slip included), or "" when none is near."""
    valid = [str(v) for v in valid]
    near = difflib.get_close_matches(str(word), valid, n=1, cutoff=0.6)
    if not near and isinstance(word, str):  # a case slip: 'jump_det' for 'JUMP_DET'
        folded = {v.lower(): v for v in valid}
        near = [folded[n] for n in difflib.get_close_matches(word.lower(), folded, n=1)]
    return near[0] if near else ""


def unknown_value(value: Any, valid: Iterable[Any], what: str | None = None) -> str:
    """``unknown observable 'v3' (valid: cp, v2, ca)``, or ``..., did you mean 'x'?``.

    ``what`` names the kind of value (key, parameter, DQ flag, ...); without it the
    message reads ``'x' is not one of [...]``.
    """
    valid = list(valid)
    near = did_you_mean(value, valid)
    hint = f", did you mean {near!r}?" if near else ""
    if what is None:
        return f"{value!r} is not one of {valid}{hint}"
    return f"unknown {what} {value!r}" + (hint or f" (valid: {', '.join(map(str, valid))})")


def torch_device(*types: str) -> Callable[[str], str | None]:
    """A ``validator`` for a torch device string whose type is one of ``types`` (e.g. cpu, cuda).

    "cpu" passes without importing torch; anything else is parsed by ``torch.device`` and
    must exist here: "cuda"/"cuda:N" need CUDA with more than N devices, "mps" needs MPS.
    """

    def check(value: str) -> str | None:
        if value == "cpu" and "cpu" in types:
            return None
        import torch

        try:
            device = torch.device(value)
        except (RuntimeError, ValueError):
            return f"{value!r} is not a torch device (use {' or '.join(types)}, e.g. cuda:0)"
        if device.type not in types:
            return f"{value!r}: ami3 runs on {' or '.join(types)}, not {device.type}"
        if device.type == "cuda":
            if not torch.cuda.is_available():
                return f"{value!r} asked for, but CUDA is not available on this machine"
            if device.index is not None and device.index >= torch.cuda.device_count():
                return (f"{value!r} asked for, but this machine has "
                        f"{torch.cuda.device_count()} CUDA device(s)")
        if device.type == "mps":
            mps = getattr(torch.backends, "mps", None)
            if mps is None or not mps.is_available():
                return f"{value!r} asked for, but MPS is not available on this machine"
            if device.index not in (None, 0):
                return f"{value!r} asked for, but this machine has one MPS device"
        return None

    return check


COMMON_PARAMS: tuple[Param, ...] = (
    Param("skip", bool, False, "skip this step (its input passes through)"),
    Param("save_results", bool, False, "write this step's product"),
    Param("suffix", str, "", "product suffix; empty means the step's default"),
    Param("output_dir", str, "", "folder for products; empty means the pipeline's or '.'"),
    Param("output_file", str, "", "product file name; empty means <input stem>_<suffix>.fits"),
)
