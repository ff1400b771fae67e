"""Benchmark of ``ami3 simulate``: 100 SUB80 F480M integrations, 11 wavelengths, oversample 4.

Target: under 10 s on 2 cores. Prints one row per case: the best of ``REPEAT``
wall-clock times of :func:`ami3.simulate.simulate_exposure` (file writing excluded) and
of the whole thing including writing the calints file.

Run: ``.venv/bin/python benchmarks/bench_simulate.py``. Timings on a shared machine are
noisy; multi-threaded BLAS under contention can be much slower than one thread
(try ``OPENBLAS_NUM_THREADS=1``).
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ami3.simulate import SimParams, simulate_exposure  # noqa: E402

REPEAT = 3
TARGET_S = 10.0
BASE = dict(filter="F480M", nints=100, n_wavelengths=11, oversample=4, photons=1e6)
CASES = [
    ("point, no jitter", dict(scene="point")),
    ("point, jitter 0.05 px", dict(scene="point", jitter_px=0.05)),
    ("binary, jitter, pistons 30 nm", dict(scene="binary", jitter_px=0.05, piston_rms_nm=30.0)),
    ("binary + far companion, tilts, defects",
     dict(scene="binary", jitter_px=0.05, piston_rms_nm=30.0, tilt_rms_nm=5.0,
          companions=((1500.0, 100.0, 5.0),), bad_pixels=10, hot_pixels=5, cosmic_rays=20,
          background_e=10.0, flat_error=0.005)),
    ("disk 50 mas, jitter", dict(scene="disk", size_mas=50.0, jitter_px=0.05)),
]


def _best(fn, *args) -> float:
    times = []
    for _ in range(REPEAT):
        t0 = time.perf_counter()
        fn(*args)
        times.append(time.perf_counter() - t0)
    return min(times)


def _simulate_and_write(params: SimParams, out: Path) -> None:
    simulate_exposure(params).write(out, overwrite=True)


def main() -> int:
    threads = os.environ.get("OPENBLAS_NUM_THREADS", "default")
    print(f"ami3 simulate benchmark: 100 x 80x80 F480M, 11 wavelengths, oversample 4 "
          f"(cpus {os.cpu_count()}, OPENBLAS_NUM_THREADS={threads}, best of {REPEAT})")
    rows = [("case", "simulate s", "with write s", f"< {TARGET_S:g} s")]
    worst = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench_calints.fits"
        for name, extra in CASES:
            params = SimParams(**BASE, **extra)
            t_sim = _best(simulate_exposure, params)
            t_all = _best(_simulate_and_write, params, out)
            worst = max(worst, t_all)
            rows.append((name, f"{t_sim:.2f}", f"{t_all:.2f}", "yes" if t_all < TARGET_S else "NO"))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)))
    if worst >= TARGET_S:
        print(f"slowest case {worst:.2f} s is over the {TARGET_S:g} s target")
    return 0


if __name__ == "__main__":
    sys.exit(main())
