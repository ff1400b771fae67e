"""The simulator's detector physics: charge migration up the ramp, inter-pixel capacitance,
intra-pixel sensitivity, the detector-fixed flat-field map and the pointing offset.

Every expectation is independent of the code under test: scalar recursions and first-order
formulas for charge migration, direct quadrature for the intra-pixel response, exact
integer shifts and the kernel's own autocorrelation for IPC.
"""

from __future__ import annotations

import numpy as np
import pytest
from astropy.io import fits
from scipy.signal import correlate2d

from ami3.cli import main
from ami3.errors import ConfigError
from ami3.instrument import PIXEL_SCALE_MAS, SUB80_REFERENCE_ROWS
from ami3.simulate import SimParams, read_truth, simulate_exposure
from ami3.simulate.detector import (
    apply_ipc,
    flat_pattern,
    ipc_kernel,
    migrate_charge,
)
from ami3.simulate.optics import OversampledImage, pixel_spectrum, pixel_transfer, pixelate

Q_REF = 30000.0
FAST = dict(n_wavelengths=3, pupil_samples=32, nints=1)
ROWS = slice(SUB80_REFERENCE_ROWS, None)


def _electrons(res) -> np.ndarray:
    """SCI of the illuminated rows as electrons per integration."""
    return res.sci[:, ROWS].astype(float) * res.electrons_per_dn_s


# -- charge migration ----------------------------------------------------------------------

def test_charge_migration_conserves_the_total_charge_edges_included():
    rng = np.random.default_rng(3)
    img = rng.uniform(0, 60000, (2, 9, 11))
    img[:, 0, 0] = 90000.0  # a bright corner: its charge must stay in the array
    for ngroups in (1, 2, 13):
        out = migrate_charge(img, ngroups, 0.05)
        assert np.allclose(out.sum(axis=(1, 2)), img.sum(axis=(1, 2)), rtol=1e-12)
        assert not np.allclose(out, img)


def _two_pixel_truth(a: float, b: float, ngroups: int, s: float) -> tuple[float, float]:
    """The two-pixel ramp (pixels exchange deflected charge), step by step, as slopes x N."""
    qa = qb = 0.0
    reads = []
    for _ in range(ngroups):
        fa = s * (qa + a / 2) / Q_REF
        fb = s * (qb + b / 2) / Q_REF
        qa, qb = qa + a * (1 - fa) + b * fb, qb + b * (1 - fb) + a * fa
        reads.append((qa, qb))
    if ngroups == 1:
        return reads[0]
    (a1, b1), (an, bn) = reads[0], reads[-1]
    k = ngroups / (ngroups - 1)
    return (an - a1) * k, (bn - b1) * k


@pytest.mark.parametrize("ngroups", [1, 2, 5, 13])
def test_charge_migration_matches_the_two_pixel_ramp(ngroups):
    s = 0.02
    total_a, total_b = 62000.0, 20000.0
    img = np.array([[total_a, total_b]])
    out = migrate_charge(img, ngroups, s)
    truth = _two_pixel_truth(total_a / ngroups, total_b / ngroups, ngroups, s)
    assert np.allclose(out[0], truth, rtol=1e-12)


def test_charge_migration_loss_follows_the_first_order_formula():
    # A lone bright pixel on a dark array, rate r per group: to first order the ramp is
    # Q_k = k r - s r^2 k^2 / (2 Q_ref), so its slope loses s r (N + 1) / (2 Q_ref).
    s = 0.02
    losses = {}
    for rate in (2000.0, 4800.0):
        for ngroups in (5, 13):
            img = np.zeros((7, 7))
            img[3, 3] = rate * ngroups
            out = migrate_charge(img, ngroups, s)
            loss = 1 - out[3, 3] / img[3, 3]
            expect = s * rate * (ngroups + 1) / (2 * Q_REF)
            assert loss == pytest.approx(expect, rel=0.05)
            # the four edge neighbours share what left, equally; the corners get nothing
            assert np.allclose(out[[2, 4, 3, 3], [3, 3, 2, 4]], loss * img[3, 3] / 4)
            assert out[2, 2] == 0.0
            losses[rate, ngroups] = loss
    # grows with the count rate (peak counts) and, at one rate, with NGROUPS
    assert losses[4800.0, 5] > losses[2000.0, 5] and losses[2000.0, 13] > losses[2000.0, 5]


