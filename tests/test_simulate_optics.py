"""Optics of the simulator against analytic physics (hexagon transform, MTF geometry)."""

from __future__ import annotations

from itertools import combinations

import numpy as np
import pytest
from test_simulate_truth import (
    HOLES_DET,
    MAS,
    SCALE,
    gaussian_centroid,
    nrm_intensity,
    pixel_integrated,
)

from ami3.instrument import Mask, get_filter
from ami3.simulate import SimParams, make_pupil, oversampled_psf, psf, simulate_exposure
from ami3.simulate.optics import OversampledImage


@pytest.mark.parametrize("rotation,wl", [(0.0, 4.3e-6), (12.0, 4.3e-6), (0.0, 2.5e-6)])
def test_single_hole_monochromatic_matches_hexagon_fraunhofer(rotation, wl):
    hole = np.array([[0.4, -0.3]])  # V2-V3; detector frame is its point reflection
    x0, y0 = 40.0 + 0.21, 40.0 - 0.37
    img = psf([wl], [1.0], (0.21, -0.37), mask=Mask(hole_centres=hole), rotation_deg=rotation)
    # the rotated mask rotates the hole centre too; a lone hole's intensity ignores it
    core = slice(34, 47)
    truth = pixel_integrated(np.arange(34, 47), np.arange(34, 47), x0, y0, [wl], [1.0],
                             -hole, nodes=6, rot=rotation)
    rel = np.abs(img[core, core] - truth) / truth.max()
    assert rel.max() < 1e-3
    # pointwise on the oversampled grid, before pixel integration
    pup = make_pupil(Mask(hole_centres=hole), rotation_deg=rotation)
    grid = oversampled_psf(pup, [wl], [1.0], (x0, y0), oversample=4, shape=(80, 80))
    ax = OversampledImage.axis(80, 4, grid.margin)
    sel = np.abs(ax - 40) < 6
    tx = (ax[sel] - x0) * SCALE[0] * MAS + 1e-13
    ty = (ax[sel] - y0) * SCALE[1] * MAS + 1.3e-13
    ana = nrm_intensity(tx[None, :], ty[:, None], wl, -hole, rot=rotation)
    ana *= SCALE[0] * SCALE[1] * MAS**2 / 16
    sim = grid.data[np.ix_(sel, sel)]
    assert np.abs(sim - ana).max() / ana.max() < 1e-3


def test_full_image_and_flux_match_analytic_seven_hole_pattern():
    params = SimParams(nints=1, noiseless=True, n_wavelengths=5, photons=1e6,
                       offset_px=(0.3, -0.2))
    res = simulate_exposure(params)
    electrons = res.noiseless[0] * params.gain * params.ngroups * params.tframe
    wl, w = get_filter("F480M").transmission(5)
    truth = 1e6 * pixel_integrated(np.arange(80), np.arange(80), 40.3, 39.8, wl, w, HOLES_DET)
    truth[:4] = 0.0  # the reference rows receive no light
    # flux: what falls on the illuminated rows, computed analytically (~91 % here)
    assert abs(electrons.sum() / truth.sum() - 1) < 5e-3
    assert 0.85 < truth.sum() / 1e6 < 0.99
    assert np.abs(electrons - truth).max() / truth.max() < 1e-3


def _power(img: np.ndarray, pad: int) -> np.ndarray:
    return np.abs(np.fft.fftshift(np.fft.fft2(img, s=(80 * pad, 80 * pad)))) ** 2


