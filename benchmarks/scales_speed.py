"""Fit time, one process, dft products against splodge-scale (scales3) products.

Usage (after ``real_alias.py --extract dft scales3`` and ``scales_null.py``, whose
calibrated products it reads from ``benchmarks/_work/real_alias/``):
``PYTHONPATH=. .venv/bin/python benchmarks/scales_speed.py [--repeat N]``. Each product is
loaded once and fitted ``N`` times by ``fit_companion`` with its default options; the
wall times are printed, dft and scales3 of the same data side by side.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

WORK = Path(__file__).resolve().parent / "_work" / "real_alias"
CASES = {"AB Dor 03102/015": "cal/03102-015/0", "AB Dor 03104/018": "cal/03104-018/0",
         "null 015-018 F480M": "null/015001_03102-018001_03102_00001"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    logging.disable(logging.WARNING)
    from ami3.modelling import FitOptions, fit_companion, load_fitdata

    for label, sub in CASES.items():
        for extract in ("dft", "scales3"):
            paths = sorted((WORK / extract / sub).glob("*caloi.fits"))
            if not paths:
                print(f"{label:20} {extract:8} missing (run real_alias.py / scales_null.py)")
                continue
            data = load_fitdata(paths[0])
            times = []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                fit_companion([data], FitOptions())
                times.append(time.perf_counter() - t0)
            print(f"{label:20} {extract:8} fit s " + " ".join(f"{t:.2f}" for t in times),
                  flush=True)


if __name__ == "__main__":
    main()
