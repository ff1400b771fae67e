"""Simulated exposures: sky convention, noise, defects, determinism, calints layout, truth."""

from __future__ import annotations

import numpy as np
import pytest
from astropy.io import fits
from test_simulate_truth import SCALE, gaussian_centroid

from ami3.errors import ConfigError, ProcessingError
from ami3.simulate import SimParams, read_truth, simulate_exposure, simulate_point_and_binary

YANG = 0.5613  # ami-facts V3I_YANG for NIRISS


def _expected_offset(sep, pa, roll):
    """ami-facts: theta_det = atan2(-dx, dy) = PA - (ROLL_REF + V3I_YANG), per-axis scale."""
    theta = np.deg2rad(pa - (roll + YANG))
    return -sep * np.sin(theta) / SCALE[0], sep * np.cos(theta) / SCALE[1]


@pytest.mark.parametrize("roll,sep", [(0.0, 400.0), (90.0, 400.0), (171.8, 400.0),
                                      (300.0, 400.0), (171.8, 1100.0)])
def test_companion_lands_where_the_sky_convention_says(roll, sep):
    pa, dmag = 33.0, 1.0
    common = dict(nints=1, noiseless=True, n_wavelengths=3, photons=1e6, roll_deg=roll)
    binary = simulate_exposure(SimParams(scene="binary", sep_mas=sep, pa_deg=pa, dmag=dmag,
                                         **common))
    f_primary = 1.0 / (1.0 + 10 ** (-0.4 * dmag))
    single = simulate_exposure(SimParams(scene="point", **{**common, "photons": 1e6 * f_primary}))
    companion = binary.noiseless[0] - single.noiseless[0]
    start = np.unravel_index(np.argmax(companion), companion.shape)
    x, y = gaussian_centroid(companion, (start[1], start[0]), sigma=3.0)
    dx, dy = _expected_offset(sep, pa, roll)
    assert abs(x - 40 - dx) < 0.02 and abs(y - 40 - dy) < 0.02
    # the header's CD matrix sends that offset to the same PA (ami-facts: CD is the authority)
    h = binary.sci_header
    cd = np.array([[h["CD1_1"], h["CD1_2"]], [h["CD2_1"], h["CD2_2"]]])
    dra, ddec = cd @ np.array([dx, dy])
    assert abs((np.rad2deg(np.arctan2(dra, ddec)) - pa + 180) % 360 - 180) < 1e-6
    assert abs(np.hypot(dra, ddec) * 3.6e6 - sep) < 1e-6 * sep
    assert h["ROLL_REF"] == roll and h["V3I_YANG"] == YANG and h["VPARITY"] == -1


def test_flat_patch_variance_is_photons_plus_read_noise():
    bg, rn = 2000.0, 18.3
    p = SimParams(nints=40, photons=0.0, background_e=bg, read_noise_e=rn, seed=3)
    res = simulate_exposure(p)
    e = res.sci[:, 10:70, 10:70].astype(float) * p.gain * p.ngroups * p.tframe
    assert abs(e.mean() / bg - 1) < 0.01
    assert abs(e.var() / (bg + rn**2) - 1) < 0.05
    assert np.all(np.isnan(res.sci[:, :4])) and np.all(res.noiseless[:, :4] == 0)


def test_pixel_variance_over_integrations_follows_the_psf():
    p = SimParams(nints=200, photons=2e6, seed=11, n_wavelengths=3)
    res = simulate_exposure(p)
    conv = p.gain * p.integration_time
    e = res.sci[:, 25:55, 25:55].astype(float) * conv
    expect = res.noiseless[0, 25:55, 25:55] * conv + p.read_noise_e**2
    ratio = e.var(axis=0, ddof=1).sum() / expect.sum()
    assert abs(ratio - 1) < 0.05
    assert abs(e.mean(axis=0).sum() / (res.noiseless[0, 25:55, 25:55] * conv).sum() - 1) < 1e-3


def test_deterministic_for_a_seed_and_seeds_matter():
    p = SimParams(nints=3, scene="binary", jitter_px=0.05, piston_rms_nm=30.0, bad_pixels=4,
                  hot_pixels=2, cosmic_rays=3, unflagged_cosmic_rays=1, flat_error=0.01,
                  background_e=5.0, seed=7, n_wavelengths=3)
    a, b = simulate_exposure(p), simulate_exposure(p)
    for name in ("sci", "err", "dq", "noiseless"):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name
    c = simulate_exposure(p.replace(seed=8))
    assert not np.array_equal(a.sci, c.sci, equal_nan=True)
    # same visit seed: the static wavefront is shared, only the small drift differs
    d = simulate_exposure(p.replace(seed=8, visit_seed=7))
    diff = d.truth.pistons_nm - a.truth.pistons_nm
    assert 0 < np.std(diff) < 0.5 * np.std(a.truth.pistons_nm)


