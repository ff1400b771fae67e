"""Kernel phase (CLEARP): speed, and point source against point source at the photon floor.

Usage: ``PYTHONPATH=. python benchmarks/kernel_phase.py [--trials 3] [--nints 20]
[--photons 1e6 1e7 1e8 1e9] [--speed-only]``.

- Speed: the kernel build (SVD, no cache) per filter; kernel-phase extraction per
  integration of a 200-integration SUB80 cube on its 80 x 80 frame (one BLAS thread,
  best of 3; re-centring included).
- Null: per photon level (photons per integration entering the pupil), ``--trials``
  calibrator/point-source pairs of one visit (10 nm rms static segment pistons, no
  drift), simulated, written and run through the pipeline (badpix -> crop -> kpextract ->
  kpcalibrate). Reported: the calibrated kernel phases' scatter over the photon floor,
  whitened (rms of L^-1 kp with C_floor = L L^T; the kernel phases are strongly
  correlated at high counts, so the per-element ratio, rms of kp / sigma_floor, also
  shown, scatters from trial to trial), the floor from the noiseless images' photon plus read noise,
  target and calibrator, for the integrations the frame selection kept), and
  chi2_red = kp^T C^-1 kp / n_kp with the product's covariance (mean over trials; one
  trial's sd is sqrt(2 / n_kp) ~ 0.09).
- Binaries (``--binaries``): per (filter, separation in lambda/D, dmag) one simulated
  calibrator/binary pair (1e7 photons per integration), through the pipeline and
  ``ami3.modelling.fit_companion`` on the calibrated kernel phases; the fraction of
  trials whose separation, PA and dmag each lie within 1 sigma (the fit's errors) and
  within 2 sigma. Small trial counts: a fraction's own uncertainty is ~sqrt(p(1-p)/n).
Targets (the kernel-phase issue): scatter <= 1.1 x floor, chi2_red 0.8-1.2, extraction
<= 0.5 ms per integration, kernel built in <= 5 s. Timings on a shared machine are noisy.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

import numpy as np

from ami3.instrument import PIXEL_SCALE_MAS, get_filter

VISIT = dict(pupil="CLEARP", filter="F480M", visit_seed=5, piston_rms_nm=10.0,
             drift_rms_nm=0.0)
CUT = 69  # the crop step's default cut, centred on the star at (40, 40)


def speed() -> list[str]:
    from threadpoolctl import threadpool_limits

    from ami3.core.kernel import build_kernel
    from ami3.core.kpextract import kernel_phases, kp_plan
    from ami3.simulate import SimParams, simulate_exposure

    t0 = time.perf_counter()
    import torch  # noqa: F401 (the extraction's), timed apart

    rows = [f"import of torch: {time.perf_counter() - t0:.2f} s"]
    for f in ("F380M", "F430M", "F480M"):
        t0 = time.perf_counter()
        model = build_kernel(f)
        rows.append(f"kernel build {f}: {time.perf_counter() - t0:.2f} s "
                    f"({model.provenance['n_sub']} sub-apertures, {len(model.uv)} uv, "
                    f"{model.n_kp} kernel phases)")
    sim = simulate_exposure(SimParams(**VISIT, nints=20, photons=1e7, seed=1))
    cube = np.tile(sim.sci * sim.electrons_per_dn_s, (10, 1, 1))  # 200 x 80 x 80
    model = build_kernel("F480M")
    plan = kp_plan(model, (80, 80), get_filter("F480M").pivot, PIXEL_SCALE_MAS)
    with threadpool_limits(1):
        kernel_phases(cube[:8], plan)
        best = min(_timed(lambda: kernel_phases(cube, plan)) for _ in range(3))
    rows.append(f"extraction 80 x 80, F480M, {model.n_kp} kernel phases: "
                f"{1e3 * best / len(cube):.3f} ms per integration (1 thread)")
    return rows


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def floor_cov(res, plan, nframes: int) -> np.ndarray:
    """Photon + read-noise floor (n_kp, n_kp) of the mean of ``nframes`` integrations (those
    the frame selection kept), from the noiseless cube."""
    from ami3.core.kpextract import fourier_at_uv, kp_covariance

    lo = 40 - CUT // 2
    e = res.noiseless[0, lo:lo + CUT, lo:lo + CUT] * res.electrons_per_dn_s
    var = e + res.truth.params.read_noise_e ** 2
    return kp_covariance(fourier_at_uv(e[None], plan)[0], var, plan) / nframes


def null_trial(folder: Path, photons: float, nints: int, seed: int, plan):
    from ami3.datamodels.kpfits import read_kpfits
    from ami3.pipeline import build_pipeline
    from ami3.simulate import SimParams, simulate_exposure

    sims, paths = [], []
    for k, role in enumerate(("cal", "pt")):
        p = SimParams(**VISIT, nints=nints, photons=photons, seed=seed + k,
                      is_psf=role == "cal", target_name=role.upper())
        sims.append(simulate_exposure(p))
        paths.append(folder / f"{role}{seed}_calints.fits")
        sims[-1].write(paths[-1])
    quiet = {a: {"save_results": False} for a in ("badpix", "crop")}
    result = build_pipeline({"output_dir": str(folder), "steps": quiet}).run_inputs(
        [paths[1]], [paths[0]], progress=False)
    assert not result.failed, result.failed
    prod = read_kpfits(folder / f"pt{seed}_calkp.fits")
    kept = [int(read_kpfits(folder / f"{r}{seed}_kp.fits").header["KPNFRAME"])
            for r in ("cal", "pt")]
    floor = floor_cov(sims[0], plan, kept[0]) + floor_cov(sims[1], plan, kept[1])
    chi2 = prod.kp @ np.linalg.solve(prod.cov, prod.kp) / len(prod.kp)
    white = np.linalg.solve(np.linalg.cholesky(floor), prod.kp)
    return prod.kp / np.sqrt(np.diag(floor)), white, chi2, sum(kept)


def null_table(levels, trials: int, nints: int) -> list[str]:
    from ami3.core.kernel import build_kernel
    from ami3.core.kpextract import kp_plan

    model = build_kernel("F480M")
    plan = kp_plan(model, (CUT, CUT), get_filter("F480M").pivot, PIXEL_SCALE_MAS,
                   window_radius=30.0, window_order=8.0)  # kpextract's defaults
    rows = [f"{'photons/int':>11s} {'trials':>6s} {'n_kp':>5s} {'white/floor':>11s} "
            f"{'diag/floor':>10s} {'chi2_red':>8s} {'frames kept':>11s}  (F480M, {nints} "
            "integrations, 10 nm static pistons)"]
    with tempfile.TemporaryDirectory() as tmp:
        for photons in levels:
            z, w, chi, kept = [], [], [], 0
            folder = Path(tmp) / f"{photons:.0e}"
            folder.mkdir()
            for t in range(trials):
                zt, wt, c, k = null_trial(folder, photons, nints, 100 * t + 1, plan)
                z.append(zt)
                w.append(wt)
                chi.append(c)
                kept += k
            z, w = np.concatenate(z), np.concatenate(w)
            rows.append(f"{photons:11.0e} {trials:6d} {model.n_kp:5d} "
                        f"{np.sqrt(np.mean(w ** 2)):11.3f} {np.sqrt(np.mean(z ** 2)):10.3f} "
                        f"{np.mean(chi):8.3f} "
                        f"{kept:5d}/{2 * trials * nints}")
    return rows


#: (filter, separation in lambda/D, dmag) of the binary trials
BINARY_CASES = [(f, s, d) for f in ("F380M", "F430M", "F480M") for s, d in
                ((1.0, 1.0), (2.0, 3.0), (4.0, 5.0))]


def binary_trial(folder: Path, filt: str, sep_ld: float, dmag: float, seed: int, nints: int):
    from ami3.datamodels.kpfits import read_kpfits
    from ami3.modelling import fit_companion
    from ami3.modelling.data import fitdata_from_kpfits
    from ami3.pipeline import build_pipeline
    from ami3.simulate import SimParams, simulate_exposure

    lam_d = get_filter(filt).pivot / 6.5 / (np.pi / 180 / 3.6e6)
    sep, pa = sep_ld * lam_d, float((37.0 * seed) % 360)
    base = dict(VISIT, filter=filt, nints=nints, photons=1e7, visit_seed=seed)
    cal = folder / f"c{seed}_calints.fits"
    sci = folder / f"b{seed}_calints.fits"
    simulate_exposure(SimParams(**base, seed=seed, is_psf=True)).write(cal)
    simulate_exposure(SimParams(**base, seed=seed + 1, scene="binary", sep_mas=sep,
                                pa_deg=pa, dmag=dmag)).write(sci)
    quiet = {a: {"save_results": False} for a in ("badpix", "crop", "kpextract")}
    build_pipeline({"output_dir": str(folder), "steps": quiet}).run_inputs(
        [sci], [cal], progress=False)
    data = fitdata_from_kpfits(read_kpfits(folder / f"b{seed}_calkp.fits"))
    b = fit_companion([data]).best
    dpa = (b.pa_deg - pa + 180.0) % 360.0 - 180.0
    z = np.array([(b.sep_mas - sep) / b.sep_err, dpa / b.pa_err,
                  (b.dmag[0] - dmag) / b.dmag_err[0]])
    return sep, pa, b, z


def binary_table(nints: int) -> list[str]:
    rows = [f"{'filter':6s} {'sep':>5s} {'dmag':>4s} {'sep mas':>8s} {'fit sep':>14s} "
            f"{'fit PA (true)':>18s} {'fit dmag':>14s} {'max|z|':>6s}"]
    inside1 = inside2 = 0
    per = np.zeros(3, int)
    with tempfile.TemporaryDirectory() as tmp:
        for k, (f, s, d) in enumerate(BINARY_CASES):
            sep, pa, b, z = binary_trial(Path(tmp), f, s, d, 11 + 10 * k, nints)
            zmax = float(np.max(np.abs(z)))
            inside1 += zmax <= 1.0
            inside2 += zmax <= 2.0
            per += np.abs(z) <= 1.0
            rows.append(f"{f:6s} {s:4.1f}L {d:4.1f} {sep:8.1f} {b.sep_mas:7.2f}+-{b.sep_err:5.2f} "
                        f"{b.pa_deg:7.2f}+-{b.pa_err:4.2f} ({pa:5.1f}) "
                        f"{b.dmag[0]:6.3f}+-{b.dmag_err[0]:5.3f} {zmax:6.2f}")
    n = len(BINARY_CASES)
    rows.append(f"within 1 sigma: sep {per[0]}/{n}, PA {per[1]}/{n}, dmag {per[2]}/{n}; all "
                f"three at once {inside1}/{n} (0.68^3 = 31 % expected); all three within 2 "
                f"sigma {inside2}/{n} (1e7 photons/int, {nints} integrations, L = lambda/6.5 m)")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--nints", type=int, default=20)
    ap.add_argument("--photons", type=float, nargs="+", default=[1e6, 1e7, 1e8, 1e9])
    ap.add_argument("--speed-only", action="store_true")
    ap.add_argument("--binaries", action="store_true", help="the binary trials only")
    args = ap.parse_args()
    logging.getLogger("ami3").setLevel(logging.ERROR)
    if args.binaries:
        for row in binary_table(args.nints):
            print(row)  # noqa: T201
        return
    for row in speed():
        print(row)  # noqa: T201
    if not args.speed_only:
        for row in null_table(args.photons, args.trials, args.nints):
            print(row)  # noqa: T201


if __name__ == "__main__":
    main()
