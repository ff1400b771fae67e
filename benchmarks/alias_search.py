"""Honest alias verdicts of single-exposure companion searches on simulated NIRISS AMI.

For each filter (F480M, F430M, F380M), separation and dmag a binary and its point-source
calibrator (same visit: 10 nm pistons, 1e7 photons x 10 integrations, one seed per
case) are simulated by ``ami3.simulate`` and reduced by the pipeline (badpix -> crop ->
extract -> clip -> calibrate) with each extraction asked for; the calibrated product is
fitted by ``ami3.modelling.fit_companion`` with the default search (no prior). The
separations include the filter's alias distance (one spacing of the lattice of
``ami3.modelling.aliases.lattice_vectors`` at the filter's wavelength: ~869, 773,
690 mas) and 1150 mas where it lies inside the default field.

Each fit is classed as
  right      the verdict is unambiguous and the best position is the truth,
  ambiguous  the fit says ambiguous (then: is the truth among its candidates?),
  wrong      the verdict is unambiguous and the best position is not the truth.
"truth first by >= 25" counts the cases detected at >= 10 sigma where the truth is the
best and every lattice equivalent is >= 25 (scaled) behind. The position angle and the
seed follow from the case; ~10 s of CPU per case and extraction.

    python benchmarks/alias_search.py [--filters F480M ...] [--seps 80 200 450 alias 1150]
        [--dmags 2 4 6] [--methods dft fringe6]
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

import numpy as np

from ami3.instrument import FILTERS
from ami3.instrument.mask import HOLE_CENTRES_M, baseline_pairs
from ami3.instrument.orientation import sep_pa_to_radec
from ami3.modelling import FitOptions, fit_companion, load_fitdata
from ami3.modelling.aliases import AMBIGUOUS_DCHI2, UNAMBIGUOUS_NSIGMA, lattice_vectors
from ami3.modelling.search import default_rmax, make_terms
from ami3.pipeline import build_pipeline
from ami3.simulate import SimParams, simulate_exposure

#: extraction settings; several: one calibrated product each, fitted together (one position,
#: one flux each); ``dft3``: every splodge sampled at 0.95, 1 and 1.05 times its centre
#: frequency (the mask scale), three "channels" whose lattices differ; ``scales3``: the
#: same samples as OI_WAVELENGTH channels of one product (``splodge_scales``), their joint
#: closure-phase covariance in OI_CORR
METHODS = {"dft": [{"method": "dft"}], "fringe6": [{"method": "fringe", "fringe_reach": 6.0}],
           "dft3": [{"scale": 0.95}, {}, {"scale": 1.05}],
           "scales3": [{"splodge_scales": [0.95, 1.0, 1.05]}]}


def alias_spacing(filt: str) -> float:
    """Shortest alias-lattice vector (mas) of the mask at the filter's wavelength."""
    b = np.array([HOLE_CENTRES_M[n] - HOLE_CENTRES_M[m] for m, n in baseline_pairs()])
    wave = FILTERS[filt].pivot
    return float(np.hypot(*lattice_vectors(b[:, 0], b[:, 1], wave, 3000.0)[0]))


def reduce_case(out: Path, filt: str, sep: float, pa: float, dmag: float, seed: int,
                methods: list[str]) -> dict[str, list[Path]]:
    """One binary and its calibrator through the pipeline per extraction."""
    common = dict(filter=filt, nints=10, photons=1e7, visit_seed=seed, piston_rms_nm=10.0,
                  roll_deg=float(seed % 360))
    cal = out / "jw09999002001_01101_00001_nis_calints.fits"
    sci = out / "jw09999001001_01101_00001_nis_calints.fits"
    simulate_exposure(SimParams(scene="point", seed=seed + 1, target_name="CAL", is_psf=True,
                                **common)).write(cal)
    simulate_exposure(SimParams(scene="binary", sep_mas=sep, pa_deg=pa, dmag=dmag, seed=seed,
                                target_name="BIN", **common)).write(sci)
    paths = {}
    for m in methods:
        paths[m] = []
        for k, ex in enumerate(METHODS[m]):
            prod = out / f"{m}{k}"
            build_pipeline({"output_dir": str(prod), "steps": {"extract": ex,
                            "calibrate": {"save_results": True}}}).run_inputs(
                [sci], [cal], progress=False)
            paths[m].append(prod / "jw09999001001_01101_00001_nis_caloi.fits")
    return paths


