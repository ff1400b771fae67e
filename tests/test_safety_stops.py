"""Clean stops of ``ami3 run``: a signal or a kill leaves no workers, lock or scratch.

A real ``ami3 run --jobs 2`` runs as a subprocess on small fake exposures whose extract
step holds scratch (tests/stop_fakes.py) and takes a while. Its processes are found in
/proc (children of the run, and theirs), so the checks need Linux.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import batch_fakes as bf
import numpy as np
import pytest

from ami3.batch.lock import LOCK_NAME, RunLock, RunLockedError, remove_stale_temporaries
from ami3.datamodels.streaming import SpillCube

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent
NSCI = 3  # science targets, each with one calibrator: 2 * NSCI exposures
DELAY = 1.5  # seconds each exposure's extract step works (holding its scratch)

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(),
                                reason="finds the run's processes in /proc (Linux)")

LAUNCH = ("import sys; sys.path.insert(0, {tests!r}); import ami3.batch.tasks as t; "
          "t.DEFAULT_ADAPTER = 'stop_fakes'; from ami3.cli import main; "
          "sys.exit(main(sys.argv[1:]))")


# -- processes --------------------------------------------------------------------------
def _processes() -> dict[int, tuple[int, str, int]]:
    """{pid: (parent pid, state, start time)} of every process, from /proc/<pid>/stat."""
    table = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()  # after "pid (comm) "
        table[int(entry)] = (int(fields[1]), fields[0], int(fields[19]))
    return table


def _descendants(root: int) -> set[tuple[int, int]]:
    """(pid, start time) of every live process below ``root``."""
    table = _processes()
    found, frontier = set(), {root}
    while frontier:
        frontier = {pid for pid, (ppid, state, _) in table.items()
                    if ppid in frontier and state not in "ZX"}
        found |= {(pid, table[pid][2]) for pid in frontier}
    return found


def _alive(recorded: set[tuple[int, int]]) -> set[tuple[int, int]]:
    table = _processes()
    return {(pid, start) for pid, start in recorded
            if pid in table and table[pid][2] == start and table[pid][1] not in "ZX"}


def _wait_until(condition, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


# -- runs --------------------------------------------------------------------------------
def _archive(folder: Path) -> dict[str, np.ndarray]:
    """NSCI science exposures, each with its own calibrator (the nearest in time)."""
    truth = {}
    for t in range(NSCI):
        name = f"jw0{t}sci_calints.fits"
        truth[name] = bf.write_calints(folder / name, seed=10 + t, target=f"SCI{t}",
                                       mjd=60000.0 + t, nints=2)
        name = f"jw0{t}cal_calints.fits"
        truth[name] = bf.write_calints(folder / name, seed=20 + t, target=f"CAL{t}",
                                       is_psf=True, mjd=60000.01 + t,
                                       observation=f"00{t + 2}", nints=2)
    return truth


def _setup(tmp_path: Path, extra: str = "") -> tuple[dict[str, np.ndarray], Path, Path]:
    truth = _archive(tmp_path / "in")
    cfg = tmp_path / "run.toml"
    cfg.write_text(f'[inputs]\nscience = ["in"]\n[pipeline]\noutput_dir = "out"\n'
                   f"[steps.extract]\ndelay = {DELAY}\n{extra}")
    return truth, cfg, tmp_path / "out"


class Run:
    """``ami3 run CONFIG --jobs 2`` as a subprocess (its own session), output in files."""

    def __init__(self, cfg: Path, tag: str) -> None:
        folder = cfg.parent
        self.stdout, self.stderr = folder / f"{tag}.out", folder / f"{tag}.err"
        env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{TESTS}"}
        with open(self.stdout, "wb") as out, open(self.stderr, "wb") as err:
            self.proc = subprocess.Popen(
                [sys.executable, "-c", LAUNCH.format(tests=str(TESTS)), "run", str(cfg),
                 "--jobs", "2"], cwd=folder, env=env, stdout=out, stderr=err,
                start_new_session=True)

    def wait(self, timeout: float = 60) -> int:
        return self.proc.wait(timeout)

    @property
    def err(self) -> str:
        return self.stderr.read_text()

    def under_way(self, out: Path) -> set[tuple[int, int]]:
        """Wait until this process and its worker both are inside a task (each holds a
        spill cube); returns the processes below the run then."""
        def busy():
            assert self.proc.poll() is None, f"the run ended early:\n{self.err}"
            spills = list(out.glob(".ami3_badpix_*.raw")) if out.is_dir() else []
            procs = _descendants(self.proc.pid)
            return procs if len(spills) >= 2 and len(procs) >= 2 else None
        return _wait_until(busy, 60, "both processes of the run to be inside a task")


@pytest.fixture
def runs():
    """Runs started by a test; any process of theirs still alive at the end is killed."""
    started: list[tuple[Run, set]] = []
    yield started
    for run, recorded in started:
        if run.proc.poll() is None:
            run.proc.kill()
            run.proc.wait()
        for pid, _ in _alive(recorded):
            os.kill(pid, signal.SIGKILL)


def _hidden(out: Path) -> list[str]:
    """Files the user did not ask for: the lock, temporaries, spill cubes (all hidden)."""
    return sorted(p.name for p in out.iterdir() if p.name.startswith("."))


def _check_products(out: Path) -> None:
    from astropy.io import fits

    for path in out.glob("*.fits"):
        with fits.open(path, checksum=True) as hdul:
            hdul.verify("exception")


# -- the tests ---------------------------------------------------------------------------
def _stop(tmp_path: Path, runs, signum: int, group: bool = False, extra: str = "") -> int:
    """Start a run, signal it once both its processes are inside a task, check that it
    stopped cleanly; returns how many exposures it said were done."""
    truth, cfg, out = _setup(tmp_path, extra)
    run = Run(cfg, "first")
    runs.append((run, set()))
    procs = run.under_way(out)
    runs[-1] = (run, procs)
    assert (out / LOCK_NAME).exists()
    (os.killpg if group else os.kill)(run.proc.pid, signum)
    assert run.wait(30) == 128 + signum, run.err
    err = run.err
    said = [line for line in err.splitlines() if "interrupted" in line]
    assert len(said) == 1, err
    match = re.fullmatch(r"ami3 run: interrupted after (\d+) of (\d+) exposures; rerun to "
                         r"resume", said[0])
    assert match, said
    assert int(match[2]) == len(truth) and int(match[1]) < len(truth)
    assert "Traceback" not in err
    _wait_until(lambda: not _alive(procs), 5, f"the run's processes {procs} to end")
    assert _hidden(out) == []  # no lock, no temporaries, no spill cubes
    _check_products(out)
    return int(match[1])


@pytest.mark.parametrize(("signum", "group"), [
    (signal.SIGTERM, False),  # kill PID: exit status 143
    pytest.param(signal.SIGINT, True, marks=pytest.mark.slow),  # Ctrl-C at a terminal,
    # to every process of the group: 130
])
def test_signal_stops_workers_removes_scratch_and_lock(tmp_path, runs, signum, group):
    done = _stop(tmp_path, runs, signum, group)
    # the workers were stopped, not waited for: as many products as the message says
    assert len(list((tmp_path / "out").glob("*_oi.fits"))) == done


@pytest.mark.slow
def test_sigterm_stops_a_dask_local_cluster(tmp_path, runs):
    """Dask cannot stop a running task: the cancelled ones may still finish (and write a
    complete product) while the cluster closes, before the lock is released."""
    pytest.importorskip("distributed")
    _stop(tmp_path, runs, signal.SIGTERM, extra='[execution]\nbackend = "dask"\n')


@pytest.mark.slow
def test_sigkill_leaves_no_orphans_and_the_rerun_sweeps(tmp_path, runs):
    truth, cfg, out = _setup(tmp_path)
    run = Run(cfg, "first")
    runs.append((run, set()))
    procs = run.under_way(out)
    runs[-1] = (run, procs)
    os.kill(run.proc.pid, signal.SIGKILL)  # the run's process only: its workers are orphaned
    run.wait(10)
    # the workers die with it (no minutes of orphans writing products unlocked)
    _wait_until(lambda: not _alive(procs), 3, f"the orphaned workers {procs} to die")
    left = _hidden(out)
    assert LOCK_NAME in left and any(n.startswith(".ami3_badpix_") for n in left), left
    _check_products(out)
    done = {p.name for p in out.glob("*_oi.fits")}

    rerun = Run(cfg, "rerun")
    runs.append((rerun, set()))
    assert rerun.wait(60) == 0, rerun.err
    assert _hidden(out) == []  # the stale lock taken over, the scratch swept
    report = json.loads((out / "run-report.json").read_text())
    assert report["counts"] == {"processed": len(truth) + NSCI - len(done),
                                "skipped": len(done), "failed": 0}
    for t in range(NSCI):
        np.testing.assert_allclose(
            bf.read_fake(out / f"jw0{t}sci_caloi.fits").cp,
            truth[f"jw0{t}sci_calints.fits"] - truth[f"jw0{t}cal_calints.fits"], atol=1e-4)


def test_start_sweeps_spill_cubes_and_temporaries(tmp_path):
    product = tmp_path / "a_oi.fits"
    product.write_bytes(b"product")
    spill = SpillCube((1, 2, 2), np.float32, tmp_path, prefix=".ami3_badpix_sci_")
    spill._fh.close()  # left as by a killed process
    for name in (".a_oi.fits.x1y2.tmp", ".a_badpix.png.abc.tmp.png", ".keep", "b.tmp"):
        (tmp_path / name).write_bytes(b"")
    with RunLock(tmp_path):
        removed = remove_stale_temporaries(tmp_path)
    assert sorted(p.name for p in removed) == sorted(
        [spill.path.name, ".a_oi.fits.x1y2.tmp", ".a_badpix.png.abc.tmp.png"])
    assert sorted(p.name for p in tmp_path.iterdir()) == [".keep", "a_oi.fits", "b.tmp"]
    with pytest.raises(ValueError, match="must start with .ami3_"):
        SpillCube((1, 2, 2), np.float32, tmp_path, prefix="spill_")


HOLD = ("import fcntl, json, os, socket, sys, time; fd = os.open(sys.argv[1], os.O_CREAT | "
        "os.O_RDWR); fcntl.flock(fd, fcntl.LOCK_EX); os.write(fd, json.dumps({'pid': "
        "int(sys.argv[2]) or os.getpid(), 'host': socket.gethostname(), 'pidns': os.readlink("
        "'/proc/self/ns/pid')}).encode()); print('held', flush=True); time.sleep(60)")


def _holder(path: Path, pid: int) -> subprocess.Popen:
    """Another process holding the flock on ``path``, whose JSON names ``pid`` (0: itself)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(path), str(pid)],
                              stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    return holder


