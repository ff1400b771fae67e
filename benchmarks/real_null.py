"""Real-data null test: every calibrator against every other calibrator of program 1093.

Usage: ``PYTHONPATH=. .venv/bin/python benchmarks/real_null.py [--data DIR] [--jobs N]
[--no-limits] [--no-abdor] [--no-null] [--amical] [--out PATH]``.

Both sides are point sources (HD 37093 obs 015/016, HD 36805 obs 018/020), so the
calibrated closure phases should be zero within their errors. For each pair of the same
filter (the earlier file calibrated by the later one, each through ami3's default
pipeline: badpix -> crop -> extract -> clip -> calibrate) the table has: the pointing
(XOFFSET/YOFFSET) of each side; CP rms (deg); CP chi2_red with the product's covariance
(OI_CORR; pseudo-inverse on its range, dof = its rank) and with the diagonal errors
alone; V2 chi2_red against 1; the
photon floor sigma_CP = 7 sqrt(1.5 / N_p) rad per integration over sqrt(frames used),
of both sides in quadrature (N_p: the median frame's sum of SCI x EFFINTTM x GAIN, see
``ami3.modelling.floor.sigma_cp_photon``); and the 3-sigma contrast limits of
``ami3 fit --limits`` (Absil, median over PA; observables cp+v2) at a few separations
beside those photon noise alone would give (``photon_noise_limit``, both sides' photons,
cp+v2 with the V2 level free, as fitted).

Unless ``--no-abdor``, a second table: AB Dor (obs 012) F480M exposure 03102 calibrated
by the calibrators the automatic grouping chooses (all at its pointing), by those at
exactly its offset, by HD 37093 at its pointing only (015, what the nearest-in-time rule
took) and across pointings (016), with the calibrator scatter term CALCPSYS and the
chi2_red of ``ami3 fit`` (binary fit, cp+v2).

AMICAL columns: ``--amical`` runs AMICAL on the same pairs (A calibrated by B) in a
separate process in its own venv ``benchmarks/.venv-amical`` (made on first use, which
needs the network), with the settings of ``benchmarks/real_vs_amical.py`` (its documented
NIRISS cleaning and extraction, ``calibrate``): CP rms, the floor with the integrations
it used, CP chi2_red with its diagonal errors (its calibrated product has no
covariance), V2 chi2_red. Without it the columns are left out.

Instrument model: ``--method fringe`` extracts by the image-plane fringe fit, and
``--instrument-model F480M=path`` (repeatable, one per filter; implies ``--method
fringe``) builds that filter's fit basis from a learned ``*_instmodel.fits``
(``benchmarks/real_instmodel.py`` learns them); pairs with a side the model was trained on
are marked "train" (the others are held out). ``--abdor-ramp`` adds AB Dor's 13-group
F480M exposure (03105) calibrated by its 5-group one (03102): V2 and CP chi2_red, which
charge migration spoils.

The tables are printed and written to ``--out`` (default
``benchmarks/RESULTS-real_null.md``, with the command, date and commit; ``-``: print
only). Products go under ``benchmarks/_work/real_null/`` (``real_null-<tag>/`` for another
method or model). About 3-4 minutes with --jobs 2, plus about a minute for AMICAL.
"""

from __future__ import annotations

import argparse
import itertools
import logging
import re
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
WORK = HERE / "_work" / "real_null"
SEPS_MAS = (150.0, 400.0, 800.0, 1400.0)
CAL_OBS = ("015", "016", "018", "020")
ABDOR = "corr_jw01093012001_03102_00001_nis_calints.fits"
ABDOR_13 = "corr_jw01093012001_03105_00001_nis_calints.fits"
#: Pipeline overrides of this run (``--method``, ``--instrument-model``); set in main and
#: passed to the workers with each task.
CONFIG: dict = {}


def _quiet() -> None:
    logging.basicConfig(level=logging.ERROR)
    logging.getLogger("ami3").setLevel(logging.ERROR)


