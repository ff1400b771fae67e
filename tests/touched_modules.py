"""Which ami3 modules a test run exercises: ``AMI3_TOUCHED=1 pytest ...`` (``make
check-touched`` for the quick tier).

With the variable set, a trace hook records each ami3 source file one of whose functions
runs in this process (subprocesses and pool workers are not seen; the hook stops once
every file is seen). At the end of the session the run fails, naming them, when a module
that defines functions had none of them run; a module that defines none (constants,
exception classes) counts when imported.
"""

from __future__ import annotations

import os
import sys
import threading
import types
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "ami3"
CO_NEWLOCALS = 0x2  # set on function code objects, not on module or class bodies
_seen: set[str] = set()
_wanted: set[str] = set()


def _has_functions(code: types.CodeType) -> bool:
    return any(isinstance(c, types.CodeType)
               and (c.co_flags & CO_NEWLOCALS or _has_functions(c)) for c in code.co_consts)


def module_files() -> dict[str, bool]:
    """Every ami3 source file -> whether it defines a function or method."""
    return {str(p): _has_functions(compile(p.read_text(), str(p), "exec"))
            for p in sorted(PACKAGE.rglob("*.py"))}


def _trace(frame, event, arg):
    code = frame.f_code
    name = code.co_filename
    if name in _wanted and name not in _seen and code.co_flags & CO_NEWLOCALS:
        _seen.add(name)
        if _seen >= _wanted:
            sys.settrace(None)
            threading.settrace(None)  # type: ignore[arg-type]
    return None


def _active() -> bool:
    return os.environ.get("AMI3_TOUCHED", "") not in ("", "0")


def pytest_configure(config: pytest.Config) -> None:
    if _active():
        _wanted.update(f for f, has in module_files().items() if has)
        sys.settrace(_trace)
        threading.settrace(_trace)


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if not _active():
        return
    sys.settrace(None)
    threading.settrace(None)  # type: ignore[arg-type]
    loaded = {str(Path(m.__file__).resolve()) for m in list(sys.modules.values())
              if getattr(m, "__file__", None)}
    missing = sorted(f for f, has in module_files().items()
                     if f not in (_seen if has else loaded))
    rel = [str(Path(f).relative_to(PACKAGE.parent)) for f in missing]
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    line = (f"ami3 modules not exercised by these tests: {', '.join(rel)}" if rel
            else f"every ami3 module exercised ({len(module_files())} files)")
    if reporter is not None:
        reporter.write_line(line)
    if rel and session.exitstatus == 0:
        session.exitstatus = 1
