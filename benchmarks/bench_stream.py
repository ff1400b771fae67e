"""CPU time per integration of the streamed read + crop + extract path (what vs_amical times).

Usage: ``PYTHONPATH=. python benchmarks/bench_stream.py [--nints 1000] [--repeat 5]
[--path CALINTS]``. Runs ``open_calints`` -> ``CropStep`` -> ``ExtractStep`` on one F480M
point-source cube (the speed cube of vs_amical.py, made in ``benchmarks/_work`` when
missing) as ``benchmarks/_work/ami3_worker.py`` does, and prints per phase the CPU
milliseconds per integration of the first run in this process (one-off set-up included:
the extraction plan) and the best of ``--repeat`` further runs, with one plain read of
the SCI cube and of the cut for scale. CPU time (``time.process_time``) is the figure
to compare on a shared machine; wall time is printed too.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from bench_memory import cube as speed_cube  # noqa: E402


def run_once(path: Path) -> tuple[dict[str, tuple[float, float]], int]:
    """(CPU s, wall s) of each phase of one streamed run, and NINTS."""
    from ami3.core.cubes import chunks
    from ami3.datamodels.calints import open_calints
    from ami3.steps.crop import CropStep
    from ami3.steps.extract import ExtractStep

    out, clock = {}, (time.process_time, time.perf_counter)
    t = [c() for c in clock]

    def lap(name: str) -> None:
        now = [c() for c in clock]
        out[name] = (now[0] - t[0], now[1] - t[1])
        t[:] = now

    exp = open_calints(path)
    lap("open_calints")
    crop = CropStep.call(exp)
    lap("crop (centring)")
    ExtractStep().run(crop)
    lap("extract (cut read + extraction)")
    out["total"] = tuple(sum(v[k] for v in out.values()) for k in (0, 1))
    t[:] = [c() for c in clock]
    for sl in chunks(exp.nints, 256):
        exp.sci[sl]
    lap("  one read of SCI")
    for sl in chunks(exp.nints, 256):
        crop.sci[sl]
    lap("  one read of the cut")
    return out, exp.nints


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nints", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--path", type=Path, default=None, help="a calints file instead")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    logging.basicConfig(level=logging.ERROR)
    path = args.path or speed_cube(args.nints)  # bench_memory.py's (vs_amical's) cube
    first, n = run_once(path)
    runs = [run_once(path)[0] for _ in range(max(args.repeat, 1))]
    best = {k: tuple(min(r[k][i] for r in runs) for i in (0, 1)) for k in first}
    print(f"{path.name}: {n} integrations; ms per integration (CPU; wall in brackets)")
    print(f"{'phase':<34} {'first run':>18} {'best of ' + str(len(runs)):>18}")
    for k in first:
        f, b = first[k], best[k]
        print(f"{k:<34} {1e3 * f[0] / n:8.4f} ({1e3 * f[1] / n:6.4f}) "
              f"{1e3 * b[0] / n:8.4f} ({1e3 * b[1] / n:6.4f})")


if __name__ == "__main__":
    main()