def test_charge_migration_off_and_zero_strength_change_nothing():
    img = np.random.default_rng(1).uniform(0, 1e5, (3, 5, 5))
    assert np.array_equal(migrate_charge(img, 13, 0.0), img)
    p = SimParams(photons=3e7, ngroups=13, noiseless=True, read_noise_e=0.0, **FAST)
    assert np.array_equal(simulate_exposure(p).sci,
                          simulate_exposure(p.replace(charge_migration=True,
                                                      migration_strength=0.0)).sci,
                          equal_nan=True)


def test_all_detector_physics_off_leaves_the_scene_light_untouched():
    p = SimParams(photons=1e7, noiseless=True, read_noise_e=0.0, **FAST)
    res = simulate_exposure(p)
    assert np.array_equal(res.sci[:, ROWS], res.noiseless[:, ROWS].astype(np.float32))
    on = simulate_exposure(p.replace(charge_migration=True, ipc=True, intrapixel=True,
                                     flat_error=0.005))
    assert not np.allclose(on.sci[:, ROWS], res.sci[:, ROWS], rtol=1e-4)


def test_default_strength_moves_under_one_percent_of_a_30000_e_peak():
    # The seed paper: charge migration below 1 % at a 30,000 e- peak (F480M, 5 groups).
    p = SimParams(noiseless=True, read_noise_e=0.0, ngroups=5, **FAST)
    base = simulate_exposure(p)
    photons = p.photons * Q_REF / (base.noiseless.max() * base.electrons_per_dn_s)
    off = _electrons(simulate_exposure(p.replace(photons=photons)))[0]
    on = _electrons(simulate_exposure(p.replace(photons=photons, charge_migration=True)))[0]
    peak = np.unravel_index(np.argmax(off), off.shape)
    assert off[peak] == pytest.approx(Q_REF, rel=1e-5)
    assert 0.005 < 1 - on[peak] / off[peak] < 0.01
    assert on.sum() == pytest.approx(off.sum(), rel=1e-6)


# -- inter-pixel capacitance --------------------------------------------------------------

def test_ipc_kernel_sums_to_one_and_a_delta_spreads_as_the_kernel():
    k = ipc_kernel(0.006, 0.0006)
    assert k.sum() == pytest.approx(1.0, abs=1e-15)
    assert k[1, 1] == pytest.approx(1 - 4 * 0.0066)
    img = np.zeros((2, 9, 9))
    img[1, 4, 5] = 1000.0
    out = apply_ipc(img, k)
    assert np.allclose(out[1, 3:6, 4:7], 1000.0 * k) and np.count_nonzero(out[1]) == 9
    assert np.count_nonzero(out[0]) == 0


def test_ipc_correlates_the_photon_noise_of_neighbours():
    p = SimParams(nints=400, photons=0.0, background_e=2000.0, read_noise_e=0.0, ipc=True,
                  ipc_edge=0.01, ipc_diagonal=0.001, n_wavelengths=1, pupil_samples=32)
    e = _electrons(simulate_exposure(p))[:, 2:-2, 2:-2]
    d = e - e.mean(axis=0)
    corr = (d[:, :, 1:] * d[:, :, :-1]).mean() / d.var()
    k = ipc_kernel(0.01, 0.001)
    auto = correlate2d(k, k)  # white noise through k: correlation = autocorrelation of k
    assert corr == pytest.approx(auto[2, 3] / auto[2, 2], abs=0.003)


# -- intra-pixel sensitivity --------------------------------------------------------------

def test_pixel_transfer_is_the_transform_of_the_intrapixel_profile():
    a = 0.05
    u = (np.arange(100000) + 0.5) / 100000 - 0.5
    r = (1 - a * (2 * u) ** 2) / (1 - a / 3)
    f = np.array([0.0, 1e-4, 0.013, 0.3, 1.0, 1.6, 2.0])
    quad = [np.mean(r * np.cos(2 * np.pi * fi * u)) for fi in f]
    assert np.allclose(pixel_transfer(f, a), quad, atol=1e-9)
    assert np.array_equal(pixel_transfer(f, 0.0), np.sinc(f))


