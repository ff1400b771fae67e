"""Bad-pixel correction: projector, exact solves, and on simulated data (against the
simulator's noiseless truth and defect lists) corrected values, closure phases, detection
and impossible integrations."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from ami3.core.badpix import (
    BadPixOptions,
    ZProjector,
    aliased_support,
    bad_pixel_mask,
    correct_bad_pixels,
    gaussian_interpolation,
    null_region,
    region_from_support,
)
from ami3.core.mtf import mtf_support
from ami3.instrument import Mask, baseline_pairs, detector_hole_centres, get_filter
from ami3.instrument.mask import triangle_baselines
from ami3.simulate import SimParams, simulate_exposure

MAS = np.pi / 180 / 3.6e6
SIZE = 69
WIN = (slice(None), slice(40 - SIZE // 2, 40 - SIZE // 2 + SIZE),
       slice(40 - SIZE // 2, 40 - SIZE // 2 + SIZE))
BASE = dict(scene="binary", nints=8, photons=1e7, sep_mas=200.0, dmag=3.0, seed=11)


def _window(sim):
    return sim.sci[WIN], sim.err[WIN], sim.dq[WIN], sim.noiseless[WIN]


def _sigma(err):
    e = np.where(np.isfinite(err), err, np.nan) ** 2
    with np.errstate(all="ignore"):
        var = np.nanmedian(np.where(np.isnan(e).all(0), 0.0, e), axis=0)
    return np.sqrt(np.where(var > 0, var, np.nanmax(var)))


def _pixel_noise(sim, truth):
    """Noise (DN/s) of each pixel about the noiseless truth: Poisson + read noise."""
    conv = sim.electrons_per_dn_s
    return np.sqrt(np.maximum(truth, 0) * conv + sim.params.read_noise_e ** 2) / conv


def closure_phases(images, pixel_scale, filter_name):
    """Independent estimator: exact DFT at the 21 predicted splodge centres, bispectrum
    averaged over frames; returns CP (35,) rad and its standard error (35,)."""
    nints, ny, nx = images.shape
    holes = detector_hole_centres(Mask().hole_centres)
    uv = np.array([holes[n] - holes[m] for m, n in baseline_pairs()]) / get_filter(
        filter_name).pivot
    yy, xx = np.mgrid[:ny, :nx]
    ph = np.exp(-2j * np.pi * (np.outer((xx - nx // 2).ravel() * pixel_scale[0] * MAS, uv[:, 0])
                              + np.outer((yy - ny // 2).ravel() * pixel_scale[1] * MAS,
                                         uv[:, 1])))
    vis = images.reshape(nints, -1).astype(float) @ ph
    idx, _ = triangle_baselines()
    bis = vis[:, idx[:, 0]] * vis[:, idx[:, 1]] * np.conj(vis[:, idx[:, 2]])
    mean = bis.mean(0)
    err = np.std(np.angle(bis * np.conj(mean)), axis=0) / np.sqrt(nints)
    return np.angle(mean), err


@pytest.fixture(scope="module")
def region():
    return null_region((SIZE, SIZE), SimParams().pixel_scale_mas, "F480M")


@pytest.fixture(scope="module")
def sims():
    """A 1e7-photon binary with 15 bad pixels in the PSF core, and the same data clean."""
    p = SimParams(**BASE, bad_pixels=15, defect_radius_px=4.0)
    return simulate_exposure(p), simulate_exposure(p.replace(bad_pixels=0))


@pytest.fixture(scope="module")
def corrected(sims, region):
    sci, err, dq, _ = _window(sims[0])
    return correct_bad_pixels(sci, bad_pixel_mask(sci, dq), _sigma(err), region)


# -- the linear algebra ---------------------------------------------------------------------
def test_projector_matches_fft(region):
    x = np.random.default_rng(0).normal(size=(5, SIZE, SIZE))
    ref = np.fft.ifft2(np.fft.fft2(x) * region.mask).real
    got = ZProjector(region, dtype=torch.float64)(torch.as_tensor(x)).numpy()
    assert np.abs(got - ref).max() < 1e-10
    assert region.fraction == pytest.approx(region.mask.mean())


@pytest.mark.parametrize("shape", [(SIZE, SIZE), (64, 70)])
def test_band_limited_image_recovered_exactly(shape):
    rng = np.random.default_rng(1)
    support = np.zeros(shape, bool)
    fy, fx = np.meshgrid(np.fft.fftfreq(shape[0]), np.fft.fftfreq(shape[1]), indexing="ij")
    support[np.hypot(fx, fy) < 0.3] = True
    region = region_from_support(support)
    truth = np.fft.ifft2(np.fft.fft2(rng.normal(size=(4,) + shape)) * support).real + 3.0
    for shared in (False, True):
        bad = np.zeros(truth.shape, bool)
        for i in range(4):
            bad[0 if shared else i].flat[rng.choice(bad[0].size, 20, replace=False)] = True
        if shared:
            bad[:] = bad[0]
        img = np.where(bad, np.nan, truth)
        res = correct_bad_pixels(img, bad, np.ones(shape), region,
                                 BadPixOptions(detect=False), dtype=torch.float64)
        assert np.abs(res.images - truth)[bad].max() < 1e-5
        assert res.usable.all() and (res.inflation[bad] >= 1).all()


def test_aliases_fold_only_for_the_undersampled_band(caplog):
    scale = SimParams().pixel_scale_mas
    # F480M is Nyquist sampled (ami-facts): nothing beyond Nyquist to fold back
    f480 = mtf_support((SIZE, SIZE), scale, "F480M")
    assert np.array_equal(aliased_support((SIZE, SIZE), scale, "F480M"), f480)
    # F277W is undersampled: its aliases add to the support
    f277 = mtf_support((SIZE, SIZE), scale, "F277W")
    folded = aliased_support((SIZE, SIZE), scale, "F277W")
    assert (folded >= f277).all() and folded.sum() > f277.sum()
    region = null_region((SIZE, SIZE), scale, "F277W")
    with caplog.at_level(logging.WARNING, logger="ami3.core.badpix"):
        correct_bad_pixels(np.ones((1, SIZE, SIZE)), np.zeros((1, SIZE, SIZE), bool),
                           np.ones((SIZE, SIZE)), region)
    assert any("poorly constrained" in r.message for r in caplog.records)


def test_gaussian_interpolation_exact_on_a_plane():
    yy, xx = np.mgrid[:20, :20]
    img = (2.0 + 0.3 * xx - 0.1 * yy)[None].astype(float)
    bad = np.zeros(img.shape, bool)
    bad[0, 10, 9] = True
    out = gaussian_interpolation(np.where(bad, np.nan, img), bad)
    assert out[0, 10, 9] == pytest.approx(img[0, 10, 9], rel=1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu(sims, region):
    sci, err, dq, _ = _window(sims[0])
    args = (sci, bad_pixel_mask(sci, dq), _sigma(err), region)
    cpu = correct_bad_pixels(*args, device="cpu", dtype=torch.float64)
    gpu = correct_bad_pixels(*args, device="cuda", dtype=torch.float64)
    assert np.array_equal(cpu.new, gpu.new) and np.array_equal(cpu.usable, gpu.usable)
    assert np.allclose(cpu.images, gpu.images, rtol=1e-6, atol=1e-6 * np.nanmax(sci))


# -- corrected values against the noiseless truth ---------------------------------------------
def test_core_bad_pixels_within_3_sigma(sims, corrected):
    sim = sims[0]
    _, _, dq, truth = _window(sim)
    bad = corrected.bad
    assert bad[0].sum() == 15 and corrected.usable.all()
    dev = (corrected.images - truth) / _pixel_noise(sim, truth)
    assert np.mean(np.abs(dev[bad]) < 3) >= 0.95
    assert np.isfinite(corrected.images).all()


# -- closure phases -----------------------------------------------------------------------
def _extract_cp(images, pixel_scale, filter_name):
    """Closure phases from the pipeline's own extraction (frame-averaged bispectrum)."""
    observables = pytest.importorskip("ami3.core.extraction")
    bis = observables.extract_raw(images, pixel_scale, filter_name).bispectrum
    mean = bis.mean(0)
    return np.angle(mean), np.std(np.angle(bis * np.conj(mean)), axis=0) / np.sqrt(len(bis))


