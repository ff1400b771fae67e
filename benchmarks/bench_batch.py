"""Batch throughput: N simulated exposures, ``--jobs 1`` against ``--jobs 2``.

Target: 50 exposures x 60 integrations, ``--jobs 2`` >= 1.7x ``--jobs 1`` on
2 cores. Prints exposures per minute for each job count and the speed-up.

    python benchmarks/bench_batch.py                      # 50 x 60, jobs 1 and 2
    python benchmarks/bench_batch.py --repeat 3           # alternate 1, 2, 1, 2, ...
    python benchmarks/bench_batch.py --exposures 8 --nints 10   # quick look

The "ceiling" row is what this machine can give this workload with no engine at all: the
exposures split by filter into ``jobs`` shares, each share run by ``--jobs 1`` in its own
forked process, all at once (each share holds whole science groups, so nothing is done
twice). Its speed-up over ``--jobs 1`` is the machine's parallel capacity for this work
(memory bandwidth and CPU steal on a virtual machine keep it under ``jobs``); the
engine's efficiency is its own speed-up over that.

A few distinct exposures are simulated (a binary and a calibrator per filter) and copied
under distinct names, so the simulator's time is not part of the measurement; every copy
is processed as a separate exposure. Each run is timed in a fresh Python process, as a cron
``ami3 run`` is (no plans or products cached from an earlier run), wall-clock from the
imports of ami3 to the report (the ceiling's shares fork after one import, whose time is
added); the CPU seconds of that process and its workers, the load average before each run
and the share of the machine's CPU time the hypervisor stole during it are printed too.
On a shared machine rerun on a quiet one before drawing conclusions: the speed-up only
means something when nothing else is running.
"""

from __future__ import annotations

import argparse
import importlib
import os
import shutil
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))


def input_paths(folder: Path, n: int) -> list[Path]:
    """The ``n`` calints files :func:`make_inputs` makes (science and calibrators
    alternating, two filters alternating by pairs)."""
    return [folder / "inputs" / (f"jw0999{i:04d}_{('sci', 'cal')[i % 2]}_"
                                 f"{('F480M', 'F380M')[(i // 2) % 2]}_nis_calints.fits")
            for i in range(n)]


def make_inputs(folder: Path, n: int, nints: int) -> list[Path]:
    """``n`` calints files: half science, half calibrators, cycling over two filters."""
    from ami3.simulate import SimParams, simulate_exposure

    folder.mkdir(parents=True, exist_ok=True)
    templates = {}
    for filt in ("F480M", "F380M"):
        for kind in ("sci", "cal"):
            path = folder / f"template_{kind}_{filt}_n{nints}.fits"
            if not path.exists():
                params = dict(filter=filt, nints=nints, photons=2e6, visit_seed=7,
                              piston_rms_nm=10.0, n_wavelengths=5, seed=len(templates) + 1,
                              program="09991")
                if kind == "sci":
                    params.update(scene="binary", sep_mas=150.0, dmag=2.0, target_name="BENCH-SCI")
                else:
                    params.update(scene="point", is_psf=True, target_name="BENCH-CAL",
                                  observation="002")
                simulate_exposure(SimParams(**params)).write(path)
            templates[(kind, filt)] = path
    files = input_paths(folder, n)
    for target in files:
        kind, filt = target.name.split("_")[1:3]
        target.parent.mkdir(exist_ok=True)
        if not target.exists():
            shutil.copy(templates[(kind, filt)], target)
    return files


def machine_times() -> tuple[int, int] | None:
    """(all, stolen) CPU ticks of this machine so far (Linux /proc/stat; None elsewhere):
    "stolen" is time the hypervisor gave the virtual CPUs to someone else."""
    try:
        fields = [int(x) for x in Path("/proc/stat").read_text().split("\n")[0].split()[1:9]]
    except (OSError, ValueError, IndexError):
        return None
    return sum(fields), fields[7]


def stolen_share(before: tuple[int, int] | None) -> str:
    """"; N % stolen" since ``before`` (machine_times), or "" where unknown."""
    after = machine_times()
    if before is None or after is None or after[0] == before[0]:
        return ""
    return f"; {100.0 * (after[1] - before[1]) / (after[0] - before[0]):.0f} % of CPU stolen"


