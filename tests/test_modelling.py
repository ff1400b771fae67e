"""Unit tests of ami3.modelling: models, closure-phase statistics, significance."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import log_ndtr
from scipy.stats import chi2 as chi2_dist
from scipy.stats import norm
from test_modelling_util import (
    F480M,
    MAS,
    closure_operator,
    niriss_uv,
    synthetic_oifits,
    true_vis,
)

from ami3.modelling import (
    SceneModel,
    build_whitener,
    closure_basis,
    companion_phasor,
    fitdata_from_oifits,
    nsigma,
    sigma_from_logp,
    ud_visibility,
)
from ami3.modelling.stats import chi2_logsf


def _disk_visibility_brute(q_over_lambda: np.ndarray, diameter_mas: float) -> np.ndarray:
    """Numerical Fourier transform of a uniform disk on a fine polar grid (independent)."""
    r_max = 0.5 * diameter_mas * MAS
    r = (np.arange(2000) + 0.5) / 2000 * r_max
    th = (np.arange(256) + 0.5) / 256 * 2 * np.pi
    rr, tt = np.meshgrid(r, th)
    w = rr  # polar area element
    out = []
    for q in q_over_lambda:
        out.append(np.sum(w * np.cos(2 * np.pi * q * rr * np.cos(tt))) / np.sum(w))
    return np.array(out)


def test_uniform_disk_matches_fourier_transform_of_a_disk():
    diam = 3.0
    b = np.linspace(1.0, 130.0, 9)
    wave = np.full(b.size, 1.65e-6)
    vis = ud_visibility(b, np.zeros_like(b), wave, np.full(b.size, 1e-12), diam)
    brute = _disk_visibility_brute(b / wave, diam)
    np.testing.assert_allclose(vis, brute, atol=2e-4)
    # first null at pi theta B / lambda = 3.8317 (the first zero of J1)
    b0 = 3.8317059702 * 1.65e-6 / (np.pi * diam * MAS)
    assert abs(ud_visibility(np.array([b0]), np.zeros(1), wave[:1], np.array([1e-12]),
                             diam)[0]) < 1e-6


def test_bandwidth_smearing_matches_brute_force_band_average():
    u, v = np.array([5.28, 3.2, -1.3]), np.array([0.5, -2.1, 4.0])
    wave, band = np.full(3, F480M[0]), np.full(3, F480M[1])
    e = companion_phasor(u, v, wave, band, np.array(400.0), np.array(-250.0))
    brute = true_vis(u, v, *F480M, [(400.0, -250.0, 1e6)], nsub=4001)  # ~ pure companion
    np.testing.assert_allclose(e, brute * (1 + 1e6) / 1e6, atol=2e-5)


def test_scene_model_matches_independent_binary_model():
    truth = [(150.0, -80.0, 0.05)]
    oif = synthetic_oifits(truth, sigma_v2=1e-12, sigma_cp_deg=1e-10)
    data = fitdata_from_oifits(oif, "syn")
    model = SceneModel(data)
    assert model.npoints == 21  # 21 V2 and 105 triangle legs share 21 baselines
    v2, cp = model.binary(150.0, -80.0, 0.05)
    np.testing.assert_allclose(v2, data.v2, atol=1e-9)
    np.testing.assert_allclose(cp, data.cp, atol=1e-9)


@pytest.mark.parametrize("nholes, rank", [(7, 15), (4, 3), (3, 1)])
def test_closure_basis_rank_from_station_indices(nholes, rank):
    from itertools import combinations

    stations = np.array([11, 3, 27, 8, 14, 5, 9])[:nholes]  # arbitrary STA_INDEX values
    sta = np.array(list(combinations(stations, 3)))
    u = closure_basis(sta)
    assert u.shape == (len(sta), rank)
    np.testing.assert_allclose(u.T @ u, np.eye(rank), atol=1e-12)


@pytest.mark.parametrize("noise, corr", [("diagonal", False), ("baseline", False),
                                         ("baseline", True)])
def test_whitened_chi2_follows_chi2_with_rank_dof(noise, corr):
    """Noise drawn from the known covariance: chi2 ~ chi2(21 V2 + 15 independent CP)."""
    rng = np.random.default_rng(1)
    oif = synthetic_oifits([], sigma_v2=0.02, sigma_cp_deg=1.0, noise=noise, write_corr=corr)
    d = fitdata_from_oifits(oif, "syn")
    w = build_whitener(d, cov_model="diagonal" if noise == "diagonal" else "auto")
    assert w.ndof == 36
    _, _, tri, _, _ = niriss_uv()
    n = 4000
    r = np.concatenate([0.02 * rng.standard_normal((n, 21)),
                        _cp_noise(rng, tri, n, diagonal=noise == "diagonal")], axis=1)
    chi = np.sum(w.whiten(r) ** 2, axis=-1)
    assert abs(chi.mean() - 36) < 4 * np.sqrt(2 * 36 / n)
    assert abs(chi.var() / (2 * 36) - 1) < 0.1


def _cp_noise(rng, tri, n, *, diagonal=False, sigma_deg=1.0):
    """(n, 35) CP noise (rad): independent, or from independent baseline phases of sd
    sigma / sqrt(3) through the closure operator (an explicit factor of the covariance:
    the same draws on every CPU, unlike multivariate_normal of a rank-15 matrix)."""
    if diagonal:
        return np.deg2rad(sigma_deg) * rng.standard_normal((n, len(tri)))
    op = closure_operator(tri)
    return np.deg2rad(sigma_deg) / np.sqrt(3.0) * (rng.standard_normal((n, 21)) @ op.T)


def test_diagonal_model_on_baseline_noise_overstates_chi2():
    """The 35 CP treated as independent overcount: E chi2 = 15 * 7/3 for baseline noise."""
    rng = np.random.default_rng(2)
    oif = synthetic_oifits([], sigma_v2=0.02, sigma_cp_deg=1.0, noise="baseline")
    d = fitdata_from_oifits(oif, "syn")
    w = build_whitener(d, {"cp"}, cov_model="diagonal")
    _, _, tri, _, _ = niriss_uv()
    r = _cp_noise(rng, tri, 4000)
    chi = np.sum(w.whiten(r) ** 2, axis=-1)
    assert chi.mean() == pytest.approx(15 * 7 / 3, rel=0.05)


def test_sigma_conversion_known_values():
    assert nsigma(9.0, 0.0, 1) == pytest.approx(3.0, abs=1e-9)
    d5 = chi2_dist.isf(2 * norm.sf(5.0), 3)
    assert nsigma(d5, 0.0, 3) == pytest.approx(5.0, abs=1e-6)
    # far tail: chi2(1) -> sigma = sqrt(delta chi2) exactly; no cap
    assert nsigma(1e4, 0.0, 1) == pytest.approx(100.0, rel=1e-6)
    assert nsigma(1e6, 0.0, 1) == pytest.approx(1000.0, rel=1e-6)
    # chi2(2): log p = -x / 2 exactly; the sigma must invert log(2 Phi(-z)) = -x / 2
    for x in (50.0, 3e3, 3e5):
        z = nsigma(x, 0.0, 2)
        assert np.log(2) + log_ndtr(-z) == pytest.approx(-x / 2, rel=1e-6)
    # systematics: the chi2 difference is divided by the reduced chi2 when > 1
    assert nsigma(18.0, 0.0, 1, chi2_red_alt=2.0) == pytest.approx(3.0, abs=1e-9)
    assert nsigma(9.0, 0.0, 1, chi2_red_alt=0.5) == pytest.approx(3.0, abs=1e-9)


def test_chi2_logsf_tail_is_continuous():
    x = np.array([30.0, 1e3, 1e4, 1e5])
    # chi2(3): sf = 2 Phi(-sqrt x) + sqrt(2 x / pi) exp(-x / 2)
    exact = np.logaddexp(np.log(2) + log_ndtr(-np.sqrt(x)),
                         0.5 * np.log(2 * x / np.pi) - x / 2)
    np.testing.assert_allclose(chi2_logsf(x, 3), exact, rtol=1e-6)
    assert np.isfinite(sigma_from_logp(chi2_logsf(1e7, 5)))


def test_niriss_uv_orientation_sign():
    """u east, v north: a companion due east gives phase -2 pi u dRA / lambda."""
    pairs, bl, *_ = niriss_uv()
    e = companion_phasor(bl[:, 0], bl[:, 1], np.full(21, 4.8e-6), np.zeros(21),
                         np.array(100.0), np.array(0.0), smear=False)
    np.testing.assert_allclose(np.angle(e), np.angle(np.exp(-2j * np.pi * bl[:, 0] * 100 * MAS
                                                            / 4.8e-6)), atol=1e-12)


def test_fov_attenuation_limits():
    """No window: 1. A window much wider than the PSF envelope: ~1 well inside it. A
    window much narrower than the envelope: the envelope itself, (2 J1(z)/z)^2."""
    from scipy.special import j1

    from ami3.modelling import FovWindow, fov_attenuation

    wave, hole = 4.8e-6, 0.82
    lam_d = wave / (hole * np.sqrt(2 * np.sqrt(3) / np.pi)) / MAS  # circle of equal area
    r = np.array([0.0, 0.3, 0.5, 0.8]) * lam_d
    np.testing.assert_allclose(fov_attenuation(r, FovWindow(), wave), 1.0)
    wide = FovWindow("tophat", radius_mas=20 * lam_d)
    np.testing.assert_allclose(fov_attenuation(r, wide, wave), 1.0, atol=0.02)
    narrow = FovWindow("supergauss", radius_mas=0.02 * lam_d, order=2.0)
    z = np.pi * r[1:] / lam_d
    np.testing.assert_allclose(fov_attenuation(r[1:], narrow, wave), (2 * j1(z) / z) ** 2,
                               atol=0.03)
    sg = FovWindow("supergauss", radius_mas=1500.0, order=4.0)
    g = fov_attenuation(np.linspace(0, 1500, 7), sg, wave)
    assert g[0] == pytest.approx(1.0) and np.all(np.diff(g) < 0)


def test_closure_amplitudes_model_statistics_and_fit():
    """OI_Q4: the model reproduces noise-free closure amplitudes; 35 quads span 14
    dimensions; noise gives chi2 ~ chi2(14); cp + ca recovers a binary."""
    from ami3.modelling import FitOptions, fit_companion

    truth = [(150.0, -80.0, 0.05)]
    d = fitdata_from_oifits(synthetic_oifits(truth, sigma_v2=1e-9, sigma_cp_deg=1e-9,
                                             sigma_lca=1e-12), "syn")
    assert d.nca == 35
    m = SceneModel(d)
    vis = (1 + 0.05 * m.phasor(150.0, -80.0)) / 1.05
    np.testing.assert_allclose(m.split_ca(vis), d.lca, atol=1e-7)
    rng = np.random.default_rng(3)
    noisy = fitdata_from_oifits(synthetic_oifits(truth, sigma_lca=0.01, rng=rng), "syn")
    w = build_whitener(noisy, {"ca"})
    assert w.ndof == 14
    r = 0.01 * rng.standard_normal((3000, 35))  # independent log-CA noise, as tabulated
    np.testing.assert_allclose(noisy.lca_err, 0.01, rtol=1e-12)
    chi = np.sum(w.whiten(r) ** 2, axis=-1)
    assert abs(chi.mean() - 14) < 4 * np.sqrt(2 * 14 / 3000)
    noisy = fitdata_from_oifits(synthetic_oifits(truth, sigma_cp_deg=0.3, sigma_lca=0.01,
                                                 rng=rng), "syn")
    r = fit_companion([noisy], FitOptions(observables=frozenset({"cp", "ca"}),
                                          sep_range=(40, 500), residual_search=False))
    assert r.ndof == 15 + 14 and r.observables == ["ca", "cp"]
    assert abs(r.best.dra_mas - 150) < 3 * r.best.sep_err + 1
    assert abs(r.best.flux_ratio[0] - 0.05) < 3 * r.best.flux_err[0]


def test_sample_covariance_from_few_frames_is_shrunk():
    """OI_CORR from n = 10 integrations (rank <= 9 < 15): without shrinkage fresh noise
    gets chi2 above its dof; with AMI3NFRM known the whitened chi2 is what a diagonal
    covariance estimated from n frames gives.

    The 15 CP in the closure basis are shrunk fully to the diagonal of their sample
    covariance (weight min(1, 15 / 10)), so fresh noise y gets chi2 = sum y_i^2 / s_ii
    with (n - 1) s_ii / c_ii ~ chi2(n - 1) independent of y: E chi2 / dof =
    E[(n - 1) / chi2(n - 1)] = (n - 1) / (n - 3) = 9 / 7 exactly. Each of K = 200
    10-frame samples gives its exact expectation E chi2 / dof = |W L|_F^2 / dof (W the
    whitener, L the factor of the true covariance); their mean must lie within 4 standard
    errors of 9 / 7, and the unshrunk one must exceed it by more than 4 standard errors
    of the paired difference (measured: 1.30 +- 0.017 shrunk, 1.73 +- 0.04 raw).
    """
    rng = np.random.default_rng(5)
    _, _, tri, _, _ = niriss_uv()
    factor = np.deg2rad(1.0) / np.sqrt(3.0) * closure_operator(tri)  # true cov = L L^T
    d = fitdata_from_oifits(synthetic_oifits([], sigma_cp_deg=1.0, noise="baseline",
                                             write_corr=True), "syn")
    ratios = []
    for _ in range(200):
        frames = np.sqrt(10) * rng.standard_normal((10, 21)) @ factor.T  # 10 x the mean's
        sample = np.cov(frames, rowvar=False) / 10  # covariance of the 10-frame mean
        err = np.sqrt(np.diag(sample))
        d.cp_err = err
        d.corr = sample / np.outer(err, err)
        row = []
        for nframes in (None, 10):
            d.nframes = nframes
            w = build_whitener(d, {"cp"})
            row.append(np.sum(w.whiten(factor.T) ** 2) / w.ndof)
        ratios.append(row)
    raw, shrunk = np.array(ratios).T
    k = len(shrunk)
    assert abs(shrunk.mean() - 9 / 7) < 4 * shrunk.std(ddof=1) / np.sqrt(k), shrunk.mean()
    gap = raw - shrunk
    assert gap.mean() > 4 * gap.std(ddof=1) / np.sqrt(k), (raw.mean(), shrunk.mean())