def test_defects_flags_and_truth():
    p = SimParams(nints=4, photons=1e6, bad_pixels=6, hot_pixels=3, cosmic_rays=5,
                  unflagged_cosmic_rays=2, defect_radius_px=15.0, seed=5, n_wavelengths=3)
    res = simulate_exposure(p)
    d = res.truth.defects
    assert d.bad_pixels.shape == (6, 2) and d.cosmic_rays.shape == (5, 3)
    for x, y in d.bad_pixels:
        assert np.all(np.isnan(res.sci[:, y, x])) and np.all(res.dq[:, y, x] & 1)
        assert np.hypot(x - 40, y - 40) <= 15.0
    for i, x, y in d.cosmic_rays:
        assert res.dq[i, y, x] & 4
    assert np.count_nonzero(res.dq[:, 4:] & 4) == 5
    conv = p.gain * p.integration_time
    for (i, x, y), q in zip(d.unflagged_cosmic_rays, d.unflagged_cosmic_ray_e, strict=True):
        assert res.dq[i, y, x] == 0
        excess = (res.sci[i, y, x] - res.noiseless[i, y, x]) * conv
        assert abs(excess - q) < 6 * np.sqrt(res.noiseless[i, y, x] * conv + q + 400)
    for (x, y), q in zip(d.hot_pixels, d.hot_pixel_e, strict=True):
        excess = (res.sci[:, y, x] - res.noiseless[:, y, x]).mean() * conv
        assert abs(excess - q) < 6 * np.sqrt((res.noiseless[0, y, x] * conv + q + 400) / 4)
    # reference rows: no light, flagged REFERENCE_PIXEL | DO_NOT_USE
    assert np.all(res.dq[:, :4] == np.uint32(2**31 + 1))


def test_written_calints_layout_headers_and_truth_round_trip(tmp_path):
    p = SimParams(nints=2, scene="binary", sep_mas=250.0, pa_deg=120.0, dmag=2.5, roll_deg=171.8,
                  jitter_px=0.03, bad_pixels=2, cosmic_rays=1, hot_pixels=1, offset_px=(0.4, -0.3),
                  piston_rms_nm=15.0, companions=((700.0, 10.0, 5.0),), seed=2, n_wavelengths=3)
    res = simulate_exposure(p)
    path = res.write(tmp_path / "sim_calints.fits")
    assert sorted(x.name for x in tmp_path.iterdir()) == ["sim_calints.fits"]  # atomic
    with pytest.raises(ProcessingError):
        res.write(path)
    with fits.open(path) as hdul:
        assert [h.name for h in hdul] == ["PRIMARY", "SCI", "ERR", "DQ", "TRUTH"]
        ph, sh = hdul[0].header, hdul["SCI"].header
        assert hdul[0].data is None
        for key, val in [("INSTRUME", "NIRISS"), ("EXP_TYPE", "NIS_AMI"), ("PUPIL", "NRM"),
                         ("FILTER", "F480M"), ("SUBARRAY", "SUB80"), ("NINTS", 2),
                         ("FILENAME", "sim_calints.fits"), ("IS_PSF", False)]:
            assert ph[key] == val
        for key in ("NGROUPS", "TFRAME", "READPATT", "DATE-OBS", "TIME-OBS", "TARGPROP",
                    "TARGNAME", "TARG_RA", "TARG_DEC", "PI_NAME", "PROGRAM", "OBSERVTN", "VISIT"):
            assert key in ph
        assert sh["BUNIT"] == "DN/s" and sh["PA_APER"] == pytest.approx(171.8 + YANG)
        assert sh["EFFINTTM"] == pytest.approx(ph["NGROUPS"] * ph["TFRAME"])
        assert sh["XPOSURE"] == pytest.approx(2 * sh["EFFINTTM"]) and sh["GAIN"] == p.gain
        assert hdul["SCI"].data.dtype == np.dtype(">f4") and hdul["SCI"].data.shape == (2, 80, 80)
        assert hdul["DQ"].data.dtype.kind == "u" and hdul["DQ"].data.dtype.itemsize == 4
        assert np.array_equal(hdul["SCI"].data, res.sci, equal_nan=True)
        assert np.array_equal(hdul["DQ"].data, res.dq)
    truth = read_truth(path)
    assert truth.params == p
    assert truth.sources == res.truth.sources and len(truth.sources) == 3
    assert np.allclose(truth.pistons_nm, res.truth.pistons_nm, rtol=0, atol=0)
    assert np.array_equal(truth.jitter_px, res.truth.jitter_px)
    for name in ("bad_pixels", "hot_pixels", "cosmic_rays", "cosmic_ray_e", "hot_pixel_e"):
        assert np.array_equal(getattr(truth.defects, name), getattr(res.truth.defects, name))
    assert truth.star_xy == (40.4, 39.7)


def test_point_and_binary_share_the_visit():
    cal, sci = simulate_point_and_binary(nints=2, piston_rms_nm=20.0, seed=4, n_wavelengths=3)
    assert cal.primary_header["IS_PSF"] and not sci.primary_header["IS_PSF"]
    assert cal.params.visit_seed == sci.params.visit_seed == 4
    assert len(sci.truth.sources) == 2 and len(cal.truth.sources) == 1
    assert np.std(sci.truth.pistons_nm - cal.truth.pistons_nm) < 0.5 * np.std(cal.truth.pistons_nm)


def test_bad_parameters_raise_one_config_error():
    with pytest.raises(ConfigError, match="filter.*scene|scene"):
        SimParams(filter="F999W", scene="galaxy")
    with pytest.raises(ConfigError, match="unknown simulation key"):
        SimParams.from_mapping({"nints": 2, "photon": 5})
    with pytest.raises(ConfigError, match="multiple"):
        SimParams(scene="multiple")
