"""The ``*_instmodel.fits`` file: a learned instrument model with its provenance.

Layout
------
PRIMARY (no data), header:
    FILETYPE = 'AMI3 INSTMODEL'; AMI3VER (ami3 version); FILTER, PUPIL; PIXSCLX,
    PIXSCLY (nominal pixel scale the model was made for, mas/pixel); NWAVE (wavelength
    nodes), OVERSAMP (sub-pixel samples per axis), PADPIX, FLATSIZE, NEXP (pupil-phase
    sets); CHI2RED0 / CHI2RED1 (reduced chi-square of the training images with a
    perfect mask and with the model), NINPUT and INPUTnnn (training exposures), DATE.
PARAMS (binary table), one row per scalar: FAMILY (see :data:`PARAMETERS`), SHAPE (of
    the family, e.g. '7x2'), INDEX (C-order position in it), VALUE (physical value), UNIT,
    DOC (what the family means).
WAVES (binary table): WAVELENGTH (m) of each node.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from astropy.io import fits
from astropy.table import Table

import ami3
from ami3.datamodels.io import atomic_write_hdulist, file_date
from ami3.errors import InputDataError
from ami3.forward.model import PARAMETERS, InstrumentModel

__all__ = ["FILETYPE", "save_model", "load_model", "check_model_for"]

FILETYPE = "AMI3 INSTMODEL"
#: Relative pixel-scale difference beyond which a model is refused.
PIXEL_SCALE_TOLERANCE = 1e-3


def _params_table(model: InstrumentModel) -> Table:
    rows = []
    for name, spec in PARAMETERS.items():
        v = model.value(name).detach().cpu().numpy()
        shape = "x".join(str(n) for n in v.shape) or "1"
        for i, x in enumerate(v.reshape(-1)):
            rows.append((name, shape, i, float(x), spec.unit, spec.doc))
    return Table(rows=rows, names=("FAMILY", "SHAPE", "INDEX", "VALUE", "UNIT", "DOC"),
                 dtype=(str, str, np.int32, np.float64, str, str))


def save_model(model: InstrumentModel, path: str | os.PathLike, *, inputs: tuple[str, ...] = (),
               chi2_red: tuple[float, float] | None = None, overwrite: bool = False) -> Path:
    """Write ``model`` atomically; ``inputs`` are the training files, ``chi2_red`` the
    training fit's (before, after)."""
    h = fits.Header()
    meta = model.metadata()
    h["FILETYPE"] = (FILETYPE, "learned NIRISS AMI instrument model")
    h["AMI3VER"] = (ami3.__version__, "ami3 version that made the model")
    h["FILTER"] = (meta["filter"], "filter the model is for")
    h["PUPIL"] = (meta["pupil"], "pupil element the model is for")
    h["PIXSCLX"] = (meta["pixel_scale"][0], "[mas/pix] nominal x pixel scale")
    h["PIXSCLY"] = (meta["pixel_scale"][1], "[mas/pix] nominal y pixel scale")
    h["NWAVE"] = (meta["n_wavelengths"], "wavelength nodes across the band")
    h["OVERSAMP"] = (meta["oversample"], "sub-pixel samples per pixel axis")
    h["PADPIX"] = (meta["pad"], "pixels computed around the data box")
    h["FLATSIZE"] = (meta["flat_size"], "side of the flat-field map (0: none)")
    h["NEXP"] = (meta["n_exposures"], "pupil-phase sets (training exposures)")
    h["GAIN"] = (meta["gain"], "[e-/DN] gain used for the charge-migration law")
    if chi2_red is not None:
        h["CHI2RED0"] = (float(chi2_red[0]), "training chi2_red, perfect mask")
        h["CHI2RED1"] = (float(chi2_red[1]), "training chi2_red, this model")
    h["NINPUT"] = (len(inputs), "training exposures")
    for i, name in enumerate(inputs):
        h[f"INPUT{i + 1:03d}"] = (Path(name).name[:68], "training exposure")
    h["DATE"] = (file_date(), "file creation date")
    hdul = fits.HDUList([
        fits.PrimaryHDU(header=h),
        fits.BinTableHDU(_params_table(model), name="PARAMS"),
        fits.BinTableHDU(Table({"WAVELENGTH": model.wavelengths.cpu().numpy()}), name="WAVES"),
    ])
    return atomic_write_hdulist(hdul, path, overwrite=overwrite, protect=inputs)


def load_model(path: str | os.PathLike, *, device: str = "cpu") -> InstrumentModel:
    """Read a model file; InputDataError (one line) for anything that is not one."""
    path = Path(path)
    try:
        with fits.open(path) as hdul:
            h = hdul[0].header
            if h.get("FILETYPE") != FILETYPE:
                raise InputDataError(f"{path}: not an ami3 instrument model (FILETYPE is "
                                     f"{h.get('FILETYPE')!r}, expected {FILETYPE!r})")
            if "PARAMS" not in hdul:
                raise InputDataError(f"{path}: instrument model has no PARAMS table")
            tab = Table(hdul["PARAMS"].data)
            model = InstrumentModel(
                h["FILTER"], n_exposures=int(h["NEXP"]), n_wavelengths=int(h["NWAVE"]),
                oversample=int(h["OVERSAMP"]), pad=int(h["PADPIX"]),
                flat_size=int(h["FLATSIZE"]),
                pixel_scale_mas=(float(h["PIXSCLX"]), float(h["PIXSCLY"])), device=device)
    except OSError as exc:
        raise InputDataError(f"{path}: cannot read instrument model: {exc}") from None
    except (KeyError, ValueError) as exc:
        raise InputDataError(f"{path}: malformed instrument model: {exc}") from None
    for name in PARAMETERS:
        rows = tab[np.char.strip(np.asarray(tab["FAMILY"], dtype=str)) == name]
        want = model.value(name).shape
        if len(rows) != int(np.prod(want)):
            raise InputDataError(f"{path}: PARAMS has {len(rows)} values of {name}, "
                                 f"expected {int(np.prod(want))}")
        vals = np.empty(len(rows))
        vals[np.asarray(rows["INDEX"], int)] = np.asarray(rows["VALUE"], float)
        model.set_value(name, vals.reshape(want))
    return model


def check_model_for(model: InstrumentModel, path: str | os.PathLike, *, filter_name: str,
                    pupil: str, pixel_scale: tuple[float, float], data_name: str = "") -> None:
    """InputDataError (one line) if the model was made for another filter, pupil or pixel
    scale than the data's."""
    what = f" for {data_name}" if data_name else ""
    if model.filter_name != str(filter_name).strip().upper():
        raise InputDataError(f"{path}: instrument model is for {model.filter_name}, not "
                             f"{str(filter_name).strip().upper()}{what}")
    if model.pupil != str(pupil).strip().upper():
        raise InputDataError(f"{path}: instrument model is for pupil {model.pupil}, not "
                             f"{pupil}{what}")
    ours = np.asarray(model.nominal_pixel_scale, float)
    theirs = np.asarray(pixel_scale, float)
    if np.any(np.abs(ours / theirs - 1.0) > PIXEL_SCALE_TOLERANCE):
        raise InputDataError(f"{path}: instrument model is for pixel scale "
                             f"{ours[0]:.4f} x {ours[1]:.4f} mas, not {theirs[0]:.4f} x "
                             f"{theirs[1]:.4f}{what}")
