"""Benchmark of the badpix core: per-integration time on 69x69 windows.

Three cases, each timed for the whole ``correct_bad_pixels`` call (solve + detection
pass) and divided by the number of integrations:

1. clean data: the detection pass only (target <= 0.1 ms/int);
2. 20 bad pixels shared by all integrations: one factorisation, batched solves
   (target <= 0.3 ms/int);
3. 20 different bad pixels in every integration: batched solves (target <= 1 ms/int).

Run: ``.venv/bin/python benchmarks/bench_badpix.py [--nints 1000] [--threads 2]``.

``--step [--files 4] [--baseline CHECKOUT]`` times the whole ``badpix`` step instead, as
``ami3 run`` runs it by default (file-backed input, product not saved, no ERR kept, one
thread, glibc's heap trimmed between files), on the simulated 1000-integration cubes of
``benchmarks/speed_vs_amical.py`` (``benchmarks/_work``; made when missing): one fresh
process per measurement with everything imported and one file processed first (so the
import of torch, charged to this step in ``ami3 run``'s per-step table, is not counted),
then ``--files`` files; this checkout and ``--baseline`` alternate, ``--repeat`` times.
"ms/int" is the best wall-clock time of ``--repeat`` runs (the target), "median" the
median wall time, "cpu ms/int" the least CPU time (``time.process_time``, all threads), a
steadier guide when the machine is shared.
The images are band-limited random fields plus white noise (what matters for speed is the
window size and the bad-pixel counts, not the scene).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from ami3.core.badpix import BadPixOptions, correct_bad_pixels, null_region
from ami3.instrument import PIXEL_SCALE_MAS

TARGETS_MS = {"detection, clean data": 0.1, "20 bad px shared": 0.3,
              "20 bad px per integration": 1.0}


def _data(nints: int, size: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    region = null_region((size, size), PIXEL_SCALE_MAS, "F480M")
    signal = np.fft.ifft2(np.fft.fft2(rng.normal(size=(nints, size, size)) * 100)
                          * ~region.mask).real + 200
    noisy = (signal + rng.normal(size=signal.shape)).astype(np.float32)
    shared = np.zeros(noisy.shape, bool)
    pick = rng.choice(size * size, 20, replace=False)
    shared.reshape(nints, -1)[:, pick] = True
    own = np.zeros(noisy.shape, bool)
    for i in range(nints):
        own[i].flat[rng.choice(size * size, 20, replace=False)] = True
    return region, noisy, shared, own


def _time(fn, repeat: int) -> tuple[float, float, float]:
    """Best wall time, median wall time and best CPU time (all threads), seconds."""
    fn()  # warm-up (caches, thread pool)
    walls, cpus = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return min(walls), float(np.median(walls)), min(cpus)


def step_worker(paths: list[str]) -> None:
    """Time the badpix step on ``paths[1:]`` after a warm-up on ``paths[0]``; print JSON."""
    import scipy.ndimage  # noqa: F401 - imported before the clock starts, as torch

    from ami3.datamodels.calints import open_calints
    from ami3.pipeline import release_free_memory
    from ami3.steps.badpix import BadPixStep

    torch.set_num_threads(1)
    out = Path(os.environ.get("TMPDIR", "/tmp"))
    step = BadPixStep(output_dir=str(out))
    step.keep_err = False

    def one(path: str) -> int:
        exposure = open_calints(path)
        product = step.run(exposure)
        product.close()
        exposure.close()
        release_free_memory()
        return exposure.nints

    one(paths[0])
    c0, t0 = time.process_time(), time.perf_counter()
    nints = sum(one(p) for p in paths[1:])
    print("STEP_JSON " + json.dumps({"cpu_ms": 1e3 * (time.process_time() - c0) / nints,
                                     "wall_ms": 1e3 * (time.perf_counter() - t0) / nints}))


def step_compare(args: argparse.Namespace) -> None:
    """This checkout against ``--baseline``, alternating, one process per measurement."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from vs_amical import speed_cubes

    cubes = [str(p) for p in speed_cubes(1000, args.files)]
    roots = {"this checkout": Path(__file__).resolve().parents[1]}
    if args.baseline:
        roots["baseline"] = args.baseline.resolve()
    runs: dict[str, list[dict]] = {k: [] for k in roots}
    for rep in range(args.repeat):
        for name in (list(roots) if rep % 2 == 0 else list(roots)[::-1]):
            env = {**os.environ, "PYTHONPATH": f"{roots[name]}{os.pathsep}"
                   f"{os.environ.get('PYTHONPATH', '')}"}
            load = os.getloadavg()[0]
            proc = subprocess.run([sys.executable, __file__, "--step-worker", *cubes[:1],
                                   *cubes], capture_output=True, text=True, env=env,
                                  check=True)
            line = [x for x in proc.stdout.splitlines() if x.startswith("STEP_JSON ")][0]
            res = json.loads(line.split(" ", 1)[1])
            runs[name].append(res)
            print(f"  {name:14s} {res['wall_ms']:.3f} ms/int wall, {res['cpu_ms']:.3f} cpu "
                  f"(load {load:.2f})", flush=True)
    print(f"badpix step, {args.files} x 1000 integrations, median of {args.repeat} "
          f"(target 0.3 ms/int)")
    for name, rs in runs.items():
        print(f"{name:14s} wall {np.median([r['wall_ms'] for r in rs]):.3f} ms/int, "
              f"cpu {np.median([r['cpu_ms'] for r in rs]):.3f} ms/int")


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--step-worker":
        step_worker(sys.argv[2:])
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nints", type=int, default=1000)
    ap.add_argument("--size", type=int, default=69)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--step", action="store_true", help="time the whole step (see above)")
    ap.add_argument("--files", type=int, default=4, help="with --step: files per measurement")
    ap.add_argument("--baseline", type=Path, help="with --step: another checkout to compare")
    args = ap.parse_args()
    if args.step:
        step_compare(args)
        return
    torch.set_num_threads(args.threads)
    region, img, shared, own = _data(args.nints, args.size)
    sigma = np.ones(region.shape)
    opts = BadPixOptions()
    cases = {"detection, clean data": np.zeros(img.shape, bool),
             "20 bad px shared": shared, "20 bad px per integration": own}
    print(f"badpix on {args.nints} x {args.size}x{args.size} windows, {args.threads} "
          f"threads, device {args.device}")
    print(f"{'case':<28}{'ms/int':>10}{'median':>10}{'cpu ms/int':>12}{'target':>10}"
          f"{'new flags':>11}")
    for name, bad in cases.items():
        masked = np.where(bad, np.nan, img)
        out = {}

        def run(masked=masked, bad=bad, out=out):
            out["r"] = correct_bad_pixels(masked, bad, sigma, region, opts, device=args.device)

        wall, median, cpu = (t / args.nints * 1e3 for t in _time(run, args.repeat))
        print(f"{name:<28}{wall:>10.3f}{median:>10.3f}{cpu:>12.3f}{TARGETS_MS[name]:>10.2f}"
              f"{int(out['r'].n_new.sum()):>11d}")


if __name__ == "__main__":
    main()