def exposure_info(path: Path) -> dict:
    """Filter, pointing, frames and photons per integration (e-) of one calints file."""
    from astropy.io import fits

    from ami3.datamodels.calints import exposure_pointing
    from ami3.instrument.detector import GAIN

    with fits.open(path, memmap=True) as hdul:
        h = hdul[0].header
        median = np.median(np.asarray(hdul[0].data, dtype=np.float64), axis=0)
    x, y = exposure_pointing(h)
    return {"path": path, "filter": str(h["FILTER"]).strip(), "xy": (x, y),
            "obs": str(h["OBSERVTN"]).strip(), "patt": int(h.get("PATT_NUM", 0)),
            "photons": float(median.sum() * float(h["EFFINTTM"]) * GAIN)}


def label(path: Path) -> str:
    """'015 F480M', '020/3 F480M' (observation, dither position of obs 020)."""
    m = re.search(r"jw01093(\d{3})001_031(\d{2})_(\d{5})", path.name)
    obs, _, dither = m.groups() if m else ("?", "", "1")
    return obs + (f"/{int(dither)}" if obs == "020" else "")


def _steps(path: Path, cfg: dict) -> dict:
    """The ``steps`` overrides for one calints file: the method, and the instrument model
    of its filter."""
    from astropy.io import fits

    ext: dict = {}
    if cfg.get("method"):
        ext["method"] = cfg["method"]
    model = cfg.get("models", {}).get(str(fits.getheader(path)["FILTER"]).strip())
    if model:
        ext.update(method="fringe", instrument_model=str(model))
    return {"extract": ext} if ext else {}


def run_exposure(path: Path, cfg: dict | None = None) -> Path:
    """The exposure product (``*_oi.fits``) of one calints file (made once, then reused)."""
    from ami3.pipeline import build_pipeline

    _quiet()
    cfg = CONFIG if cfg is None else cfg
    out = cfg.get("work", WORK) / "exposures"
    product = out / path.name.replace("_calints.fits", "_oi.fits")
    if not product.exists():
        build_pipeline({"output_dir": str(out), "steps": _steps(path, cfg)}
                       ).process_exposure(path)
    return product


def calibrate_pair(sci: Path, cals: list[Path], folder: Path, limits: bool,
                   cfg: dict | None = None) -> dict:
    """Calibrate ``sci`` by ``cals`` (exposure products), measure, and fit (optionally limits)."""
    from astropy.io import fits

    from ami3.batch.adapter import load_exposure_product
    from ami3.modelling import FitOptions, fit_companion, load_fitdata
    from ami3.pipeline import ExposureOutcome, build_pipeline

    _quiet()
    cfg = CONFIG if cfg is None else cfg
    pipe = build_pipeline({"output_dir": str(folder)})
    outcomes = [ExposureOutcome(sci, "science",
                                load_exposure_product(run_exposure(sci, cfg)))]
    outcomes += [ExposureOutcome(c, "calibrator", load_exposure_product(run_exposure(c, cfg)))
                 for c in cals]
    (res,) = pipe.calibrate_all(outcomes)
    if res.error:
        raise RuntimeError(res.error)
    prod = load_exposure_product(res.product_path)
    cp, cov = np.asarray(prod.cp, float), np.asarray(prod.cp_cov, float)
    rank = np.linalg.matrix_rank(cov, tol=1e-10 * np.abs(cov).max())
    chi2_cp = float(cp @ np.linalg.pinv(cov, rcond=1e-10, hermitian=True) @ cp) / rank
    v2, e2 = np.asarray(prod.v2, float), np.asarray(prod.v2_err, float)
    frames = int(str(res.frames).split("/")[0])
    fit = fit_companion([load_fitdata(res.product_path)], FitOptions(limits=limits))
    out = {"cp_rms": float(np.sqrt(np.mean(cp**2))), "chi2_cp": chi2_cp,
           "chi2_cp_diag": float(np.mean((cp / np.asarray(prod.cp_err, float)) ** 2)),
           "chi2_v2": float(np.mean(((v2 - 1.0) / e2) ** 2)), "frames": frames,
           "fit_chi2": float(fit.chi2_red), "used": res.used, "pointing": res.pointing,
           "cal_frames": [int(o.product.n_frames) for o in outcomes[1:]],
           "tau": fits.getheader(res.product_path).get("CALCPSYS")}
    if limits and fit.limits is not None:
        lim = fit.limits
        out["limits"] = np.interp(SEPS_MAS, lim.sep_mas, lim.dmag(lim.absil_curve[0])).tolist()
    return out


