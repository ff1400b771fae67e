"""ami3.modelling.response (window response of an exact-frequency extraction) and
ami3.modelling.floor (photon-noise detection limits from the facts-page formula)."""

from __future__ import annotations

import numpy as np
import pytest
from test_modelling_util import MAS, niriss_uv

from ami3.modelling import FovWindow
from ami3.modelling.floor import photon_noise_limit, sigma_cp_photon
from ami3.modelling.response import _psf, window_centre, window_profile, window_response

WAVE, REL_BAND = 4.817e-6, 0.063
WINDOW = FovWindow("supergauss", radius_mas=1572.6, order=4.0)


@pytest.fixture(scope="module")
def response():
    _, bl, *_ = niriss_uv()
    return bl, window_response(WINDOW, bl[:, 0], bl[:, 1], WAVE, REL_BAND * WAVE)


def _direct(bl: np.ndarray, s: tuple[float, float], nwave: int = 11):
    """Windowed transform of the model PSF at sky offset s (mas), summed directly on a
    grid around the window (independent of the FFT convolutions): (Z_b (21,), D)."""
    step = 0.2 * WAVE * (1 - 0.5 * REL_BAND) / np.max(np.hypot(*bl.T)) / MAS
    ax = np.arange(-110, 111) * step  # covers the window (w < 1e-10 beyond 3450 mas)
    waves = WAVE * (1 + REL_BAND * ((np.arange(nwave) + 0.5) / nwave - 0.5))
    psf = _psf((ax - s[0]) * MAS, (ax - s[1]) * MAS, bl[:, 0], bl[:, 1], waves, 0.82)
    w = window_profile(np.hypot(ax[None, :], ax[:, None]), WINDOW)
    k = np.exp(-2j * np.pi * (bl[:, 0, None, None] * ax[None, None, :]
                              + bl[:, 1, None, None] * ax[None, :, None]) * MAS / WAVE)
    return np.sum(w * psf * k, axis=(1, 2)), np.sum(w * psf)


@pytest.mark.slow
def test_window_response_is_the_windowed_transform(response):
    """rho_b(s) e^{-2 pi i k_b.s} G-normalised equals the direct windowed transform of a
    source at s divided by that of a centred one, at a map node and between nodes."""
    bl, r = response
    z0, d0 = _direct(bl, (0.0, 0.0))
    h = r.axis[1] - r.axis[0]
    for s in ((8 * h, -3 * h), (212.3, -95.7)):
        z, d = _direct(bl, s)
        e = np.exp(-2j * np.pi * (bl[:, 0] * s[0] + bl[:, 1] * s[1]) * MAS / WAVE)
        tol = 1e-9 if s[0] == 8 * h else 2e-4
        np.testing.assert_allclose(r.splodge(*s) * e, z / z0, atol=tol)
        assert r.flux(*s) == pytest.approx(d / d0, abs=tol)


def test_window_response_symmetry_and_size(response):
    """A centrosymmetric PSF: rho(-t) = conj rho(t); rho(0) = G(0) = 1; the per-baseline
    departures from the scalar G are small but not zero at 300 mas (~1e-3)."""
    bl, r = response
    t = np.array([[250.0, 160.0]])
    np.testing.assert_allclose(r.splodge(*(-t.T)), np.conj(r.splodge(*t.T)), atol=1e-9)
    np.testing.assert_allclose(r.splodge(0.0, 0.0), 1.0, atol=1e-12)
    assert r.flux(0.0, 0.0) == pytest.approx(1.0)
    rho, g = r.splodge(300.0, 0.0), r.flux(300.0, 0.0)
    dev = np.abs(rho / g - 1)
    assert 1e-4 < dev.max() < 1e-2
    assert 0.97 < g < 0.99  # cf. fov_attenuation: 0.9817


def test_window_centre_is_the_windowed_photocentre(response):
    """The window follows the photocentre: c = f G s / (1 + f G) to first order."""
    _, r = response
    f, s = 0.063, np.array([212.0, -212.0])
    c = window_centre(r, s[:1], s[1:], np.array([f]))
    g = r.flux(*s)
    np.testing.assert_allclose(c, f * g * s / (1 + f * g), rtol=0.03)
    assert np.allclose(window_centre(r, s[:1], s[1:], np.array([0.0])), 0.0)


def test_photon_noise_limit_ensemble_mean():
    """Averaged over PA and many separations the companion phases are random: the CP
    chi2 per unit contrast^2 is tr(P) / 2 / sigma_phi^2 = 7.5 / sigma_phi^2 (15
    independent closure phases), the V2 one 21 * 1.5 / sigma_phi^2, or (20 / 2) /
    sigma_phi^2 with the V2 level free (``v2_scale``: the mean over the 21 baselines is
    lost); a calibrator of the same photons costs 2.5 log10(sqrt 2) = 0.376 mag."""
    for obs, scale, expect, tol in ((("cp",), False, 7.5, 0.04), (("v2",), False, 31.5, 0.02),
                                    (("v2",), True, 10.0, 0.04)):
        vals = []
        for sep in np.linspace(3000.0, 9000.0, 61):
            lim = photon_noise_limit(sep, photons=1e9, wave=4.8e-6, rel_band=0.0, npa=90,
                                     observables=obs, v2_scale=scale)
            vals.append(np.mean(9.0 / 10 ** (-0.8 * lim.dmag)) * lim.sigma_cp**2 / 3.0)
        assert np.mean(vals) == pytest.approx(expect, rel=tol)
    one = photon_noise_limit(200.0, photons=1e9, wave=WAVE, rel_band=REL_BAND)
    cal = photon_noise_limit(200.0, photons=1e9, calibrator_photons=1e9, wave=WAVE,
                             rel_band=REL_BAND)
    assert one.dmag_median - cal.dmag_median == pytest.approx(2.5 * np.log10(np.sqrt(2)))
    assert cal.sigma_cp == pytest.approx(np.sqrt(2) * sigma_cp_photon(1e9))
    assert sigma_cp_photon(1e9) == pytest.approx(7 * np.sqrt(1.5e9) / 1e9)
    with pytest.raises(ValueError, match="observables"):
        photon_noise_limit(200.0, photons=1e9, wave=WAVE, rel_band=0.0, observables=("x",))


def test_trials_factor_and_global_significance():
    """One position: no look-elsewhere correction (N_eff = 1); a wide grid: N_eff > 1,
    and the search significance is below the local one, equal for N_eff = 1, and
    negligibly different for a strong detection."""
    from test_modelling_util import synthetic_oifits

    from ami3.modelling import fitdata_from_oifits, make_terms
    from ami3.modelling.search import trials_factor
    from ami3.modelling.stats import nsigma, nsigma_global

    terms = make_terms([fitdata_from_oifits(synthetic_oifits([], sigma_cp_deg=0.5), "s")])
    assert trials_factor(terms, np.array([150.0]), np.array([-80.0])) == 1.0
    xx, yy = np.meshgrid(np.linspace(-600, 600, 41), np.linspace(-600, 600, 41))
    n_eff = trials_factor(terms, xx.ravel(), yy.ravel())
    assert 2.0 < n_eff < 1e4
    assert nsigma_global(100.0, 85.0, 3, 1.0) == pytest.approx(nsigma(100.0, 85.0, 3))
    assert nsigma_global(100.0, 85.0, 3, n_eff) < nsigma(100.0, 85.0, 3) - 0.1
    assert nsigma_global(1e4, 0.0, 3, n_eff) == pytest.approx(nsigma(1e4, 0.0, 3), rel=0.01)
