"""Batch throughput: N simulated exposures, ``--jobs 1`` against ``--jobs 2``.

Target (issue 8): 50 exposures x 60 integrations, ``--jobs 2`` >= 1.7x ``--jobs 1`` on
2 cores. Prints exposures per minute for each job count and the speed-up.

    python benchmarks/bench_batch.py                      # 50 x 60, jobs 1 and 2
    python benchmarks/bench_batch.py --exposures 8 --nints 10   # quick look

A few distinct exposures are simulated (a binary and a calibrator per filter) and copied
under distinct names, so the simulator's time is not part of the measurement; every copy
is processed as a separate exposure. Timings are wall-clock, from the plan to the report,
with the pipeline's modules already imported (so the order of the job counts does not
matter); the CPU seconds of this process and its workers and the load average before each
run are printed too. On a shared machine rerun on a quiet one before drawing conclusions:
the speed-up only means something when nothing else is running.
"""

from __future__ import annotations

import argparse
import importlib
import os
import shutil
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))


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
    files = []
    for i in range(n):
        kind, filt = ("sci", "cal")[i % 2], ("F480M", "F380M")[(i // 2) % 2]
        target = folder / "inputs" / f"jw0999{i:04d}_{kind}_{filt}_nis_calints.fits"
        target.parent.mkdir(exist_ok=True)
        if not target.exists():
            shutil.copy(templates[(kind, filt)], target)
        files.append(target)
    return files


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
    """(wall seconds, CPU seconds of this process and its workers, failures) of one run."""
    from ami3.batch import BatchOptions, run_batch
    from ami3.batch.tasks import load_adapter
    from ami3.runconfig import RunConfig

    # imports done before timing, so that the first job count measured does not pay them
    for module in getattr(load_adapter(adapter), "PRELOAD", ()):
        importlib.import_module(module)
    if out.exists():
        shutil.rmtree(out)
    cfg = RunConfig(science=files, calibrators=[], pipeline={"output_dir": str(out)})
    c0, t0 = cpu_seconds(), time.perf_counter()
    result = run_batch(cfg, BatchOptions(jobs=jobs, force=True, adapter=adapter))
    seconds = time.perf_counter() - t0
    time.sleep(0.2)  # let the fork server reap the workers it started
    cpu = cpu_seconds() - c0
    if result.failed:
        for item in result.failed[:5]:
            print(f"  FAILED {item.line()}", file=sys.stderr)
    return seconds, cpu, len(result.failed)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--exposures", type=int, default=50, help="number of exposures")
    parser.add_argument("--nints", type=int, default=60, help="integrations per exposure")
    parser.add_argument("--jobs", type=int, nargs="+", default=[1, 2], help="job counts")
    parser.add_argument("--work", default=str(HERE / "_work" / "batch"), help="scratch folder")
    parser.add_argument("--adapter", default="ami3.batch.adapter",
                        help="pipeline adapter module (see ami3.batch.adapter)")
    parser.add_argument("--strict", action="store_true",
                        help="exit 1 when the speed-up of the last job count is below 1.7x")
    args = parser.parse_args(argv)
    work = Path(args.work)
    files = make_inputs(work, args.exposures, args.nints)
    print(f"{args.exposures} exposures x {args.nints} integrations")
    rates = {}
    for jobs in args.jobs:
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        seconds, cpu, failed = run_once(files, work / f"out-j{jobs}", jobs, args.adapter)
        rates[jobs] = args.exposures / seconds * 60.0
        print(f"  --jobs {jobs}: {seconds:7.1f} s  {rates[jobs]:7.1f} exposures/min  "
              f"(CPU {cpu:.1f} s; load average {load:.2f} before)"
              + (f"  ({failed} failed)" if failed else ""))
    first, last = args.jobs[0], args.jobs[-1]
    speedup = rates[last] / rates[first]
    print(f"  speed-up --jobs {last} / --jobs {first}: {speedup:.2f}x (target >= 1.7x)")
    return 1 if args.strict and speedup < 1.7 else 0


if __name__ == "__main__":
    sys.exit(main())
