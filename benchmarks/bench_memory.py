"""Memory and time of the per-exposure chain against NINTS (is memory flat in NINTS?).

Usage: ``PYTHONPATH=. python benchmarks/bench_memory.py [--nints 250 1000 4000]
[--files 4] [--no-save] [--method dft]``.

For each NINTS a fresh subprocess imports ``ami3.pipeline``, notes its resident size (VmRSS;
scipy.stats included, which the clip step imports and batch workers preload), then runs
``Ami3Pipeline.process_exposure`` (badpix -> crop -> extract -> clip, shipped defaults but
every one of these steps saving its product: ``*_badpix.fits``, ``*_crop.fits``,
``*_rawoi.fits`` and ``*_oi.fits`` are written to a temporary folder) on ``--files`` F480M
point-source cubes of that many integrations (one simulated cube, made in
``benchmarks/_work`` when missing, processed ``--files`` times). Printed per NINTS: VmRSS
after the last file minus VmRSS after the imports, the peak (``ru_maxrss``) minus the same,
and CPU / wall milliseconds per integration (CPU time of the process: the figure to compare
on a shared machine).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
WORK = HERE / "_work"


def cube(nints: int) -> Path:
    """The speed cube of bench_pipeline.py / vs_amical.py with ``nints`` integrations."""
    from ami3.simulate import SimParams, simulate_exposure

    WORK.mkdir(parents=True, exist_ok=True)
    path = WORK / f"speed0_nints{nints}_calints.fits"
    if not path.exists():
        simulate_exposure(SimParams(nints=nints, photons=1e7, seed=10, jitter_px=0.02,
                                    piston_rms_nm=20.0, visit_seed=1)).write(path)
    return path


def worker(path: str, files: int, save: bool, method: str) -> None:
    """Run in the subprocess: imports, then the chain ``files`` times; print JSON."""
    import logging
    import resource

    import scipy.special  # noqa: F401 (imported by clip's first call; batch workers preload it)
    import torch
    from _util import rss_mb as rss

    from ami3.pipeline import EXPOSURE_STEPS, build_pipeline

    torch.set_num_threads(1)
    logging.basicConfig(level=logging.ERROR)
    base = rss()
    with tempfile.TemporaryDirectory(prefix="ami3_mem_") as out:
        pipe = build_pipeline({"output_dir": out})
        for alias in EXPOSURE_STEPS:
            pipe.steps[alias].params["save_results"] = save
        name, _, reach = method.partition(":")  # fringe:6 = fringe with fringe_reach 6
        pipe.steps["extract"].params["method"] = name
        if reach:
            pipe.steps["extract"].params["fringe_reach"] = float(reach)
        t, c = time.perf_counter(), time.process_time()
        after = []
        for _ in range(files):
            product = pipe.process_exposure(Path(path))  # noqa: F841 (kept while measured)
            after.append(rss() - base)
        wall, cpu = time.perf_counter() - t, time.process_time() - c
    from astropy.io import fits

    del product
    nints = int(fits.getheader(path, "SCI")["NAXIS3"]) * files
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0 - base
    print("BENCH_JSON " + json.dumps({"after": after, "peak": peak, "nints": nints,
                                      "cpu_ms": 1e3 * cpu / nints,
                                      "wall_ms": 1e3 * wall / nints}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nints", type=int, nargs="+", default=[250, 1000, 4000])
    ap.add_argument("--files", type=int, default=4, help="exposures per process")
    ap.add_argument("--no-save", action="store_true", help="write no products")
    ap.add_argument("--method", default="dft",
                    help="extraction method (dft, fringe, ...; fringe:R sets fringe_reach = R)")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args.worker, args.files, not args.no_save, args.method)
        return
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(HERE.parent), os.environ.get("PYTHONPATH", "")])}
    print(f"ami3 per-exposure chain (badpix -> crop -> extract ({args.method}) -> clip, "
          f"otherwise shipped defaults, "
          f"products {'not written' if args.no_save else 'written'}), {args.files} exposures "
          "per fresh process, F480M 80x80")
    print(f"{'NINTS':>6} {'RSS above imports MB':>21} {'peak above imports MB':>22} "
          f"{'CPU ms/int':>11} {'wall ms/int':>12}")
    for n in args.nints:
        cmd = [sys.executable, __file__, "--worker", str(cube(n)), "--files", str(args.files),
               "--method", args.method]
        if args.no_save:
            cmd.append("--no-save")
        run = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
        line = next((ln for ln in run.stdout.splitlines() if ln.startswith("BENCH_JSON ")),
                    None)
        if line is None:
            sys.exit(f"NINTS {n}: worker failed\n{run.stderr[-3000:]}")
        r = json.loads(line[len("BENCH_JSON "):])
        print(f"{n:>6} {r['after'][-1]:>21.1f} {r['peak']:>22.1f} {r['cpu_ms']:>11.3f} "
              f"{r['wall_ms']:>12.3f}")


if __name__ == "__main__":
    main()