def floor_deg(a: dict, na: int, b: dict, nb: int) -> float:
    """Photon-noise CP error of the calibrated pair, deg (both sides in quadrature)."""
    from ami3.modelling.floor import sigma_cp_photon

    return float(np.rad2deg(np.hypot(sigma_cp_photon(a["photons"] * na),
                                     sigma_cp_photon(b["photons"] * nb))))


def floor_limits(a: dict, na: int, b: dict, nb: int) -> list[float]:
    from ami3.instrument.filters import FILTERS
    from ami3.modelling.floor import photon_noise_limit

    f = FILTERS[a["filter"]]
    return [photon_noise_limit(s, photons=a["photons"] * na, calibrator_photons=b["photons"]
                               * nb, wave=f.pivot, rel_band=f.fractional_width,
                               observables=("cp", "v2"), v2_scale=True, npa=90).dmag_median
            for s in SEPS_MAS]


def _where(xy: tuple[float, float]) -> str:
    return f"({round(xy[0], 2) + 0.0:+.2f}, {round(xy[1], 2) + 0.0:+.2f})"


def _task(args):
    return calibrate_pair(*args)


def _exposure_task(args):
    return run_exposure(*args)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(HERE.parent.parent / "shared/data/jwst-1093"))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--no-limits", action="store_true", help="skip ami3 fit --limits")
    ap.add_argument("--no-abdor", action="store_true", help="skip the AB Dor table")
    ap.add_argument("--no-null", action="store_true", help="skip the calibrator pairs")
    ap.add_argument("--amical", action="store_true",
                    help="AMICAL CP rms too (benchmarks/.venv-amical, made on first use)")
    ap.add_argument("--out", default="",
                    help="markdown report to write ('-': print only; default "
                    "benchmarks/RESULTS-real_null.md for ami3's default method, else '-')")
    ap.add_argument("--method", default="", help="extract method (default: ami3's)")
    ap.add_argument("--instrument-model", action="append", default=[], metavar="FILTER=PATH",
                    help="learned instrument model of a filter (implies --method fringe)")
    ap.add_argument("--filters", default="", help="comma-separated filters only")
    ap.add_argument("--abdor-ramp", action="store_true",
                    help="AB Dor 03105 (13 groups) calibrated by 03102 (5 groups)")
    args = ap.parse_args()
    if not args.out:  # only the default method's run is the published results file
        args.out = "-" if args.method or args.instrument_model else str(
            HERE / "RESULTS-real_null.md")
    if args.out != "-" and not Path(args.out).resolve().parent.is_dir():
        sys.exit(f"{args.out}: its folder does not exist")
    _quiet()
    models = dict(m.split("=", 1) for m in args.instrument_model)
    tag = "-".join([args.method] * bool(args.method) + [Path(p).stem for p in models.values()])
    CONFIG.update(method=args.method, models={k.upper(): str(Path(v).resolve())
                                              for k, v in models.items()},
                  work=WORK.with_name(f"real_null-{tag}") if tag else WORK)
    CONFIG["trained"] = _trained(CONFIG["models"].values())
    root = Path(args.data)
    files = sorted(p for p in root.glob("corr_jw01093*_calints.fits")
                   if p.name[12:15] in CAL_OBS)
    if not files:
        sys.exit(f"{root}: no program-1093 calibrator files (see ../shared/data/README.md)")
    if args.filters:
        keep = {f.strip().upper() for f in args.filters.split(",")}
        files = [p for p in files if exposure_info(p)["filter"] in keep]
    info = {p: exposure_info(p) for p in files}
    pairs = [] if args.no_null else [(a, b) for a, b in itertools.combinations(files, 2)
                                     if info[a]["filter"] == info[b]["filter"]]
    abdor = [] if args.no_abdor or not (root / ABDOR).exists() else abdor_cases(root, files)
    ramp = args.abdor_ramp and (root / ABDOR_13).exists()
    work = CONFIG["work"]
    extra = [root / ABDOR] * bool(abdor or ramp) + [root / ABDOR_13] * ramp
    with ProcessPoolExecutor(max(args.jobs, 1)) as pool:
        list(pool.map(_exposure_task, [(p, CONFIG) for p in files + extra]))
        jobs = [(a, [b], work / "pairs" / f"{label(a)}-{label(b)}".replace("/", "d")
                 / info[a]["filter"], not args.no_limits, CONFIG) for a, b in pairs]
        jobs += [(root / ABDOR, cals, work / "abdor" / name, False, CONFIG)
                 for name, cals in abdor]
        jobs += [(root / ABDOR_13, [root / ABDOR], work / "abdor-ramp", False, CONFIG)] * ramp
        results = list(pool.map(_task, jobs))
    amical = run_amical(pairs, info) if args.amical and pairs else None
    lines = preamble(sys.argv[1:], amical is not None)
    if pairs:
        lines += null_table(pairs, info, results[:len(pairs)], amical, not args.no_limits)
    if abdor:
        lines += [""] + abdor_table(abdor, results[len(pairs):len(pairs) + len(abdor)])
    if ramp:
        r = results[-1]
        lines += ["", "AB Dor F480M 03105 (13 groups, ~62,000 e- peak) calibrated by 03102 "
                  "(5 groups, ~24,000 e-)", "", "| V2 chi2_red (against 1) | CP rms (deg) | "
                  "CP chi2_red |", "|---|---|---|",
                  f"| {r['chi2_v2']:.2f} | {r['cp_rms']:.3f} | {r['chi2_cp']:.2f} |"]
    print("\n".join(lines))
    if args.out != "-":
        write_results(Path(args.out), lines)
        print(f"\nwritten: {args.out}")


