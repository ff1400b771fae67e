"""Progress of a step through its input: a hook the framework calls as work is done.

A step reports how many integrations of its input it has done (``Step.progress``, per
chunk of a streamed cube); :meth:`Step.run` reports the step's start and end. Whoever
runs the steps (``ami3.batch.tasks``) connects one callable with :func:`progress_hook`;
without one the reports cost nothing. A failing callable never fails the step.
"""

from __future__ import annotations

import contextvars
import logging
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StepProgress:
    """``step`` (alias) on ``name`` (input file name): ``done`` of ``total`` integrations;
    ``state`` is "start", "chunk" or "end" (``total`` is 0 when unknown)."""

    step: str
    name: str
    done: int = 0
    total: int = 0
    state: str = "chunk"


ProgressHook = Callable[[StepProgress], None]

_hook: contextvars.ContextVar[ProgressHook | None] = contextvars.ContextVar(
    "ami3_progress_hook", default=None)


@contextmanager
def progress_hook(hook: ProgressHook | None) -> Iterator[None]:
    """Within the block (this thread), every step's progress goes to ``hook``."""
    token = _hook.set(hook)
    try:
        yield
    finally:
        _hook.reset(token)


def report(event: StepProgress) -> None:
    """Hand ``event`` to the connected hook, if any; its failures are logged, not raised."""
    hook = _hook.get()
    if hook is None:
        return
    try:
        hook(event)
    except Exception as exc:  # noqa: BLE001 - progress must never fail the work
        log.debug("progress hook failed: %s", exc)
