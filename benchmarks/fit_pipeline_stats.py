"""Binary fits through the pipeline: binary recovery, honest errors, single-star
false detections and detection limits against the photon-noise floor.

For every noise realisation a science exposure and its own point-source calibrator
(same visit: shared static wavefront, ``visit_seed``; own photon/read noise and piston
drift, ``seed``) are simulated (``ami3.simulate``), F480M, 1e7 photons x 100
integrations, 10 nm rms static pistons (simulator default drift, 1 nm), a roll angle
that changes from realisation to realisation, and run through the default pipeline
(badpix -> crop -> extract -> clip -> calibrate, ``build_pipeline(...).run_inputs``).
The calibrated product (``_caloi.fits``) is fitted by ``ami3.modelling`` (V2 + CP, the
field-of-view attenuation of the extraction window from the product header, i.e.
``FovWindow`` on):

- binaries (150 mas dmag 5, 300 mas dmag 3): ``fit_companion`` in a +-150 mas search box
  around the truth (a prior: one filter cannot tell the truth from its aliases ~869 mas
  away); coverage of the reported 1-sigma intervals (sep, PA, dmag: ``Companion.*_err``,
  formal errors times sqrt(max(1, chi2_red))) and the fraction within 2 sigma;
- single stars: the default full search (detections > 3 sigma are false), then the
  3-sigma limits of ``detection_limits`` (Absil and injection-recovery) on an annulus
  185-215 mas (5 mas cells, median over the annulus; no search there), for V2 + CP and
  for CP alone,
  against ``ami3.modelling.floor.photon_noise_limit`` (facts-page photon noise of the
  science and of the calibrator, mask geometry, the same Delta chi2 = 9 threshold; no
  fitting code); and the products' closure-phase errors against the facts formula.

Inputs (calints) and products are cached under ``benchmarks/_work/fit_pipeline_stats``
(``--fresh`` remakes them). Run:

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/fit_pipeline_stats.py \
        [--realisations 30] [--workers 2] [--cases b150,b300,single] [--drift-nm 0]
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing as mp
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
WORK = HERE / "_work" / "fit_pipeline_stats"
PHOTONS, NINTS, FILTER = 1e7, 100, "F480M"
WAVE, REL_BAND = 4.817e-6, 0.063  # F480M pivot and width (ami-facts)
#: (scene, sep mas, PA deg, dmag) of each case
CASES = {"b150": ("binary", 150.0, 45.0, 5.0), "b300": ("binary", 300.0, 250.0, 3.0),
         "single": ("point", 0.0, 0.0, 0.0)}
BOX_HALF = 150.0  # search box half width around the truth, mas
LIMIT_SEP, LIMIT_ANNULUS, LIMIT_STEP = 200.0, (185.0, 215.0), 5.0


@dataclass
class Outcome:
    """Fit of one realisation (NaN where it does not apply)."""

    case: str
    realisation: int
    sep: float = np.nan
    pa: float = np.nan
    dmag: float = np.nan
    sep_err: float = np.nan
    pa_err: float = np.nan
    dmag_err: float = np.nan
    nsigma: float = np.nan
    nsigma_global: float = np.nan  # corrected for the search's trials (look-elsewhere)
    chi2_red: float = np.nan
    cp_err_cal_deg: float = np.nan  # median T3PHIERR of the calibrated product
    cp_err_sci_deg: float = np.nan  # median T3PHIERR of the science exposure alone
    lim_absil: float = np.nan  # dmag, V2 + CP
    lim_inj: float = np.nan
    lim_absil_cp: float = np.nan  # dmag, CP only
    lim_inj_cp: float = np.nan
    seconds_cpu: float = 0.0


def _params(case: str, r: int, drift_nm: float | None = None):
    """(science, calibrator) SimParams of realisation ``r`` (drift None: the simulator's
    default per-exposure piston drift, 10 % of the 10 nm static pistons)."""
    from ami3.simulate import SimParams

    scene, sep, pa, dmag = CASES[case]
    k = list(CASES).index(case)
    common = dict(filter=FILTER, nints=NINTS, photons=PHOTONS, piston_rms_nm=10.0,
                  drift_rms_nm=drift_nm, visit_seed=10_000 + 100 * k + r,
                  roll_deg=(37.0 * r + 11.0 * k) % 360.0, offset_px=(0.2, -0.1))
    cal = SimParams(scene="point", seed=20_000 + 100 * k + r, is_psf=True,
                    target_name="SIM-CAL", observation=f"{200 + k:03d}", **common)
    sci = SimParams(scene=scene, sep_mas=sep or 200.0, pa_deg=pa, dmag=dmag or 3.0,
                    seed=30_000 + 100 * k + r, target_name="SIM-SCI",
                    observation=f"{100 + k:03d}", **common)
    return sci, cal


def _inputs(case: str, r: int, fresh: bool, drift_nm: float | None
            ) -> tuple[Path, Path, Path]:
    """Simulate (or reuse) the science and calibrator calints and run the pipeline."""
    from ami3.pipeline import build_pipeline
    from ami3.simulate import simulate_exposure

    tag = "" if drift_nm is None else f"_drift{drift_nm:g}"
    folder = WORK / f"{case}{tag}_r{r:02d}"
    if fresh and folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True, exist_ok=True)
    sci_p, cal_p = _params(case, r, drift_nm)
    sci, cal = folder / "sci_calints.fits", folder / "cal_calints.fits"
    for path, p in ((sci, sci_p), (cal, cal_p)):
        if not path.exists():
            simulate_exposure(p).write(path)
    caloi, oi = folder / "prod" / "sci_caloi.fits", folder / "prod" / "sci_oi.fits"
    if not (caloi.exists() and oi.exists()):
        quiet = {a: {"save_results": False} for a in ("badpix", "crop", "extract")}
        pipe = build_pipeline({"output_dir": str(folder / "prod"), "steps": quiet})
        res = pipe.run_inputs([sci], [cal], progress=False)
        if res.failed:
            raise RuntimeError(f"{case} r{r}: {res.failed}")
    return caloi, oi, folder


def _median_cp_err_deg(path: Path) -> float:
    from ami3.datamodels.oifits import read_oifits

    return float(np.median(np.asarray(read_oifits(path).t3[0]["T3PHIERR"], float)))


def _box(sep: float, pa: float) -> tuple[float, float, float, float]:
    x, y = sep * np.sin(np.deg2rad(pa)), sep * np.cos(np.deg2rad(pa))
    return (x - BOX_HALF, x + BOX_HALF, y - BOX_HALF, y + BOX_HALF)


def _limits_at(data, observables: frozenset[str]) -> tuple[float, float]:
    """Median Absil and injection 3-sigma limits (dmag) on the annulus around LIMIT_SEP,
    on the data as they are (single stars: nothing to remove).

    Injection cells never recovered count as infinitely bright limits (not dropped)."""
    from ami3.modelling import detection_limits, make_grid, make_terms

    terms = make_terms([data], set(observables))
    grid = make_grid(terms, sep_range=LIMIT_ANNULUS, step=LIMIT_STEP)
    lim = detection_limits(terms, grid, ndof=sum(t.ndof for t in terms),
                           chi2_base=sum(t.chi2_base() for t in terms))
    sel = np.isfinite(lim.absil_map[0])
    absil = np.median(lim.absil_map[0][sel])
    inj = np.median(np.where(np.isfinite(lim.injection_map[0]), lim.injection_map[0],
                             np.inf)[sel])
    return float(lim.dmag(np.array(absil))), float(lim.dmag(np.array(inj)))


def run_one(task: tuple[str, int, bool, float | None]) -> Outcome:
    """Simulate, reduce and fit one realisation (worker entry point)."""
    import torch

    torch.set_num_threads(1)
    logging.getLogger("ami3").setLevel(logging.ERROR)  # e.g. the charge-migration warning
    from ami3.modelling import FitOptions, fit_companion, load_fitdata

    case, r, fresh, drift_nm = task
    caloi, oi, _ = _inputs(case, r, fresh, drift_nm)
    c0 = time.process_time()
    data = load_fitdata(caloi)
    out = Outcome(case, r, cp_err_cal_deg=_median_cp_err_deg(caloi),
                  cp_err_sci_deg=_median_cp_err_deg(oi))
    scene, sep, pa, _ = CASES[case]
    if scene == "binary":
        res = fit_companion([data], FitOptions(box=_box(sep, pa), residual_search=False))
    else:
        res = fit_companion([data], FitOptions(residual_search=False))
        out.lim_absil, out.lim_inj = _limits_at(data, frozenset({"v2", "cp"}))
        out.lim_absil_cp, out.lim_inj_cp = _limits_at(data, frozenset({"cp"}))
    b = res.best
    out.sep, out.pa, out.dmag = b.sep_mas, b.pa_deg, float(b.dmag[0])
    out.sep_err, out.pa_err, out.dmag_err = b.sep_err, b.pa_err, float(b.dmag_err[0])
    out.nsigma, out.nsigma_global, out.chi2_red = b.nsigma, b.nsigma_global, res.chi2_red
    out.seconds_cpu = time.process_time() - c0
    return out


def _z(o: Outcome) -> np.ndarray:
    """(3,) normalised errors of sep, PA, dmag against the truth."""
    _, sep, pa, dmag = CASES[o.case]
    dpa = (o.pa - pa + 180.0) % 360.0 - 180.0
    return np.array([(o.sep - sep) / o.sep_err, dpa / o.pa_err, (o.dmag - dmag) / o.dmag_err])


def report(outcomes: list[Outcome]) -> None:
    """Print the tables: binary recovery and coverage, then single-star false detections."""
    from ami3.modelling.floor import photon_noise_limit, sigma_cp_photon

    print("\nBinaries (coverage of the reported 1-sigma intervals; 55-80 % wanted)")
    print(f"{'case':7s} {'n':>3s} {'cov sep':>8s} {'cov PA':>7s} {'cov dmag':>9s} "
          f"{'pooled':>7s} {'all<2sig':>9s} {'med chi2r':>9s} {'bias sep/PA/dmag (sig)':>24s}")
    for case in (c for c in CASES if CASES[c][0] == "binary"):
        os_ = [o for o in outcomes if o.case == case]
        if not os_:
            continue
        z = np.array([_z(o) for o in os_])
        cov = np.mean(np.abs(z) <= 1.0, axis=0)
        in2 = np.mean(np.all(np.abs(z) <= 2.0, axis=1))
        print(f"{case:7s} {len(os_):3d} {cov[0]:8.0%} {cov[1]:7.0%} {cov[2]:9.0%} "
              f"{np.mean(np.abs(z) <= 1.0):7.0%} {in2:9.0%} "
              f"{np.median([o.chi2_red for o in os_]):9.2f} "
              f"{'/'.join(f'{m:+.2f}' for m in np.mean(z, axis=0)):>24s}")
        rms = "/".join(f"{v:.2f}" for v in np.sqrt(np.mean(z**2, 0)))
        in2_each = "/".join(f"{v:.0%}" for v in np.mean(np.abs(z) <= 2.0, axis=0))
        print(f"        rms z sep/PA/dmag {rms}; within 2 sigma {in2_each}; median reported "
              f"errors {np.median([o.sep_err for o in os_]):.3f} mas, "
              f"{np.median([o.pa_err for o in os_]):.3f} deg, "
              f"{np.median([o.dmag_err for o in os_]):.4f} mag")
    singles = [o for o in outcomes if o.case == "single"]
    if not singles:
        return
    print(f"\nSingle stars, n = {len(singles)} (full search)")
    for label, key in (("search significance (look-elsewhere corrected)", "nsigma_global"),
                       ("local significance, chi2(3) at the best position", "nsigma")):
        ns = np.array([getattr(o, key) for o in singles])
        print(f"  detections > 3 sigma, {label}: {np.sum(ns > 3)} ({np.mean(ns <= 3):.0%} "
              f"clean; >= 95 % wanted); max {ns.max():.2f}, median {np.median(ns):.2f}")
    total = PHOTONS * NINTS
    s_sci = np.rad2deg(sigma_cp_photon(total))
    print(f"  CP error, facts formula (N_p = {total:.0e}): science {s_sci:.4f} deg, calibrated "
          f"(sci + equal cal) {s_sci * np.sqrt(2):.4f} deg")
    med_sci = np.median([o.cp_err_sci_deg for o in singles])
    med_cal = np.median([o.cp_err_cal_deg for o in singles])
    print(f"  CP error, pipeline (median): science {med_sci:.4f} deg ({med_sci / s_sci:.2f} x "
          f"floor), calibrated {med_cal:.4f} deg ({med_cal / s_sci / np.sqrt(2):.2f} x floor)")
    print(f"  3-sigma limit at {LIMIT_SEP:.0f} mas (median over PA / realisations, dmag):")
    for obs, ab, inj in ((("cp",), "lim_absil_cp", "lim_inj_cp"),
                         (("cp", "v2"), "lim_absil", "lim_inj")):
        est = photon_noise_limit(LIMIT_SEP, photons=total, calibrator_photons=total,
                                 wave=WAVE, rel_band=REL_BAND, observables=obs)
        a = np.median([getattr(o, ab) for o in singles])
        i = np.median([getattr(o, inj) for o in singles])
        e = est.dmag_median
        print(f"    {'+'.join(obs):6s} photon-noise estimate {e:5.2f} (PA range "
              f"{est.dmag.min():.2f}-{est.dmag.max():.2f}); Absil {a:5.2f} ({a - e:+.2f}), "
              f"injection {i:5.2f} ({i - e:+.2f})")
        if "v2" in obs:  # the fit profiles a V2 calibration factor: the V2 level is free
            e = photon_noise_limit(LIMIT_SEP, photons=total, calibrator_photons=total,
                                   wave=WAVE, rel_band=REL_BAND, observables=obs,
                                   v2_scale=True).dmag_median
            print(f"    {'':6s} with the V2 level free (as fitted): estimate {e:5.2f}; Absil "
                  f"({a - e:+.2f}), injection ({i - e:+.2f})")
    one = -2.5 * np.log10(3.0 * sigma_cp_photon(total))
    print(f"    (for reference: 3 x sigma_CP of one closure phase, science alone: {one:.2f})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--realisations", type=int, default=30)
    ap.add_argument("--workers", type=int, default=2, help="processes (1-2 on this machine)")
    ap.add_argument("--cases", default=",".join(CASES), help="comma-separated subset of "
                    + ", ".join(CASES))
    ap.add_argument("--fresh", action="store_true", help="re-simulate and re-reduce")
    ap.add_argument("--drift-nm", type=float, default=None,
                    help="per-exposure piston drift rms, nm (default: the simulator's, 1 nm)")
    args = ap.parse_args()
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    bad = set(cases) - set(CASES)
    if bad:
        ap.error(f"unknown cases {sorted(bad)}; known: {', '.join(CASES)}")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    tasks = [(c, r, args.fresh, args.drift_nm) for c in cases for r in range(args.realisations)]
    t0, c0 = time.perf_counter(), time.process_time()
    if args.workers > 1:
        with mp.get_context("spawn").Pool(args.workers) as pool:
            outcomes = pool.map(run_one, tasks, chunksize=1)
    else:
        outcomes = [run_one(t) for t in tasks]
    wall = time.perf_counter() - t0
    child = os.times()
    cpu = time.process_time() - c0 + child.children_user + child.children_system
    drift = "simulator default (1 nm)" if args.drift_nm is None else f"{args.drift_nm:g} nm"
    print(f"piston drift between exposures: {drift}")
    print(f"{len(tasks)} realisations, {args.workers} worker(s): wall {wall:.0f} s, CPU "
          f"{cpu:.0f} s (all processes); fitting CPU {sum(o.seconds_cpu for o in outcomes):.0f} s")
    report(outcomes)


if __name__ == "__main__":
    main()
