"""Fits of wide companions with and without the products' response table.

The product's own response table (AMI3_RESPONSE) against the first-principles window
model that products without it use. For each separation, a bright dmag-4 binary and its
point-source calibrator (same visit, F480M, 10 nm pistons, 1e9 photons x 20
integrations) go through the pipeline (badpix -> crop -> extract -> clip -> calibrate);
``ami3.modelling.fit_companion`` then fits the calibrated product twice, with its table
and with the table dropped. Also printed: the closure phases each model predicts at the
true position against the same pair without noise (% of the largest |CP|; calibrated
and with pistons, so not the noiseless-extraction figures of tests/test_response.py).
The PA and seed follow from the separation. Prints a table; ~30 s of CPU.

    python benchmarks/wide_binaries.py [--seps 500 700 1000 1300] [--method dft]
"""

from __future__ import annotations

import argparse
import logging
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from ami3.instrument.orientation import sep_pa_to_radec
from ami3.modelling import FitOptions, fit_companion, load_fitdata
from ami3.modelling.models import SceneModel
from ami3.pipeline import build_pipeline
from ami3.simulate import SimParams, simulate_exposure

DMAG = 4.0


def reduce_pair(out: Path, sep: float, pa: float, method: str, seed: int, *, photons: float,
                nints: int, noiseless: bool = False) -> Path:
    """A binary and its calibrator through the pipeline; the calibrated product's path."""
    common = dict(filter="F480M", nints=nints, photons=photons, visit_seed=seed,
                  piston_rms_nm=10.0, roll_deg=11.0, offset_px=(0.2, -0.1),
                  noiseless=noiseless)
    cal, sci = out / "cal_calints.fits", out / "sci_calints.fits"
    simulate_exposure(SimParams(scene="point", seed=seed + 1, is_psf=True, target_name="C",
                                **common)).write(cal)
    simulate_exposure(SimParams(scene="binary", sep_mas=sep, pa_deg=pa, dmag=DMAG,
                                seed=seed + 2, target_name="S", **common)).write(sci)
    steps = {a: {"save_results": False} for a in ("badpix", "crop")}
    steps["extract"] = {"save_results": False, "method": method}
    res = build_pipeline({"output_dir": str(out / "prod"), "steps": steps}).run_inputs(
        [sci], [cal], progress=False)
    if res.failed:
        raise RuntimeError(res.failed)
    return out / "prod" / "sci_caloi.fits"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seps", type=float, nargs="+", default=[500.0, 700.0, 1000.0, 1300.0],
                    help="separations, mas")
    ap.add_argument("--method", default="dft", help="extraction method (steps.extract)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    print(f"method {args.method}, F480M, dmag {DMAG}; biases = fit - truth")
    print(f"{'sep mas':>8} {'model':>17} {'CP miss %':>10} {'dsep mas':>9} {'+-':>5} "
          f"{'dPA deg':>8} {'ddmag':>8} {'+-':>6} {'nsigma':>7}")
    for sep in args.seps:
        pa, seed = (0.07 * sep + 215.0) % 360.0, 700 + int(sep) // 10
        dra, ddec = sep_pa_to_radec(sep, pa)
        with tempfile.TemporaryDirectory() as tmp:
            truth = load_fitdata(reduce_pair(Path(tmp) / "a", sep, pa, args.method, seed,
                                             photons=1e7, nints=2, noiseless=True))
            data = load_fitdata(reduce_pair(Path(tmp) / "b", sep, pa, args.method, seed,
                                            photons=1e9, nints=20))
        opts = FitOptions(box=(dra - 150, dra + 150, ddec - 150, ddec + 150),
                          residual_search=False)
        for label, keep in (("AMI3_RESPONSE", True), ("first principles", False)):
            t, d = (x if keep else replace(x, response=None) for x in (truth, data))
            cp = np.rad2deg(SceneModel(t).binary(dra, ddec, 10 ** (-0.4 * DMAG))[1])
            miss = 100 * np.abs(np.rad2deg(t.cp) - cp).max() / np.abs(cp).max()
            b = fit_companion([d], opts).best
            print(f"{sep:>8.0f} {label:>17} {miss:>10.2f} {b.sep_mas - sep:>+9.2f} "
                  f"{b.sep_err_formal:>5.2f} {(b.pa_deg - pa + 180) % 360 - 180:>+8.3f} "
                  f"{b.dmag[0] - DMAG:>+8.4f} {b.dmag_err_formal[0]:>6.4f} {b.nsigma:>7.0f}",
                  flush=True)


if __name__ == "__main__":
    main()
