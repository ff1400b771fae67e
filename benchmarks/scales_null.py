"""Calibrator against calibrator with several splodge scales: is anything found in nothing?

Usage: ``PYTHONPATH=. .venv/bin/python benchmarks/scales_null.py [--data DIR] [--jobs N]
[--extract dft scales3]``.

Matched-pointing pairs of point-source calibrators of program 1093 (HD 37093 obs 015, HD
36805 obs 018 and 020), the first calibrated by the second through the default pipeline
with each extraction of ``benchmarks/real_alias.py`` (products shared with it, under
``benchmarks/_work/real_alias/``). Per pair and extraction: CP rms (deg) and chi2_red
with the product's covariance (pseudo-inverse, dof = its rank) per channel (scale 0.95,
1, 1.05), the same over all channels together with the joint covariance (OI_CORR), and
the default ``ami3 fit`` of the product (cp + v2): the best companion's significance and
flux ratio, chi2_red, and the fit's time. Both sides are point sources: a significant
"companion" here is a false detection.
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
#: (A, B): A calibrated by B; obs, exposure
PAIRS = (("015", "018", "03102"), ("015", "018", "03104"), ("018", "020/1", "03102"),
         ("020/1", "020/2", "03102"))


def _chi2(cp: np.ndarray, cov: np.ndarray) -> float:
    rank = np.linalg.matrix_rank(cov, tol=1e-10 * np.abs(cov).max())
    return float(cp @ np.linalg.pinv(cov, rcond=1e-10, hermitian=True) @ cp) / rank


def run_pair(args) -> dict:
    """CP statistics per channel and jointly, and the fit, of A calibrated by B."""
    a, b, extract = args
    sys.path.insert(0, str(HERE))
    from real_alias import WORK, _quiet, calibrate

    from ami3.datamodels.observables import MeanObservables, channel_list
    from ami3.datamodels.oifits import read_oifits
    from ami3.modelling import FitOptions, fit_companion, load_fitdata

    _quiet()
    folder = WORK / extract / "null" / f"{a.name[12:24]}-{b.name[12:30]}"
    path = calibrate(a, [b], extract, 0, folder)
    mean = MeanObservables.from_oifits(read_oifits(path))
    out = {"chan": [(float(np.sqrt(np.mean(c.cp ** 2))), _chi2(c.cp, c.cp_cov))
                    for c in channel_list(mean)]}
    if mean.channel_cp_cov is not None:
        cp = np.concatenate([c.cp for c in channel_list(mean)])
        out["joint"] = _chi2(cp, mean.channel_cp_cov)
    t0 = time.perf_counter()
    fit = fit_companion([load_fitdata(path)], FitOptions())
    out.update(dt=time.perf_counter() - t0, nsigma=float(fit.best.nsigma),
               flux=float(fit.best.flux_ratio[0]), sep=float(fit.best.sep_mas),
               chi2r=float(fit.chi2_red), ambiguous=bool(fit.ambiguous))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(HERE.parent.parent / "shared/data/jwst-1093"))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--extract", nargs="+", default=["dft", "scales3"])
    args = ap.parse_args()
    root = Path(args.data)

    def find(obs: str, expo: str) -> Path:
        o, _, n = obs.partition("/")
        return root / f"corr_jw01093{o}001_{expo}_0000{n or '1'}_nis_calints.fits"

    todo = [(find(a, e), find(b, e), ex, f"{a}-{b} {e}") for a, b, e in PAIRS
            for ex in args.extract]
    print(f"{'pair':18} {'extract':8} {'CP rms / chi2r per channel (deg)':>44} "
          f"{'joint':>6} {'sigma':>6} {'flux':>8} {'sep':>5} {'chi2r':>6} {'fit s':>6}")
    with ProcessPoolExecutor(max(args.jobs, 1)) as pool:
        for (_, _, ex, lab), r in zip(todo, pool.map(run_pair, [t[:3] for t in todo]),
                                      strict=True):
            chans = "  ".join(f"{rms:5.3f}/{c2:5.2f}" for rms, c2 in r["chan"])
            joint = f"{r['joint']:6.2f}" if "joint" in r else "     -"
            print(f"{lab:18} {ex:8} {chans:>44} {joint} {r['nsigma']:6.1f} {r['flux']:8.5f} "
                  f"{r['sep']:5.0f} {r['chi2r']:6.2f} {r['dt']:6.1f}", flush=True)


if __name__ == "__main__":
    main()
