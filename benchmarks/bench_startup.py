"""Start-up of the command line: ``ami3 --help``, ``config show``, ``config validate`` and a
no-op rerun (every product up to date), beside the interpreter's own floor.

Usage: ``PYTHONPATH=. python benchmarks/bench_startup.py [--repeats 5]``.

Each command runs ``--repeats`` times in a fresh process (``python -m ami3 ...``); printed:
the median wall and CPU (user + system of the process) seconds, the targets, and the load
average. The no-op rerun is of two science and two calibrator exposures of 20 integrations
(``benchmarks/_work``, made when missing) after a first run into a temporary folder. Rows
``python`` and ``numpy + astropy.io.fits`` are the floors: the interpreter alone, and the
imports any command reading FITS headers needs. On a loaded machine the CPU column is the
steadier one; the wall times are indicative.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

#: Targets, seconds of wall time.
TARGETS = {"ami3 --help": 0.3, "ami3 config show": 0.5, "ami3 config validate": 0.5,
           "ami3 run (no-op rerun)": 1.0}


def timed(cmd: list[str], env: dict) -> tuple[float, float]:
    """(wall, CPU) seconds of one run of ``cmd``."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode not in (0, 2):  # ``config validate`` of nothing exits 2
        raise RuntimeError(f"{cmd} failed ({proc.returncode}): {proc.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    from vs_amical import speed_cubes

    from ami3.cli.demo import write_run_config

    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    py = [sys.executable]
    ami3 = [*py, "-m", "ami3"]
    cubes = speed_cubes(20, 4)
    with tempfile.TemporaryDirectory(prefix="ami3-startup-") as tmp:
        config = write_run_config(Path(tmp) / "run.toml", cubes[:2], cubes[2:], Path(tmp) / "out")
        run = [*ami3, "run", str(config), "--no-progress", "-q"]
        subprocess.run(run, check=True, capture_output=True, env=env)  # the first run
        commands = {
            "python": [*py, "-c", "pass"],
            "numpy + astropy.io.fits": [*py, "-c", "import numpy, astropy.io.fits"],
            "ami3 --help": [*ami3, "--help"],
            "ami3 config show": [*ami3, "config", "show"],
            "ami3 config validate": [*ami3, "config", "validate", str(config)],
            "ami3 run (no-op rerun)": run,
        }
        print(f"median of {args.repeats} fresh processes (load {os.getloadavg()[0]:.2f} on "
              f"{os.cpu_count()} CPUs)")
        print(f"{'command':26s}{'wall s':>9s}{'CPU s':>9s}{'target s':>10s}")
        for name, cmd in commands.items():
            runs = [timed(cmd, env) for _ in range(args.repeats)]
            wall = statistics.median(r[0] for r in runs)
            cpu = statistics.median(r[1] for r in runs)
            target = f"{TARGETS[name]:10.2f}" if name in TARGETS else " " * 10
            print(f"{name:26s}{wall:9.3f}{cpu:9.3f}{target}", flush=True)
    print(f"finished (load {os.getloadavg()[0]:.2f}); timings on a shared machine are indicative")


if __name__ == "__main__":
    main()
