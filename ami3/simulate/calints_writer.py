"""Write a simulated exposure as a standard ``*_calints.fits`` file, with its truth.

Layout: PRIMARY (no data; exposure keywords) + SCI (float32, DN/s) + ERR (float32, DN/s)
+ DQ (uint32) + TRUTH (binary table). Arrays are (nints, 80, 80) (FITS NAXIS1 = 80
columns = x).

The TRUTH table has one row per item, columns

====== ===== ===============================================================
KIND   20A   'param', 'source', 'piston', 'tilt_x', 'tilt_y', 'jitter',
             'bad_pixel', 'hot_pixel', 'cosmic_ray', 'cosmic_ray_unflagged'
NAME   24A   parameter name; 'primary' / 'companion1' ...; 'hole1' ... 'hole7'
INTEG  J     0-based integration (jitter, cosmic rays), else -1
X, Y   D     0-based pixel position (x = column, y = row) or jitter (dx, dy) px;
             NaN where not applicable
VALUE  D     numeric value: parameter (bools 0/1, None NaN), source flux fraction,
             piston/tilt nm, defect charge e- (NaN for bad pixels)
UNIT   12A   unit of VALUE
TEXT   nA    JSON: the exact parameter value (strings, tuples, None), or the
             source's fields {x, y, flux_fraction, sep_mas, pa_deg, dmag}
====== ===== ===============================================================

:func:`read_truth` turns the table back into a :class:`ami3.simulate.SimTruth`.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from astropy.io import fits

from ami3 import __version__
from ami3.datamodels.io import atomic_write_hdulist
from ami3.errors import InputDataError
from ami3.instrument import NIRISS_VPARITY, SUB80_SHAPE, cd_matrix

if TYPE_CHECKING:  # pragma: no cover
    from ami3.simulate.params import SimParams
    from ami3.simulate.result import SimResult
    from ami3.simulate.truth import SimTruth

__all__ = ["build_headers", "read_truth", "truth_table", "write_calints"]

#: FITS 1-based reference pixel: the nominal star position (40, 40) 0-based.
CRPIX = (SUB80_SHAPE[1] // 2 + 1.0, SUB80_SHAPE[0] // 2 + 1.0)


def build_headers(params: "SimParams", truth: "SimTruth") -> tuple[fits.Header, fits.Header]:
    """(PRIMARY, SCI) headers of a simulated exposure (see the module docstring)."""
    p = params
    tint = p.integration_time
    ph = fits.Header()
    for key, val, com in [
        ("TELESCOP", "JWST", "telescope"), ("INSTRUME", "NIRISS", "instrument"),
        ("DETECTOR", "NIS", "detector"), ("EXP_TYPE", "NIS_AMI", "exposure type"),
        ("PUPIL", p.pupil, "pupil wheel element"), ("FILTER", p.filter, "filter wheel element"),
        ("SUBARRAY", "SUB80", "subarray"), ("SUBSIZE1", SUB80_SHAPE[1], "columns"),
        ("SUBSIZE2", SUB80_SHAPE[0], "rows"), ("NINTS", p.nints, "integrations"),
        ("NGROUPS", p.ngroups, "groups per integration"), ("NFRAMES", 1, "frames per group"),
        ("TFRAME", p.tframe, "[s] frame time"), ("TGROUP", p.tframe, "[s] group time"),
        ("READPATT", "NISRAPID", "readout pattern"),
        ("EFFINTTM", tint, "[s] effective integration time NGROUPS*TFRAME"),
        ("EFFEXPTM", p.nints * tint, "[s] effective exposure time"),
        ("DATE-OBS", p.date_obs, "UTC date at start of exposure"),
        ("TIME-OBS", p.time_obs, "UTC time at start of exposure"),
        ("TARGPROP", p.target_name, "proposer's target name"),
        ("TARGNAME", p.target_name, "target name"), ("TARG_RA", p.target_ra, "[deg] target RA"),
        ("TARG_DEC", p.target_dec, "[deg] target Dec"), ("PI_NAME", p.pi_name, "PI"),
        ("IS_PSF", bool(p.is_psf), "PSF reference (calibrator)"),
        ("FILENAME", "", "file name"), ("PROGRAM", p.program, "program number"),
        ("OBSERVTN", p.observation, "observation number"), ("VISIT", p.visit, "visit number"),
        ("ORIGIN", "ami3", "simulated by ami3 simulate"),
        ("SIMULATE", True, "simulated data: truth in the TRUTH extension"),
        ("AMI3VER", __version__, "ami3 version"),
        ("SIMSEED", p.seed, "exposure random seed"),
        ("VISSEED", p.effective_visit_seed, "visit random seed"),
        ("XOFFSET", p.pointing_arcsec[0], "[arcsec] pointing offset, detector x"),
        ("YOFFSET", p.pointing_arcsec[1], "[arcsec] pointing offset, detector y"),
    ] + _physics_cards(p):
        ph[key] = (val, com)
    return ph, _sci_header(p, truth)


def _physics_cards(p: "SimParams") -> list[tuple[str, object, str]]:
    """The simulated detector physics, 0 where switched off (the TRUTH table has them too)."""
    return [
        ("SIMCMIG", p.migration_strength if p.charge_migration else 0.0,
         "charge migration strength at 30000 e-, 0 = off"),
        ("SIMIPCE", p.ipc_edge if p.ipc else 0.0, "IPC to each edge neighbour, 0 = off"),
        ("SIMIPCD", p.ipc_diagonal if p.ipc else 0.0, "IPC to each corner, 0 = off"),
        ("SIMIPIX", p.intrapixel_edge if p.intrapixel else 0.0,
         "intra-pixel response loss at the edges"),
        ("SIMFLAT", p.flat_error, "flat-field error rms, 0 = off"),
        ("SIMFSEED", p.effective_flat_seed, "flat-field map seed"),
        ("SIMWINX", p.window_origin_px[0], "[px] cube origin on the detector, x"),
        ("SIMWINY", p.window_origin_px[1], "[px] cube origin on the detector, y"),
    ]


def _sci_header(p: "SimParams", truth: "SimTruth") -> fits.Header:
    cd = cd_matrix(truth.pa_aper, p.pixel_scale_mas)
    # CRVAL is the sky position of the nominal pixel: the star minus its offset.
    dra_cos, ddec = cd @ np.asarray(p.star_offset_px, float)
    crval1 = p.target_ra - dra_cos / np.cos(np.deg2rad(p.target_dec))
    crval2 = p.target_dec - ddec
    h = fits.Header()
    for key, val, com in [
        ("BUNIT", "DN/s", "electrons / GAIN / EFFINTTM"),
        ("GAIN", p.gain, "[e-/DN] gain used for SCI and ERR"),
        ("RDNOISE", p.read_noise_e, "[e-] read noise per pixel per integration"),
        ("EFFINTTM", p.integration_time, "[s] effective integration time NGROUPS*TFRAME"),
        ("XPOSURE", p.nints * p.integration_time, "[s] effective exposure time"),
        ("ROLL_REF", p.roll_deg, "[deg] V3 roll angle at the reference point"),
        ("V3I_YANG", p.v3i_yang_deg, "[deg] angle from V3 to the detector y axis"),
        ("VPARITY", NIRISS_VPARITY, "V2-V3 to detector parity"),
        ("PA_V3", p.roll_deg, "[deg] V3 position angle (taken = ROLL_REF)"),
        ("PA_APER", truth.pa_aper, "[deg] ROLL_REF + V3I_YANG"),
        ("CTYPE1", "RA---TAN", ""), ("CTYPE2", "DEC--TAN", ""),
        ("CUNIT1", "deg", ""), ("CUNIT2", "deg", ""),
        ("CRPIX1", CRPIX[0], "nominal star pixel (1-based)"),
        ("CRPIX2", CRPIX[1], "nominal star pixel (1-based)"),
        ("CRVAL1", float(crval1), "[deg] RA at CRPIX"),
        ("CRVAL2", float(crval2), "[deg] Dec at CRPIX"),
        ("CD1_1", float(cd[0, 0]), ""), ("CD1_2", float(cd[0, 1]), ""),
        ("CD2_1", float(cd[1, 0]), ""), ("CD2_2", float(cd[1, 1]), ""),
        ("XREF_SCI", CRPIX[0], "aperture reference x (1-based)"),
        ("YREF_SCI", CRPIX[1], "aperture reference y (1-based)"),
    ]:
        h[key] = (val, com)
    return h


def _param_row(name: str, value) -> tuple:
    if isinstance(value, bool):
        num = float(value)
    elif isinstance(value, (int, float)):
        num = float(value)
    else:
        num = np.nan
    text = json.dumps(list(value) if isinstance(value, tuple) else value)
    return ("param", name, -1, np.nan, np.nan, num, "", text)


def truth_table(truth: "SimTruth") -> fits.BinTableHDU:
    """The TRUTH binary table (layout in the module docstring)."""
    nan = np.nan
    rows = [_param_row(f.name, getattr(truth.params, f.name))
            for f in dataclasses.fields(truth.params)]
    for i, s in enumerate(truth.sources):
        name = "primary" if i == 0 else f"companion{i}"
        rows.append(("source", name, -1, s.x, s.y, s.flux_fraction, "",
                     json.dumps(dataclasses.asdict(s))))
    for kind, vals in (("piston", truth.pistons_nm), ("tilt_x", truth.tilts_nm[:, 0]),
                       ("tilt_y", truth.tilts_nm[:, 1])):
        rows += [(kind, f"hole{h + 1}", -1, nan, nan, float(v), "nm", "")
                 for h, v in enumerate(vals)]
    rows += [("jitter", "", i, float(dx), float(dy), nan, "px", "")
             for i, (dx, dy) in enumerate(truth.jitter_px)]
    d = truth.defects
    rows += [("bad_pixel", "", -1, float(x), float(y), nan, "", "") for x, y in d.bad_pixels]
    rows += [("hot_pixel", "", -1, float(x), float(y), float(a), "e-", "")
             for (x, y), a in zip(d.hot_pixels, d.hot_pixel_e, strict=True)]
    for kind, hits, amps in (("cosmic_ray", d.cosmic_rays, d.cosmic_ray_e),
                             ("cosmic_ray_unflagged", d.unflagged_cosmic_rays,
                              d.unflagged_cosmic_ray_e)):
        rows += [(kind, "", int(i), float(x), float(y), float(a), "e-", "")
                 for (i, x, y), a in zip(hits, amps, strict=True)]
    cols = list(zip(*rows, strict=True))
    width = max(8, max(len(t) for t in cols[7]))
    hdu = fits.BinTableHDU.from_columns([
        fits.Column("KIND", "20A", array=np.array(cols[0])),
        fits.Column("NAME", "24A", array=np.array(cols[1])),
        fits.Column("INTEG", "J", array=np.array(cols[2], np.int32)),
        fits.Column("X", "D", array=np.array(cols[3], float), unit="pixel"),
        fits.Column("Y", "D", array=np.array(cols[4], float), unit="pixel"),
        fits.Column("VALUE", "D", array=np.array(cols[5], float)),
        fits.Column("UNIT", "12A", array=np.array(cols[6])),
        fits.Column("TEXT", f"{width}A", array=np.array(cols[7])),
    ], name="TRUTH")
    hdu.header["XSTAR"] = (truth.star_xy[0], "primary x, 0-based pixels, before jitter")
    hdu.header["YSTAR"] = (truth.star_xy[1], "primary y, 0-based pixels, before jitter")
    hdu.header["PA_APER"] = (truth.pa_aper, "[deg] ROLL_REF + V3I_YANG")
    hdu.header["TRUTHVER"] = (1, "TRUTH table layout version")
    return hdu


def write_calints(result: "SimResult", path: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Write ``result`` to ``path`` atomically (temporary file + rename); return the path."""
    path = Path(path)
    ph = result.primary_header.copy()
    ph["FILENAME"] = path.name
    hdul = fits.HDUList([
        fits.PrimaryHDU(header=ph),
        fits.ImageHDU(result.sci.astype(np.float32), header=result.sci_header.copy(), name="SCI"),
        fits.ImageHDU(result.err.astype(np.float32), name="ERR"),
        fits.ImageHDU(result.dq.astype(np.uint32), name="DQ"),
        truth_table(result.truth),
    ])
    hdul["ERR"].header["BUNIT"] = "DN/s"
    return atomic_write_hdulist(hdul, path, overwrite=overwrite)


