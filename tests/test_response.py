"""The response maps every extraction publishes (AMI3_RESPONSE, ``ami3.core.response``):
exact for the model point source, and what lets ``ami3 fit`` model companions far out.
The fringe fit's versions of these checks are in test_fringes.py."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from test_extract import PS, _sim

from ami3.core.observables import (
    ExtractOptions,
    _dft,
    _finish,
    _placed_window,
    extract_raw,
    fourier_response,
    make_plan,
)
from ami3.core.response import (
    PAD,
    RESPONSE_REACH,
    grid_shift,
    padded_point_source,
    padded_shape,
    response_maps,
)

OFFSETS = ((3, -2), (-5, 4), (12, 9), (RESPONSE_REACH, -RESPONSE_REACH))


def _moved(psf: np.ndarray, shape: tuple[int, int], at: tuple[float, float]) -> np.ndarray:
    """The padded point source moved to ``at`` (pixels from the cut's centre) by a
    band-limited shift, cut to ``shape``."""
    (ny, nx), (nby, nbx) = shape, psf.shape
    ky, kx = np.fft.fftfreq(nby)[:, None], np.fft.fftfreq(nbx)[None, :]
    ramp = np.exp(-2j * np.pi * (ky * grid_shift(nby, ny, at[1]) + kx * grid_shift(nbx, nx, at[0])))
    return np.fft.ifft2(np.fft.fft2(psf) * ramp).real[PAD:PAD + ny, PAD:PAD + nx]


@pytest.mark.parametrize("method,shape", [("dft", (69, 69)), ("dft", (68, 68)),
                                          ("fft", (69, 69))])
def test_fourier_maps_are_the_extraction_of_moved_point_sources(method, shape):
    """At integer offsets d the maps equal the extraction itself (its DFT kernel, or the
    FFT and matched filter of a grid method, window fixed at the centre, phases
    referenced there) applied to the model point source moved to centre + d: to 1e-6,
    the float32 FFT the maps are made with."""
    plan = make_plan(shape, PS, "F480M", ExtractOptions(method=method))
    c = (0.23, -0.31)
    maps = fourier_response(plan, c)
    psf = padded_point_source(plan.geom)
    assert psf.shape == padded_shape(shape)
    cm = torch.tensor([c], dtype=torch.float64)
    window = torch.as_tensor(_placed_window(plan, c))

    def extract(image):
        img = torch.as_tensor(image)[None]
        raw = _finish(_dft(img, plan.kernel("cpu", torch.float64, c)), img * window, cm, plan)
        return raw.dc.numpy()[0], raw.splodges.numpy()[0]

    dc0, z0 = extract(_moved(psf, shape, c))
    o = RESPONSE_REACH
    assert np.allclose(maps.rho[:, o, o], 1.0) and maps.gain[o, o] == pytest.approx(1.0)
    for d in OFFSETS:
        dc, z = extract(_moved(psf, shape, (c[0] + d[0], c[1] + d[1])))
        ramp = np.exp(2j * np.pi * (plan.geom.freq[:, 0] * d[0] + plan.geom.freq[:, 1] * d[1]))
        assert np.abs(z / z0 * ramp - maps.rho[:, o + d[1], o + d[0]]).max() < 1e-6
        assert dc / dc0 == pytest.approx(maps.gain[o + d[1], o + d[0]], abs=1e-6)
        assert maps.centring_gain[o + d[1], o + d[0]] == pytest.approx(dc / dc0, abs=1e-6)


def test_coarse_band_sampling_of_the_maps():
    """The maps' point source has 11 band samples (``RESPONSE_WAVELENGTHS``) where the
    extraction's model has 41: the ratios move by < 1e-4 over the whole reach (measured
    7e-5), far below what a companion fit resolves."""
    plan = make_plan((69, 69), PS, "F480M", ExtractOptions())
    c = (0.2, 0.1)
    coarse = fourier_response(plan, c)
    from ami3.core.observables import fourier_kernels

    fine = response_maps(padded_point_source(plan.geom, n_wavelengths=41),
                         fourier_kernels(plan, c), _placed_window(plan, c), c, plan.geom.freq)
    assert np.abs(coarse.rho - fine.rho).max() < 1e-4
    assert np.abs(coarse.gain - fine.gain).max() < 1e-4


@pytest.mark.parametrize("method,sep,pa,roll,tol_frac", [
    ("dft", 500.0, 60.0, 40.0, 0.03), ("dft", 1000.0, 200.0, 15.0, 0.03),
    ("dft", 1300.0, 60.0, 40.0, 0.03), ("fft", 700.0, 60.0, 40.0, 0.03)])
def test_wide_binary_cp_matches_the_products_response(tmp_path, method, sep, pa, roll,
                                                      tol_frac):
    """Check 2 beyond the issue's separations, through the product's own response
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
    tol = np.maximum(0.02, tol_frac * np.abs(expected))
    assert np.abs(expected).max() > 0.5
    assert np.all(np.abs(cp - expected) <= tol), (np.abs(cp - expected) / tol).max()
