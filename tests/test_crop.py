"""Centring and cropping against the simulator's truth (positions, jitter, hole tilts)."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from astropy.io import fits

from ami3.core.centring import find_centres, plan_cuts, slope_frequencies
from ami3.datamodels.calints import read_calints
from ami3.errors import ProcessingError
from ami3.instrument import PIXEL_SCALE_MAS
from ami3.simulate import SimParams, simulate_exposure
from ami3.steps.crop import CropStep

MAS = np.pi / 180 / 3.6e6


def truth_xy(result) -> tuple[np.ndarray, np.ndarray]:
    """True per-integration PSF positions: star position plus jitter."""
    x0, y0 = result.truth.star_xy
    return x0 + result.truth.jitter_px[:, 0], y0 + result.truth.jitter_px[:, 1]


def simulate(**kw):
    base = dict(nints=6, jitter_px=0.03, seed=1, n_wavelengths=5, oversample=2)
    base.update(kw)
    return simulate_exposure(SimParams(**base))


@pytest.fixture(autouse=True)
def _quiet_simulator(caplog):
    caplog.set_level(logging.ERROR, logger="ami3.simulate")


@pytest.mark.parametrize("offset", [(0.3, -0.2), (0.5, 0.5), (-0.45, 0.13), (0.0, 0.0)])
def test_noiseless_centres_match_truth(offset):
    sim = simulate(offset_px=offset, noiseless=True)
    c = find_centres(sim.sci, filter_name="F480M")
    tx, ty = truth_xy(sim)
    assert np.abs(c.x - tx).max() < 2e-3 and np.abs(c.y - ty).max() < 2e-3
    assert c.converged.all()


@pytest.mark.parametrize("filt,offset", [("F480M", (0.3, -0.2)), ("F480M", (-0.45, 0.37)),
                                         ("F380M", (0.21, 0.5)), ("F277W", (-0.1, -0.33))])
def test_1e7_photon_centres_match_truth(filt, offset):
    sim = simulate(filter=filt, offset_px=offset, photons=1e7, nints=12, seed=7)
    c = find_centres(sim.sci, filter_name=filt)
    tx, ty = truth_xy(sim)
    err = np.concatenate([c.x - tx, c.y - ty])
    # photon noise is ~3e-3 px per axis at 1e7 photons in F480M: rms and bias well inside 0.01
    assert np.sqrt(np.mean(err ** 2)) < 5e-3
    assert abs(np.mean(c.x - tx)) < 3e-3 and abs(np.mean(c.y - ty)) < 3e-3
    assert np.abs(err).max() < 0.015


def test_centroid_method_noiseless():
    sim = simulate(offset_px=(0.3, -0.2), noiseless=True)
    c = find_centres(sim.sci, filter_name="F480M", method="centroid")
    tx, ty = truth_xy(sim)
    assert np.abs(c.x - tx).max() < 5e-3 and np.abs(c.y - ty).max() < 5e-3


def test_hole_tilts_move_the_centre_by_their_mean():
    # Physics: a tilt t (wavefront at a hole's flat edge, r = 0.41 m) tilts that hole's beam
    # by t / r rad; the envelope (what centring measures) moves by the mean over holes.
    sim = simulate(offset_px=(0.3, -0.2), noiseless=True, tilt_rms_nm=10.0, jitter_px=0.0)
    shift = sim.truth.tilts_nm.mean(axis=0) * 1e-9 / 0.41 / (np.array(PIXEL_SCALE_MAS) * MAS)
    assert np.hypot(*shift) > 0.02  # the effect is real at this tilt
    c = find_centres(sim.sci, filter_name="F480M")
    tx, ty = truth_xy(sim)
    assert np.abs(c.x - tx - shift[0]).max() < 2e-3
    assert np.abs(c.y - ty - shift[1]).max() < 2e-3


def test_nan_pixels_do_not_break_centring(caplog):
    sim = simulate(offset_px=(0.3, -0.2), noiseless=True)
    sci = sim.sci.copy()
    sci[2, 40, 41] = np.nan          # a core pixel in one integration
    sci[:, 38, 36] = np.nan          # a dead pixel near the core in every integration
    sci[4, 50:53, 30:33] = np.nan     # a small cluster
    with caplog.at_level(logging.WARNING, logger="ami3.core.centring"):
        c = find_centres(sci, filter_name="F480M")
    assert "non-finite" in caplog.text
    tx, ty = truth_xy(sim)
    assert np.isfinite(c.x).all() and np.isfinite(c.y).all()
    assert np.abs(c.x - tx).max() < 0.01 and np.abs(c.y - ty).max() < 0.01


def test_an_empty_integration_gets_the_median_centre(caplog):
    sim = simulate(offset_px=(0.3, -0.2), noiseless=True, nints=5)
    sci = np.nan_to_num(sim.sci)
    sci[2] = 0.0
    with caplog.at_level(logging.WARNING, logger="ami3.core.centring"):
        c = find_centres(sci, filter_name="F480M")
    assert "no measurable centre" in caplog.text
    assert np.isfinite(c.x).all() and not c.converged[2] and c.converged[[0, 1, 3, 4]].all()


def test_cut_convention_odd_and_even():
    x, y = np.array([40.3, 40.6]), np.array([39.8, 39.4])
    for size, half in ((69, 34), (68, 34), (9, 4), (8, 4)):
        plan = plan_cuts(x, y, size, (80, 80), per_integration=True)
        assert plan.centre_index == half
        np.testing.assert_array_equal(plan.x0 + half, [40, 41])
        np.testing.assert_array_equal(plan.y0 + half, [40, 39])
        np.testing.assert_allclose(plan.dx, [0.3, -0.4], atol=1e-12)
        np.testing.assert_allclose(plan.dy, [-0.2, 0.4], atol=1e-12)
    shared = plan_cuts(x, y, 69, (80, 80))  # one cut at the median centre (40.45, 39.6)
    np.testing.assert_array_equal(shared.x0, [6, 6])
    np.testing.assert_allclose(shared.dx, x - 40, atol=1e-12)


@pytest.mark.parametrize("size", [69, 68])
def test_crop_step_product_follows_truth(size, tmp_path):
    sim = simulate(offset_px=(0.3, -0.2), photons=1e7)
    path = sim.write(tmp_path / "sim_calints.fits")
    product = CropStep.call(path, size=size, save_results=True, output_dir=str(tmp_path))
    assert product.sci.shape == (6, size, size) and product.dq.shape == product.sci.shape
    assert product.err is not None and product.err.shape == product.sci.shape
    t = product.tables["CENTRES"]
    tx, ty = truth_xy(sim)
    assert np.abs(t["XCEN"] - tx).max() < 0.015 and np.abs(t["YCEN"] - ty).max() < 0.015
    half = size // 2
    # the centre pixel of the cut is the integer pixel nearest the (median) centre
    assert t["X0"][0] + half == round(np.median(tx)) and t["Y0"][0] + half == round(np.median(ty))
    np.testing.assert_allclose(t["DX"], t["XCEN"] - (t["X0"] + half), atol=1e-9)
    assert np.abs(t["DX"]).max() < 0.6 and np.abs(t["DY"]).max() < 0.6
    assert product.origin == (int(t["X0"][0]), int(t["Y0"][0]))
    raw = read_calints(path)
    x0, y0 = product.origin
    np.testing.assert_array_equal(product.sci, raw.sci[:, y0:y0 + size, x0:x0 + size])
    out = tmp_path / "sim_crop.fits"
    with fits.open(out) as hdul:
        assert {"SCI", "ERR", "DQ", "CENTRES"} <= {h.name for h in hdul}
    back = read_calints(out)
    assert back.origin == product.origin and back.sci.shape == (6, size, size)
    np.testing.assert_allclose(back.tables["CENTRES"]["DX"], t["DX"])


def test_crop_per_integration_follows_large_jitter():
    sim = simulate(offset_px=(0.3, -0.2), noiseless=True, jitter_px=0.8, nints=8, seed=3)
    product = CropStep.call(sim_exposure(sim), per_integration=True, size=61)
    t = product.tables["CENTRES"]
    tx, ty = truth_xy(sim)
    assert np.abs(t["XCEN"] - tx).max() < 5e-3 and np.abs(t["YCEN"] - ty).max() < 5e-3
    np.testing.assert_array_equal(t["X0"] + 30, np.rint(tx).astype(int))
    np.testing.assert_array_equal(t["Y0"] + 30, np.rint(ty).astype(int))
    assert len(set(zip(t["X0"], t["Y0"]))) > 1  # the jitter really moved the cut
    assert np.abs(t["DX"]).max() <= 0.5 + 1e-9 and np.abs(t["DY"]).max() <= 0.5 + 1e-9


def sim_exposure(sim):
    """The simulation as an Exposure, through a real file round trip."""
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        return read_calints(sim.write(Path(tmp) / "sim_calints.fits"))


def test_star_too_close_to_edge_is_a_clear_error(tmp_path):
    sim = simulate(offset_px=(6.2, 0.0), noiseless=True, nints=2, jitter_px=0.0)
    path = sim.write(tmp_path / "edge_calints.fits")
    with pytest.raises(ProcessingError) as err:
        CropStep.call(path, size=69)
    msg = str(err.value)
    assert "edge_calints.fits" in msg and "integration 0" in msg and "69" in msg
    assert "46.2" in msg  # the measured centre is named
    CropStep.call(path, size=61)  # a smaller cut fits


def test_frequencies_stay_inside_the_central_splodge():
    f = slope_frequencies("F480M", PIXEL_SCALE_MAS)
    lag = np.hypot(f[:, 0] / (PIXEL_SCALE_MAS[0] * MAS), f[:, 1] / (PIXEL_SCALE_MAS[1] * MAS))
    lag *= 4.971e-6  # longest wavelength of F480M
    # nearest baseline splodges (1.32 m, 0.82 m holes) start at a lag of 0.50 m
    assert lag.max() < 0.5 - 0.1 and len(f) >= 4


def test_real_commissioning_file_crops(shared_data, tmp_path):
    path = shared_data / "jwst-1093" / "corr_jw01093015001_03102_00001_nis_calints.fits"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    product = CropStep.call(path, save_results=True, output_dir=str(tmp_path))
    t = product.tables["CENTRES"]
    assert product.sci.shape[1:] == (69, 69)
    assert np.all(np.abs(t["XCEN"] - 40) < 1) and np.all(np.abs(t["YCEN"] - 40) < 1)
    assert np.std(t["XCEN"]) < 0.1 and np.std(t["YCEN"]) < 0.1  # JWST pointing is stable
    assert (tmp_path / "corr_jw01093015001_03102_00001_nis_crop.fits").is_file()