def _trained(models) -> set[str]:
    """File names the instrument models were trained on (their INPUTnnn cards)."""
    from astropy.io import fits

    names: set[str] = set()
    for path in models:
        h = fits.getheader(path)
        names |= {str(h[k]) for k in h if k.startswith("INPUT") and k != "INPUT"}
    return names


def abdor_cases(root: Path, files: list[Path]) -> list[tuple[str, list[Path]]]:
    """(name, calibrators): the automatic choice, HD 37093 at the pointing, across it."""
    from ami3.batch.grouping import match_calibrators
    from ami3.batch.inventory import scan_inputs

    records = scan_inputs([root / ABDOR], files)
    sci = next(r for r in records if r.name == ABDOR)
    auto = match_calibrators(sci, [r for r in records if r.role == "calibrator"])
    f480 = [p for p in files if "_03102_" in p.name]
    return [("automatic: " + ", ".join(label(c.path) for c in auto.calibrators),
             [c.path for c in auto.calibrators]),
            ("same offset only: 015, 018, 020/1", [p for p in f480 if "93015" in p.name
                                                   or "93018" in p.name or "_00001_" in p.name
                                                   and "93020" in p.name]),
            ("015 only (nearest in time, same pointing)", [p for p in f480 if "93015" in p.name]),
            ("016 only (across pointings)", [p for p in f480 if "93016" in p.name])]


def run_amical(pairs, info) -> list[dict]:
    """AMICAL's calibrated pairs (A by B), in its own venv: CP rms, chi2s, frames used.

    AMICAL's calibrated product has diagonal errors only, so its CP chi2_red is over the
    35 triangles with its own ``e_cp``; V2 chi2_red as for ami3 (against 1).
    """
    sys.path.insert(0, str(HERE))
    import real_vs_amical as rva

    got = rva.run_amical([(f"{label(a)}-{label(b)}", info[a]["filter"], a, b) for a, b in pairs])
    out = []
    for g in got:
        cp, e_cp = np.asarray(g["cp"], float), np.asarray(g["e_cp"], float)
        v2, e_v2 = np.asarray(g["v2"], float), np.asarray(g["e_v2"], float)
        out.append({"cp_rms": float(np.sqrt(np.mean(cp**2))),
                    "chi2_cp": float(np.mean((cp / e_cp) ** 2)),
                    "chi2_v2": float(np.mean(((v2 - 1.0) / e_v2) ** 2)),
                    "frames": tuple(int(n) for n in g["frames"])})
    return out