@pytest.mark.parametrize("estimator", [closure_phases, _extract_cp],
                         ids=["independent-dft", "ami3-extract"])
def test_closure_phases_match_defect_free_data(sims, corrected, estimator):
    sim, clean_sim = sims
    scale = sim.params.pixel_scale_mas
    cp_clean, cp_err = estimator(clean_sim.sci[WIN], scale, "F480M")
    cp_fix, _ = estimator(corrected.images, scale, "F480M")
    gauss = gaussian_interpolation(sim.sci[WIN], corrected.bad)
    cp_gauss, _ = estimator(gauss, scale, "F480M")
    rms_fix = np.sqrt(np.mean(np.angle(np.exp(1j * (cp_fix - cp_clean))) ** 2))
    rms_gauss = np.sqrt(np.mean(np.angle(np.exp(1j * (cp_gauss - cp_clean))) ** 2))
    assert rms_fix <= 0.3 * np.median(cp_err)
    assert rms_fix < rms_gauss / 10


# -- detection ------------------------------------------------------------------------------
def test_detects_unflagged_hot_pixels_and_hits(region):
    p = SimParams(**BASE, hot_pixels=12, unflagged_cosmic_rays=25, defect_radius_px=22.0,
                  hot_pixel_e=1500.0, cosmic_ray_e=2500.0)
    sim = simulate_exposure(p)
    sci, err, dq, truth = _window(sim)
    flagged = bad_pixel_mask(sci, dq)
    res = correct_bad_pixels(sci, flagged, _sigma(err), region)
    assert np.array_equal(res.bad, flagged) and not (res.bad & res.new).any()
    d, conv, off = sim.truth.defects, sim.electrons_per_dn_s, WIN[1].start
    sigma_e = _pixel_noise(sim, truth) * conv
    events = [(i, y - off, x - off, a) for (x, y), a in zip(d.hot_pixels, d.hot_pixel_e)
              for i in range(p.nints)]
    events += [(i, y - off, x - off, a) for (i, x, y), a in
               zip(d.unflagged_cosmic_rays, d.unflagged_cosmic_ray_e)]
    strong = [(i, y, x) for i, y, x, a in events if a >= 10 * sigma_e[i, y, x]]
    assert len(strong) >= 50
    found = np.mean([res.new[e] for e in strong])
    assert found >= 0.95
    # no ringing lobes of the hits flagged: new flags off the injected defects are rare
    injected = np.zeros(res.new.shape, bool)
    for i, y, x, _ in events:
        injected[i, y, x] = True
    assert (res.new & ~injected).mean() < 1e-3
    # the found outliers are corrected back to the truth within a few sigma
    hit = np.array([e for e in strong if res.new[e]]).T
    dev = (res.images - truth)[tuple(hit)] / _pixel_noise(sim, truth)[tuple(hit)]
    assert np.mean(np.abs(dev) < 3) >= 0.9


