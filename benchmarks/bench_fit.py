"""Benchmark of ``ami3.modelling``: grid search and detection-limit maps.

Cases (wall-clock and CPU seconds; the machine may be shared, so CPU is the steadier guide):

1. 200 x 200 grid, flux ratio fitted at every cell (linear + 2 exact Gauss-Newton steps),
   on one NIRISS snapshot: 21 V2 + 35 CP, F480M with bandwidth smearing.
   Target < 2 s on 2 cores.
2. The same grid size as fouriever's benchmark search (1248 cells; fouriever 6-12 s on
   this kind of machine): target >= 10x faster, i.e. <= 0.6 s.
3. Detection-limit maps (Absil + injection-recovery with bisection) on a 50 x 50 map
   (fouriever 54-142 s): target >= 10x faster, i.e. <= 5.4 s.
4. The real PIONIER AX Cir file (900 V2 + 600 CP), a 100 x 100 grid, for reference.

Run: ``.venv/bin/python benchmarks/bench_fit.py [--threads 2]``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from ami3.instrument.mask import HOLE_CENTRES_M, baseline_pairs, closure_triangles
from ami3.modelling import FitData, detection_limits, grid_chi2, make_grid, make_terms
from ami3.modelling.search import Grid

MAS = np.pi / 180 / 3.6e6
PIONIER = Path(__file__).resolve().parents[2] / "shared/data/oifits/real/pionier_axcir.oifits"


def niriss_fitdata(seed: int = 0) -> FitData:
    """One noisy F480M snapshot of a dmag-5 companion at 150 mas (direct FitData)."""
    rng = np.random.default_rng(seed)
    wave, band = 4.817e-6, 0.063 * 4.817e-6
    xy = HOLE_CENTRES_M
    pairs = np.array(baseline_pairs(7))
    tri = np.array(closure_triangles(7))
    bl = xy[pairs[:, 1]] - xy[pairs[:, 0]]
    l1, l2 = xy[tri[:, 1]] - xy[tri[:, 0]], xy[tri[:, 2]] - xy[tri[:, 1]]

    def vis(uv):
        p = (uv[:, 0] * -141.0 + uv[:, 1] * -51.3) * MAS
        return (1 + 0.01 * np.exp(-2j * np.pi * p / wave)) / 1.01

    v2 = np.abs(vis(bl)) ** 2 + 0.004 * rng.standard_normal(21)
    cp = np.angle(vis(l1) * vis(l2) * vis(-(l1 + l2))) + np.deg2rad(0.3) * rng.standard_normal(35)
    one = np.ones
    return FitData("bench", bl[:, 0], bl[:, 1], wave * one(21), band * one(21), v2,
                   0.004 * one(21), l1[:, 0], l1[:, 1], l2[:, 0], l2[:, 1], wave * one(35),
                   band * one(35), cp, np.deg2rad(0.3) * one(35), tri + 1, np.zeros(35, int))


def timed(fn, repeat: int = 3):
    best_wall, best_cpu, out = np.inf, np.inf, None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        best_wall = min(best_wall, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    return best_wall, best_cpu, out


def square_grid(n: int, half: float) -> Grid:
    ax = np.linspace(-half, half, n)
    return Grid(ax, ax.copy(), np.ones((n, n), dtype=bool))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2, help="torch/BLAS threads (info only)")
    ap.parse_args()
    terms = make_terms([niriss_fitdata()])
    rows = []
    for n, label, target in ((200, "grid 200x200, 21 V2 + 35 CP", 2.0),
                             (35, "grid 1248 cells (fouriever: 6-12 s)", 0.6)):
        g = square_grid(n, 1000.0)
        xx, yy = np.meshgrid(g.dra, g.ddec)
        sel = np.hypot(xx, yy).ravel() <= 1e9
        if n == 35:  # 1225 ~ 1248 cells
            sel = np.ones(xx.size, bool)
        x, y = xx.ravel()[sel], yy.ravel()[sel]
        wall, cpu, _ = timed(lambda x=x, y=y: grid_chi2(terms, x, y))
        rows.append((label, wall, cpu, target))
    g = square_grid(50, 1000.0)
    chi2 = terms[0].chi2_base()
    wall, cpu, _ = timed(lambda: detection_limits(terms, g, ndof=36, chi2_base=chi2), 1)
    rows.append(("limit maps 50x50, Absil + injection (fouriever: 54-142 s)", wall, cpu, 5.4))
    if PIONIER.is_file():
        from ami3.modelling import load_fitdata

        pt = make_terms([load_fitdata(PIONIER)])
        gp = make_grid(pt, box=(-50, 50, -50, 50), step=1.0)
        xx, yy = np.meshgrid(gp.dra, gp.ddec)
        wall, cpu, _ = timed(lambda: grid_chi2(pt, xx.ravel(), yy.ravel()), 1)
        rows.append(("PIONIER 101x101 grid, 900 V2 + 600 CP", wall, cpu, float("nan")))
    print(f"{'case':62s} {'wall s':>8s} {'cpu s':>8s} {'target s':>9s}")
    for label, wall, cpu, target in rows:
        flag = "" if not np.isfinite(target) else ("ok" if wall <= target else "SLOW")
        print(f"{label:62s} {wall:8.3f} {cpu:8.3f} {target:9.2f} {flag}")


if __name__ == "__main__":
    main()
