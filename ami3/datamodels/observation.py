"""What the OIFITS writer needs to know about an exposure, shared by the observables and
their OIFITS conversion (a module of its own, so neither imports the other back)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ami3.instrument import PIXEL_SCALE_MAS

#: EXTNAME of the extraction's response to off-centre sources (every ami3 extraction), carried
#: from rawoi to oi and caloi (``ami3.modelling.response.ProductResponse`` reads it).
RESPONSE_EXTNAME = "AMI3_RESPONSE"


@dataclass
class ObservationInfo:
    """What the OIFITS writer needs to know about the exposure (from ``ExposureMeta``).

    target : target name; ra, dec : deg; mjd : exposure start/mid (MJD); int_time : s per
    integration; filter : NIRISS filter name; is_psf : calibrator flag; pa_aper : deg;
    pixel_scale : (x, y) mas/pixel; date_obs : ISO date; program, observation : strings.
    """

    target: str = ""
    ra: float = float("nan")
    dec: float = float("nan")
    mjd: float = float("nan")
    int_time: float = 0.0
    filter: str = ""
    is_psf: bool = False
    pa_aper: float = 0.0
    pixel_scale: tuple[float, float] = PIXEL_SCALE_MAS
    date_obs: str = ""
    program: str = ""
    observation: str = ""

    @classmethod
    def from_meta(cls, meta: Any) -> "ObservationInfo":
        """From an ``ami3.datamodels.calints.ExposureMeta`` (duck-typed)."""
        int_time = float(getattr(meta, "tframe", 0.0)) * max(int(getattr(meta, "ngroups", 1)), 1)
        return cls(target=meta.target, ra=float(meta.ra), dec=float(meta.dec),
                   mjd=float(meta.mjd), int_time=int_time, filter=meta.filter,
                   is_psf=bool(meta.is_psf), pa_aper=float(meta.pa_aper),
                   pixel_scale=tuple(float(s) for s in meta.pixel_scale),
                   date_obs=str(meta.date_obs), program=str(getattr(meta, "program", "")),
                   observation=str(getattr(meta, "observation", "")))


__all__ = ["RESPONSE_EXTNAME", "ObservationInfo"]