def test_clean_data_few_false_flags(sims, region):
    sci, err, dq, _ = _window(sims[1])
    res = correct_bad_pixels(sci, bad_pixel_mask(sci, dq), _sigma(err), region)
    assert res.new.mean() < 1e-3
    assert 0.8 < res.noise_scale < 1.5


# -- impossible integrations ------------------------------------------------------------------
def test_impossible_integrations_flagged(sims, region, caplog):
    sci, err, dq, _ = _window(sims[1])
    sci = sci.copy()
    sci[0] = np.nan
    rng = np.random.default_rng(5)
    sci[1].flat[rng.choice(sci[1].size, 2000, replace=False)] = np.nan
    sci[2, 28:42, 28:42] = np.nan  # a 14x14 hole in the core: too few constraints inside
    with caplog.at_level(logging.WARNING, logger="ami3.core.badpix"):
        res = correct_bad_pixels(sci, bad_pixel_mask(sci, dq), _sigma(err), region)
    assert res.usable.tolist() == [False] * 3 + [True] * (len(sci) - 3)
    assert "null region can constrain" in res.reasons[0]
    assert "ill-posed" in res.reasons[2]
    assert np.isnan(res.images[0]).all() and res.n_corrected[:3].tolist() == [0, 0, 0]
    assert np.isnan(res.images[2, 30, 30])  # left as it was, not filled with garbage
    assert sum("integration 2" in r.message for r in caplog.records) == 1
    assert np.isfinite(res.images[3:]).all()


def test_chunks_give_the_same_correction(sims, region):
    sci, err, dq, _ = _window(sims[0])
    bad = bad_pixel_mask(sci, dq)
    whole = correct_bad_pixels(sci, bad, _sigma(err), region, BadPixOptions(detect=False))
    parts = correct_bad_pixels(sci, bad, _sigma(err), region,
                               BadPixOptions(detect=False, chunk=3))
    assert np.allclose(whole.images[bad], parts.images[bad], rtol=1e-5)
    assert np.array_equal(whole.inflation, parts.inflation)
