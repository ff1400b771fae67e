"""Small fake steps and inputs for the batch tests (an adapter module for ami3.batch).

The inputs are tiny calints-like files whose SCI rows hold known constants: row block k
(of 35) of every integration equals ``values[k]``. The fake ``extract`` returns the block
means as "closure phases", so the truth of every product is known from the inputs alone:
an exposure's CP = its values; a calibrated CP = science values - mean of the calibrators'.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from astropy.io import fits

from ami3.batch.adapter import GroupSummary
from ami3.datamodels.calints import read_calints
from ami3.datamodels.io import atomic_write_hdulist, file_date
from ami3.steps.calibrate import calibrate_output_path
from ami3.stpipe import Param, Pipeline, Step

EXPOSURE_STEPS = ("badpix", "crop", "extract", "clip")
GROUP_STEPS = ("calibrate", "fit")
NCP = 35
NY = NX = 70  # 35 blocks of 2 rows


def values_for(seed: int) -> np.ndarray:
    """The known per-block values of input ``seed`` (deg)."""
    return np.round(np.random.default_rng(seed).normal(0.0, 5.0, NCP), 3)


def write_calints(path: Path, *, seed: int, target: str, filter: str = "F380M",
                  is_psf: bool = False, program: str = "1093", observation: str = "001",
                  mjd: float = 60000.0, nints: int = 3, pupil: str = "NRM") -> np.ndarray:
    """Write a calints-like file; returns its block values (the truth)."""
    vals = values_for(seed)
    sci = np.repeat(vals, NY // NCP)[None, :, None] * np.ones((nints, NY, NX))
    primary = fits.Header()
    for key, value in (("DATE", "2026-01-01T00:00:00"), ("TELESCOP", "JWST"),
                       ("INSTRUME", "NIRISS"), ("EXP_TYPE", "NIS_AMI"), ("PUPIL", pupil),
                       ("FILTER", filter), ("TARGPROP", target), ("IS_PSF", is_psf),
                       ("PROGRAM", program), ("OBSERVTN", observation), ("EXPMID", mjd),
                       ("NINTS", nints), ("NGROUPS", 5), ("ROLL_REF", 10.0),
                       ("V3I_YANG", -0.57), ("VPARITY", -1)):
        primary[key] = value
    hdul = fits.HDUList([fits.PrimaryHDU(header=primary),
                         fits.ImageHDU(sci.astype(np.float32), name="SCI"),
                         fits.ImageHDU(np.full(sci.shape, 0.1, np.float32), name="ERR"),
                         fits.ImageHDU(np.zeros(sci.shape, np.uint32), name="DQ")])
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_hdulist(hdul, path, overwrite=True)
    return vals


@dataclass
class FakeObs:
    """A product: CP and errors (deg), filter, primary header, original file name."""

    cp: np.ndarray
    cp_err: np.ndarray
    filter: str
    header: fits.Header
    filename: str

    def write(self, path, overwrite: bool = False) -> Path:
        header = self.header.copy()
        header["DATE"] = file_date()
        header["FILTER"] = self.filter
        header["AMI3FILE"] = self.filename
        cols = [fits.Column("T3PHI", "D", array=self.cp, unit="deg"),
                fits.Column("T3PHIERR", "D", array=self.cp_err, unit="deg"),
                fits.Column("FLAG", "L", array=np.zeros(len(self.cp), bool))]
        table = fits.BinTableHDU.from_columns(cols, name="OI_T3")
        table.header["INSNAME"] = "NIRISS_" + self.filter
        return atomic_write_hdulist(fits.HDUList([fits.PrimaryHDU(header=header), table]),
                                    path, overwrite=overwrite)


def read_fake(path) -> FakeObs:
    with fits.open(path) as hdul:
        t = hdul["OI_T3"].data
        return FakeObs(np.array(t["T3PHI"]), np.array(t["T3PHIERR"]),
                       hdul[0].header["FILTER"], hdul[0].header.copy(),
                       hdul[0].header["AMI3FILE"])


class BadPixStep(Step):
    """fake badpix: pass through"""

    class_alias = "badpix"
    default_suffix = "badpix"

    def process(self, exposure):
        return exposure


class CropStep(BadPixStep):
    """fake crop: pass through"""

    class_alias = "crop"
    default_suffix = "crop"


class ExtractStep(Step):
    """fake extract: block means as closure phases"""

    class_alias = "extract"
    default_suffix = "rawoi"
    spec = (Param("delay", float, 0.0, "seconds to sleep (to make runs measurable)"),
            Param("die_outside", int, 0, "kill any process but the one with this id (to "
                  "test lost workers; 0: never)"))

    def process(self, exposure):
        if self.die_outside and os.getpid() != self.die_outside:
            os._exit(9)
        time.sleep(self.delay)
        blocks = exposure.sci.reshape(exposure.nints, NCP, -1).astype(np.float64)
        cp = blocks.mean(axis=(0, 2))
        header = exposure.meta.header.copy()
        return FakeObs(cp, np.full(NCP, 0.5), exposure.meta.filter, header,
                       exposure.meta.filename)


class ClipStep(Step):
    """fake clip: pass through (its product is the exposure's "oi")"""

    class_alias = "clip"
    default_suffix = "oi"

    def process(self, obs):
        return obs


class CalibrateStep(Step):
    """fake calibrate: science CP minus the mean calibrator CP; with no calibrator, as the
    real step, the science CP flagged CALSTAT = UNCALIBRATED (saved as ``_uncaloi``)"""

    class_alias = "calibrate"
    default_suffix = "caloi"

    def output_path(self, product, suffix=None):
        return calibrate_output_path(self, product, suffix)

    def process(self, pair):
        sci, cals = pair
        header = sci.header.copy()
        if not cals:
            header["CALSTAT"] = "UNCALIBRATED"
            header.setdefault("CALREASN", "no calibrator given")
            return FakeObs(sci.cp, sci.cp_err, sci.filter, header, sci.filename)
        header["CALSTAT"] = "CALIBRATED"
        header.remove("CALREASN", ignore_missing=True)
        mean = np.mean([c.cp for c in cals], axis=0)
        err = np.sqrt(sci.cp_err ** 2 + np.mean([c.cp_err for c in cals], axis=0) ** 2 / len(cals))
        return FakeObs(sci.cp - mean, err, sci.filter, header, sci.filename)


class FitStep(Step):
    """fake fit: off"""

    class_alias = "fit"
    spec = ()

    def process(self, obs):
        return obs


class FakePipeline(Pipeline):
    class_alias = "pipeline"
    step_defs = {"badpix": BadPixStep, "crop": CropStep, "extract": ExtractStep,
                 "clip": ClipStep, "calibrate": CalibrateStep, "fit": FitStep}


def build_pipeline(config):
    config = dict(config)
    steps = dict(config.get("steps", {}))
    steps["fit"] = {"skip": True, **steps.get("fit", {})}
    config["steps"] = steps
    return FakePipeline(config)


def run_exposure(pipeline, path):
    product = read_calints(path)
    for alias in EXPOSURE_STEPS:
        product = pipeline.steps[alias].run(product)
    return product


def load_exposure_product(path):
    return read_fake(path)


def calibrate(pipeline, science, calibrators):
    product = pipeline.steps["calibrate"].run((science[1], [p for _, p in calibrators]))
    return GroupSummary(product.filter, "all", float(np.sqrt(np.mean(product.cp ** 2))))
