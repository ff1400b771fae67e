"""Every ami3 module imports (also those no quick test reaches); ``make check-touched``
checks that the quick tier runs a function of each (tests/touched_modules.py)."""

from __future__ import annotations

import importlib
import pkgutil

from touched_modules import module_files

import ami3


def test_every_module_imports():
    names = [m.name for m in pkgutil.walk_packages(ami3.__path__, "ami3.")]
    for name in names:
        importlib.import_module(name)
    assert len(names) + 1 == len(module_files())  # + ami3/__init__.py: nothing unlisted
