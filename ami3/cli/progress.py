"""What ``ami3 run`` shows while it works: a progress bar on a terminal, plain lines else.

The bar counts the tasks of the current phase (exposures, then science groups) and moves
within each task as its steps report integrations done (``ami3.batch.tasks.TaskProgress``,
from this process or the workers), so it shows an ETA during a long exposure or a
``--jobs`` run. Without a terminal, one line per finished task and at most one line per
``interval`` seconds about the work in progress.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import IO

PHASES = {"exposure": "exposures", "group": "science groups"}


class RunProgress:
    """Progress of a batch run on ``stream``: a tqdm bar when ``tty``, else plain lines.

    Connect :meth:`phase`, :meth:`step` and :meth:`finished` to the batch runner
    (``BatchOptions.on_phase``, ``on_progress``, ``progress``); :meth:`close` at the end.
    """

    def __init__(self, stream: IO[str] | None = None, *, tty: bool | None = None,
                 interval: float = 10.0) -> None:
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.interval = interval
        self.bar = None
        self.kind, self.total = "", 0
        self.fractions: dict[str, float] = {}
        self.done: set[str] = set()
        self._last_line = 0.0
        self._lock = threading.Lock()

    def phase(self, kind: str, names: list[str]) -> None:
        """A phase of ``len(names)`` tasks of ``kind`` begins."""
        with self._lock:
            self._close_bar()
            self.kind, self.total = kind, len(names)
            self.fractions, self.done = dict.fromkeys(names, 0.0), set()
            if self.tty and names:
                from tqdm import tqdm

                self.bar = tqdm(total=self.total, desc=PHASES.get(kind, kind),
                                file=self.stream, unit="file", dynamic_ncols=True,
                                bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/"
                                "{total_fmt} [{elapsed}<{remaining}{postfix}]")

    def step(self, event) -> None:
        """A task reported progress (a ``TaskProgress``)."""
        with self._lock:
            if event.name in self.done or event.name not in self.fractions:
                return  # late news of a finished task, or of another phase
            self.fractions[event.name] = max(self.fractions[event.name], event.fraction)
            where = f"{event.name} {event.step}" + (
                f" {event.done}/{event.total} integrations" if event.total else "")
            if self.bar is not None:
                self.bar.set_postfix_str(where, refresh=False)
                self._move()
            elif self.tty is False and time.monotonic() - self._last_line >= self.interval:
                self._line(f"  {event.kind} {where}")

    def finished(self, result) -> None:
        """A task ended (a ``TaskResult``)."""
        with self._lock:
            self.done.add(result.name)
            self.fractions[result.name] = 1.0
            state = "FAILED" if result.error else "done"
            if self.bar is not None:
                self.bar.set_postfix_str(f"{result.name} {state}", refresh=False)
                self._move()
            else:
                self._line(f"  {result.kind} {result.name}: {state} ({result.seconds:.1f} s)"
                           f" [{len(self.done)}/{self.total}]")

    def close(self) -> None:
        """Close the progress bar (nothing when printing lines)."""
        with self._lock:
            self._close_bar()

    def _move(self) -> None:
        self.bar.update(sum(self.fractions.values()) - self.bar.n)

    def _line(self, text: str) -> None:
        print(text, file=self.stream, flush=True)
        self._last_line = time.monotonic()

    def _close_bar(self) -> None:
        if self.bar is not None:
            self._move()
            self.bar.close()
            self.bar = None
