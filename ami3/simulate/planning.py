"""Observation planning from the photon-noise floor of closure phases (ami-facts).

sigma_CP = N_h / (N_p V) * sqrt(1.5 N_p) (Ireland 2013, background and read noise
neglected), so N_p = 1.5 N_h^2 / (V^2 sigma_CP^2); sigma_CP (radians) equals the
1-sigma binary contrast in the high-contrast regime, so a contrast c detected at
n_sigma needs sigma_CP = c / n_sigma.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ami3.instrument import SUB80_REFERENCE_ROWS, TFRAME_SUB80, get_filter
from ami3.instrument.detector import CHARGE_MIGRATION_LIMIT_E

__all__ = ["PlanResult", "integrations_needed", "photons_for_contrast", "plan"]


def photons_for_contrast(contrast: float, *, n_sigma: float = 1.0, n_holes: int = 7,
                         visibility: float = 1.0) -> float:
    """Photons N_p needed to detect ``contrast`` (flux ratio) at ``n_sigma``."""
    if not (contrast > 0 and n_sigma > 0 and visibility > 0):
        raise ValueError("contrast, n_sigma and visibility must be > 0")
    sigma_cp = contrast / n_sigma
    return 1.5 * n_holes**2 / (visibility**2 * sigma_cp**2)


def integrations_needed(photons: float, rate_e_s: float, *, ngroups: int = 5,
                        tframe: float = TFRAME_SUB80) -> int:
    """SUB80 integrations collecting ``photons`` at ``rate_e_s`` (e-/s from the source)."""
    if rate_e_s <= 0 or ngroups < 1 or tframe <= 0:
        raise ValueError("rate, ngroups and tframe must be positive")
    return max(1, math.ceil(photons / (rate_e_s * ngroups * tframe)))


@dataclass(frozen=True)
class PlanResult:
    """Photons and integrations for a contrast goal (times in s, counts in e-)."""

    contrast: float
    dmag: float
    n_sigma: float
    sigma_cp_deg: float
    photons: float
    rate_e_s: float | None
    ngroups: int
    tframe: float
    nints: int | None
    exposure_s: float | None
    peak_fraction: float | None
    peak_pixel_e: float | None
    peak_limit_e: float = CHARGE_MIGRATION_LIMIT_E


def plan(*, contrast: float | None = None, dmag: float | None = None, n_sigma: float = 1.0,
         rate_e_s: float | None = None, ngroups: int = 5, tframe: float = TFRAME_SUB80,
         filter_name: str = "F480M", peak: bool = True) -> PlanResult:
    """Photons for ``contrast`` (or ``dmag``) and, given a count rate, SUB80 integrations.

    With ``peak``, the brightest pixel per integration is estimated from the noiseless
    simulated PSF of ``filter_name`` (limit ~30,000 e- for < 1 % charge migration).
    """
    if (contrast is None) == (dmag is None):
        raise ValueError("give exactly one of contrast and dmag")
    c = 10.0 ** (-0.4 * dmag) if contrast is None else float(contrast)
    nph = photons_for_contrast(c, n_sigma=n_sigma)
    nints = exposure = frac = peak_e = None
    if rate_e_s is not None:
        nints = integrations_needed(nph, rate_e_s, ngroups=ngroups, tframe=tframe)
        exposure = nints * ngroups * tframe
        if peak:
            frac = _peak_fraction(filter_name)
            peak_e = frac * rate_e_s * ngroups * tframe
    return PlanResult(c, -2.5 * math.log10(c), n_sigma, math.degrees(c / n_sigma), nph,
                      rate_e_s, ngroups, tframe, nints, exposure, frac, peak_e)


def _peak_fraction(filter_name: str) -> float:
    from ami3.simulate.optics import psf

    wl, w = get_filter(filter_name).transmission(11)
    img = psf(wl, w)
    img[:SUB80_REFERENCE_ROWS] = 0.0
    return float(img.max())
