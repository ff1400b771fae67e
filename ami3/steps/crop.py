"""The ``crop`` step: measure each integration's PSF centre and cut a square around it."""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from ami3._lazy import lazy_function
from ami3.core.cubes import chunks
from ami3.core.names import CENTRING_METHODS
from ami3.datamodels.streaming import IntegrationCube, is_lazy
from ami3.errors import InputDataError, ProcessingError
from ami3.stpipe import Param, Step

if TYPE_CHECKING:  # the science (torch) is imported when a step runs
    from astropy.table import Table

    from ami3.core.centring import CutPlan
    from ami3.datamodels.calints import Exposure

#: How far (pixels) the centres may wander before a single cut is worth a warning.
DRIFT_WARN_PX = 0.5


def centres_table(plan: CutPlan, x: np.ndarray, y: np.ndarray, origin: tuple[int, int],
                  method: str) -> Table:
    """The CENTRES table: cut positions and residual offsets per integration.

    INT is the 0-based cube plane; X0, Y0 the SUB80 position of the cut's pixel [0, 0]
    (= the product's origin); DX, DY the PSF centre minus the cut's centre pixel, which is
    index ``size // 2`` on each axis; XCEN, YCEN the measured centre in SUB80 pixels.
    """
    from astropy.table import Table

    table = Table()
    table["INT"] = np.arange(len(x), dtype=np.int32)
    table["X0"] = (plan.x0 + origin[0]).astype(np.int32)
    table["Y0"] = (plan.y0 + origin[1]).astype(np.int32)
    table["DX"], table["DY"] = plan.dx, plan.dy
    table["XCEN"], table["YCEN"] = x + origin[0], y + origin[1]
    for name in ("X0", "Y0", "DX", "DY", "XCEN", "YCEN"):
        table[name].unit = "pixel"
    table.meta.update({"CUTSIZE": plan.size, "CENTPIX": plan.centre_index, "CENTMETH": method})
    return table


class CutCube(IntegrationCube):
    """The cut-outs of a file-backed cube, cut block by block when read (``cut``)."""

    def __init__(self, cube, plan: CutPlan) -> None:
        self.cube, self.plan, self.dtype = cube, plan, cube.dtype
        self.shape = (cube.shape[0], plan.size, plan.size)

    def _read(self, i0: int, i1: int) -> np.ndarray:
        from ami3.core.centring import CutPlan, cut

        if i1 <= i0:
            return np.empty((0, self.plan.size, self.plan.size), self.dtype)
        p, sl = self.plan, slice(i0, i1)
        x0, y0, s = p.x0[sl], p.y0[sl], p.size
        if (hasattr(self.cube, "section") and np.all(x0 == x0[0])
                and np.all(y0 == y0[0])):  # one window for the block: convert only the cut
            ys, xs = int(y0[0]), int(x0[0])
            return self.cube.section(i0, i1, slice(ys, ys + s), slice(xs, xs + s))
        sub = CutPlan(x0=x0, y0=y0, dx=p.dx[sl], dy=p.dy[sl], size=s)
        return cut(np.asarray(self.cube[sl]), sub)

    def columns(self, p0: int, p1: int) -> np.ndarray:
        """Pixels ``p0:p1`` of the flattened cut-outs, (nints, p1 - p0), cut 256 integrations at a
        time."""
        return np.concatenate([self[sl].reshape(sl.stop - sl.start, -1)[:, p0:p1]
                               for sl in chunks(self.shape[0], 256)])


def _cut(cube, plan: CutPlan):
    from ami3.core.centring import cut

    return CutCube(cube, plan) if is_lazy(cube) else cut(cube, plan)


def cropped_exposure(exposure: Exposure, plan: CutPlan, table: Table) -> Exposure:
    """A new Exposure holding the cut-outs, with origin, CRPIX and tables updated."""
    x0, y0 = int(plan.x0[0]), int(plan.y0[0])
    sci_header = exposure.meta.sci_header.copy()
    for key, shift in (("CRPIX1", x0), ("CRPIX2", y0)):
        if key in sci_header and np.all(plan.x0 == plan.x0[0]) and np.all(plan.y0 == plan.y0[0]):
            sci_header[key] = float(sci_header[key]) - shift
    meta = replace(exposure.meta, header=exposure.meta.header.copy(), sci_header=sci_header)
    tables = exposure.tables | {"CENTRES": table}  # a file's unread tables stay unread
    return exposure.replace(
        sci=_cut(exposure.sci, plan), dq=_cut(exposure.dq, plan), meta=meta, tables=tables,
        err=None if exposure.err is None else _cut(exposure.err, plan),
        origin=(exposure.origin[0] + x0, exposure.origin[1] + y0))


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