def test_a_lock_still_held_for_a_dead_pid_is_broken(tmp_path):
    """A process the dead run left (here: any other process) still holds the flock; the
    pid the lock names is dead, so the lock is stale and the next run breaks it. A lock
    held for a live pid stays."""
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True).stdout.strip()
    holders = [_holder(tmp_path / "a" / LOCK_NAME, int(dead))]
    try:
        with RunLock(tmp_path / "a"):
            info = json.loads((tmp_path / "a" / LOCK_NAME).read_text())
            assert info["pid"] == os.getpid() and info["host"] == socket.gethostname()
        assert not (tmp_path / "a" / LOCK_NAME).exists()
        holders.append(_holder(tmp_path / "b" / LOCK_NAME, 0))
        with pytest.raises(RunLockedError, match=f"pid {holders[-1].pid} "):
            RunLock(tmp_path / "b").acquire()
    finally:
        for holder in holders:
            holder.kill()
            holder.communicate()


def test_a_worker_whose_run_died_exits():
    """The portable fallback: a worker's watchdog ends it once the run's process is gone."""
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True).stdout.strip()
    code = ("import os; from ami3.orphans import watch_parents; "
            f"watch_parents(os.getppid(), {dead}); print('not reached')")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, timeout=30)
    assert done.returncode == 128 + signal.SIGKILL and "not reached" not in done.stdout
