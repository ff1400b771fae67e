"""Products of a fit: ``<stem>_fit.json``, ``_chi2map.png``, ``_corner.png``,
``_limits.fits``, ``_limits.csv``, ``_limits.png``, all written atomically."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
from astropy.io import fits

import ami3
from ami3.datamodels.io import atomic_write_hdulist, atomic_write_text
from ami3.modelling.aliases import Alternative
from ami3.modelling.fit import Companion, FitResult
from ami3.modelling.limits import LimitsResult
from ami3.modelling.plots import chi2_map_figure, corner_figure, limits_figure, save_figure


def _clean(x):
    """JSON-safe: numpy -> python, NaN/inf -> None."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def _companion_dict(c: Companion, names: list[str]) -> dict:
    return {
        "dra_mas": c.dra_mas, "ddec_mas": c.ddec_mas, "sep_mas": c.sep_mas,
        "sep_err_mas": c.sep_err, "pa_deg": c.pa_deg, "pa_err_deg": c.pa_err,
        "flux_ratio": dict(zip(names, c.flux_ratio.tolist(), strict=False)),
        "dmag": dict(zip(names, c.dmag.tolist(), strict=False)), "nsigma": c.nsigma, "chi2": c.chi2,
    }


def alternative_dict(a: Alternative, names: list[str]) -> dict:
    """One entry of the JSON's ``alternatives``."""
    sep, pa = a.sep_pa
    flux = np.maximum(a.flux, 1e-12)
    return {"sep_mas": sep, "pa_deg": pa, "dra_mas": a.dra, "ddec_mas": a.ddec,
            "flux_ratio": float(a.flux[0]), "dmag": float(-2.5 * np.log10(flux[0])),
            "dmag_per_file": dict(zip(names, (-2.5 * np.log10(flux)).tolist(), strict=False)),
            "delta_chi2": a.dchi2, "delta_chi2_scaled": a.dchi2_scaled,
            "lattice_equivalent": a.lattice, "in_search_range": a.in_search}


def result_dict(r: FitResult) -> dict:
    """The ``_fit.json`` content: the verdict (``ambiguous``, ``alternatives``: every
    lattice-equivalent position in the field and the other minima, with contrast and
    delta chi2 to the best) first, then the best position and details."""
    b = r.best
    chi2_best = r.minima[0].chi2
    out = {
        "ambiguous": bool(r.ambiguous),
        "alternatives": [alternative_dict(a, r.names) for a in r.alternatives],
        "sep_mas": b.sep_mas, "sep_err_mas": b.sep_err, "pa_deg": b.pa_deg,
        "pa_err_deg": b.pa_err, "flux_ratio": b.flux_ratio[0], "flux_ratio_err": b.flux_err[0],
        "dmag": b.dmag[0], "dmag_err": b.dmag_err[0], "dra_mas": b.dra_mas,
        "ddec_mas": b.ddec_mas,
        # the significance of one position only where the position is decided
        "nsigma": None if r.ambiguous else b.nsigma,
        "nsigma_global": None if r.ambiguous else b.nsigma_global,
        "nsigma_companion": b.nsigma,
        "n_trials": r.search.n_eff, "chi2_red": r.chi2_red, "ndof": r.ndof,
        "observables": r.observables,
        "dmag_per_file": dict(zip(r.names, b.dmag.tolist(), strict=False)),
        "minima": [{"dra_mas": m.dra, "ddec_mas": m.ddec, "sep_mas": m.sep_pa[0],
                    "pa_deg": m.sep_pa[1], "flux_ratio": m.flux.tolist(), "chi2": m.chi2,
                    "delta_chi2": m.chi2 - chi2_best,
                    "nsigma": None if r.ambiguous else m.nsigma}
                   for m in r.minima],
        "errors": ("*_err keys are formal least-squares errors times sqrt(max(1, chi2_red)) "
                   f"= x{b.error_scale:.3f}; *_err_formal are the formal errors"),
        "sep_err_formal_mas": b.sep_err_formal, "pa_err_formal_deg": b.pa_err_formal,
        "flux_ratio_err_formal": b.flux_err_formal[0], "dmag_err_formal": b.dmag_err_formal[0],
        "per_file": [{"file": n, "flux_ratio": f, "flux_ratio_err": fe, "dmag": d,
                      "dmag_err": de} for n, f, fe, d, de in
                     zip(r.names, b.flux_ratio, b.flux_err, b.dmag, b.dmag_err, strict=False)],
        "v2_scale_per_file": dict(zip(r.names, r.v2_scale.tolist(), strict=False)),
        "chi2": chi2_best, "chi2_single": r.chi2_single, "diameter_mas": b.diameter_mas,
        "files": r.names, "ami3_version": ami3.__version__,
    }
    if r.second is not None:
        out["second_companion"] = _companion_dict(r.second, r.names)
    if r.mcmc is not None:
        mc = r.mcmc
        out["mcmc"] = {"about": ("the lowest-chi2 candidate only: the position is ambiguous"
                                 if r.ambiguous else "the best position"),
                       "nwalkers": mc.nwalkers, "nsteps": mc.nsteps, "burn_in": mc.burn,
                       "autocorr_time": mc.tau.tolist(), "acceptance": mc.acceptance,
                       "likelihood_error_scale": math.sqrt(mc.scale),
                       "summary": mc.summary()}
    return _clean(out)


