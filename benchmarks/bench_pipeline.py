"""The whole ``ami3 run`` chain on simulated files in one process: time and memory per step.

Usage: ``PYTHONPATH=. python benchmarks/bench_pipeline.py [--nints 1000] [--files 4]
[--no-save] [--profile N]``.

Runs ``Ami3Pipeline.run_inputs`` (badpix -> crop -> extract -> clip on every exposure, then
calibrate) with the shipped default configuration on ``--files`` simulated F480M point-source
cubes (the first half science, the rest calibrators; the same cubes as
``benchmarks/vs_amical.py``, made in ``benchmarks/_work`` when missing). Products are written
to a temporary folder as ``ami3 run`` writes them (``--no-save``: nothing written). Printed:

- import time of ``ami3.pipeline`` (wall and CPU);
- per step: wall and CPU seconds in all, and milliseconds per integration;
- the whole run (wall and CPU) and the whole process (imports included);
- memory: resident size after each exposure and the peak (``getrusage`` ru_maxrss), all
  above the post-import footprint.

CPU time (``time.process_time``: this process, all its threads) is the figure to compare on
a shared machine; wall time there depends on what else runs.
"""

from __future__ import annotations

import argparse
import cProfile
import logging
import pstats
import resource
import sys
import tempfile
import time
from pathlib import Path

T_START, C_START = time.perf_counter(), time.process_time()

import numpy as np  # noqa: E402
from _util import rss_mb  # noqa: E402 (benchmarks/ is on sys.path)

from ami3.pipeline import EXPOSURE_STEPS, build_pipeline  # noqa: E402

T_IMPORT, C_IMPORT = time.perf_counter() - T_START, time.process_time() - C_START

HERE = Path(__file__).resolve().parent
WORK = HERE / "_work"


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def cubes(nints: int, files: int) -> list[Path]:
    """The speed cubes of vs_amical.py (made here when missing)."""
    from ami3.simulate import SimParams, simulate_exposure

    WORK.mkdir(parents=True, exist_ok=True)
    paths = []
    for k in range(files):
        p = WORK / f"speed{k}_nints{nints}_calints.fits"
        if not p.exists():
            simulate_exposure(SimParams(nints=nints, photons=1e7, seed=10 + k, jitter_px=0.02,
                                        piston_rms_nm=20.0, visit_seed=1)).write(p)
        paths.append(p)
    return paths


class StepTimer:
    """Wraps a step's ``run`` to add up its wall and CPU seconds."""

    def __init__(self, step) -> None:
        self.step, self.inner = step, step.run
        self.wall = self.cpu = 0.0
        step.run = self

    def __call__(self, obj):
        t, c = time.perf_counter(), time.process_time()
        try:
            return self.inner(obj)
        finally:
            self.wall += time.perf_counter() - t
            self.cpu += time.process_time() - c


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nints", type=int, default=1000)
    ap.add_argument("--files", type=int, default=4)
    ap.add_argument("--no-save", action="store_true", help="write no products")
    ap.add_argument("--profile", type=int, default=0, metavar="N",
                    help="print the N most expensive functions (cProfile, cumulative)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    paths = cubes(args.nints, args.files)
    n_sci = max(1, len(paths) // 2)
    science, calibrators = paths[:n_sci], paths[n_sci:] or paths[:1]
    base = rss_mb()
    with tempfile.TemporaryDirectory(prefix="ami3_bench_") as out:
        pipe = build_pipeline({"output_dir": out})
        for alias in (*EXPOSURE_STEPS, "calibrate"):
            pipe.steps[alias].params["save_results"] = not args.no_save
        timers = {alias: StepTimer(pipe.steps[alias]) for alias in (*EXPOSURE_STEPS,
                                                                     "calibrate")}
        after = []
        process = pipe.process_exposure

        def tracked(path):
            product = process(path)
            after.append(rss_mb() - base)
            return product

        pipe.process_exposure = tracked
        prof = cProfile.Profile() if args.profile else None
        t, c = time.perf_counter(), time.process_time()
        if prof:
            prof.enable()
        result = pipe.run_inputs(science, calibrators, progress=False)
        if prof:
            prof.disable()
        wall, cpu = time.perf_counter() - t, time.process_time() - c
    if result.failed:
        sys.exit("failed: " + "; ".join(result.failed))
    nints = sum(o.product.nints if hasattr(o.product, "nints") else args.nints
                for o in result.exposures)
    print(f"ami3 pipeline: {len(science)} science + {len(calibrators)} calibrator files x "
          f"{args.nints} integrations (F480M, default configuration, products "
          f"{'not written' if args.no_save else 'written'}); {nints} integrations in all")
    print(f"import ami3.pipeline: {T_IMPORT:.2f} s wall, {C_IMPORT:.2f} s CPU; "
          f"RSS after imports {base:.0f} MB")
    print(f"{'step':<10} {'wall s':>8} {'CPU s':>8} {'wall ms/int':>12} {'CPU ms/int':>11}")
    for alias, tm in timers.items():
        print(f"{alias:<10} {tm.wall:>8.2f} {tm.cpu:>8.2f} {1e3 * tm.wall / nints:>12.3f} "
              f"{1e3 * tm.cpu / nints:>11.3f}")
    ce = [timers[a] for a in ("crop", "extract")]
    print(f"{'crop+extr':<10} {sum(x.wall for x in ce):>8.2f} {sum(x.cpu for x in ce):>8.2f} "
          f"{1e3 * sum(x.wall for x in ce) / nints:>12.3f} "
          f"{1e3 * sum(x.cpu for x in ce) / nints:>11.3f}")
    print(f"{'run':<10} {wall:>8.2f} {cpu:>8.2f} {1e3 * wall / nints:>12.3f} "
          f"{1e3 * cpu / nints:>11.3f}")
    print(f"whole process (imports included): {time.perf_counter() - T_START:.2f} s wall, "
          f"{time.process_time() - C_START:.2f} s CPU")
    print("RSS above imports after each exposure (MB): "
          + ", ".join(f"{m:.0f}" for m in after)
          + f"; peak {peak_rss_mb() - base:.0f} MB above imports")
    cp = [s.cp_rms_deg for s in result.science]
    print("calibrated CP rms (deg): " + ", ".join(f"{v:.4f}" for v in cp)
          + f" (median {np.median(cp):.4f})")
    if prof:
        pstats.Stats(prof).sort_stats("cumulative").print_stats(args.profile)


if __name__ == "__main__":
    main()