def amical_version() -> str:
    """The AMICAL version in its venv (``?`` when it cannot be read)."""
    import subprocess

    py = HERE / ".venv-amical" / "bin" / "python"
    proc = subprocess.run([str(py), "-c", "import amical; print(amical.__version__)"],
                          capture_output=True, text=True)
    return proc.stdout.strip().splitlines()[-1] if proc.returncode == 0 and proc.stdout else "?"


def _span(values, digits: int = 2) -> str:
    """'0.10-0.12' (min-max to ``digits`` decimals), or one value when they round alike."""
    lo, hi = f"{min(values):.{digits}f}", f"{max(values):.{digits}f}"
    return lo if lo == hi else f"{lo}-{hi}"


def null_table(pairs, info, results, amical, limits: bool) -> list[str]:
    """Markdown lines: one row per pair (ami3, then AMICAL), then a summary per filter."""
    seps = "/".join(f"{s:.0f}" for s in SEPS_MAS)
    head = ["filter", "pair", "train", "pointing A", "pointing B", "same", "CP rms (deg)",
            "floor (deg)", "rms/floor", "CP chi2_red", "CP chi2_red diag", "V2 chi2_red"]
    if amical is not None:
        head += ["AMICAL CP rms", "AMICAL floor", "AMICAL rms/floor", "AMICAL CP chi2_red diag",
                 "AMICAL V2 chi2_red"]
    if limits:
        head += [f"3σ Δmag fit @{seps} mas", "3σ Δmag photon floor"]
    how = ", ".join(f"{k}={v}" for k, v in CONFIG.items() if k in ("method", "models") and v)
    lines = ["Calibrator against calibrator, program 1093 (A calibrated by B; "
             + (how or "ami3 defaults") + (", AMICAL beside" if amical is not None else "")
             + ")", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    order = sorted(range(len(pairs)), key=lambda k: (info[pairs[k][0]]["filter"], k))
    groups: dict[tuple[str, bool], list[int]] = {}
    for k in order:
        (a, b), r = pairs[k], results[k]
        ia, ib = info[a], info[b]
        fl = floor_deg(ia, r["frames"], ib, r["cal_frames"][0])
        same = bool(np.hypot(*np.subtract(ia["xy"], ib["xy"])) <= 0.05)
        groups.setdefault((ia["filter"], same), []).append(k)
        train = "/".join(x for x, p in (("A", a), ("B", b)) if p.name in CONFIG.get("trained", ()))
        row = [ia["filter"], f"{label(a)} / {label(b)}", train or "-", _where(ia["xy"]),
               _where(ib["xy"]),
               "yes" if same else "NO", f"{r['cp_rms']:.3f}", f"{fl:.3f}",
               f"{r['cp_rms'] / fl:.2f}", f"{r['chi2_cp']:.2f}", f"{r['chi2_cp_diag']:.2f}",
               f"{r['chi2_v2']:.2f}"]
        if amical is not None:
            m = amical[k]
            afl = floor_deg(ia, m["frames"][0], ib, m["frames"][1])
            m["floor"] = afl
            row += [f"{m['cp_rms']:.3f}", f"{afl:.3f}", f"{m['cp_rms'] / afl:.2f}",
                    f"{m['chi2_cp']:.2f}", f"{m['chi2_v2']:.2f}"]
        if limits:
            row.append("/".join(f"{v:.1f}" for v in r.get("limits", [np.nan] * 4)))
            row.append("/".join(f"{v:.1f}" for v in floor_limits(ia, r["frames"], ib,
                                                                 r["cal_frames"][0])))
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "Summary (min-max over the pairs of each filter and pointing match)", ""]
    head = ["filter", "same pointing", "pairs", "ami3 CP rms (deg)", "ami3 rms/floor",
            "ami3 CP chi2_red (cov)", "ami3 V2 chi2_red"]
    if amical is not None:
        head += ["AMICAL CP rms (deg)", "AMICAL rms/floor", "AMICAL CP chi2_red diag",
                 "AMICAL V2 chi2_red"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (filt, same), ks in sorted(groups.items(), key=lambda g: (g[0][0], not g[0][1])):
        rs = [results[k] for k in ks]
        floors = [floor_deg(info[pairs[k][0]], results[k]["frames"], info[pairs[k][1]],
                            results[k]["cal_frames"][0]) for k in ks]
        row = [filt, "yes" if same else "NO", str(len(ks)), _span([r["cp_rms"] for r in rs], 3),
               _span([r["cp_rms"] / f for r, f in zip(rs, floors, strict=True)]),
               _span([r["chi2_cp"] for r in rs]), _span([r["chi2_v2"] for r in rs])]
        if amical is not None:
            ms = [amical[k] for k in ks]
            row += [_span([m["cp_rms"] for m in ms], 3),
                    _span([m["cp_rms"] / m["floor"] for m in ms]),
                    _span([m["chi2_cp"] for m in ms]), _span([m["chi2_v2"] for m in ms])]
        lines.append("| " + " | ".join(row) + " |")
    if amical is None:
        lines += ["", "AMICAL columns: run with --amical (AMICAL in benchmarks/.venv-amical, "
                  "made on first use; needs the network once)."]
    return lines


def abdor_table(cases, results) -> list[str]:
    """Markdown lines of the AB Dor table."""
    lines = ["AB Dor (obs 012) F480M 03102 by four calibrator sets; ami3 fit (binary, cp+v2)",
             "", "| calibrators | NCALUSED | CALPOINT | CALCPSYS (deg) | fit chi2_red |",
             "|---|---|---|---|---|"]
    for (name, _), r in zip(cases, results, strict=True):
        tau = "-" if r["tau"] is None else f"{r['tau']:.3f}"
        lines.append(f"| {name} | {r['used']} | {r['pointing']} | {tau} | "
                     f"{r['fit_chi2']:.2f} |")
    return lines


def preamble(argv: list[str], amical: bool) -> list[str]:
    """Title, command, date, commit and (with AMICAL) its version and settings."""
    import datetime
    import os
    import subprocess

    git = ["git", "-C", str(HERE.parent)]
    commit = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip() or "?"
    dirty = subprocess.run([*git, "status", "--porcelain", "--untracked-files=no", "--",
                            "ami3", "benchmarks", ":!benchmarks/RESULTS-*"],
                           capture_output=True, text=True).stdout.strip()
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = ["# Real-data null test: calibrator against calibrator, program 1093", "",
             "Written by `benchmarks/real_null.py` (do not edit by hand; run it again).", "",
             f"- command: `PYTHONPATH=. python benchmarks/real_null.py {' '.join(argv)}`",
             f"- date: {now}; ami3 commit {commit}" + (" (with local changes)" if dirty else "")
             + f"; load average {os.getloadavg()[0]:.1f}",
             "- ami3: default pipeline (badpix, crop, extract, clip, calibrate); CP chi2_red "
             "with the product's covariance (pseudo-inverse, dof = its rank); diag: "
             "over the 35 triangles with the diagonal errors alone; V2 chi2_red against 1.",
             "- floor: photon-noise CP error of the pair, both sides in quadrature, "
             "7 sqrt(1.5/N_p) rad per integration over sqrt(integrations used).",
             "- pointing: XOFFSET/YOFFSET (arcsec); same: within 0.05 arcsec."]
    if amical:
        lines.append(f"- AMICAL {amical_version()} in its own venv (benchmarks/.venv-amical), "
                     "as its docs give for NIRISS: `select_clean_data(isz=69, r1=32, dr=2, "
                     "apod=True, window=32, clip=False)`, `extract_bs(maskname='g7', "
                     "instrum='NIRISS', peakmethod='fft', fw_splodge=0.7, "
                     "bs_multi_tri=False)`, `calibrate(A, B)`; its calibrated product has "
                     "diagonal errors only (chi2 over 35 triangles); floor with the "
                     "integrations it used.")
    return lines + [""]


def write_results(path: Path, lines: list[str]) -> None:
    """Write the report whole (a temporary file renamed over ``path``)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)


if __name__ == "__main__":
    main()
