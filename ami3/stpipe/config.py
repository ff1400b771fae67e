"""TOML configuration: load, merge, validate (every problem at once) and render."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from ami3 import _toml as tomllib
from ami3.errors import ConfigError, os_error
from ami3.stpipe.params import Param, unknown_value


def load_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; ConfigError with the file name and the parser's message."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such configuration file") from None
    except OSError as exc:
        raise os_error(exc, path, "read the configuration", ConfigError) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None


def absolute_paths(value: Any, base: Path) -> Any:
    """``value`` (a path, or a list of them; globs allowed) made absolute against ``base``;
    "" and values of other types (left for the checks to report) as they are."""
    if isinstance(value, list):
        return [absolute_paths(v, base) for v in value]
    if isinstance(value, str) and value and not Path(value).is_absolute():
        return str(base / value)
    return value


def merge(base: Mapping[str, Any], *overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Deep merge of nested dicts; later mappings win."""
    out = {k: (merge(v) if isinstance(v, Mapping) else v) for k, v in base.items()}
    for over in overrides:
        for key, value in over.items():
            if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
                out[key] = merge(out[key], value)
            else:
                out[key] = merge(value) if isinstance(value, Mapping) else value
    return out


def parse_value(raw: str) -> Any:
    """A command-line value as a TOML literal (``30``, ``true``, ``[1, 2]``); a bare word
    is taken as a string."""
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def parse_assignment(text: str) -> dict[str, Any]:
    """``steps.extract.window_radius=30`` -> {"steps": {"extract": {"window": 30}}} (TOML value)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected KEY=VALUE, e.g. "
                          "steps.extract.window_radius=30")
    key, raw = (s.strip() for s in text.split("=", 1))
    value = parse_value(raw)
    out: dict[str, Any] = {}
    node = out
    parts = key.split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value
    return out


def validate_params(values: Mapping[str, Any], spec: Iterable[Param], where: str
                    ) -> tuple[dict[str, Any], list[str]]:
    """Coerce ``values`` against ``spec``: (values with defaults filled, problems)."""
    spec = {p.name: p for p in spec}
    out = {name: p.default for name, p in spec.items()}
    if not isinstance(values, Mapping):
        return out, [f"{where}: expected a table of settings, got {values!r}"]
    problems = []
    for key, value in values.items():
        if key not in spec:
            problems.append(unknown_key(where, key, spec, "parameter"))
            continue
        coerced, problem = spec[key].check(value)
        if problem:
            problems.append(f"{where}.{key}: {problem}")
        else:
            out[key] = coerced
    return out, problems


def unknown_key(where: str, key: str, valid: Iterable[str], what: str = "key") -> str:
    """``where: unknown key 'sizee', did you mean 'size'?`` (or the valid keys, if none is near)."""
    return f"{where}: {unknown_value(key, valid, what)}"


def raise_problems(problems: list[str], source: str | None = None) -> None:
    """Raise one ConfigError listing every problem (no-op when there are none).

    The error's ``problems`` attribute holds the list, so that a caller gathering the
    problems of several parts can list them all at once.
    """
    if problems:
        head = f"{source}: " if source else ""
        text = problems[0] if len(problems) == 1 else (
            f"{len(problems)} problems: " + "; ".join(problems))
        error = ConfigError(head + text)
        error.problems = list(problems)
        raise error


def problems_of(error: ConfigError) -> list[str]:
    """The problems a ConfigError lists (its message, when it lists none)."""
    return list(getattr(error, "problems", None) or [str(error)])


def toml_value(value: Any) -> str:
    """A TOML literal for a simple value (None is written as "")."""
    if value is None:
        return '""'
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def render_section(title: str, spec: Iterable[Param], values: Mapping[str, Any] | None = None,
                   doc: str = "", *, array: bool = False) -> str:
    """A TOML section with each parameter's help and rule as comments.

    ``array`` writes ``[[title]]``, one table of an array of tables.
    """
    lines = [f"[[{title}]]" if array else f"[{title}]"]
    if doc:
        lines.insert(0, f"# {doc}")
    for p in spec:
        lines.append(f"# {p.help} ({p.rule()})")
        lines.append(f"{p.name} = {toml_value((values or {}).get(p.name, p.default))}")
    return "\n".join(lines) + "\n"
