"""One run per output folder: an exclusive lock on ``<output_dir>/.ami3-run.lock``.

The lock is a kernel ``flock`` on that file, which also holds JSON (pid, host, start).
A second run finds it taken and stops with :class:`RunLockedError` naming the holder.
The kernel drops the lock when its process dies however it dies (SIGKILL included), so a
lock file left by a dead process is stale by construction: the next run takes it over,
logging which pid left it. The file is removed when a run ends, also when it is stopped
by a signal. Should a lock still be held while the pid it names is dead on this host (a
process the dead run forked kept the descriptor), it is broken: the file is replaced.

A run's start also sweeps the scratch a killed run left (:data:`SCRATCH_GLOBS`).
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import socket
import time
from pathlib import Path

from ami3.datamodels.streaming import SPILL_GLOB
from ami3.errors import Ami3Error, os_error
from ami3.orphans import pid_alive

log = logging.getLogger(__name__)

LOCK_NAME = ".ami3-run.lock"

#: Scratch names in an output folder: atomic-write temporaries (``.<name>.<random>.tmp``,
#: plots' ``.tmp.png``) and spill cubes (badpix's ``.ami3_badpix_*.raw``).
SCRATCH_GLOBS = (".*.tmp", ".*.tmp.png", SPILL_GLOB)

#: Seconds a lock naming a dead pid must stay so before it is broken (a live run writes
#: its own pid right after taking the lock).
BREAK_AFTER = 0.5


class RunLockedError(Ami3Error):
    """Another ami3 run holds the output folder's lock (exit status 3)."""

    exit_code = 3


def _read_info(fd: int) -> dict:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        text = os.read(fd, 4096).decode(errors="replace")
        info = json.loads(text) if text.strip() else {}
        return info if isinstance(info, dict) else {}
    except (OSError, ValueError):
        return {}


def pid_namespace() -> str:
    """This process's pid namespace ("" where there is no /proc): pids of a lock written
    from another container of the same host name mean nothing here."""
    try:
        return os.readlink("/proc/self/ns/pid")
    except OSError:
        return ""


def _dead_holder(info: dict) -> bool:
    """Whether ``info`` names a process of this host (and pid namespace) that is gone."""
    pid = info.get("pid")
    return (isinstance(pid, int) and info.get("host") == socket.gethostname()
            and info.get("pidns", "") == pid_namespace() and not pid_alive(pid))


class RunLock:
    """Context manager holding ``<folder>/.ami3-run.lock`` for the duration of a run."""

    def __init__(self, folder: str | os.PathLike) -> None:
        self.path = Path(folder) / LOCK_NAME
        self.fd: int | None = None
        self.previous: dict = {}

    def __enter__(self) -> "RunLock":
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def acquire(self) -> None:
        """Take the lock (taking over a dead run's); RunLockedError when a live run holds it.

        An OSError (folder missing or read-only) becomes a one-line ProcessingError.
        """
        try:
            self._acquire()
        except OSError as exc:
            raise os_error(exc, self.path, "create the run lock") from None

    def _acquire(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_CREAT | os.O_RDWR, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                info = _read_info(fd)
                if _dead_holder(info) and self._break(fd, info):
                    continue
                os.close(fd)
                raise RunLockedError(
                    f"{self.path}: another ami3 run (pid {info.get('pid', '?')} on "
                    f"{info.get('host', '?')}, since {info.get('since', '?')} UTC) is using "
                    "this output folder; wait for it to finish") from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)  # the file was removed by a finishing run meanwhile: try again
        self.previous = _read_info(fd)
        if self.previous.get("pid"):
            log.warning("%s: taking over a stale lock left by pid %s (started %s UTC), "
                        "which did not finish", self.path, self.previous.get("pid"),
                        self.previous.get("since"))
        info = {"pid": os.getpid(), "host": socket.gethostname(), "pidns": pid_namespace(),
                "since": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime())}
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, json.dumps(info).encode())
        os.fsync(fd)
        self.fd = fd

    def _break(self, fd: int, info: dict) -> bool:
        """Replace a lock file still held for a dead pid (``fd``: it, opened); closes ``fd``
        and returns True when broken, False (``fd`` open) when it changed meanwhile."""
        time.sleep(BREAK_AFTER)
        if _read_info(fd) != info:
            return False
        try:
            if os.fstat(fd).st_ino == os.stat(self.path).st_ino:
                self.path.unlink()
        except FileNotFoundError:
            pass
        os.close(fd)
        log.warning("%s: broke a stale lock of pid %s (started %s UTC), which is dead but "
                    "whose lock was still held", self.path, info.get("pid"), info.get("since", "?"))
        return True

    def release(self) -> None:
        """Remove the lock file and drop the lock (nothing when not held)."""
        if self.fd is None:
            return
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass
        os.close(self.fd)  # closing drops the flock
        self.fd = None


def remove_stale_temporaries(folder: str | os.PathLike, quiet: bool = False) -> list[Path]:
    """Delete the scratch (:data:`SCRATCH_GLOBS`) a killed or stopped run left in
    ``folder``; call it holding the folder's lock. ``quiet``: log at debug level only."""
    removed = []
    for pattern in SCRATCH_GLOBS:
        for tmp in Path(folder).glob(pattern):
            try:
                tmp.unlink()
                removed.append(tmp)
            except OSError:
                pass
    if removed:
        log.log(logging.DEBUG if quiet else logging.WARNING,
                "%s: removed %d scratch file(s) left by an interrupted run", folder,
                len(removed))
    return removed
