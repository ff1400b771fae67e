"""What went into a simulated exposure: the truth the tests compare against."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ami3.simulate.detector import Defects
from ami3.simulate.params import SimParams
from ami3.simulate.scene import SourceTruth

__all__ = ["SimTruth"]


@dataclass(frozen=True)
class SimTruth:
    """What went into an exposure (all pixel positions 0-based, x = column, y = row).

    Attributes
    ----------
    params : SimParams
        Every input parameter (seeds included).
    sources : tuple of SourceTruth
        The primary (index 0) and the companions, detector positions before jitter.
    pa_aper : float
        ROLL_REF + V3I_YANG, degrees.
    pistons_nm : (nholes,) float; tilts_nm : (nholes, 2) float
        Total (static + drift) per-hole wavefront errors, nm, in the detector frame.
    jitter_px : (nints, 2) float
        Per-integration pointing offsets (dx, dy), pixels.
    defects : Defects
        Bad/hot pixels and cosmic-ray hits.
    """

    params: SimParams
    sources: tuple[SourceTruth, ...]
    pa_aper: float
    pistons_nm: np.ndarray
    tilts_nm: np.ndarray
    jitter_px: np.ndarray
    defects: Defects

    @property
    def star_xy(self) -> tuple[float, float]:
        """Primary position (x, y) pixels, before jitter."""
        return self.sources[0].x, self.sources[0].y
