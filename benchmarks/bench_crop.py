"""Speed and accuracy of the crop step's centring and cutting (prints a table).

Usage: ``PYTHONPATH=. python benchmarks/bench_crop.py [--nints 1000] [--repeat 5]``. Simulates one
F480M point-source exposure (1e7 photons, 0.03 px jitter) with ami3.simulate, tiles it to
``nints`` integrations and times ``find_centres`` + ``plan_cuts`` + ``cut`` (best of
``--repeat``), reporting ms per integration and the centring error against the truth.
Timings on a shared machine are noisy: rerun on an idle one.
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np
import torch

from ami3.core.centring import find_centres, plan_cuts
from ami3.datamodels.cutouts import cut
from ami3.simulate import SimParams, simulate_exposure


def best_time(fn, repeat: int, clock=time.perf_counter) -> float:
    times = []
    for _ in range(repeat):
        t0 = clock()
        fn()
        times.append(clock() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nints", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    logging.basicConfig(level=logging.ERROR)
    sim = simulate_exposure(SimParams(nints=50, photons=1e7, jitter_px=0.03, seed=2,
                                      offset_px=(0.3, -0.2)))
    reps = -(-args.nints // 50)  # tiles are measured independently
    sci = np.tile(np.nan_to_num(sim.sci), (reps, 1, 1))[: args.nints]
    tx = np.tile(sim.truth.star_xy[0] + sim.truth.jitter_px[:, 0], reps)[: args.nints]
    ty = np.tile(sim.truth.star_xy[1] + sim.truth.jitter_px[:, 1], reps)[: args.nints]
    print(f"torch threads {torch.get_num_threads()}, nints {args.nints}, F480M, 1e7 photons")
    print(f"{'method':<10} {'centre ms/int':>14} {'(cpu ms/int)':>13} {'cut ms/int':>11} "
          f"{'rms err px':>11} {'max err px':>11}")
    for method in ("fourier", "centroid"):
        find_centres(sci[:20], filter_name="F480M", method=method)  # warm up
        def run():
            return find_centres(sci, filter_name="F480M", method=method)

        t_c = best_time(run, args.repeat)
        t_cpu = best_time(run, args.repeat, time.process_time)
        c = find_centres(sci, filter_name="F480M", method=method)
        plan = plan_cuts(c.x, c.y, 69, sci.shape[1:])
        t_cut = best_time(lambda: cut(sci, plan), args.repeat)
        err = np.concatenate([c.x - tx, c.y - ty])
        print(f"{method:<10} {1e3 * t_c / args.nints:>14.4f} {1e3 * t_cpu / args.nints:>13.4f} "
              f"{1e3 * t_cut / args.nints:>11.4f} "
              f"{np.sqrt(np.mean(err ** 2)):>11.4f} {np.abs(err).max():>11.4f}")


if __name__ == "__main__":
    main()
