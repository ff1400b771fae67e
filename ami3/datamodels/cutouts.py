"""The crop step's product: square cut-outs of an exposure and its CENTRES table.

Where to cut is the science's (``ami3.core.centring.plan_cuts``, a ``CutPlan``: x0, y0
(nints,) int, the array index of each cut's pixel [0, 0]; dx, dy (nints,) float, the PSF
centre minus the cut's centre pixel, index ``size // 2``; ``size``); this module cuts
(in memory, or block by block from a file-backed cube) and writes and reads the CENTRES
table that carries the plan to the extraction.
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from ami3.datamodels.streaming import IntegrationCube, is_lazy

if TYPE_CHECKING:
    from astropy.table import Table

    from ami3.core.centring import CutPlan
    from ami3.datamodels.calints import Exposure


def cut(cube: np.ndarray, plan: CutPlan) -> np.ndarray:
    """Cut-outs (nints, size, size) of a (nints, ny, nx) cube following ``plan``."""
    s = plan.size
    if np.all(plan.x0 == plan.x0[0]) and np.all(plan.y0 == plan.y0[0]):
        x0, y0 = int(plan.x0[0]), int(plan.y0[0])
        return np.ascontiguousarray(cube[:, y0:y0 + s, x0:x0 + s])
    out = np.empty((cube.shape[0], s, s), dtype=cube.dtype)
    for i, (x0, y0) in enumerate(zip(plan.x0, plan.y0, strict=True)):
        out[i] = cube[i, y0:y0 + s, x0:x0 + s]
    return out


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


def cut_centres(exposure: Exposure) -> np.ndarray | None:
    """PSF centres (nints, 2) (cx, cy) of a cut exposure, pixels from its centre
    ((n - 1) / 2), from the crop step's CENTRES (DX, DY from index size // 2); None
    without a CENTRES table that fits the exposure."""
    table = exposure.tables.get("CENTRES")
    if table is None or not {"DX", "DY"} <= set(table.colnames) or len(table) != exposure.nints:
        return None
    ny, nx = exposure.sci.shape[1:]
    return np.column_stack([np.asarray(table["DX"], float) + (nx // 2 - (nx - 1) / 2),
                            np.asarray(table["DY"], float) + (ny // 2 - (ny - 1) / 2)])


class CutCube(IntegrationCube):
    """The cut-outs of a file-backed cube, cut block by block when read (``cut``)."""

    def __init__(self, cube, plan: CutPlan) -> None:
        self.cube, self.plan, self.dtype = cube, plan, cube.dtype
        self.shape = (cube.shape[0], plan.size, plan.size)

    def _read(self, i0: int, i1: int) -> np.ndarray:
        if i1 <= i0:
            return np.empty((0, self.plan.size, self.plan.size), self.dtype)
        p, sl = self.plan, slice(i0, i1)
        x0, y0, s = p.x0[sl], p.y0[sl], p.size
        if (hasattr(self.cube, "section") and np.all(x0 == x0[0])
                and np.all(y0 == y0[0])):  # one window for the block: convert only the cut
            ys, xs = int(y0[0]), int(x0[0])
            return self.cube.section(i0, i1, slice(ys, ys + s), slice(xs, xs + s))
        sub = replace(p, x0=x0, y0=y0, dx=p.dx[sl], dy=p.dy[sl])
        return cut(np.asarray(self.cube[sl]), sub)

    def columns(self, p0: int, p1: int) -> np.ndarray:
        """Pixels ``p0:p1`` of the flattened cut-outs, (nints, p1 - p0), cut 256 integrations at a
        time."""
        n = self.shape[0]
        return np.concatenate([self[i0:i0 + 256].reshape(min(n, i0 + 256) - i0, -1)[:, p0:p1]
                               for i0 in range(0, n, 256)])


def _cut(cube, plan: CutPlan):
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
