"""The ``badpix`` step: Fourier-power-minimisation bad-pixel correction (Ireland 2013).

Works on a square working window around the star (so the SUB80 edges and reference rows
play no part); pixels outside it are passed through. Output DQ: newly found outliers get
OUTLIER (16); corrected pixels keep their input bits (SCI is finite there); integrations
that cannot be corrected get DO_NOT_USE and NaN everywhere (the jwst convention) and
USABLE = False in ``BADPIX``, for frame selection downstream.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch
from astropy.table import Table
from scipy.ndimage import maximum_filter, uniform_filter

from ami3.core.badpix import (
    BadPixOptions,
    BadPixResult,
    bad_pixel_mask,
    correct_bad_pixels,
    null_region,
)
from ami3.core.robust import nanmedian0
from ami3.datamodels.calints import Exposure, read_calints
from ami3.errors import ConfigError, InputDataError
from ami3.instrument import DQ, GAIN, READ_NOISE_E, SUB80_REFERENCE_ROWS
from ami3.instrument.detector import AMI_BAD_BITS
from ami3.stpipe import Param, Step

_DQ_NAMES = tuple(m.name for m in DQ)


def window_slices(image: np.ndarray, size: int, first_row: int) -> tuple[slice, slice]:
    """Square window of side ``size`` round the brightest (5x5-smoothed) spot of ``image``.

    Rows below ``first_row`` (reference pixels) are excluded; the window is shifted to fit
    and shrunk when the frame is smaller.
    """
    ny, nx = image.shape
    size = min(size, ny - first_row, nx)
    smooth = uniform_filter(np.nan_to_num(image, nan=0.0), 5)
    smooth[:first_row] = -np.inf
    yc, xc = np.unravel_index(int(np.argmax(smooth)), smooth.shape)
    y0 = int(np.clip(yc - size // 2, first_row, ny - size))
    x0 = int(np.clip(xc - size // 2, 0, nx - size))
    return slice(y0, y0 + size), slice(x0, x0 + size)


def expected_noise(exposure: Exposure, win: tuple[slice, slice]) -> np.ndarray:
    """Per-pixel noise (ny, nx) DN/s in the window: median ERR, else a Poisson+read model.

    Missing ERR values (bad pixels) take the largest value of their 5x5 neighbourhood.
    """
    sci = exposure.sci[(slice(None),) + win].astype(float)
    if exposure.err is not None:
        err = exposure.err[(slice(None),) + win].astype(float)
        err = np.where(np.isfinite(err) & (err > 0), err, np.nan)
        var = nanmedian0(err ** 2)
    else:
        t = max(exposure.meta.ngroups, 1) * exposure.meta.tframe * GAIN
        level = nanmedian0(np.where(np.isfinite(sci), sci, np.nan))
        var = np.maximum(np.nan_to_num(level), 0.0) / t + (READ_NOISE_E / t) ** 2
    sigma = np.sqrt(var)
    missing = ~np.isfinite(sigma)
    if missing.any():
        near = maximum_filter(np.where(missing, 0.0, sigma), 5)
        fill = float(np.median(sigma[~missing])) if (~missing).any() else 1.0
        sigma = np.where(missing, np.where(near > 0, near, fill), sigma)
    return sigma


def badpix_table(result: BadPixResult, win: tuple[slice, slice], origin: tuple[int, int],
                 options: BadPixOptions) -> Table:
    """The BADPIX table: per-integration counts and usability."""
    table = Table()
    table["INT"] = np.arange(len(result.usable), dtype=np.int32)
    table["N_FLAGGED"] = result.n_flagged.astype(np.int32)
    table["N_CORRECTED"] = result.n_corrected.astype(np.int32)
    table["N_NEW"] = result.n_new.astype(np.int32)
    table["USABLE"] = result.usable.astype(bool)
    table.meta.update({"WINX0": win[1].start + origin[0], "WINY0": win[0].start + origin[1],
                       "WINSIZE": win[0].stop - win[0].start, "NSIGMA": options.n_sigma,
                       "NOISESCL": round(float(result.noise_scale), 4),
                       "NITER": result.n_iter})
    return table


def _dq_bits(names: list[str]) -> int:
    bits = 0
    for name in names:
        key = str(name).strip().upper()
        if key not in _DQ_NAMES:
            raise ConfigError(f"steps.badpix.dq_bits: unknown DQ flag {name!r}; known: "
                              f"{', '.join(_DQ_NAMES)}")
        bits |= int(DQ[key])
    return bits


def _device(name: str) -> torch.device:
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ConfigError(f"steps.badpix.device: {name!r} is not a torch device") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"steps.badpix.device: {name!r} asked for but CUDA is not available")
    return device


class BadPixStep(Step):
    """Correct flagged bad pixels and find unflagged ones by Fourier power minimisation."""

    class_alias = "badpix"
    default_suffix = "badpix"
    input_loader = staticmethod(read_calints)
    spec = (
        Param("dq_bits", list, [m.name for m in DQ if m & AMI_BAD_BITS], "DQ flags that "
              "mark a pixel bad (NaN pixels are always bad)", item=str),
        Param("threshold", float, 1e-3, "MTF level below which Fourier pixels are the null "
              "region", bounds=(1e-8, 0.5)),
        Param("dilate", int, 0, "grow the MTF support by this many Fourier pixels",
              bounds=(0, 10)),
        Param("n_sigma", float, 5.0, "detection threshold for new outliers, robust sigmas "
              "of the noise-normalised high-pass residual", bounds=(2.0, 1000.0)),
        Param("max_iter", int, 10, "detection / re-solve rounds at most (0: no detection)",
              bounds=(0, 100)),
        Param("window", int, 69, "side of the working window around the star, pixels",
              bounds=(16, 80)),
        Param("device", str, "cpu", "torch device (cpu, cuda, cuda:1, ...)"),
        Param("save_plots", bool, False, "write a before/after PNG of one integration"),
    )

    def process(self, exposure: Exposure) -> Exposure:
        name = exposure.meta.filename
        if not exposure.meta.filter:
            raise InputDataError(f"{name}: FILTER keyword absent; the null region needs it")
        first_row = max(0, SUB80_REFERENCE_ROWS - exposure.origin[1])
        win = window_slices(nanmedian0(exposure.sci), self.window, first_row)
        region = null_region((win[0].stop - win[0].start, win[1].stop - win[1].start),
                             exposure.meta.pixel_scale, exposure.meta.filter,
                             threshold=self.threshold, dilate=self.dilate)
        cube = (slice(None),) + win
        options = BadPixOptions(n_sigma=self.n_sigma, max_iter=self.max_iter,
                                detect=self.max_iter > 0)
        bad = bad_pixel_mask(exposure.sci[cube], exposure.dq[cube], _dq_bits(self.dq_bits))
        sigma = expected_noise(exposure, win)
        result = correct_bad_pixels(exposure.sci[cube], bad, sigma, region, options,
                                    device=_device(self.device))
        product = self._product(exposure, result, win, sigma, options)
        self.log.info("%s: %d-pixel window at (%d, %d); |Z| = %.1f %% of the plane; "
                      "%d flagged, %d new, %d/%d integrations usable", name,
                      win[0].stop - win[0].start, win[1].start, win[0].start,
                      100 * region.fraction, int(result.n_flagged.sum()),
                      int(result.n_new.sum()), int(result.usable.sum()), len(result.usable))
        if self.save_plots:
            self._plot(exposure.sci[cube], result, name)
        return product

    def _product(self, exposure: Exposure, result: BadPixResult, win: tuple[slice, slice],
                 sigma: np.ndarray, options: BadPixOptions) -> Exposure:
        cube = (slice(None),) + win
        sci, dq = exposure.sci.copy(), exposure.dq.copy()
        sci[cube] = result.images
        dq[cube] |= np.where(result.new, np.uint32(DQ.OUTLIER), np.uint32(0))
        dq[~result.usable] |= np.uint32(DQ.DO_NOT_USE)
        sci[~result.usable] = np.nan  # DO_NOT_USE pixels are NaN (jwst convention)
        err = None
        if exposure.err is not None:
            err = exposure.err.copy()
            fixed = (result.bad | result.new) & result.usable[:, None, None]
            err[cube] = np.where(fixed, sigma[None] * result.inflation, err[cube])
            err[~result.usable] = np.nan
        meta = replace(exposure.meta, header=exposure.meta.header.copy(),
                       sci_header=exposure.meta.sci_header.copy())
        tables = {**exposure.tables,
                  "BADPIX": badpix_table(result, win, exposure.origin, options)}
        return exposure.replace(sci=sci, err=err, dq=dq, meta=meta, tables=tables)

    def _plot(self, window: np.ndarray, result: BadPixResult, name: str) -> None:
        from ami3.plotting.badpix import plot_badpix

        counts = (result.bad | result.new).sum(axis=(1, 2)) * result.usable
        i = int(np.argmax(counts)) if counts.any() else 0
        path = plot_badpix(window[i], result.images[i], result.bad[i], result.new[i],
                           self.plot_path(f"badpix_int{i}"), title=f"{name}: integration {i}")
        self.log.info("wrote %s", path)
