"""The ``crop`` step: measure each integration's PSF centre and cut a square around it."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ami3._lazy import lazy_function
from ami3.core.names import CENTRING_METHODS
from ami3.errors import InputDataError, ProcessingError
from ami3.stpipe import Param, Step

if TYPE_CHECKING:  # the science (torch) is imported when a step runs
    from ami3.datamodels.calints import Exposure

#: How far (pixels) the centres may wander before a single cut is worth a warning.
DRIFT_WARN_PX = 0.5


class CropStep(Step):
    """Find each integration's PSF centre (~1e-3 pixel) and cut a ``size`` square round it.

    By default one cut (around the median centre) serves every integration: JWST's
    pointing is stable to a few mas, and a single cut keeps the same detector pixels in
    every frame (no one-pixel flips between frames when the centre sits near a pixel edge,
    identical windows for frame averaging); the per-integration sub-pixel offsets go to
    CENTRES for the extraction to remove as tip/tilt. A spread of centres over 0.5 pixel
    is logged as a warning. With ``per_integration`` the product's ``origin`` (and CRPIX)
    is that of integration 0; CENTRES X0/Y0 hold every integration's own cut.
    """

    class_alias = "crop"
    default_suffix = "crop"
    input_loader = staticmethod(lazy_function("ami3.datamodels.calints:read_calints"))
    spec = (
        Param("size", int, 69, "side of the cut-out square, pixels (the PSF centre pixel "
              "lands on index size // 2)", bounds=(8, 80)),
        Param("method", str, "fourier", "centring method: windowed Fourier phase slope or "
              "windowed centroid", choices=CENTRING_METHODS),
        Param("per_integration", bool, False, "cut each integration around its own centre "
              "instead of one cut around the median centre"),
        Param("n_iter", int, 4, "Newton iterations of the centring window on the mean frame",
              bounds=(1, 20)),
        Param("window_sigma", float, None, "Gaussian window sigma for centring, pixels "
              '("" = 0.8 lambda / hole width)', bounds=(2.0, 80.0), nullable=True),
        Param("chunk", int, 256, "integrations centred together (memory grows with it, not "
              "with NINTS)", bounds=(1, 100000)),
    )

    def process(self, exposure: Exposure) -> Exposure:
        """Find the PSF centre of each integration and cut ``size`` x ``size`` pixels around
        the median centre (each its own with ``per_integration``); returns the cropped
        exposure with its CENTRES table."""
        from ami3.core.centring import find_centres, plan_cuts
        from ami3.datamodels.cutouts import centres_table, cropped_exposure

        name = exposure.meta.filename
        try:
            centres = find_centres(exposure.sci, filter_name=exposure.meta.filter,
                                   pixel_scale_mas=exposure.meta.pixel_scale,
                                   method=self.method, window_sigma=self.window_sigma,
                                   n_iter=self.n_iter, chunk=self.chunk,
                                   progress=self.progress)
        except ValueError as exc:
            raise InputDataError(f"{name}: cannot centre ({exc})") from None
        stuck = ~centres.converged if centres.failed is None else (
            ~centres.converged & ~centres.failed)  # empty frames are reported as such
        if stuck.any():
            self.log.warning("%s: centring did not converge in %d of %d integrations",
                             name, int(stuck.sum()), len(centres.x))
        try:
            plan = plan_cuts(centres.x, centres.y, self.size, exposure.sci.shape[1:],
                             per_integration=self.per_integration)
        except ProcessingError as exc:
            raise ProcessingError(f"{name}: {exc}") from None
        spread = max(np.ptp(centres.x), np.ptp(centres.y))
        if not self.per_integration and spread > DRIFT_WARN_PX:
            self.log.warning("%s: centres span %.2f pixels over the exposure; consider "
                             "per_integration = true", name, spread)
        self.log.info("%s: centre (%.3f, %.3f) +- (%.3f, %.3f) px (SUB80), %d-pixel cut at "
                      "(%d, %d)", name, np.median(centres.x) + exposure.origin[0],
                      np.median(centres.y) + exposure.origin[1], np.std(centres.x),
                      np.std(centres.y), self.size, plan.x0[0] + exposure.origin[0],
                      plan.y0[0] + exposure.origin[1])
        table = centres_table(plan, centres.x, centres.y, exposure.origin, centres.method)
        return cropped_exposure(exposure, plan, table)