def test_intrapixel_response_weights_the_light_across_each_pixel():
    # A band-limited Gaussian on the oversampled grid, pixelated with the response, against
    # direct quadrature of Gaussian x r(u) r(v) over each pixel.
    a, sigma, (x0, y0) = 0.04, 1.3, (10.3, 9.6)
    os_, m, shape = 4, 4, (20, 20)
    ys, xs = (OversampledImage.axis(n, os_, m) for n in shape)

    def g(t, c):
        return np.exp(-0.5 * ((t - c) / sigma) ** 2) / (np.sqrt(2 * np.pi) * sigma)

    data = np.outer(g(ys, y0), g(xs, x0)) / os_**2
    grid = OversampledImage(data, shape, os_, m)
    img = pixelate(pixel_spectrum(grid, a), grid)[0]
    u = (np.arange(2000) + 0.5) / 2000 - 0.5
    r = (1 - a * (2 * u) ** 2) / (1 - a / 3)
    px = np.array([np.mean(g(i + u, x0) * r) for i in range(shape[1])])
    py = np.array([np.mean(g(j + u, y0) * r) for j in range(shape[0])])
    assert np.allclose(img, np.outer(py, px), atol=1e-9, rtol=1e-6)
    # centred light gains, and the star's total is kept to the profile's mean of 1
    plain = pixelate(pixel_spectrum(grid), grid)[0]
    assert img[10, 10] > plain[10, 10] and img.sum() == pytest.approx(plain.sum(), rel=2e-3)


# -- flat field and pointing --------------------------------------------------------------

def test_flat_map_has_the_requested_rms_and_stays_on_the_detector():
    flat = flat_pattern((80, 80), 0.005, 21)
    assert flat.mean() == pytest.approx(1.0, abs=3 * 0.005 / 80)
    assert flat.std() == pytest.approx(0.005, rel=0.04)
    # one flat seed, different exposures and visits: the same map, whatever the noise seeds
    p = SimParams(photons=0.0, background_e=1000.0, noiseless=True, read_noise_e=0.0,
                  flat_error=0.005, flat_seed=21, n_wavelengths=1, pupil_samples=32, nints=1)
    a = _electrons(simulate_exposure(p))[0]
    b = _electrons(simulate_exposure(p.replace(seed=5, visit_seed=9)))[0]
    assert np.allclose(a / 1000.0, flat[ROWS], rtol=1e-6) and np.array_equal(a, b)


def _centroid(img: np.ndarray, x: float, y: float, sigma: float = 3.0) -> np.ndarray:
    """Centroid (x, y) under a Gaussian window at (x, y): a smooth window keeps the sum over
    pixels equal to the integral for this band-limited image, whatever the sub-pixel phase."""
    yy, xx = np.mgrid[: img.shape[0], : img.shape[1]]
    w = img * np.exp(-0.5 * ((xx - x) ** 2 + (yy - y) ** 2) / sigma**2)
    return np.array([(w * xx).sum(), (w * yy).sum()]) / w.sum()


def test_pointing_offset_moves_the_star_by_offset_over_pixel_scale():
    p = SimParams(noiseless=True, read_noise_e=0.0, **FAST)
    base = simulate_exposure(p).noiseless[0]
    # whole pixels: the image moves as a whole (up to the far wings that the padded
    # optics grid wraps, ~3e-8 of the peak)
    shift = (5, -3)
    pointing = tuple(n * s / 1000.0 for n, s in zip(shift, PIXEL_SCALE_MAS, strict=True))
    moved = simulate_exposure(p.replace(pointing_arcsec=pointing))
    assert np.allclose(moved.noiseless[0, 20:60, 20:60], base[23:63, 15:55], rtol=0,
                       atol=1e-7 * base.max())
    # program 1093's second pointing: the centroid moves by offset / pixel scale
    pointing = (-0.915, 0.924)
    res = simulate_exposure(p.replace(pointing_arcsec=pointing))
    d = np.array(pointing) * 1000.0 / np.array(PIXEL_SCALE_MAS)
    c0 = _centroid(base, 40.0, 40.0)
    c1 = _centroid(res.noiseless[0], 40.0 + d[0], 40.0 + d[1])
    assert np.allclose(c1 - c0, d, rtol=0, atol=1e-6)
    assert np.allclose(res.truth.star_xy, (40.0 + d[0], 40.0 + d[1]), atol=1e-12)
    assert (res.primary_header["XOFFSET"], res.primary_header["YOFFSET"]) == pointing


def test_flat_map_does_not_move_with_the_pointing():
    p = SimParams(noiseless=True, read_noise_e=0.0, flat_error=0.01, flat_seed=4, **FAST)
    flat = flat_pattern((80, 80), 0.01, 4)
    for pointing in ((0.0, 0.0), (-0.915, 0.924)):
        on = simulate_exposure(p.replace(pointing_arcsec=pointing))
        off = simulate_exposure(p.replace(pointing_arcsec=pointing, flat_error=0.0))
        lit = off.sci[0] > 1e-3 * np.nanmax(off.sci[0])
        assert np.allclose(on.sci[0][lit] / off.sci[0][lit], flat[lit], rtol=1e-5)