def cpu_seconds() -> float:
    """CPU seconds of this process and of its child processes' trees (Linux; else only
    this process): the local engine's fork server is a child, and reaps the workers."""
    total = time.process_time()
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    try:
        children = Path(f"/proc/self/task/{os.getpid()}/children").read_text().split()
    except OSError:
        return total
    for pid in children:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += sum(int(x) for x in fields[11:15]) / tick  # utime stime cutime cstime
    return total


def run_once(files: list[Path], out: Path, jobs: int, adapter: str
             ) -> tuple[float, float, int]:
    """(wall seconds, CPU seconds of this process and its workers, failures) of one run,
    from before ami3 is imported (when it is not yet) to the report, as ``ami3 run``."""
    if out.exists():
        shutil.rmtree(out)
    c0, t0 = cpu_seconds(), time.perf_counter()
    from ami3.batch import BatchOptions, run_batch
    from ami3.runconfig import RunConfig

    cfg = RunConfig(science=files, calibrators=[], pipeline={"output_dir": str(out)})
    result = run_batch(cfg, BatchOptions(jobs=jobs, force=True, adapter=adapter))
    seconds = time.perf_counter() - t0
    time.sleep(0.2)  # let the fork server reap the workers it started
    cpu = cpu_seconds() - c0
    if result.failed:
        for item in result.failed[:5]:
            print(f"  FAILED {item.line()}", file=sys.stderr)
    return seconds, cpu, len(result.failed)


def _share_worker(files: list[Path], out: Path, adapter: str, start, conn) -> None:
    start.wait()
    seconds, cpu, failed = run_once(files, out, 1, adapter)
    conn.send((seconds, cpu, failed))
    conn.close()


def run_ceiling(files: list[Path], out: Path, jobs: int, adapter: str
                ) -> tuple[float, float, int]:
    """(wall seconds, CPU seconds, failures) of ``jobs`` forked ``--jobs 1`` runs on shares
    by filter."""
    import multiprocessing

    by_filter: dict[str, list[Path]] = {}
    for f in files:
        by_filter.setdefault(f.name.split("_")[2], []).append(f)
    shares: list[list[Path]] = [[] for _ in range(jobs)]
    for group in sorted(by_filter.values(), key=len, reverse=True):
        min(shares, key=len).extend(group)  # whole filters: groups stay together
    context = multiprocessing.get_context("fork")  # a fresh process that ran no threads yet
    start = context.Event()
    procs, pipes = [], []
    for k, share in enumerate(s for s in shares if s):
        here, there = context.Pipe(duplex=False)
        proc = context.Process(target=_share_worker,
                               args=(share, out / f"share{k}", adapter, start, there))
        proc.start()
        procs.append(proc)
        pipes.append(here)
    time.sleep(0.5)  # every share is forked and waiting
    t0 = time.perf_counter()
    start.set()
    done = [p.recv() for p in pipes]
    seconds = time.perf_counter() - t0
    for proc in procs:
        proc.join()
    return seconds, sum(c for _, c, _ in done), sum(f for _, _, f in done)


def in_fresh_process(kind: str, jobs: int, work: Path, args) -> tuple[float, float, int]:
    """Run ``run_once`` (kind "jobs") or ``run_ceiling`` (kind "ceiling") in a new Python
    process; (wall seconds, CPU seconds or nan, failures)."""
    import json
    import subprocess

    cmd = [sys.executable, __file__, "--exposures", str(args.exposures), "--nints",
           str(args.nints), "--work", str(work), "--adapter", args.adapter,
           "--child", kind, str(jobs)]
    done = subprocess.run(cmd, check=True, capture_output=True, text=True)
    seconds, cpu, failed = json.loads(done.stdout.strip().splitlines()[-1])
    return seconds, cpu, failed


