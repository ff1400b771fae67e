"""Speed and memory of the extraction (crop + extract), per method (prints a table).

Usage: ``PYTHONPATH=. python benchmarks/bench_extract.py [--nints 1000] [--repeat 3]
[--threads 2] [--device cpu]``. Simulates one F480M point-source exposure (1e7 photons,
0.03 px jitter), tiles it to ``nints`` integrations, centres and cuts 69 x 69 with the
crop science (``ami3.core.centring``) and times :func:`ami3.core.extraction.extract_raw`
(best of ``--repeat``), reporting ms per integration, the resident-memory growth above
the post-import footprint for ``nints`` and 4 x ``nints`` (flat = streaming works), and
the per-integration CP scatter. Timings on a shared machine are noisy: rerun on an idle
one.
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np
import torch
from _util import rss_mb  # noqa: E402 (benchmarks/ is on sys.path)

from ami3.core.centring import find_centres, plan_cuts
from ami3.core.extraction import extract_raw
from ami3.core.observables import ExtractOptions
from ami3.datamodels.cutouts import cut
from ami3.simulate import SimParams, simulate_exposure

PS = (65.3249, 65.7226)


def best_time(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def cube(nints: int) -> np.ndarray:
    sim = simulate_exposure(SimParams(nints=50, photons=1e7, jitter_px=0.03, seed=2,
                                      offset_px=(0.3, -0.2)))
    reps = -(-nints // 50)
    return np.tile(np.nan_to_num(sim.sci), (reps, 1, 1))[:nints].astype(np.float32)


def crop(sci: np.ndarray):
    c = find_centres(sci, filter_name="F480M")
    plan = plan_cuts(c.x, c.y, 69, sci.shape[1:])
    cents = np.column_stack([plan.dx, plan.dy])
    return cut(sci, plan), cents


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nints", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    logging.basicConfig(level=logging.ERROR)
    sci = cube(args.nints)
    cuts, cents = crop(sci)
    print(f"torch threads {torch.get_num_threads()}, device {args.device}, nints {args.nints}, "
          "F480M, 1e7 photons, 69x69")
    t_crop = best_time(lambda: crop(sci), args.repeat)
    print(f"crop (centre + cut): {1e3 * t_crop / args.nints:.4f} ms/int")
    print(f"{'method':<8} {'extract ms/int':>15} {'crop+extract':>13} {'CP rms/int deg':>15}")
    for method in ("dft", "fft", "gauss", "square"):
        opts = ExtractOptions(method=method)
        extract_raw(cuts[:8], PS, "F480M", centres=cents[:8], options=opts, device=args.device)
        t = best_time(lambda o=opts: extract_raw(cuts, PS, "F480M", centres=cents, options=o,
                                                 device=args.device), args.repeat)
        m = extract_raw(cuts, PS, "F480M", centres=cents, options=opts, device=args.device)
        print(f"{method:<8} {1e3 * t / args.nints:>15.4f} {1e3 * (t + t_crop) / args.nints:>13.4f} "
              f"{np.median(np.std(m.cp, axis=0)):>15.4f}")
    # memory above the post-import (and post-plan) footprint, nints and 4 nints
    big = np.concatenate([cuts] * 4)
    bigc = np.concatenate([cents] * 4)
    for n, imgs, cc in ((args.nints, cuts, cents), (4 * args.nints, big, bigc)):
        base = rss_mb()
        extract_raw(imgs, PS, "F480M", centres=cc, device=args.device)
        print(f"memory above footprint, {n} integrations (input cube {imgs.nbytes / 2**20:.0f} MB "
              f"held by the caller): {rss_mb() - base:+.1f} MB")


if __name__ == "__main__":
    main()