@pytest.mark.parametrize("rotation", [0.0, 4.0])
def test_splodges_at_predicted_frequencies(rotation):
    pad = 4
    params = SimParams(nints=1, noiseless=True, n_wavelengths=1, photons=1.0,
                       mask_rotation_deg=rotation)
    img = simulate_exposure(params).noiseless[0]
    t = np.deg2rad(rotation)  # the mask option rotates the detector-frame holes CCW
    holes = HOLES_DET @ np.array([[np.cos(t), np.sin(t)], [-np.sin(t), np.cos(t)]])
    amp = np.sqrt(_power(img, pad))
    wl = get_filter("F480M").transmission(1)[0][0]
    c = 80 * pad // 2
    worst = 0.0
    for m, n in combinations(range(7), 2):
        for sign in (1, -1):
            b = sign * (holes[n] - holes[m])
            px = c + b[0] / wl * SCALE[0] * MAS * 80 * pad
            py = c + b[1] / wl * SCALE[1] * MAS * 80 * pad
            ix, iy = int(round(px)), int(round(py))
            sub = amp[iy - 5:iy + 6, ix - 5:ix + 6]
            jy, jx = np.unravel_index(sub.argmax(), sub.shape)
            jy, jx = iy - 5 + jy, ix - 5 + jx
            assert 0 < jx - (ix - 5) < 10 and 0 < jy - (iy - 5) < 10, "peak on the search edge"
            a = amp[jy, jx - 1:jx + 2]
            b_ = amp[jy - 1:jy + 2, jx]
            fx = jx + 0.5 * (a[0] - a[2]) / (a[0] - 2 * a[1] + a[2])
            fy = jy + 0.5 * (b_[0] - b_[2]) / (b_[0] - 2 * b_[1] + b_[2])
            worst = max(worst, np.hypot(fx - px, fy - py) / pad)  # in Fourier pixels (1/80)
    assert worst < 0.3


def test_no_power_beyond_mtf_support():
    pad = 2
    params = SimParams(nints=1, noiseless=True, n_wavelengths=11, photons=1.0)
    power = _power(simulate_exposure(params).noiseless[0], pad)
    wl, _ = get_filter("F480M").transmission(11)
    c = 80 * pad // 2
    fy, fx = np.mgrid[-c:c, -c:c] / (80 * pad)  # cycles per pixel
    vectors = [np.zeros(2)] + [s * (HOLES_DET[n] - HOLES_DET[m])
                               for m, n in combinations(range(7), 2) for s in (1, -1)]
    reach = 2 * 0.82 / np.sqrt(3) + 0.1  # hexagon autocorrelation radius (+10 cm)
    outside = np.ones(power.shape, bool)
    for lam in np.linspace(wl.min() * 0.98, wl.max() * 1.02, 9):
        x, y = fx / (SCALE[0] * MAS) * lam, fy / (SCALE[1] * MAS) * lam  # metres in the pupil
        for b in vectors:
            outside &= np.hypot(x - b[0], y - b[1]) > reach
    assert outside.sum() > 0.5 * outside.size
    # the analytic image has a 1.3e-6 floor here from its truncation by the array edges
    assert power[outside].max() / power.max() < 1e-5


@pytest.mark.parametrize("offset", [(0.3, -0.2), (-1.7, 2.45)])
def test_centroid_equals_offset(offset):
    params = SimParams(nints=1, noiseless=True, n_wavelengths=5, photons=1.0, offset_px=offset)
    img = simulate_exposure(params).noiseless[0]
    x, y = gaussian_centroid(img, (40.0, 40.0))
    assert abs(x - (40 + offset[0])) < 0.01 and abs(y - (40 + offset[1])) < 0.01


def test_pistons_change_fringes_not_flux():
    base = SimParams(nints=1, noiseless=True, n_wavelengths=3, photons=1.0)
    flat = simulate_exposure(base).noiseless[0]
    bumpy = simulate_exposure(base.replace(piston_rms_nm=50.0, tilt_rms_nm=10.0)).noiseless[0]
    assert abs(bumpy.sum() / flat.sum() - 1) < 2e-3
    assert np.abs(bumpy - flat).max() > 1e-2 * flat.max()


def test_extended_disk_scales_splodges_by_disk_visibility():
    from scipy.special import j1

    pad, size = 4, 60.0
    p = SimParams(nints=1, noiseless=True, n_wavelengths=1, photons=1.0)
    point = np.sqrt(_power(simulate_exposure(p).noiseless[0], pad))
    disk_img = simulate_exposure(p.replace(scene="disk", size_mas=size)).noiseless[0]
    disk = np.sqrt(_power(disk_img, pad))
    wl = get_filter("F480M").transmission(1)[0][0]
    c = 80 * pad // 2
    for m, n in [(0, 1), (2, 3), (1, 5)]:
        b = HOLES_DET[n] - HOLES_DET[m]
        ix = int(round(c + b[0] / wl * SCALE[0] * MAS * 80 * pad))
        iy = int(round(c + b[1] / wl * SCALE[1] * MAS * 80 * pad))
        z = np.pi * size * MAS * np.hypot(*b) / wl
        assert abs(disk[iy, ix] / point[iy, ix] - 2 * j1(z) / z) < 0.01