def read_truth(path: str | os.PathLike) -> "SimTruth":
    """The :class:`SimTruth` stored in the TRUTH extension of a simulated calints file."""
    from ami3.simulate.detector import Defects
    from ami3.simulate.params import SimParams
    from ami3.simulate.scene import SourceTruth
    from ami3.simulate.truth import SimTruth

    with fits.open(path) as hdul:
        if "TRUTH" not in hdul:
            raise InputDataError(f"{path}: no TRUTH extension (not an ami3 simulation)")
        t = hdul["TRUTH"].data
        kind = np.char.strip(t["KIND"].astype(str))
        name = np.char.strip(t["NAME"].astype(str))
        text, integ = t["TEXT"].astype(str), np.asarray(t["INTEG"], int)
        x, y, val = (np.asarray(t[c], float) for c in ("X", "Y", "VALUE"))
        pa_aper = float(hdul["TRUTH"].header["PA_APER"])

    def sel(k: str) -> np.ndarray:
        return kind == k

    pairs = zip(name[sel("param")], text[sel("param")], strict=True)
    params = SimParams.from_mapping({n: json.loads(v) for n, v in pairs}, source=str(path))
    sources = tuple(SourceTruth(**json.loads(v)) for v in text[sel("source")])

    def xy(k: str) -> np.ndarray:
        return np.stack([x[sel(k)], y[sel(k)]], 1).astype(int).reshape(-1, 2)

    def ixy(k: str) -> np.ndarray:
        return np.stack([integ[sel(k)], x[sel(k)], y[sel(k)]], 1).astype(int).reshape(-1, 3)

    defects = Defects(xy("bad_pixel"), xy("hot_pixel"), val[sel("hot_pixel")],
                      ixy("cosmic_ray"), val[sel("cosmic_ray")], ixy("cosmic_ray_unflagged"),
                      val[sel("cosmic_ray_unflagged")])
    tilts = np.stack([val[sel("tilt_x")], val[sel("tilt_y")]], axis=1)
    jitter = np.stack([x[sel("jitter")], y[sel("jitter")]], axis=1)
    return SimTruth(params, sources, pa_aper, val[sel("piston")], tilts, jitter, defects)
