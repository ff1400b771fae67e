"""Scenes: point sources placed on the sky, and extended-source visibilities.

Sky placement follows the project convention (ami-facts, :mod:`ami3.instrument`):
a companion at separation ``sep`` (mas) and PA ``pa`` (deg east of north) has
(dRA, dDec) = sep * (sin pa, cos pa) and lands on the detector at
``sky_to_detector(dRA, dDec, aperture_pa(roll, v3i_yang), pixel_scale)`` pixels from the
primary, i.e. theta_det = atan2(-dx, dy) = PA - PA_APER with PA_APER = ROLL_REF + V3I_YANG.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ami3.instrument import aperture_pa, sky_to_detector
from ami3.instrument.orientation import sep_pa_to_radec

__all__ = ["EXTENDED_KINDS", "SCENE_KINDS", "SourceTruth", "extended_visibility", "place_sources"]

#: Scene kinds accepted by the simulator.
SCENE_KINDS = frozenset({"point", "binary", "multiple", "disk", "gaussian", "ring"})
#: Kinds whose primary is an extended source (convolution of the PSF).
EXTENDED_KINDS = frozenset({"disk", "gaussian", "ring"})


@dataclass(frozen=True)
class SourceTruth:
    """One point source of a scene (the primary is index 0).

    Attributes
    ----------
    x, y : float
        Position on the detector, pixels (0-based, x = column), before jitter.
    flux_fraction : float
        Fraction of the scene's photons.
    sep_mas, pa_deg, dmag : float
        Sky offset from the primary and magnitude difference (0, 0, 0 for the primary).
    """

    x: float
    y: float
    flux_fraction: float
    sep_mas: float
    pa_deg: float
    dmag: float


def place_sources(
    primary_xy: tuple[float, float], companions: tuple[tuple[float, float, float], ...],
    roll_deg: float, v3i_yang_deg: float, pixel_scale: tuple[float, float],
) -> tuple[SourceTruth, ...]:
    """Detector positions and flux fractions of the primary and its companions.

    ``companions`` holds (sep_mas, pa_deg, dmag) triples; flux ratio 10**(-0.4 dmag)
    relative to the primary; the fractions sum to 1.
    """
    ratios = np.array([1.0] + [10.0 ** (-0.4 * c[2]) for c in companions])
    frac = ratios / ratios.sum()
    out = [SourceTruth(float(primary_xy[0]), float(primary_xy[1]), float(frac[0]), 0.0, 0.0, 0.0)]
    pa_aper = aperture_pa(roll_deg, v3i_yang_deg)
    for (sep, pa, dmag), f in zip(companions, frac[1:], strict=True):
        dra, ddec = sep_pa_to_radec(sep, pa)
        dx, dy = sky_to_detector(dra, ddec, pa_aper, pixel_scale)
        out.append(SourceTruth(float(primary_xy[0] + dx), float(primary_xy[1] + dy), float(f),
                               float(sep), float(pa), float(dmag)))
    return tuple(out)


def extended_visibility(
    kind: str, size_mas: float, fx: np.ndarray, fy: np.ndarray, *, ring_width_mas: float = 0.0,
) -> np.ndarray:
    """Normalised visibility (broadcast of fx, fy) of a circular extended source.

    Parameters
    ----------
    kind : {'disk', 'gaussian', 'ring'}
        Uniform disk of diameter ``size_mas``; circular Gaussian of FWHM ``size_mas``;
        uniform annulus of outer diameter ``size_mas`` and width ``ring_width_mas``
        (0: infinitely thin ring, J0).
    fx, fy : float arrays, cycles per mas
        Spatial frequencies on the sky (any orientation: the sources are circular).
    """
    rho = np.hypot(fx, fy)
    if kind == "gaussian":
        return np.exp(-((np.pi * size_mas * rho) ** 2) / (4.0 * np.log(2.0)))
    if kind == "disk":
        return _disk(size_mas, rho)
    if kind == "ring":
        outer = size_mas / 2.0
        inner = max(outer - ring_width_mas, 0.0)
        if ring_width_mas <= 0.0:
            from scipy.special import j0

            return j0(np.pi * size_mas * rho)
        return (outer**2 * _disk(2 * outer, rho) - inner**2 * _disk(2 * inner, rho)) / (
            outer**2 - inner**2)
    raise ValueError(f"unknown extended source kind {kind!r}; known: {sorted(EXTENDED_KINDS)}")


def _disk(diameter: float, rho: np.ndarray) -> np.ndarray:
    from scipy.special import j1

    z = np.pi * diameter * np.asarray(rho, float)
    out = np.ones_like(z)
    nz = z > 1e-8
    out[nz] = 2.0 * j1(z[nz]) / z[nz]
    return out
