"""Photon-noise floor of NIRISS AMI binary detection, from the ami-facts formula alone.

An independent yardstick for the fitted detection limits (``limits``): it uses only the
mask geometry (``ami3.instrument.mask``) and the photon-noise closure-phase error of
Ireland (2013) quoted on the facts page,

    sigma_CP = N_h / (N_p V) sqrt(1.5 N_p)  rad  (point source: V = 1),

and none of the fitting, whitening or limit code. That formula is the closure phase of
three independent baseline phases, each with photon-noise variance
sigma_phi^2 = sigma_CP^2 / 3 (circular complex noise of N_p photons on a fringe of
amplitude N_p V / N_h), so the closure phases have covariance sigma_phi^2 T T^T (T the
35 x 21 closure operator) and 15 independent components. For circular noise the
amplitude error equals the phase error, sigma_|V| / |V| = sigma_phi, so photon-noise V2
errors are 2 sigma_phi (V = 1).

A faint companion (flux ratio c << 1) at r adds c sin(2 pi b.r / lambda) to the phase
of baseline b and c (cos(2 pi b.r / lambda) - 1) to |V| (band-averaged over a top-hat
band); the closure-phase signature is the sum of the phase terms over each triangle. The
3-sigma limit is the c at which the chi2 of "no companion" against the noise-free binary
reaches the Absil threshold (Delta chi2 = 9, one parameter): c = 3 / sqrt(s^T C^-1 s).
With ``v2_scale`` the V2 are known only up to a common factor (as the fit profiles one,
``search`` module notes), so only the part of the V2 signature orthogonal to the point
source's V2 (its deviation from the mean over baselines, the errors being equal) counts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2 as chi2_dist
from scipy.stats import norm

from ami3.instrument.mask import (
    HOLE_CENTRES_M,
    baseline_pairs,
    closure_phase_operator,
    independent_triangles,
)
from ami3.modelling.response import MAS

#: Two-sided 3-sigma tail probability (the false-alarm level of the 3-sigma limits).
P_3SIGMA = 2.0 * norm.sf(3.0)


def sigma_cp_photon(photons: float, *, n_holes: int = 7, visibility: float = 1.0) -> float:
    """Photon-noise closure-phase error (rad) of ``photons`` detected (facts page)."""
    if photons <= 0 or visibility <= 0:
        raise ValueError("photons and visibility must be > 0")
    return n_holes * np.sqrt(1.5 * photons) / (photons * visibility)


@dataclass(frozen=True)
class PhotonLimit:
    """3-sigma photon-noise contrast limits at one separation.

    sigma_cp : per-closure-phase error used, rad (calibrator noise included if asked);
    pa_deg : (npa,) position angles; dmag : (npa,) limits, magnitudes;
    dmag_median : median over PA; observables : which observables were combined.
    """

    sep_mas: float
    sigma_cp: float
    pa_deg: np.ndarray
    dmag: np.ndarray
    observables: tuple[str, ...]

    @property
    def dmag_median(self) -> float:
        """Median over position angle of the contrast limit, magnitudes."""
        return float(np.median(self.dmag))


def photon_noise_limit(sep_mas: float, *, photons: float, wave: float, rel_band: float,
                       calibrator_photons: float | None = None,
                       observables: tuple[str, ...] = ("cp",), npa: int = 360,
                       nwave: int = 21, hole_centres: np.ndarray = HOLE_CENTRES_M,
                       v2_scale: bool = False) -> PhotonLimit:
    """3-sigma contrast limit (dmag) around a point source at ``sep_mas``, per PA.

    Parameters
    ----------
    sep_mas : separation, mas.
    photons : photons detected from the science target (all integrations).
    wave : central wavelength, m; rel_band : full band width / wave (top hat).
    calibrator_photons : photons of a point-source calibrator subtracted from the
        science closure phases (None: no calibration noise); its photon noise adds in
        quadrature.
    observables : subset of ("cp", "v2").
    npa, nwave : position angles and wavelengths sampled.
    hole_centres : (N_h, 2) hole positions, m (any rotation or mirror: PA-averaged
        results do not depend on the orientation).
    v2_scale : the V2 level is free (a calibration factor): its mean carries nothing.
    """
    if not set(observables) <= {"cp", "v2"} or not observables:
        raise ValueError(f"observables must be a non-empty subset of ('cp', 'v2'), "
                         f"got {observables!r}")
    nh = len(hole_centres)
    var_cp = sigma_cp_photon(photons, n_holes=nh) ** 2
    if calibrator_photons:
        var_cp += sigma_cp_photon(calibrator_photons, n_holes=nh) ** 2
    var_phi = var_cp / 3.0
    pairs = np.array(baseline_pairs(nh))
    base = hole_centres[pairs[:, 1]] - hole_centres[pairs[:, 0]]  # (nbl, 2) m
    tri = closure_phase_operator(nh)[list(independent_triangles(nh))]  # (15, nbl)
    pa = np.arange(npa) * (360.0 / npa)
    r = sep_mas * MAS * np.stack([np.sin(np.deg2rad(pa)), np.cos(np.deg2rad(pa))], -1)
    sigma = (1.0 + rel_band * ((np.arange(nwave) + 0.5) / nwave - 0.5)) / wave  # 1/m
    arg = 2.0 * np.pi * (r @ base.T)[..., None] * sigma  # (npa, nbl, nwave)
    chi2 = np.zeros(npa)  # chi2 per unit c^2
    if "cp" in observables:
        s = np.sin(arg).mean(-1) @ tri.T  # (npa, 15) closure-phase signature per unit c
        cov = var_phi * tri @ tri.T
        chi2 += np.einsum("pi,pi->p", s, np.linalg.solve(cov, s.T).T)
    if "v2" in observables:
        dv2 = 2.0 * (np.cos(arg).mean(-1) - 1.0)  # V2 signature per unit c
        if v2_scale:
            dv2 = dv2 - dv2.mean(axis=-1, keepdims=True)
        chi2 += np.sum(dv2**2, axis=-1) / (4.0 * var_phi)
    thr = float(chi2_dist.isf(P_3SIGMA, 1))  # 9: the Absil threshold
    flux = np.sqrt(thr / chi2)
    return PhotonLimit(float(sep_mas), float(np.sqrt(var_cp)), pa, -2.5 * np.log10(flux),
                       tuple(sorted(observables)))
