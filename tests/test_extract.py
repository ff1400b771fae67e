"""Extraction against the simulator's truth (point source, binaries, photon noise, baseline
lengths) and the extract step."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ami3.core.averaging import mean_observables
from ami3.core.extraction import extract_raw, search_mask
from ami3.core.observables import ExtractOptions
from ami3.core.splodges import point_source_otf, sky_uv
from ami3.datamodels.calints import read_calints
from ami3.instrument import Mask
from ami3.instrument.mask import triangle_baselines
from ami3.instrument.orientation import sep_pa_to_radec
from ami3.modelling.floor import sigma_cp_photon
from ami3.simulate import SimParams, simulate_exposure

PS = (65.3249, 65.7226)
CUT = (slice(6, 75), slice(6, 75))  # 69 x 69 around SUB80 pixel (40, 40)


def _sim(tmp_path, name: str, **kw):
    """(simulation result, Exposure cut to 69 x 69 around (40, 40), noiseless cut)."""
    res = simulate_exposure(SimParams(**kw))
    exp = read_calints(res.write(tmp_path / f"{name}_calints.fits"))
    cut = exp.replace(sci=exp.sci[(slice(None),) + CUT], dq=exp.dq[(slice(None),) + CUT],
                      err=None, origin=(6, 6))
    return res, cut, res.noiseless[(slice(None),) + CUT]


@pytest.fixture(scope="module")
def point(tmp_path_factory):
    """Noiseless point source at offset (0.2, 0.1) px: (Exposure cut, noiseless cut)."""
    _, exp, clean = _sim(tmp_path_factory.mktemp("pt"), "pt", nints=1, noiseless=True,
                         photons=1e7, offset_px=(0.2, 0.1))
    return exp, clean


def _model_cp(u, v, wave, dra, ddec, ratio, band=None):
    """Analytic binary closure phases (35,) deg at baselines (u, v) (21,) m.

    V = (1 + r exp(-2 pi i (u dRA + v dDec) / lambda)) / (1 + r); monochromatic at
    ``wave`` or averaged over ``band`` (wavelengths, weights) at fixed u, v.
    """
    mas = np.pi / 180 / 3.6e6
    waves, weights = (np.array([wave]), np.array([1.0])) if band is None else band
    p = (u * dra + v * ddec) * mas
    vis = sum(w * (1 + ratio * np.exp(-2j * np.pi * p / lam))
              for lam, w in zip(waves, weights, strict=True))
    idx, _ = triangle_baselines(7)
    return np.rad2deg(np.angle(vis[idx[:, 0]] * vis[idx[:, 1]] * np.conj(vis[idx[:, 2]])))


def _uv(exp, plan):
    uv = sky_uv(plan.geom.freq, plan.geom.wavelength, exp.meta.pixel_scale, cd=exp.meta.cd,
                pa_aper=exp.meta.pa_aper)
    return uv[:, 0], uv[:, 1]


# -- a noiseless point source off the pixel centre -----------------------------------------
@pytest.mark.parametrize("method", ["dft", "fft"])
def test_point_source_noiseless_offset(tmp_path, method):
    res, exp, clean = _sim(tmp_path, "pt", nints=2, noiseless=True, offset_px=(0.3, -0.2),
                           photons=1e7)
    m = extract_raw(clean, PS, "F480M", options=ExtractOptions(method=method))
    assert np.abs(m.cp).max() <= 0.01
    # the PSF centre is found to << 0.01 pixel
    assert np.allclose(m.centres, [0.3, -0.2], atol=2e-3)
    # closure amplitudes within 1e-3 of 1 (measured 3.5e-4 dft, 2.6e-4 fft: the
    # simulator's default 11-sample band against the model's 41)
    assert np.abs(m.ca - 1).max() <= 1e-3
    # |V| normalised by the point-source transfer
    assert np.allclose(np.abs(m.vis), 1.0, atol=1e-3)


@pytest.mark.parametrize("method", ["dft", "fft"])
def test_point_source_transfer_is_exact(tmp_path, method):
    """The model point source behind the transfer is exact: against a simulation converged
    to ~1e-5 (64 -> 256 tile points per hole and 11 -> 81 band samples move the
    extracted closure amplitudes by 3e-4; 256 -> 512 and oversample 4 -> 8 by < 1e-5), the
    point-source |V| and closure amplitudes are 1 to 1e-4 (measured 2e-5 dft, 1e-5 fft).
    The former transfer (PSF from a 4x Fourier grid, i.e. wrapped every 276 pixels, and a
    rasterised hole) was off by 1.3e-3 here."""
    _, _, clean = _sim(tmp_path, "fine", nints=1, noiseless=True, offset_px=(0.3, -0.2),
                       photons=1e7, pupil_samples=256, n_wavelengths=81)
    m = extract_raw(clean, PS, "F480M", options=ExtractOptions(method=method),
                    dtype=torch.float64)
    assert np.abs(m.ca - 1).max() <= 1e-4
    assert np.allclose(np.abs(m.vis), 1.0, atol=1e-4)


# -- binaries against the analytic model ---------------------------------------------------
BINARIES = [(150.0, 2.0, 30.0, 0.0), (300.0, 4.0, 120.0, 75.0), (300.0, 2.0, 250.0, 200.0),
            (150.0, 4.0, 300.0, 310.0)]


@pytest.mark.parametrize("method", ["dft", "fringe"])
@pytest.mark.parametrize("sep,dmag,pa,roll", BINARIES)
def test_binary_cp_matches_analytic_model(tmp_path, point, sep, dmag, pa, roll, method):
    """Binary CP against the bare analytic binary at the product's u, v: the exact-frequency
    DFT and the fringe fit made exact for sources within 6 pixels (``fringe_reach``;
    the plain fit misses by 2-13x the tolerance here: measured 0.85 of it at worst)."""
    common = dict(nints=1, noiseless=True, photons=1e7, roll_deg=roll, offset_px=(0.2, 0.1))
    pclean = point[1]  # a point source's closure phases do not depend on the roll
    _, bexp, bclean = _sim(tmp_path, "b", scene="binary", sep_mas=sep, pa_deg=pa, dmag=dmag,
                           **common)
    opts = ExtractOptions(method=method, fringe_reach=6.0 if method == "fringe" else 0.0)
    mp = extract_raw(pclean, PS, "F480M", options=opts)
    mb = extract_raw(bclean, PS, "F480M", options=opts)
    cp = mb.cp[0] - mp.cp[0]
    u, v = _uv(bexp, mb.plan)
    dra, ddec = sep_pa_to_radec(sep, pa)
    model = _model_cp(u, v, mb.plan.geom.wavelength, dra, ddec, 10 ** (-0.4 * dmag))
    tol = np.maximum(0.02, 0.03 * np.abs(model))
    assert np.abs(model).max() > 1.0  # a real signal
    assert np.all(np.abs(cp - model) <= tol), np.abs(cp - model).max()
    # the wrong sign convention (or a mirrored sky) fails
    wrong = _model_cp(u, v, mb.plan.geom.wavelength, -dra, ddec, 10 ** (-0.4 * dmag))
    assert not np.all(np.abs(cp - wrong) <= tol)


@pytest.mark.parametrize("method", ["fft", "gauss"])
def test_binary_grid_methods_match_enveloped_model(tmp_path, point, method):
    """Matched filters average the companion's phase over the splodge: the model is the
    point-baseline one with the companion weighted by the filter's envelope
    E_b(s) = sum_p w_bp OTF_p exp(-2 pi i (k_p - f_b) . s) / sum_p w_bp OTF_p (s: its
    detector offset, from the truth)."""
    sep, dmag, pa = 300.0, 2.0, 60.0
    common = dict(nints=1, noiseless=True, photons=1e7, roll_deg=40.0, offset_px=(0.2, 0.1))
    pclean = point[1]
    res, bexp, bclean = _sim(tmp_path, "b", scene="binary", sep_mas=sep, pa_deg=pa,
                             dmag=dmag, **common)
    opts = ExtractOptions(method=method)
    mb = extract_raw(bclean, PS, "F480M", options=opts)
    cp = mb.cp[0] - extract_raw(pclean, PS, "F480M", options=opts).cp[0]
    plan = mb.plan
    prim, comp = res.truth.sources[:2]
    s = np.array([comp.x - prim.x, comp.y - prim.y])
    ny, nx = plan.geom.shape
    k = np.stack([np.fft.fftfreq(nx)[plan.grid_index % nx],
                  np.fft.fftfreq(ny)[plan.grid_index // nx]], -1)
    f = np.fft.fftfreq(nx)
    otf = point_source_otf(plan.geom, nx) * np.outer(np.sinc(f), np.sinc(f))
    w = plan.grid_weight * otf.ravel()[plan.grid_index]
    env = np.sum(w * np.exp(-2j * np.pi * ((k - plan.geom.freq[:, None]) @ s)), 1) / w.sum(1)
    u, v = _uv(bexp, plan)
    dra, ddec = sep_pa_to_radec(sep, pa)
    mas = np.pi / 180 / 3.6e6
    ratio = 10 ** (-0.4 * dmag)
    vis = 1 + ratio * env * np.exp(-2j * np.pi * (u * dra + v * ddec) * mas / plan.geom.wavelength)
    idx, _ = triangle_baselines(7)
    model = np.rad2deg(np.angle(vis[idx[:, 0]] * vis[idx[:, 1]] * np.conj(vis[idx[:, 2]])))
    assert np.abs(model).max() > 1.0
    # the window's convolution of the splodge is not in this envelope model: looser
    # than the dft check (measured: fft 5 %, gauss 1.5 % of the largest |CP|)
    dev = np.abs(cp - model) / np.abs(model).max()
    assert dev.max() < 0.08, dev.max()


# -- photon noise added to the simulator's noiseless image --------------------------------
def _noisy(clean: np.ndarray, photons: float, nints: int, seed: int, read_e: float = 0.0):
    rng = np.random.default_rng(seed)
    lam = clean[0] / clean[0].sum() * photons
    e = rng.poisson(np.broadcast_to(lam, (nints,) + lam.shape)).astype(float)
    return e + rng.normal(0.0, read_e, e.shape) if read_e else e


def test_errors_are_honest(point):
    clean = point[1]
    means, errs = [], []
    for k in range(20):
        m = extract_raw(_noisy(clean, 1e6, 25, seed=k, read_e=18.3), PS, "F480M")
        avg = mean_observables(m.vis, m.v2, m.bispectrum)
        means.append(avg.cp)
        errs.append(avg.cp_err)
    scatter = np.std(np.array(means), axis=0, ddof=1)
    ratio = np.median(scatter) / np.median(np.array(errs))
    assert 0.8 <= ratio <= 1.25, ratio


def test_cp_noise_scales_without_floor(point):
    clean = point[1]
    photons = np.array([1e6, 1e7, 1e8, 1e9])
    rms = []
    for k, n in enumerate(photons):
        m = extract_raw(_noisy(clean, n, 40, seed=100 + k), PS, "F480M")
        rms.append(np.median(np.std(m.cp, axis=0, ddof=1)))
    scaled = np.array(rms) * np.sqrt(photons)
    assert np.all(np.abs(scaled / scaled[0] - 1) < 0.2), scaled / scaled[0]


def test_cp_noise_reaches_photon_floor(point):
    """The default extraction is photon-efficient: its per-integration CP scatter at 1e8
    photons in the cut (no read noise) is within a few per cent of the Ireland (2013)
    floor. Measured 1.05 (the window's weighting; no window: 1.02-1.03); an extraction
    that drops photons fails (a 16-pixel super-Gaussian window: 1.12)."""
    clean = point[1]
    m = extract_raw(_noisy(clean, 1e8, 60, seed=11), PS, "F480M")
    rms = np.sqrt(np.mean(np.var(m.cp, axis=0, ddof=1)))
    ratio = rms / np.rad2deg(sigma_cp_photon(1e8))
    assert 0.95 <= ratio <= 1.08, ratio


# -- baseline lengths ----------------------------------------------------------------------
@pytest.mark.parametrize("roll", [0.0, 137.0])
def test_baseline_lengths_match_the_paper(tmp_path, roll):
    _, exp, clean = _sim(tmp_path, "pt", nints=1, noiseless=True, photons=1e7, roll_deg=roll)
    m = extract_raw(clean, PS, "F480M")
    u, v = _uv(exp, m.plan)
    assert np.allclose(np.hypot(u, v), Mask().baseline_lengths, rtol=0.01)


# -- internals -----------------------------------------------------------------------------
def test_chunking_and_fixed_window_agree(point):
    clean = point[1]
    imgs = _noisy(clean, 1e8, 30, seed=7)
    a = extract_raw(imgs, PS, "F480M", chunk=256)
    b = extract_raw(imgs, PS, "F480M", chunk=7)
    c = extract_raw(imgs, PS, "F480M", centres=a.centres, fixed_window=False)
    assert np.allclose(a.cp, b.cp, atol=1e-3)
    # one window for the exposure vs one re-centred per integration: second order only
    assert np.abs(a.cp - c.cp).max() < 0.1 * np.std(a.cp, axis=0).min()


def test_mask_search_recovers_rotation(tmp_path):
    _, _, clean = _sim(tmp_path, "rot", nints=2, noiseless=True, photons=1e7,
                       mask_rotation_deg=1.0)
    fit = search_mask(clean, PS, "F480M")
    assert abs(fit.rotation_deg - 1.0) < 0.1
    assert abs(fit.scale - 1.0) < 0.003
    assert fit.power_gain > 1.0


def test_bad_pixels_are_counted(point):
    clean = point[1]
    imgs = np.repeat(clean, 3, axis=0)
    imgs[1, 0, :] = np.nan  # 1.4 % of the pixels: unusable
    imgs[2, 0, :20] = np.nan  # 0.4 %: usable
    m = extract_raw(imgs, PS, "F480M")
    assert m.badfrac[1] == pytest.approx(69 / 69**2)
    assert m.usable.tolist() == [True, False, True]


def test_exact_hexagon_transform_and_overlap():
    """The analytic hole transform and autocorrelation behind the point-source model, against
    brute-force sums over a 1000 x 1000 grid of the hexagon (flat sides top and bottom)."""
    from ami3.core.mtf import hexagon_autocorrelation, hexagon_transform

    f2f, n = 0.82, 1000
    x = (np.arange(n) + 0.5) / n - 0.5  # metres, 1 mm cells
    xx, yy = np.meshgrid(x, x)

    def inside(px, py):
        ok = np.ones(px.shape, bool)
        for ang in np.deg2rad([90.0, 30.0, -30.0]):
            ok &= np.abs(np.cos(ang) * px + np.sin(ang) * py) <= f2f / 2
        return ok

    hexa = inside(xx, yy)
    for lag in [(0.1, 0.05), (0.3, -0.2), (0.0, 0.6), (0.7, 0.0), (0.2, 0.7)]:
        brute = np.sum(hexa & inside(xx - lag[0], yy - lag[1])) / hexa.sum()
        assert hexagon_autocorrelation(*lag, f2f) == pytest.approx(brute, abs=2e-3)
    for u in [(0.0, 0.0), (0.3, 0.2), (1.1, -0.7), (0.0, 3.3), (4.1, 4.0)]:
        brute = np.sum(hexa * np.cos(2 * np.pi * (xx * u[0] + yy * u[1]))) / n**2
        assert hexagon_transform(*u, f2f) == pytest.approx(brute, abs=2e-6)
    assert hexagon_autocorrelation(0.0, 0.0, f2f) == pytest.approx(1.0, abs=1e-15)
    assert hexagon_autocorrelation(0.0, 0.83, f2f) == 0.0  # beyond the flat-to-flat width


def _direct_model_psf(geom, n_wavelengths: int, pixel_mtf: bool,
                      at: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """The model PSF (ny, nx) by brute force, centred at ``at`` (cx, cy) pixels from the
    cut's centre: every band sample's H^2 |sum of the holes' phasors|^2 on the whole node
    grid of ``splodges.pixel_nodes``, no symmetry, no interpolation in wavelength."""
    from ami3.core.mtf import MAS, hexagon_transform
    from ami3.core.splodges import pixel_nodes, pixel_sum
    from ami3.instrument import get_filter

    x, wq = pixel_nodes(geom.shape[1], pixel_mtf)
    y, _ = pixel_nodes(geom.shape[0], pixel_mtf)
    x, y = x - at[0], y - at[1]
    sx, sy = (p * MAS for p in geom.pixel_scale)
    img = np.zeros(geom.shape)
    for lk, wk in zip(*get_filter(geom.filter_name).transmission(n_wavelengths), strict=True):
        ux, uy = x * sx / lk, y * sy / lk
        field = np.exp(-2j * np.pi * np.outer(uy, geom.holes[:, 1])) @ np.exp(
            -2j * np.pi * np.outer(geom.holes[:, 0], ux))
        h2 = hexagon_transform(ux[None, :], uy[:, None], geom.flat_to_flat,
                               geom.rotation_deg) ** 2
        img += wk / lk**2 * pixel_sum(h2 * np.abs(field) ** 2, wq)
    return img * sx * sy / (7 * np.sqrt(3.0) / 2.0 * geom.flat_to_flat**2)


@pytest.mark.parametrize("shape, filt, rot, pixel_mtf", [
    ((31, 31), "F277W", 1.5, True), ((30, 30), "F480M", 0.0, True),
    ((31, 30), "F380M", -2.0, False)])
def test_model_psf_matches_direct_band_sum(shape, filt, rot, pixel_mtf):
    """The model PSF (half the grid by symmetry, the hole envelope interpolated in
    wavelength from a few band nodes) equals the direct sum over all 41 band samples."""
    from ami3.core.splodges import (
        MODEL_WAVELENGTHS,
        band_interpolation,
        model_point_source,
        splodge_geometry,
    )
    from ami3.instrument import get_filter

    geom = splodge_geometry(shape, PS, filt, rotation_deg=rot)
    wl, _ = get_filter(filt).transmission(MODEL_WAVELENGTHS)
    assert len(band_interpolation(wl, 2e-5, geom.flat_to_flat)[0]) < MODEL_WAVELENGTHS
    fast = model_point_source(geom, pixel_mtf=pixel_mtf)
    direct = _direct_model_psf(geom, MODEL_WAVELENGTHS, pixel_mtf)
    assert np.abs(fast - direct).max() < 1e-11 * direct.max()  # measured <= 1.7e-12
    # the comparison resolves the band sampling: 40 samples instead of 41 is far off
    assert np.abs(_direct_model_psf(geom, 40, pixel_mtf) - direct).max() > 1e-7 * direct.max()


def test_cpu_threads_restores_torch_and_blas_threads():
    """``cpu_threads(n)`` sets torch's and the BLAS pools' threads for the block and puts
    them back afterwards, also when the block raises; None leaves them alone."""
    from threadpoolctl import threadpool_info

    from ami3.threads import cpu_threads

    def blas() -> list[int]:
        return [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]

    before = (torch.get_num_threads(), blas())
    with cpu_threads(1):
        assert torch.get_num_threads() == 1 and set(blas()) <= {1}
    assert (torch.get_num_threads(), blas()) == before
    with pytest.raises(RuntimeError), cpu_threads(1):
        raise RuntimeError("inside")
    assert (torch.get_num_threads(), blas()) == before
    with cpu_threads(None):
        assert (torch.get_num_threads(), blas()) == before
