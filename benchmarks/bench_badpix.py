"""Benchmark of the badpix core: per-integration time on 69x69 windows.

Three cases, each timed for the whole ``correct_bad_pixels`` call (solve + detection
pass) and divided by the number of integrations:

1. clean data: the detection pass only (target <= 0.1 ms/int);
2. 20 bad pixels shared by all integrations: one factorisation, batched solves
   (target <= 0.3 ms/int);
3. 20 different bad pixels in every integration: batched solves (target <= 1 ms/int).

Run: ``.venv/bin/python benchmarks/bench_badpix.py [--nints 1000] [--threads 2]``.
"ms/int" is the best wall-clock time of ``--repeat`` runs (the target), "median" the
median wall time, "cpu ms/int" the least CPU time (``time.process_time``, all threads), a
steadier guide when the machine is shared.
The images are band-limited random fields plus white noise (what matters for speed is the
window size and the bad-pixel counts, not the scene).
"""

from __future__ import annotations

import argparse
import time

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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nints", type=int, default=1000)
    ap.add_argument("--size", type=int, default=69)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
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
