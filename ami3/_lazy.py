"""Package attributes imported on first use (PEP 562), so that importing one light module
of a package does not import all of its heavy ones."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from importlib import import_module
from typing import Any


def lazy_function(spec: str) -> Callable[..., Any]:
    """The function ``"module:name"`` names, imported on its first call."""
    module, name = spec.split(":")
    found: list[Callable[..., Any]] = []

    def call(*args: Any, **kwargs: Any) -> Any:
        if not found:
            found.append(getattr(import_module(module), name))
        return found[0](*args, **kwargs)

    call.__name__ = call.__qualname__ = name
    call.__doc__ = f"``{spec}``, imported on first use."
    return call


def lazy_exports(package: str, namespace: dict[str, Any], homes: Mapping[str, str],
                 ) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``__getattr__`` and ``__dir__`` for ``package`` whose public names live in the
    submodules ``homes`` gives (name -> submodule); a name is cached in ``namespace`` (the
    package's globals) once imported."""

    def __getattr__(name: str) -> Any:
        if name not in homes:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(import_module(f"{package}.{homes[name]}"), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(homes))

    return __getattr__, __dir__
