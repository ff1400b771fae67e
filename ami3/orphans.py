"""Helper processes that die with the ami3 run that started them.

Linux does it in the kernel: ``prctl(PR_SET_PDEATHSIG, SIGKILL)`` kills a process when
its parent dies, however the parent dies. Local workers set it for themselves (and keep
a watchdog thread, the portable fallback); the fork server they are forked from gets it
by importing this module (standard library only, so at once) first of its preload: a
direct child of the run whose environment names the run (:data:`RUN_PID_VAR`) sets it
on import, so that it cannot linger after a SIGKILL of the run while it imports the
pipeline's modules.
"""

from __future__ import annotations

import os
import signal
import sys
import time

#: The environment variable naming the run's pid while its fork server starts.
RUN_PID_VAR = "AMI3_RUN_PID"
#: Seconds between a worker's checks that its parents are alive.
WATCH_EVERY = 0.5
PR_SET_PDEATHSIG = 1
KILLED = 128 + signal.SIGKILL


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this host (a zombie counts as alive)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def die_with_parent() -> bool:
    """Linux: the kernel SIGKILLs this process when its parent dies; True if set."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def watch_parents(parent: int, run: int) -> None:
    """Exit at once when this process is re-parented or the run's process ``run`` is gone
    (the portable fallback of :func:`die_with_parent`; run it in a daemon thread)."""
    while os.getppid() == parent and pid_alive(run):
        time.sleep(WATCH_EVERY)
    os._exit(KILLED)


def _on_import() -> None:
    run = os.environ.get(RUN_PID_VAR)
    if run and run == str(os.getppid()):
        die_with_parent()
        if not pid_alive(int(run)) or str(os.getppid()) != run:  # died meanwhile
            os._exit(KILLED)


_on_import()
