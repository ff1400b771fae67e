"""Closure-phase noise against companion fidelity of ami3's linear estimators, computed.

Every ami3 extraction is linear in the image once placed, z_b = sum_x K_b(x) I(x), so
its noise and its response to a companion follow exactly from its kernels and the model
point source, without simulating (``vs_amical.py`` measures the same things on simulated
pairs, ~2 min, and agrees within its errors: ``dft`` 0.0916 deg here against 0.0942 +-
0.005 measured at 1e6, 0.0075 against 0.0074 at 1e8; ``fringe:6`` 0.0841 against 0.0845;
responses as measured). For each estimator:

- calibrated CP rms (deg) of 100-integration point-source pairs at 1e6 and 1e8 photons
  per integration, under the pairs' conditions of ``vs_amical.py`` (sub-pixel offsets and
  read noise measured on the real program-1093 cubes): the linearised photon + read noise
  of every pixel, var = N PSF + sigma_read^2, through the kernels (no pistons, no jitter);
- the companion response of ``vs_amical.py --response``: rms over its dmag-5 binaries
  (100-350 mas, placed as the simulator places them) and the 35 triangles of the closure
  phases against the band-smeared analytic truth's (for a noise-weighted fit, under its
  weights: ``vs_amical.py`` measures noiseless binaries, which the fit takes unweighted);
- and the Cramer-Rao bound of the pixel-level likelihood for the point source's closure
  phases (any unbiased estimator).

AMICAL (measured there: 0.0918 deg at 1e6, 0.0107 at 1e8, response 0.978) sits near the
Fourier windows' frontier: within the few per cent between these figures and the
simulations, no window is clearly below it. The windows trade noise under read noise for
response; the fringe fit's noise weights beat the frontier, and its ``fringe_reach`` buys
the response back. ~6 s of CPU.

    python benchmarks/estimator_frontier.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from vs_amical import (  # noqa: E402  (the pairs' conditions, one definition)
    PREC_NINTS,
    REAL_CAL_OFFSET,
    REAL_READ_NOISE_E,
    REAL_TGT_OFFSET,
    RESPONSE_DMAG,
    RESPONSE_POSITIONS,
)

from ami3.core import fringes  # noqa: E402
from ami3.core.extraction import fourier_kernels  # noqa: E402
from ami3.core.observables import ExtractOptions, make_plan  # noqa: E402
from ami3.instrument import (  # noqa: E402
    PIXEL_SCALE_MAS,
    aperture_pa,
    get_filter,
    sky_to_detector,
)
from ami3.instrument.mask import triangle_baselines  # noqa: E402
from ami3.instrument.orientation import sep_pa_to_radec  # noqa: E402
from ami3.simulate import SimParams  # noqa: E402

SHAPE = (69, 69)
PHOTONS = (1e6, 1e8)
IDX, SIGN = triangle_baselines(7)
#: (35, 21) closure phase = CLOSURE @ baseline phases
CLOSURE = np.zeros((35, 21))
for _k in range(3):
    CLOSURE[np.arange(35), IDX[:, _k]] += SIGN[:, _k]


def point_sources(geom, centre, offsets) -> np.ndarray:
    """Model point sources (m, ny, nx) at ``centre`` + ``offsets`` (m, 2) pixels (any)."""
    return np.stack([fringes._point_source(fringes.shifted_basis(geom, (centre[0] + dx,
                                                                        centre[1] + dy)))
                     for dx, dy in offsets])


def cp_variance(kernels: np.ndarray, psf: np.ndarray, photons: float, read: float
                ) -> np.ndarray:
    """Per-integration CP variance (35,) rad^2 of complex kernels (21, ny, nx)."""
    z = np.einsum("byx,yx->b", kernels, psf)
    a = np.imag(kernels / z[:, None, None]).reshape(21, -1)  # d phi_b = a_b . dI / N
    var = photons * np.clip(psf, 0.0, None).ravel() + read**2
    t = CLOSURE @ a
    return np.einsum("tn,n->t", t**2, var) / photons**2


def response(kernels: np.ndarray, geom, centre) -> float:
    """CP rms of the dmag-5 binaries over the band-smeared analytic truth's, as
    ``vs_amical.companion_response`` (binaries placed as the simulator places them)."""
    f = 10 ** (-0.4 * RESPONSE_DMAG)
    sim = SimParams()
    pa_aper = aperture_pa(sim.roll_deg, sim.v3i_yang_deg)
    d = np.array([sky_to_detector(*sep_pa_to_radec(sep, pa), pa_aper)
                  for sep, pa in RESPONSE_POSITIONS])
    images = point_sources(geom, centre, np.vstack([[0.0, 0.0], d]))
    z = np.einsum("byx,myx->mb", kernels, images)
    meas = CLOSURE @ np.angle(1 + f * z[1:] / z[0]).T
    cycles = d @ geom.freq.T  # k_b . d: the truth's (u dRA + v dDec) / lambda
    smear = np.sinc(cycles * get_filter("F480M").bandwidth / geom.wavelength)
    truth = CLOSURE @ np.angle(1 + f * np.exp(-2j * np.pi * cycles) * smear).T
    return float(np.sqrt(np.mean(meas**2) / np.mean(truth**2)))


def dft_kernels(radius: float, order: float):
    """Kernel maker (centre, var) -> (21, ny, nx) of the windowed exact-frequency DFT."""
    plan = make_plan(SHAPE, PIXEL_SCALE_MAS, "F480M",
                     ExtractOptions(window_radius=radius, window_order=order))

    def make(centre, var):
        k = fourier_kernels(plan, centre)
        return k[1:22] + 1j * k[22:43]
    return make


def fringe_kernels(reach: float):
    """Kernel maker of the noise-weighted fringe fit, exact within ``reach`` pixels."""
    def make(centre, var):
        geom = make_plan(SHAPE, PIXEL_SCALE_MAS, "F480M", ExtractOptions()).geom
        basis = fringes.shifted_basis(geom, centre)
        if reach > 0:
            offsets = fringes.reach_offsets(reach)
            rows = fringes.faithful_projection(
                basis, fringes.moved_point_sources(geom, centre, offsets), offsets,
                geom.freq, var)
        else:
            rows = fringes.projection(basis, var)
        return (rows[fringes.COS] + 1j * rows[fringes.SIN]).reshape(21, *SHAPE)
    return make


def cramer_rao(geom, centre, photons: float, read: float) -> np.ndarray:
    """Per-integration CRB (35,) rad^2 of the CPs: point-source model E + sum (Re V C +
    Im V S) with the flux free and var = N PSF + read^2."""
    basis = fringes.shifted_basis(geom, centre)[:43].reshape(43, -1)
    psf = basis[0] + basis[fringes.COS].sum(axis=0)
    var = photons * np.clip(psf, 0.0, None) + read**2
    jac = np.concatenate([psf[None], photons * basis[1:]])  # d/dN, d/dRe V, d/dIm V
    cov = np.linalg.inv((jac / var) @ jac.T)[fringes.SIN, fringes.SIN]
    return np.diag(CLOSURE @ cov @ CLOSURE.T)


def calibrated(v_tgt: np.ndarray, v_cal: np.ndarray) -> float:
    """Calibrated CP rms (deg) over 35 triangles of PREC_NINTS-integration means."""
    return float(np.rad2deg(np.sqrt(np.mean(v_tgt + v_cal) / PREC_NINTS)))


def main() -> None:
    geom = make_plan(SHAPE, PIXEL_SCALE_MAS, "F480M", ExtractOptions()).geom
    pairs = ((REAL_TGT_OFFSET, REAL_READ_NOISE_E[0]), (REAL_CAL_OFFSET, REAL_READ_NOISE_E[1]))
    psfs = [fringes._point_source(fringes.shifted_basis(geom, c))
            for c, _ in pairs]
    rows = [("dft, supergauss 24 px order 4 (default)", dft_kernels(24, 4))]
    rows += [(f"dft, supergauss {r:g} px order {o:g}", dft_kernels(r, o))
             for r, o in ((16, 4), (20, 4), (20, 8), (18, 2), (28, 4), (32, 4))]
    rows += [("fringe (plain fit)", fringe_kernels(0.0))]
    rows += [(f"fringe, fringe_reach {r:g}", fringe_kernels(r)) for r in (5.0, 6.0, 7.0, 8.0)]
    print(f"F480M {SHAPE[0]}x{SHAPE[1]}; target at {REAL_TGT_OFFSET} px, "
          f"{REAL_READ_NOISE_E[0]:g} e-, calibrator at {REAL_CAL_OFFSET} px, "
          f"{REAL_READ_NOISE_E[1]:g} e-; {PREC_NINTS} integrations; CP rms in deg")
    head = f"{'estimator':42s} {'1e6':>8s} {'1e8':>9s} {'response':>9s} {'1e6/resp':>9s}"
    print(head)
    print("-" * len(head))
    for name, make in rows:
        noise = []
        for photons in PHOTONS:
            v = []
            for (c, read), psf in zip(pairs, psfs, strict=True):
                var = photons * np.clip(psf, 0.0, None) + read**2
                v.append(cp_variance(make(c, var), psf, photons, read))
            noise.append(calibrated(*v))
        psf, (c, read) = psfs[0], pairs[0]
        r = response(make(c, 1e6 * np.clip(psf, 0.0, None) + read**2), geom, c)
        print(f"{name:42s} {noise[0]:8.4f} {noise[1]:9.5f} {r:9.4f} {noise[0] / r:9.4f}",
              flush=True)
    crb = [calibrated(*(cramer_rao(geom, c, p, read) for c, read in pairs)) for p in PHOTONS]
    print(f"{'Cramer-Rao bound (any unbiased estimator)':42s} {crb[0]:8.4f} {crb[1]:9.5f}")


if __name__ == "__main__":
    main()