def test_recentred_cube_keeps_the_star_and_slides_the_flat_map():
    p = SimParams(noiseless=True, read_noise_e=0.0, flat_error=0.01, flat_seed=4, **FAST)
    pointing = (-0.915, 0.924)
    d = np.array(pointing) * 1000.0 / np.array(PIXEL_SCALE_MAS)
    whole = np.round(d).astype(int)
    res = simulate_exposure(p.replace(pointing_arcsec=pointing, recentre=True))
    assert np.allclose(res.truth.star_xy, 40.0 + d - whole, atol=1e-12)
    off = simulate_exposure(p.replace(pointing_arcsec=pointing, recentre=True, flat_error=0.0))
    # the detector's map, drawn independently: the subarray's pixels, then a wider frame
    m = 24
    core = 1 + 0.01 * np.random.default_rng([4, 103]).standard_normal((80, 80))
    big = 1 + 0.01 * np.random.default_rng([4, 104]).standard_normal((80 + 2 * m,) * 2)
    big[m:m + 80, m:m + 80] = core
    seen = big[m + whole[1]:m + whole[1] + 80, m + whole[0]:m + whole[0] + 80]
    lit = off.sci[0] > 1e-3 * np.nanmax(off.sci[0])
    assert np.allclose(res.sci[0][lit] / off.sci[0][lit], seen[lit], rtol=1e-5)
    assert (res.primary_header["SIMWINX"], res.primary_header["SIMWINY"]) == tuple(whole)


# -- parameters, headers, truth, command line ----------------------------------------------

@pytest.mark.parametrize("bad", [dict(migration_strength=-0.1), dict(ipc_edge=0.3),
                                 dict(intrapixel_edge=1.0), dict(pointing_arcsec=(2.0, 0.0)),
                                 dict(pointing_arcsec=(1.0,)),
                                 dict(pointing_arcsec=(1.7, 0.0), recentre=True)])
def test_bad_physics_parameters_are_refused(bad):
    with pytest.raises(ConfigError, match="simulation parameters"):
        SimParams(**bad)


def test_cli_switches_reach_the_header_and_the_truth(tmp_path):
    out = tmp_path / "phys_calints.fits"
    assert main(["simulate", "--out", str(out), "--nints", "1", "--ngroups", "13",
                 "--detector-physics", "--ipc-edge", "0.005", "--flat-seed", "3",
                 "--pointing", "-0.915", "0.924"]) == 0
    p = read_truth(out).params
    assert (p.charge_migration, p.ipc, p.intrapixel, p.ngroups) == (True, True, True, 13)
    assert (p.ipc_edge, p.flat_error, p.flat_seed, p.pointing_arcsec) == (
        0.005, 0.005, 3, (-0.915, 0.924))
    with fits.open(out) as hdul:
        h = hdul[0].header
        assert (h["XOFFSET"], h["YOFFSET"], h["NGROUPS"]) == (-0.915, 0.924, 13)
        assert (h["SIMCMIG"], h["SIMIPCE"], h["SIMFLAT"], h["SIMFSEED"]) == (
            p.migration_strength, 0.005, 0.005, 3)
    plain = tmp_path / "plain_calints.fits"
    assert main(["simulate", "--out", str(plain), "--nints", "1"]) == 0
    with fits.open(plain) as hdul:
        assert (hdul[0].header["SIMCMIG"], hdul[0].header["SIMIPCE"]) == (0.0, 0.0)
        assert (hdul[0].header["XOFFSET"], hdul[0].header["YOFFSET"]) == (0.0, 0.0)


def test_toml_keys_switch_the_physics_on(tmp_path):
    cfg = tmp_path / "sim.toml"
    cfg.write_text('[defaults]\nnints = 1\nn_wavelengths = 3\npupil_samples = 32\n'
                   'charge_migration = true\nflat_error = 0.005\nflat_seed = 8\n'
                   '[[exposure]]\nout = "a_calints.fits"\n'
                   '[[exposure]]\nout = "b_calints.fits"\npointing_arcsec = [-0.915, 0.924]\n')
    assert main(["simulate", str(cfg)]) == 0
    a, b = (read_truth(tmp_path / n).params for n in ("a_calints.fits", "b_calints.fits"))
    assert a.charge_migration and b.charge_migration and a.flat_seed == b.flat_seed == 8
    assert b.pointing_arcsec == (-0.915, 0.924) and a.pointing_arcsec == (0.0, 0.0)