def limits_hdulist(lim: LimitsResult) -> fits.HDUList:
    """Radial curves (table CURVES) and the maps (images ABSIL, INJECTION, flux ratio)."""
    cols = [fits.Column("SEP_MAS", "D", unit="mas", array=lim.sep_mas)]
    for k in range(len(lim.names)):
        for tag, curve in (("ABSIL", lim.absil_curve[k]), ("INJ", lim.injection_curve[k])):
            cols.append(fits.Column(f"FLUX_{tag}_{k}", "D", array=curve))
            cols.append(fits.Column(f"DMAG_{tag}_{k}", "D", unit="mag", array=lim.dmag(curve)))
    curves = fits.BinTableHDU.from_columns(cols, name="CURVES")
    for k, n in enumerate(lim.names):
        curves.header[f"FILE{k}"] = n
    curves.header["NSIGMA"] = (3.0, "detection-limit significance")
    hdus = [fits.PrimaryHDU(), curves]
    g = lim.grid
    for name, m in (("ABSIL", lim.absil_map), ("INJECTION", lim.injection_map)):
        h = fits.ImageHDU(m.astype(np.float32), name=name)
        h.header["CRPIX1"], h.header["CRVAL1"], h.header["CDELT1"] = 1, float(g.dra[0]), g.step
        h.header["CRPIX2"], h.header["CRVAL2"], h.header["CDELT2"] = 1, float(g.ddec[0]), g.step
        h.header["CUNIT1"], h.header["CUNIT2"] = "mas", "mas"
        h.header["BUNIT"] = "flux ratio"
        hdus.append(h)
    return fits.HDUList(hdus)


def limits_csv(lim: LimitsResult) -> str:
    """The radial limit curves as CSV text: ``sep_mas``, then the Absil and injection limits
    (dmag) of each file."""
    head = ["sep_mas"] + [f"{t}_{k}" for k in range(len(lim.names))
                          for t in ("dmag_absil", "dmag_injection")]
    rows = [",".join(head)]
    for i, s in enumerate(lim.sep_mas):
        vals = [f"{s:.4f}"]
        for k in range(len(lim.names)):
            vals += [f"{lim.dmag(lim.absil_curve[k, i]):.4f}",
                     f"{lim.dmag(lim.injection_curve[k, i]):.4f}"]
        rows.append(",".join(vals))
    return "\n".join(rows) + "\n"


def product_names(stem: str, *, mcmc: bool, limits: bool) -> list[str]:
    """The file names :func:`write_products` writes for a fit with these options."""
    names = [f"{stem}_fit.json", f"{stem}_chi2map.png"]
    if mcmc:
        names.append(f"{stem}_corner.png")
    if limits:
        names += [f"{stem}_limits.fits", f"{stem}_limits.csv", f"{stem}_limits.png"]
    return names


def write_products(r: FitResult, output_dir: str | os.PathLike, stem: str,
                   *, overwrite: bool = True) -> list[Path]:
    """Write every product of ``r`` into ``output_dir``; returns the paths written."""
    out = Path(output_dir)
    paths = [atomic_write_text(out / f"{stem}_fit.json", json.dumps(result_dict(r), indent=2)),
             save_figure(chi2_map_figure(r), out / f"{stem}_chi2map.png")]
    if r.mcmc is not None:
        paths.append(save_figure(corner_figure(r.mcmc), out / f"{stem}_corner.png"))
    if r.limits is not None:
        paths.append(atomic_write_hdulist(limits_hdulist(r.limits), out / f"{stem}_limits.fits",
                                          overwrite=overwrite))
        paths.append(atomic_write_text(out / f"{stem}_limits.csv", limits_csv(r.limits)))
        paths.append(save_figure(limits_figure(r.limits), out / f"{stem}_limits.png"))
    return paths
