"""The response maps every extraction publishes (AMI3_RESPONSE, ``ami3.core.response``):
exact for the model point source, and what lets ``ami3 fit`` model companions far out.
The fringe fit's versions of these checks are in test_fringes.py."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from test_extract import PS, _sim

from ami3.core.extraction import _placed_window, extract_raw, fourier_response
from ami3.core.observables import ExtractOptions, _finish, make_plan
from ami3.core.observables import dft as _dft
from ami3.core.response import (
    RESPONSE_REACH,
    RESPONSE_WAVELENGTHS,
    padded_point_source,
    padded_shape,
    response_maps,
)

OFFSETS = ((3, -2), (-5, 4), (12, 9), (RESPONSE_REACH, -RESPONSE_REACH))


@pytest.mark.parametrize("method,shape,filt", [("dft", (69, 69), "F480M"),
                                               ("dft", (68, 68), "F480M"),
                                               ("dft", (69, 69), "F380M"),
                                               ("fft", (69, 69), "F430M")])
def test_fourier_maps_are_the_extraction_of_moved_point_sources(method, shape, filt):
    """At integer offsets d the maps equal the extraction itself (its DFT kernel, or the
    FFT and matched filter of a grid method, window fixed at the centre, phases
    referenced there) applied to the model point source evaluated directly at centre + d
    (brute force, ``test_extract._direct_model_psf``, with the maps' band sampling): the
    band-limited shift the maps use is exact for these Nyquist-sampled filters to the
    light it cannot hold (rho and gain within 1e-6, measured <= 2e-7); the centring
    window's moments too (measured <= 9e-8 px)."""
    from test_extract import _direct_model_psf

    from ami3.core.splodges import splodge_geometry

    plan = make_plan(shape, PS, filt, ExtractOptions(method=method))
    c = (0.23, -0.31)
    maps = fourier_response(plan, c)
    assert padded_point_source(plan.geom).shape == padded_shape(shape)
    cm = torch.tensor([c], dtype=torch.float64)
    window = _placed_window(plan, c)
    geom = splodge_geometry(shape, PS, filt)
    x = np.arange(shape[1]) - (shape[1] - 1) / 2.0 - c[0]
    y = np.arange(shape[0]) - (shape[0] - 1) / 2.0 - c[1]

    def extract(at):
        image = _direct_model_psf(geom, RESPONSE_WAVELENGTHS, True, at=at)
        img = torch.as_tensor(image)[None]
        raw = _finish(_dft(img, plan.kernel("cpu", torch.float64, c)),
                      img * torch.as_tensor(window), cm, plan)
        wi = window * image
        return (raw.dc.numpy()[0], raw.splodges.numpy()[0],
                np.array([np.sum(wi * x[None, :]), np.sum(wi * y[:, None])]))

    dc0, z0, _ = extract(c)
    o = RESPONSE_REACH
    assert np.allclose(maps.rho[:, o, o], 1.0) and maps.gain[o, o] == pytest.approx(1.0)
    for d in OFFSETS:
        dc, z, mom = extract((c[0] + d[0], c[1] + d[1]))
        ramp = np.exp(2j * np.pi * (plan.geom.freq[:, 0] * d[0] + plan.geom.freq[:, 1] * d[1]))
        at = (slice(None), o + d[1], o + d[0])
        assert np.abs(z / z0 * ramp - maps.rho[at]).max() < 1e-6, d
        assert dc / dc0 == pytest.approx(maps.gain[at[1:]], abs=1e-6)
        assert maps.centring_gain[at[1:]] == pytest.approx(dc / dc0, abs=1e-6)
        assert np.abs(mom / dc0 - maps.moment[at]).max() < 1e-6  # pixels


def test_undersampled_filters_carry_no_table(tmp_path):
    """F277W is undersampled: the band-limited shift behind the maps aliases (the check
    above gives rho off by 0.12 there), so its products carry no response table (the fit
    falls back to the window model)."""
    assert extract_raw(np.ones((2, 69, 69)), PS, "F277W").response is None
    assert extract_raw(np.ones((2, 69, 69)), PS, "F480M").response is not None


def test_coarse_band_sampling_of_the_maps():
    """The maps' point source has 11 band samples (``RESPONSE_WAVELENGTHS``) where the
    extraction's model has 41: the ratios move by < 1e-4 over the whole reach (measured
    7e-5), far below what a companion fit resolves."""
    plan = make_plan((69, 69), PS, "F480M", ExtractOptions())
    c = (0.2, 0.1)
    coarse = fourier_response(plan, c)
    from ami3.core.extraction import fourier_kernels

    fine = response_maps(padded_point_source(plan.geom, n_wavelengths=41),
                         fourier_kernels(plan, c), _placed_window(plan, c), c, plan.geom.freq)
    assert np.abs(coarse.rho - fine.rho).max() < 1e-4
    assert np.abs(coarse.gain - fine.gain).max() < 1e-4


@pytest.mark.parametrize("method,sep,pa,roll,worst", [
    ("dft", 500.0, 60.0, 40.0, 0.01), ("dft", 1000.0, 200.0, 15.0, 0.01),
    ("dft", 1300.0, 60.0, 40.0, 0.01), ("fft", 700.0, 60.0, 40.0, 0.02)])
def test_wide_binary_cp_matches_the_products_response(tmp_path, method, sep, pa, roll,
                                                      worst):
    """Binary CP at wide separations (500-1300 mas), through the product's own response
    (SceneModel with the AMI3_RESPONSE maps): noiseless dmag-4 binaries, target CP minus
    the point source's, within max(0.02 deg, 3 % of |CP|) (measured 0.01-0.4 % of the
    largest |CP| for ``dft``, 0.8 % for ``fft`` at 700 mas). The first-principles window
    model that products without the table fall back on misses by 2 % (500 mas) to 15 %
    (1300 mas) for ``dft`` and 45 % for ``fft`` at 700 mas."""
    from ami3.instrument.orientation import sep_pa_to_radec
    from ami3.modelling.data import fitdata_from_oifits
    from ami3.modelling.models import SceneModel
    from ami3.steps.extract import ExtractStep

    common = dict(nints=2, noiseless=True, photons=1e7, roll_deg=roll, offset_px=(0.2, 0.1))
    opts = ExtractOptions(method=method)
    point = extract_raw(_sim(tmp_path, "p", **common)[2], PS, "F480M", options=opts)
    _, exp, _ = _sim(tmp_path, "b", scene="binary", sep_mas=sep, pa_deg=pa, dmag=4.0,
                     **common)
    step = ExtractStep(method=method, save_results=False, save_oi=False)
    step.run(exp)
    cp = step.mean.cp - np.rad2deg(np.angle(point.bispectrum.mean(axis=0)))
    ones = {k: np.ones_like(getattr(step.mean, k)) for k in
            ("vis_amp_err", "vis_phi_err", "v2_err", "t3amp_err", "cp_err", "ca_err")}
    noiseless = replace(step.mean, cp_cov=np.eye(35), **ones)  # errors of 0 are unusable
    assert noiseless.response is not None
    model = SceneModel(fitdata_from_oifits(noiseless.to_oifits()))
    assert model.response is not None and not model.smear
    dra, ddec = sep_pa_to_radec(sep, pa)
    expected = np.rad2deg(model.binary(dra, ddec, 10 ** -1.6)[1])
    tol = np.maximum(0.02, 0.03 * np.abs(expected))
    assert np.abs(expected).max() > 0.5
    assert np.all(np.abs(cp - expected) <= tol), (np.abs(cp - expected) / tol).max()
    assert np.abs(cp - expected).max() < worst * np.abs(expected).max()  # as measured


def test_search_beyond_the_maps_is_flagged(tmp_path, caplog):
    """The maps reach 23 pixels, 1.5 arcsec: the default search and a box inside stay
    quiet; a hand-set annulus beyond gets a warning naming the file (the model gives a
    companion there no light)."""
    import logging

    from ami3.modelling import make_grid, make_terms
    from ami3.modelling.data import fitdata_from_oifits
    from ami3.steps.extract import ExtractStep

    _, exp, _ = _sim(tmp_path, "p", nints=2, photons=1e7, offset_px=(0.2, 0.1), seed=3)
    step = ExtractStep(save_results=False, save_oi=False)
    step.run(exp)
    data = fitdata_from_oifits(step.mean.to_oifits(), name="p_oi.fits")
    reach = data.response.reach_mas
    assert 1450 < reach < 1520  # 23 px at 65.3-65.7 mas/px
    terms = make_terms([data], {"cp"})

    def flagged() -> bool:
        return any("p_oi.fits" in r.getMessage() and "AMI3_RESPONSE" in r.getMessage()
                   for r in caplog.records)

    with caplog.at_level(logging.WARNING, logger="ami3.modelling.search"):
        make_grid(terms)
        make_grid(terms, box=(-1000.0, 1000.0, -1000.0, 1000.0))
        make_grid(terms, sep_range=(100.0, 2000.0), warn=False)
        assert not flagged()
        make_grid(terms, sep_range=(100.0, 2000.0))
        assert flagged()


@pytest.mark.slow
def test_bright_wide_companion_unbiased_through_the_pipeline(tmp_path):
    """A dmag-4 companion at 1300 mas, 1e9 photons x 20 integrations, through the pipeline
    (crop's phase-slope centres, then extract) and fitted through the product's table:
    separation and dmag within 3 formal sigma (measured -0.0008 +- 0.0009 mag, +0.07 +-
    0.05 mas). The extraction places its window on the mean image's windowed photocentre,
    which the table's centring models; left at the crop's centre, the window sat ~0.1
    pixel short of it and the dmag came out +0.0067 (7 sigma)."""
    from test_modelling_pipeline import _simulate_and_reduce

    from ami3.instrument.orientation import sep_pa_to_radec
    from ami3.modelling import FitOptions, fit_companion, load_fitdata

    sep, dmag = 1300.0, 4.0
    pa = (0.07 * sep + 215.0) % 360.0
    caloi, _ = _simulate_and_reduce(tmp_path, {"scene": "binary", "sep_mas": sep,
                                               "pa_deg": pa, "dmag": dmag},
                                    photons=1e9, nints=20, seed=830)
    x, y = sep_pa_to_radec(sep, pa)
    b = fit_companion([load_fitdata(caloi)], FitOptions(
        box=(x - 150, x + 150, y - 150, y + 150), residual_search=False)).best
    assert abs(b.sep_mas - sep) < 3 * b.sep_err_formal
    assert abs(b.dmag[0] - dmag) < 3 * b.dmag_err_formal[0]
