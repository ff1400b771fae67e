"""Learning an instrument model from calibrator exposures, start to finish.

:func:`learn_model` reads the calibrators (point sources, one filter), cuts each around
its star with its pixel noise (:func:`ami3.forward.fit.images_from_exposure`), fits the
shared instrument parameters and one set of pupil phases per exposure by L-BFGS
(:func:`ami3.forward.fit.fit_model`), first the pupil phases alone (the ideal mask's
residuals, CHI2RED0), then everything named in ``free`` (CHI2RED1), and writes the
``*_instmodel.fits`` (:mod:`ami3.forward.model_file`) with the training files named.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ami3.errors import InputDataError

log = logging.getLogger(__name__)

__all__ = ["LearnResult", "learn_model", "parameter_rows"]


@dataclass
class LearnResult:
    """What :func:`learn_model` made: the model, its file, and the training fit's
    chi2_red with the ideal mask (pupil phases fitted) and with the model."""

    model: object
    path: Path | None
    chi2_red_ideal: float
    chi2_red_model: float
    seconds: float
    inputs: tuple[str, ...]
    sets: list
    nuisances: list
    #: per exposure: (data, ideal-mask model, learned model, sigma), each (n, n), the
    #: first image of the set (the mean image in "mean" mode)
    images: list = None


def learn_model(paths: list[str | os.PathLike], out: str | os.PathLike | None = None, *,
                free: tuple[str, ...] | None = None, radius: int = 16, mode: str = "mean",
                n_wavelengths: int = 5, max_seconds: float = float("inf"), max_iter: int = 600,
                overwrite: bool = False) -> LearnResult:
    """Fit an instrument model to calibrator calints ``paths`` (one filter, NRM) and write
    it to ``out`` (None: not written). ``free``: parameter families to fit (default
    :data:`ami3.forward.fit.DEFAULT_FREE`); ``mode``: "mean" (each exposure's mean image)
    or "ints" (every integration, with its own shift and flux). One-line InputDataError
    naming the file for calibrators that cannot constrain it. The fit stops after
    ``max_iter`` evaluations (deterministic); a finite ``max_seconds`` stops it earlier, and
    the model then depends on the machine's speed."""
    import time

    from ami3.datamodels.calints import read_calints
    from ami3.forward.fit import DEFAULT_FREE, fit_model, images_from_exposure
    from ami3.forward.model import InstrumentModel
    from ami3.forward.model_file import save_model

    if not paths:
        raise InputDataError("no calibrator exposures to learn the instrument model from")
    t0 = time.perf_counter()
    exposures = [read_calints(p) for p in paths]
    first = exposures[0].meta
    for e in exposures[1:]:
        if str(e.meta.filter).upper() != str(first.filter).upper():
            raise InputDataError(f"{e.meta.filename}: FILTER {e.meta.filter} differs from "
                                 f"{first.filename}'s {first.filter}; one model per filter")
    model = InstrumentModel(first.filter, n_exposures=len(exposures),
                            n_wavelengths=n_wavelengths,
                            pixel_scale_mas=tuple(float(s) for s in first.pixel_scale))
    sets = [images_from_exposure(e, model, exposure=i, radius=radius, mode=mode)
            for i, e in enumerate(exposures)]
    ideal, nuis = fit_model(model, sets, free=("piston", "tilt"), max_iter=max_iter,
                            max_seconds=max_seconds / 3)
    before = _first_images(model, sets, nuis)
    res, nuis = fit_model(model, sets, free=DEFAULT_FREE if free is None else free,
                          max_iter=max_iter, max_seconds=max_seconds, nuisances=nuis)
    after = _first_images(model, sets, nuis)
    images = [(s.images[0].numpy(), b, a, np.sqrt(s.variance[0].numpy()) * (
        s.weight[0].numpy() > 0)) for s, b, a in zip(sets, before, after, strict=True)]
    inputs = tuple(str(p) for p in paths)
    path = None
    if out is not None:
        path = save_model(model, out, inputs=inputs, chi2_red=(ideal.chi2_red, res.chi2_red),
                          overwrite=overwrite)
        log.info("wrote %s (training chi2_red %.3f with the ideal mask, %.3f with the model)",
                 path, ideal.chi2_red, res.chi2_red)
    return LearnResult(model, path, ideal.chi2_red, res.chi2_red, time.perf_counter() - t0,
                       inputs, sets, nuis, images)


def _first_images(model, sets, nuis) -> list[np.ndarray]:
    import torch

    with torch.no_grad():
        return [p.render(model, s)[0].numpy() for s, p in zip(sets, nuis, strict=True)]


def parameter_rows(model) -> list[tuple[str, str, str]]:
    """(family, value(s), unit) rows of the shared parameters, for tables and plots."""
    from ami3.forward.model import PARAMETERS, PER_EXPOSURE

    rows = []
    for name, spec in PARAMETERS.items():
        if name in PER_EXPOSURE or name == "flat":
            continue
        v = np.atleast_1d(model.value(name).detach().cpu().numpy()).ravel()
        txt = " ".join(f"{x:.4g}" for x in v[:8]) + (" ..." if v.size > 8 else "")
        rows.append((name, txt, spec.unit))
    return rows
