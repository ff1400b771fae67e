"""The simulator's full pupil (CLEARP): geometry against the published obscuration, the
gridded transform against the NRM's independent hexagon transform, and the written file."""

from __future__ import annotations

import numpy as np
import pytest
from astropy.io import fits

from ami3.cli import main
from ami3.errors import ConfigError
from ami3.instrument import Mask, clearp, get_filter
from ami3.simulate import SimParams, read_truth, simulate_exposure
from ami3.simulate.optics import MAS_TO_RAD, field, full_field
from ami3.simulate.pupil import FullPupil, make_full_pupil, make_pupil

FAST = dict(n_wavelengths=3, pupil_samples=32, nints=1)


def _sampled(n: int = 1400):
    pitch = 7.0 / n
    c = (np.arange(n) - (n - 1) / 2.0) * pitch
    xx, yy = np.meshgrid(c, c)
    seg = clearp._in_hexagons(xx, yy, clearp.segment_centres(), clearp.SEGMENT_FLAT_TO_FLAT_M)
    return xx, yy, seg


@pytest.mark.slow
def test_par_disc_and_holder_hide_the_published_fractions_of_the_segments():
    xx, yy, seg = _sampled()
    disc = np.hypot(xx, yy) <= clearp.CLEARP_PAR_RADIUS_M
    holder = clearp._on_struts(xx, yy, clearp.CLEARP_STRUTS) & ~disc
    area = seg.sum()
    assert (seg & disc).sum() / area == pytest.approx(0.038, abs=0.001)
    assert (seg & holder).sum() / area == pytest.approx(0.021, abs=0.001)
    assert len(clearp.segment_centres()) == 18


def test_segments_sit_on_the_nrm_hole_lattice():
    # every NRM hole lies on a segment centre (the mask sits on the primary's segments)
    seg = clearp.segment_centres()
    d = np.hypot(*(Mask().hole_centres[:, None, :] - seg[None]).transpose(2, 0, 1))
    assert d.min(axis=1).max() < 1e-3


def test_full_pupil_is_point_reflected_into_the_detector_frame():
    pup = make_full_pupil(samples=136)
    c = pup.coords
    j0 = np.argmin(np.abs(c))
    # the +V3 struts (telescope's and PAR's, 0.117 m wide) lie along -y on the detector
    up = pup.transmission[np.argmin(np.abs(c - 2.0)), j0]
    down = pup.transmission[np.argmin(np.abs(c + 2.0)), j0]
    assert down == 0.0 and up > 0.9
    assert pup.area == pytest.approx(clearp.ClearPupil.measure(700).clearp_area, rel=0.01)


@pytest.mark.slow
def test_gridded_transform_of_one_segment_matches_the_hexagon_tile_transform():
    # one segment as a FullPupil against the NRM code's analytic hexagon tile at that centre
    centre = np.array([[1.14315, 1.98]])
    hole = make_pupil(Mask(hole_centres=-centre, flat_to_flat=1.313), samples=128)
    n, pitch = 512, 6.8 / 512
    c = (np.arange(n) - (n - 1) / 2.0) * pitch
    # anti-alias by 4 x 4 supersampling
    f = (c[:, None] + (np.arange(4)[None, :] + 0.5 - 2) / 4 * pitch).ravel()
    fx, fy = np.meshgrid(f, f)
    sub = clearp._in_hexagons(fx, fy, centre, 1.313).reshape(n, 4, n, 4).mean(axis=(1, 3))
    seg = np.where(sub > 0, 0, -1)
    pup = FullPupil(sub, pitch, seg, centre, np.zeros(1), np.zeros((1, 2)))
    wl = 4.3e-6
    theta = np.linspace(-40, 40, 61) * 65.6 * MAS_TO_RAD
    e_grid = full_field(pup, wl, theta, theta)
    e_tile = field(hole, wl, theta, theta)
    assert np.abs(e_grid - e_tile).max() < 2e-3 * np.abs(e_tile).max()


def test_segment_piston_changes_the_field_by_its_phase():
    pup = make_full_pupil(samples=64)
    wl = 4.8e-6
    pist = np.zeros(18)
    pist[3] = wl * 1e9 / 4  # a quarter wave: that segment's contribution turns by pi/2
    aberr = make_full_pupil(samples=64, pistons_nm=pist)
    e0 = full_field(pup, wl, np.zeros(1), np.zeros(1))[0, 0]
    e1 = full_field(aberr, wl, np.zeros(1), np.zeros(1))[0, 0]
    seg_area = (pup.transmission * (pup.segment == 3)).sum() * pup.pitch**2
    assert e0.real == pytest.approx(pup.area, rel=1e-9)
    assert e1 == pytest.approx(pup.area - seg_area + 1j * seg_area, rel=1e-9)


@pytest.mark.slow
def test_clearp_exposure_keeps_the_photons_and_is_sharper_than_the_mask():
    base = dict(FAST, photons=1e6, noiseless=True, filter="F430M")
    clear = simulate_exposure(SimParams(pupil="CLEARP", **base))
    nrm = simulate_exposure(SimParams(**base))
    e = clear.noiseless[0] * clear.electrons_per_dn_s
    # the 80 x 80 frame (less 4 reference rows) catches most of the photons
    assert 0.93 < e.sum() / 1e6 < 1.0
    # the peak of the full pupil's PSF: area / lambda^2 per steradian at the centre,
    # ~ (A_clear / A_nrm) times the mask's per photon
    ratio = clear.noiseless.max() / nrm.noiseless.max()
    area_ratio = make_full_pupil(samples=128).area / make_pupil().area
    assert ratio == pytest.approx(area_ratio, rel=0.15)
    assert get_filter("F430M")  # the filter exists for both pupils


@pytest.mark.slow
def test_cli_writes_clearp_with_its_truth(tmp_path):
    out = tmp_path / "clear_calints.fits"
    rc = main(["simulate", "--out", str(out), "--pupil", "clearp", "--nints", "1",
               "--scene", "binary", "--sep", "300", "--dmag", "2"])
    assert rc == 0
    assert fits.getheader(out)["PUPIL"] == "CLEARP"
    truth = read_truth(out)
    assert truth.params.pupil == "CLEARP" and len(truth.sources) == 2
    assert len(truth.pistons_nm) == 18


def test_unknown_pupil_is_a_config_error():
    with pytest.raises(ConfigError, match="pupil 'GR700XD' not one of NRM, CLEARP"):
        SimParams(pupil="GR700XD")
