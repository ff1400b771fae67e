"""Fitting the instrument model to calibrator images by autograd (L-BFGS).

The data of an exposure are either its mean image with the per-pixel variance of that
mean estimated from the scatter of the integrations (``mode="mean"``), or every
integration with the per-pixel variance of one integration (``mode="ints"``, with a
sub-pixel shift and a flux per integration). The objective is the noise-weighted
chi-square over the pixels within ``radius`` of the star, plus a weak Gaussian prior
(variance 1 / ``prior`` on every raw parameter, in steps of the :data:`PARAMETERS` scale) that
only matters along directions the images do not constrain (e.g. a common scaling of the
hole positions against the pixel scale).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ami3.datamodels.calints import Exposure, exposure_pointing
from ami3.errors import InputDataError
from ami3.forward.model import PER_EXPOSURE, InstrumentModel
from ami3.forward.optics import Grid
from ami3.instrument import DQ, GAIN, READ_NOISE_E
from ami3.instrument.filters import FILTERS

log = logging.getLogger(__name__)

__all__ = ["ImageSet", "FitResult", "electrons_per_unit", "images_from_exposure", "fit_model",
           "chi_square", "MIN_INTEGRATIONS", "DEFAULT_FREE"]

#: Fewer integrations than this cannot give a per-pixel noise estimate worth weighting by.
MIN_INTEGRATIONS = 5
#: What a full fit frees by default (the flat field only with several pointings).
DEFAULT_FREE = ("hole_offset", "hole_width", "hole_amp", "band", "pixel_scale", "rotation",
                "jitter", "ipc", "intrapixel", "cm", "piston", "tilt")
#: Starting raw value of the jitter (0.01 px): at exactly zero its gradient vanishes.
_JITTER_START = 1.0


@dataclass
class ImageSet:
    """The images of one exposure prepared for fitting.

    images, variance : (b, n, n) float64 tensors, data unit (DN/s); weight (b, n, n) 1/var
        where usable, 0 elsewhere
    grid : the data box; exposure : index of the model's pupil-phase set
    electrons_per_unit : GAIN x EFFINTTM (= NGROUPS x TFRAME): e- per DN/s at the end of
        an integration; ngroups : groups per integration (charge migration up the ramp)
    """

    name: str
    images: torch.Tensor
    variance: torch.Tensor
    weight: torch.Tensor
    grid: Grid
    exposure: int
    electrons_per_unit: float
    filter_name: str
    ngroups: int = 1
    pointing: tuple[float, float] = (float("nan"), float("nan"))
    mode: str = "mean"

    @property
    def n_data(self) -> int:
        """Number of pixels with a positive weight (the fitted data points)."""
        return int((self.weight > 0).sum())


def _check_exposure(exp: Exposure, model: InstrumentModel) -> None:
    name, meta = exp.filename, exp.meta
    if str(meta.pupil).strip().upper() != "NRM":
        raise InputDataError(f"{name}: PUPIL is {meta.pupil!r}; the instrument model needs NRM")
    filt = str(meta.filter).strip().upper()
    if filt not in FILTERS:
        raise InputDataError(f"{name}: FILTER {meta.filter!r} is no AMI filter "
                             f"({', '.join(FILTERS)})")
    if filt != model.filter_name:
        raise InputDataError(f"{name}: FILTER is {filt} but the instrument model is for "
                             f"{model.filter_name}")
    if exp.nints < MIN_INTEGRATIONS:
        raise InputDataError(f"{name}: only {exp.nints} integration(s); the instrument model "
                             f"needs at least {MIN_INTEGRATIONS} to estimate the pixel noise")


def electrons_per_unit(exp: Exposure) -> float:
    """e- per DN/s at the end of an integration: GAIN x EFFINTTM (NGROUPS x TFRAME)."""
    tint = float(exp.meta.sci_header.get(
        "EFFINTTM", exp.header.get("EFFINTTM", exp.meta.ngroups * exp.meta.tframe)))
    return GAIN * tint


def images_from_exposure(exp: Exposure, model: InstrumentModel, *, exposure: int = 0,
                         radius: int = 21, mode: str = "mean") -> ImageSet:
    """Cut the box of ``radius`` pixels around the star and estimate the pixel noise.

    Pixels that are non-finite, DO_NOT_USE, exactly zero in the mean (the zeroed outskirts
    of the 1093 files) or farther than ``radius`` from the brightest pixel get no weight.
    InputDataError (one line naming the file) for a wrong pupil or filter, too few
    integrations, or saturated pixels near the star.
    """
    if mode not in ("mean", "ints"):
        raise ValueError(f"mode must be 'mean' or 'ints', got {mode!r}")
    _check_exposure(exp, model)
    sci = np.asarray(exp.sci, dtype=np.float64)
    dq = np.asarray(exp.dq)
    good = np.isfinite(sci) & ((dq & np.uint32(DQ.DO_NOT_USE)) == 0)
    data = np.where(good, sci, 0.0)
    nvalid = good.sum(0)
    mean = data.sum(0) / np.maximum(nvalid, 1)
    py, px = np.unravel_index(np.argmax(np.where(nvalid >= MIN_INTEGRATIONS, mean, -np.inf)),
                              mean.shape)
    ny, nx = mean.shape
    r = min(int(radius), py, px, ny - 1 - py, nx - 1 - px)
    box = (slice(py - r, py + r + 1), slice(px - r, px + r + 1))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    sat = (dq[(slice(None),) + box] & np.uint32(DQ.SATURATED)) != 0
    inside = yy**2 + xx**2 <= r * r
    if np.any(sat[:, inside]):
        n = int(np.any(sat, axis=0)[inside].sum())
        raise InputDataError(f"{exp.filename}: {n} pixel(s) within {r} pixels of the star are "
                             "flagged SATURATED; the instrument model cannot use this exposure")
    d, g = data[(slice(None),) + box], good[(slice(None),) + box]
    k = nvalid[box]
    m = mean[box]
    var1 = (np.where(g, (d - m) ** 2, 0.0).sum(0) / np.maximum(k - 1, 1))
    epu = electrons_per_unit(exp)
    floor = (READ_NOISE_E / epu) ** 2  # one read's noise, DN/s squared
    var1 = np.maximum(var1, floor)
    usable = inside & (k >= MIN_INTEGRATIONS) & (m != 0.0)
    if mode == "mean":
        images, var = m[None], (var1 / np.maximum(k, 1))[None]
        weight = np.where(usable, 1.0 / var, 0.0)
    else:
        images, var = d, np.broadcast_to(var1, d.shape).copy()
        weight = np.where(usable[None] & g, 1.0 / var, 0.0)
    tt = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float64)  # noqa: E731
    return ImageSet(exp.filename, tt(images), tt(var), tt(weight),
                    Grid(int(px - r), int(py - r), 2 * r + 1, model.oversample), exposure, epu,
                    str(exp.meta.filter).upper(), int(exp.meta.ngroups),
                    exposure_pointing(exp.header), mode)


@dataclass
class FitResult:
    """Outcome of :func:`fit_model`."""

    chi2: float
    n_data: int
    n_params: int
    seconds: float
    evaluations: int
    centres: list[np.ndarray]
    fluxes: list[np.ndarray]
    shifts: list[np.ndarray | None]
    history: list[float] = field(default_factory=list)

    @property
    def chi2_red(self) -> float:
        """chi2 per degree of freedom (data points less fitted parameters)."""
        return self.chi2 / max(self.n_data - self.n_params, 1)


class _ImageParams(torch.nn.Module):
    """Per-image nuisance parameters of one ImageSet: centre, log flux, shifts."""

    def __init__(self, s: ImageSet, model: InstrumentModel):
        super().__init__()
        w = (s.weight > 0).to(s.images.dtype)
        img = (s.images * w).sum(0)
        yy, xx = torch.meshgrid(torch.arange(s.grid.n, dtype=img.dtype),
                                torch.arange(s.grid.n, dtype=img.dtype), indexing="ij")
        c = torch.stack([(img * xx).sum() / img.sum() + s.grid.x0,
                         (img * yy).sum() / img.sum() + s.grid.y0])
        self.centre = torch.nn.Parameter(c.detach().clone())
        with torch.no_grad():
            unit = model.render(s.grid, self.centre, torch.ones(1, dtype=img.dtype),
                                exposure=s.exposure, electrons_per_unit=s.electrons_per_unit,
                                ngroups=s.ngroups)
            flux = (s.images * w).sum((1, 2)) / (unit * w).sum((1, 2)).clamp_min(1e-30)
        self.log_flux = torch.nn.Parameter(torch.log(flux.clamp_min(1e-30)))
        b = s.images.shape[0]
        self.shifts = torch.nn.Parameter(torch.zeros((b, 2), dtype=img.dtype)) \
            if s.mode == "ints" and b > 1 else None

    def render(self, model: InstrumentModel, s: ImageSet) -> torch.Tensor:
        sh = None if self.shifts is None else self.shifts - self.shifts.mean(0)
        flux = torch.exp(self.log_flux)
        # the charge migration depends on the absolute counts: the flux enters it
        return model.render(s.grid, self.centre, flux, exposure=s.exposure, shifts=sh,
                            electrons_per_unit=s.electrons_per_unit, ngroups=s.ngroups)


def chi_square(model: InstrumentModel, sets: list[ImageSet], nuis: list[_ImageParams]
               ) -> torch.Tensor:
    """Noise-weighted chi-square of the model against every image set."""
    total = 0.0
    for s, p in zip(sets, nuis, strict=True):
        r = s.images - p.render(model, s)
        total = total + (s.weight * r * r).sum()
    return total


def _free_parameters(model: InstrumentModel, free: tuple[str, ...]) -> list[torch.nn.Parameter]:
    unknown = set(free) - set(model.raw)
    if unknown:
        raise ValueError(f"unknown model parameters {sorted(unknown)}; known: {sorted(model.raw)}")
    if "flat" in free and model.flat_size == 0:
        raise ValueError("the model has no flat-field map (flat_size=0)")
    out = []
    for name, p in model.raw.items():
        p.requires_grad_(name in free)
        if name in free:
            out.append(p)
    return out


def _check_flat(sets: list[ImageSet], free: tuple[str, ...]) -> None:
    """A flat-field map needs the star at several places on the detector."""
    if "flat" not in free:
        return
    spots = {(round(float(s.grid.x0)), round(float(s.grid.y0)), round(p[0], 2), round(p[1], 2))
             for s in sets for p in [s.pointing]}
    if len(spots) < 2:
        raise InputDataError(f"{sets[0].name}: one pointing cannot constrain a flat field; "
                             "give exposures at two or more pointings or dithers")


def fit_model(model: InstrumentModel, sets: list[ImageSet], *,
              free: tuple[str, ...] = DEFAULT_FREE, max_iter: int = 200,
              max_seconds: float = float("inf"), prior: float = 0.01, log_every: int = 10,
              nuisances: list[_ImageParams] | None = None) -> tuple[FitResult, list]:
    """Fit the parameters named in ``free`` (and every image's centre and flux) by L-BFGS.

    Returns the result and the per-image parameter modules (to continue a fit). Progress
    (chi-square, evaluations, seconds) goes to the log every ``log_every`` evaluations.
    """
    if not sets:
        raise ValueError("no image sets to fit")
    for s in sets:
        if s.filter_name != model.filter_name:
            raise InputDataError(f"{s.name}: FILTER is {s.filter_name} but the instrument "
                                 f"model is for {model.filter_name}")
        if s.exposure >= model.n_exposures:
            raise ValueError(f"{s.name}: exposure index {s.exposure} but the model has "
                             f"{model.n_exposures} pupil-phase sets")
    _check_flat(sets, free)
    if "jitter" in free and float(model.raw["jitter"].abs()) < 1e-6:
        with torch.no_grad():
            model.raw["jitter"].fill_(_JITTER_START)
    params = _free_parameters(model, free)
    nuis = nuisances or [_ImageParams(s, model) for s in sets]
    for p in nuis:
        params += [q for q in p.parameters()]
    n_data = sum(s.n_data for s in sets)
    n_shared = sum(p.numel() for n, p in model.raw.items() if n in free and n not in PER_EXPOSURE)
    n_exp = sum(model.raw[n][0].numel() for n in PER_EXPOSURE if n in free) * \
        len({s.exposure for s in sets})
    n_params = n_shared + n_exp + sum(q.numel() for p in nuis for q in p.parameters())
    priors = [p for n, p in model.raw.items() if n in free]
    opt = torch.optim.LBFGS(params, lr=1.0, max_iter=20, history_size=30,
                            line_search_fn="strong_wolfe", tolerance_grad=1e-10,
                            tolerance_change=1e-12)
    history: list[float] = []
    t0 = time.perf_counter()

    def closure() -> torch.Tensor:
        opt.zero_grad()
        chi2 = chi_square(model, sets, nuis)
        loss = (chi2 + prior * sum((p * p).sum() for p in priors)) / n_data
        loss.backward()
        history.append(float(chi2.detach()))
        if log_every and len(history) % log_every == 0:
            log.info("instrument model fit: %d evaluations, chi2_red %.4g, %.1f s",
                     len(history), history[-1] / max(n_data - n_params, 1),
                     time.perf_counter() - t0)
        return loss

    if params:
        for _ in range(max(1, max_iter // 20)):
            before = len(history)
            opt.step(closure)
            if len(history) - before < 2 or time.perf_counter() - t0 > max_seconds:
                break
            if len(history) > 2 and abs(history[-2] - history[-1]) < 1e-9 * history[-1]:
                break
    with torch.no_grad():
        chi2 = float(chi_square(model, sets, nuis))
    for p in model.raw.values():
        p.requires_grad_(False)
    res = FitResult(chi2, n_data, n_params, time.perf_counter() - t0, len(history),
                    [p.centre.detach().numpy().copy() for p in nuis],
                    [torch.exp(p.log_flux).detach().numpy().copy() for p in nuis],
                    [None if p.shifts is None else p.shifts.detach().numpy().copy() for p in nuis],
                    history)
    log.info("instrument model fit: chi2_red %.4g over %d pixels, %d evaluations, %.1f s",
             res.chi2_red, n_data, res.evaluations, res.seconds)
    return res, nuis