def _child(kind: str, jobs: int, files: list[Path], work: Path, adapter: str) -> int:
    import json

    if kind == "ceiling":  # imports once, then the shares fork: add the imports' time
        c0, t0 = cpu_seconds(), time.perf_counter()
        for module in getattr(importlib.import_module(adapter), "PRELOAD", ()):
            importlib.import_module(module)
        imports, import_cpu = time.perf_counter() - t0, cpu_seconds() - c0
        seconds, cpu, failed = run_ceiling(files, work / "out-ceiling", jobs, adapter)
        seconds, cpu = seconds + imports, cpu + jobs * import_cpu
    else:
        seconds, cpu, failed = run_once(files, work / f"out-j{jobs}", jobs, adapter)
    print(json.dumps([seconds, cpu, failed]))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--exposures", type=int, default=50, help="number of exposures")
    parser.add_argument("--nints", type=int, default=60, help="integrations per exposure")
    parser.add_argument("--jobs", type=int, nargs="+", default=[1, 2], help="job counts")
    parser.add_argument("--work", default=str(HERE / "_work" / "batch"), help="scratch folder")
    parser.add_argument("--adapter", default="ami3.batch.adapter",
                        help="pipeline adapter module (see ami3.batch.adapter)")
    parser.add_argument("--repeat", type=int, default=1,
                        help="rounds over the job counts (medians are printed)")
    parser.add_argument("--no-ceiling", action="store_true",
                        help="skip the no-engine ceiling row")
    parser.add_argument("--child", nargs=2, metavar=("KIND", "JOBS"), help=argparse.SUPPRESS)
    parser.add_argument("--strict", action="store_true",
                        help="exit 1 when the speed-up of the last job count is below 1.7x")
    args = parser.parse_args(argv)
    work = Path(args.work)
    if args.child:  # before anything imports ami3: the run is timed from its imports
        return _child(args.child[0], int(args.child[1]), input_paths(work, args.exposures),
                      work, args.adapter)
    make_inputs(work, args.exposures, args.nints)
    print(f"{args.exposures} exposures x {args.nints} integrations")
    first, last = args.jobs[0], args.jobs[-1]
    walls: dict[int, list[float]] = {j: [] for j in args.jobs}
    ceilings: list[float] = []
    for round_ in range(args.repeat):
        if args.repeat > 1:
            print(f" round {round_ + 1}")
        if not args.no_ceiling and last > 1:
            load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
            ticks = machine_times()
            seconds, cpu, failed = in_fresh_process("ceiling", last, work, args)
            ceilings.append(seconds)
            print(f"  ceiling {last}: {seconds:7.1f} s  {args.exposures / seconds * 60:7.1f} "
                  f"exposures/min  (CPU {cpu:.1f} s; {last} forked --jobs 1 runs on shares "
                  f"by filter; load average {load:.2f} before{stolen_share(ticks)})"
                  + (f"  ({failed} failed)" if failed else ""))
        for jobs in args.jobs:
            load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
            ticks = machine_times()
            seconds, cpu, failed = in_fresh_process("jobs", jobs, work, args)
            walls[jobs].append(seconds)
            print(f"  --jobs {jobs}: {seconds:7.1f} s  {args.exposures / seconds * 60:7.1f} "
                  f"exposures/min  (CPU {cpu:.1f} s; load average {load:.2f} before"
                  f"{stolen_share(ticks)})"
                  + (f"  ({failed} failed)" if failed else ""))
    median = {j: statistics.median(w) for j, w in walls.items()}
    rounds = [a / b for a, b in zip(walls[first], walls[last], strict=True)]
    speedup = statistics.median(rounds)
    print(f"  speed-up --jobs {last} / --jobs {first}: {speedup:.2f}x (target >= 1.7x)"
          + (f"; per round {', '.join(f'{r:.2f}' for r in rounds)}" if len(rounds) > 1 else ""))
    if ceilings:
        ceiling = median[first] / statistics.median(ceilings)
        print(f"  machine ceiling for this work: {ceiling:.2f}x; engine efficiency "
              f"{speedup / ceiling:.0%} of it")
    return 1 if args.strict and speedup < 1.7 else 0


if __name__ == "__main__":
    sys.exit(main())
