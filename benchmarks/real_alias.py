"""Real AB Dor, one file at a time: does the default fit headline AB Dor C or say ambiguous?

Usage: ``PYTHONPATH=. .venv/bin/python benchmarks/real_alias.py [--data DIR] [--jobs N]
[--extract dft fringe6 ...] [--cals matched|auto]``.

Each AB Dor file of program 1093 (obs 012: 03102 F480M, 03103 F430M, 03104 F380M, 03105
F480M 13 groups) is calibrated through ami3's default pipeline (badpix -> crop ->
extract -> clip -> calibrate) by each point-source calibrator of its filter at its
pointing (HD 37093 obs 015, HD 36805 obs 018 and 020/1-4; ``--cals auto``: the
calibrators the automatic grouping chooses, one product per file) and fitted alone by
``ami3.modelling.fit_companion`` with the default options (no prior on the position).
AB Dor C is taken as sep 328 mas, PA 280.5 deg (the literature position of the epoch,
also what the three filters fitted together give); a best position within 30 mas of it
is "C".

Verdicts: ``C`` (unambiguous and C), ``ambig`` (ambiguous; ``+``: C among the candidates
within the ambiguity margin), ``WRONG`` (unambiguous and not C: the failure to avoid).
Columns: the best position, its significance, the delta chi2 (raw, to the best) of the
candidate nearest C and of the closest lattice equivalent, and the fit's time.

``--extract``: extraction settings to compare (``dft``: the default; ``fringe6``:
``method = "fringe"``, ``fringe_reach = 6``). Exposure products are kept under
``benchmarks/_work/real_alias/<extract>/`` and reused.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
WORK = HERE / "_work" / "real_alias"
ABDOR_C = (328.0, 280.5)  # sep mas, PA deg
NEAR_C_MAS = 30.0
#: extraction settings; several: one calibrated product each, fitted together (one position,
#: one flux each): ``dft3`` samples every splodge at 0.95, 1 and 1.05 times its centre
#: frequency (the mask scale; triangles still close), as three "channels"; ``scales3``: the
#: same as three OI_WAVELENGTH channels of one product (``splodge_scales``, joint OI_CORR)
EXTRACT = {"dft": [{}], "fringe6": [{"method": "fringe", "fringe_reach": 6.0}],
           "dft3": [{"scale": 0.95}, {}, {"scale": 1.05}],
           "scales3": [{"splodge_scales": [0.95, 1.0, 1.05]}]}


def _quiet() -> None:
    logging.basicConfig(level=logging.ERROR)
    logging.getLogger("ami3").setLevel(logging.ERROR)


def _config(extract: str, k: int, folder: Path) -> dict:
    return {"output_dir": str(folder), "steps": {"extract": dict(EXTRACT[extract][k])}}


def run_exposure(args: tuple[Path, str, int]) -> Path:
    """The exposure product of one calints file with one extraction (made once)."""
    from ami3.pipeline import build_pipeline

    path, extract, k = args
    _quiet()
    out = WORK / extract / f"exposures{k}"
    product = out / path.name.replace("_calints.fits", "_oi.fits")
    if not product.exists():
        build_pipeline(_config(extract, k, out)).process_exposure(path)
    return product


def calibrate(sci: Path, cals: list[Path], extract: str, k: int, folder: Path) -> Path:
    """The calibrated product of ``sci`` by ``cals`` with extraction ``k`` of ``extract``."""
    from ami3.batch.adapter import load_exposure_product
    from ami3.pipeline import ExposureOutcome, build_pipeline

    pipe = build_pipeline(_config(extract, k, folder))
    outcomes = [ExposureOutcome(sci, "science",
                                load_exposure_product(run_exposure((sci, extract, k))))]
    outcomes += [ExposureOutcome(c, "calibrator",
                                 load_exposure_product(run_exposure((c, extract, k))))
                 for c in cals]
    (res,) = pipe.calibrate_all(outcomes)
    if res.error:
        raise RuntimeError(res.error)
    return res.product_path


def calibrate_and_fit(sci: Path, cals: list[Path], extract: str, folder: Path) -> dict:
    """Calibrate ``sci`` by ``cals``, fit the product(s) alone, classify against C."""
    from ami3.instrument.orientation import sep_pa_to_radec
    from ami3.modelling import FitOptions, fit_companion, load_fitdata
    from ami3.modelling.aliases import AMBIGUOUS_DCHI2

    _quiet()
    datas = [load_fitdata(calibrate(sci, cals, extract, k, folder / str(k)))
             for k in range(len(EXTRACT[extract]))]
    t0 = time.perf_counter()
    fit = fit_companion(datas, FitOptions())
    dt = time.perf_counter() - t0
    c = np.array(sep_pa_to_radec(*ABDOR_C), float)
    b = fit.best
    best_is_c = bool(np.hypot(b.dra_mas - c[0], b.ddec_mas - c[1]) < NEAR_C_MAS)
    near_c = [a for a in fit.alternatives if np.hypot(a.dra - c[0], a.ddec - c[1]) < NEAR_C_MAS]
    d_c = 0.0 if best_is_c else (min(a.dchi2 for a in near_c) if near_c else np.inf)
    listed = best_is_c or any(a.dchi2_scaled < AMBIGUOUS_DCHI2 for a in near_c)
    lat = [a.dchi2 for a in fit.alternatives if a.lattice]
    if fit.ambiguous:
        verdict = "ambig" + ("+" if listed else "-")
    else:
        verdict = "C" if best_is_c else "WRONG"
    return {"verdict": verdict, "best": f"{b.sep_mas:.0f}/{b.pa_deg:.1f}",
            "nsigma": float(b.nsigma), "d_c": float(d_c),
            "d_lat": float(min(lat)) if lat else np.inf, "chi2_red": float(fit.chi2_red),
            "n_alt": len(fit.alternatives), "dt": dt}


def _task(args):
    return calibrate_and_fit(*args)


def cases(root: Path, how: str) -> list[tuple[Path, list[Path], str]]:
    """(AB Dor file, calibrators, label) per AB Dor file and calibrator choice."""
    from ami3.batch.grouping import match_calibrators
    from ami3.batch.inventory import scan_inputs

    sys.path.insert(0, str(HERE))
    from real_null import exposure_info, label

    sci = sorted(root.glob("corr_jw01093012001_031*_calints.fits"))
    cals = sorted(p for p in root.glob("corr_jw01093*_calints.fits")
                  if p.name[12:15] in ("015", "016", "018", "020"))
    info = {p: exposure_info(p) for p in sci + cals}
    out = []
    if how == "auto":
        records = scan_inputs(sci, cals)
        pool = [r for r in records if r.role == "calibrator"]
        for s in sci:
            rec = next(r for r in records if r.path == s)
            chosen = [c.path for c in match_calibrators(rec, pool).calibrators]
            out.append((s, chosen, "auto: " + ",".join(label(c) for c in chosen)))
        return out
    for s in sci:
        for c in cals:
            same = info[c]["filter"] == info[s]["filter"]
            near = np.hypot(*np.subtract(info[c]["xy"], info[s]["xy"])) < 0.1
            if same and near:
                out.append((s, [c], label(c)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(HERE.parent.parent / "shared/data/jwst-1093"))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--extract", nargs="+", default=["dft"], choices=EXTRACT)
    ap.add_argument("--cals", default="matched", choices=("matched", "auto"))
    args = ap.parse_args()
    _quiet()
    root = Path(args.data)
    todo = cases(root, args.cals)
    if not todo:
        sys.exit(f"{root}: no program-1093 AB Dor files (see ../shared/data/README.md)")
    files = sorted({p for s, cs, _ in todo for p in [s, *cs]})
    from astropy.io import fits

    filt = {p: str(fits.getheader(p)["FILTER"]).strip() for p in files}
    print(f"AB Dor C = sep {ABDOR_C[0]:g} mas, PA {ABDOR_C[1]:g} deg; default fit, one file")
    print(f"{'extract':8} {'file':6} {'filter':6} {'calibrator':14} {'verdict':8} "
          f"{'best sep/PA':>12} {'sigma':>6} {'dchi2 C':>8} {'dchi2 lat':>9} "
          f"{'chi2r':>6} {'fit s':>6}")
    with ProcessPoolExecutor(max(args.jobs, 1)) as pool:
        for ex in args.extract:
            list(pool.map(run_exposure, [(p, ex, k) for p in files
                                         for k in range(len(EXTRACT[ex]))]))
            jobs = [(s, cs, ex, WORK / ex / "cal" / f"{s.name[19:24]}-{lab[:12]}".replace(
                "/", "d"))
                    for s, cs, lab in todo]
            tally: dict[str, int] = {}
            for (s, _, lab), r in zip(todo, pool.map(_task, jobs), strict=True):
                tally[r["verdict"]] = tally.get(r["verdict"], 0) + 1
                print(f"{ex:8} {s.name[19:24]:6} {filt[s]:6} {lab:14} {r['verdict']:8} "
                      f"{r['best']:>12} {r['nsigma']:6.1f} {r['d_c']:8.1f} "
                      f"{r['d_lat']:9.1f} {r['chi2_red']:6.2f} {r['dt']:6.1f}", flush=True)
            print(f"{ex:8} totals: " + ", ".join(f"{k} {v}" for k, v in sorted(tally.items())))


if __name__ == "__main__":
    main()