def classify(paths: list[Path], truth: np.ndarray) -> dict:
    """Verdict of the default fit of the product(s) against the true (dRA, dDec) mas."""
    datas = [load_fitdata(p) for p in paths]
    data = datas[0]
    t0 = time.perf_counter()
    r = fit_companion(datas, FitOptions(residual_search=False))
    dt = time.perf_counter() - t0
    terms = make_terms(datas)
    tol = 0.1 * float(data.min_wave / data.max_baseline) / (np.pi / 180 / 3.6e6)
    b = r.best
    at_truth = np.hypot(b.dra_mas - truth[0], b.ddec_mas - truth[1]) < max(tol, 3 * b.sep_err)
    cands = [(a.dra, a.ddec, a.dchi2_scaled) for a in r.alternatives]
    near = [d for x, y, d in cands if np.hypot(x - truth[0], y - truth[1]) < tol]
    listed = bool(at_truth or any(d < AMBIGUOUS_DCHI2 for d in near))
    lat = [a.dchi2_scaled for a in r.alternatives if a.lattice]
    margin = min(lat) if lat else np.inf
    verdict = "ambiguous" if r.ambiguous else ("right" if at_truth else "wrong")
    return {"verdict": verdict, "listed": listed, "nsigma": b.nsigma, "margin": margin,
            "first": bool(at_truth), "dt": dt, "in_field": float(np.hypot(*truth))
            <= default_rmax(terms),
            "best": f"{b.sep_mas:.0f}/{b.pa_deg:.0f}"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--filters", nargs="+", default=["F480M", "F430M", "F380M"])
    ap.add_argument("--seps", nargs="+", default=["100", "300", "alias", "1150"])
    ap.add_argument("--dmags", nargs="+", type=float, default=[2.0, 5.0])
    ap.add_argument("--methods", nargs="+", default=["dft", "fringe6"], choices=METHODS)
    args = ap.parse_args()
    logging.disable(logging.WARNING)
    rows: dict[str, list[dict]] = {m: [] for m in args.methods}
    print(f"{'filter':6} {'sep':>6} {'pa':>5} {'dmag':>4}  " + "  ".join(
        f"{m:>8}: verdict   sigma margin best" for m in args.methods))
    with tempfile.TemporaryDirectory(prefix="ami3_alias_") as tmp:
        k = 0
        for filt in args.filters:
            for s in args.seps:
                sep = alias_spacing(filt) if s == "alias" else float(s)
                for dmag in args.dmags:
                    k += 1
                    pa = (37.0 + 71.0 * k) % 360.0
                    out = Path(tmp) / f"case{k}"
                    out.mkdir()
                    paths = reduce_case(out, filt, sep, pa, dmag, 100 + k, args.methods)
                    truth = np.array(sep_pa_to_radec(sep, pa), float)
                    line = f"{filt:6} {sep:6.0f} {pa:5.0f} {dmag:4.1f}  "
                    for m in args.methods:
                        c = classify(paths[m], truth)
                        c.update(filt=filt, sep=sep, dmag=dmag)
                        rows[m].append(c)
                        tag = c["verdict"] + ("" if c["verdict"] != "ambiguous" else
                                              ("+" if c["listed"] else "-"))
                        line += (f"{m:>8}: {tag:10} {c['nsigma']:6.1f} {c['margin']:6.1f} "
                                 f"{c['best']:>9}  ")
                    print(line, flush=True)
    print("\nverdicts (ambiguous+: the truth among the candidates within delta chi2 "
          f"{AMBIGUOUS_DCHI2:g}; margin: smallest scaled delta chi2 of a lattice equivalent)")
    print(f"{'method':8} {'n':>3} {'right':>6} {'ambig':>6} {'wrong':>6} {'listed':>7} "
          f"{'>=10sig':>8} {'first>=25':>10} {'fit s':>6}")
    for m, rs in rows.items():
        n = len(rs)
        frac = {v: sum(r["verdict"] == v for r in rs) / n for v in ("right", "ambiguous",
                                                                      "wrong")}
        amb = [r for r in rs if r["verdict"] == "ambiguous"]
        det = [r for r in rs if r["nsigma"] >= UNAMBIGUOUS_NSIGMA]
        good = [r for r in det if r["first"] and r["margin"] >= AMBIGUOUS_DCHI2]
        print(f"{m:8} {n:3d} {frac['right']:6.2f} {frac['ambiguous']:6.2f} "
              f"{frac['wrong']:6.2f} {sum(r['listed'] for r in amb):3d}/{len(amb):<3d} "
              f"{len(det):8d} {len(good):4d}/{len(det):<5d} "
              f"{np.median([r['dt'] for r in rs]):6.2f}")


if __name__ == "__main__":
    main()
