"""The image-plane fringe fit (``method = "fringe"``) against analytic models and the
simulator's truth; the Fourier methods' versions of these checks are in test_extract.py."""

from __future__ import annotations

import numpy as np
import pytest
from test_extract import BINARIES, PS, _direct_model_psf, _noisy, _sim

from ami3.core import fringes
from ami3.core.averaging import mean_observables
from ami3.core.extraction import extract_raw
from ami3.core.mtf import MAS, hexagon_transform
from ami3.core.observables import ExtractOptions
from ami3.core.splodges import model_point_source, splodge_geometry
from ami3.instrument import baseline_pairs, get_filter
from ami3.modelling.floor import sigma_cp_photon

FRINGE = ExtractOptions(method="fringe")


def _direct_basis(geom, centre, n_wavelengths: int) -> np.ndarray:
    """Fringe basis (43, ny, nx) at ``centre`` by brute force: every baseline's H^2 cos and
    H^2 sin on 6 x 6 Gauss-Legendre points per pixel, no symmetry, no Fourier shift."""
    ny, nx = geom.shape
    t, wq = np.polynomial.legendre.leggauss(6)
    t, wq = t / 2, wq / 2
    x = ((np.arange(nx) - (nx - 1) / 2.0 - centre[0])[:, None] + t).ravel()
    y = ((np.arange(ny) - (ny - 1) / 2.0 - centre[1])[:, None] + t).ravel()
    sx, sy = (p * MAS for p in geom.pixel_scale)
    pairs = np.array(baseline_pairs(7))
    d = geom.holes[pairs[:, 1]] - geom.holes[pairs[:, 0]]
    out = np.zeros((43, ny * 6, nx * 6))
    for lk, wk in zip(*get_filter(geom.filter_name).transmission(n_wavelengths), strict=True):
        ux, uy = x * sx / lk, y * sy / lk
        h2 = hexagon_transform(ux[None, :], uy[:, None], geom.flat_to_flat) ** 2 * wk / lk**2
        arg = 2 * np.pi * (d[:, 0, None, None] * ux[None, None, :]
                           + d[:, 1, None, None] * uy[None, :, None])
        out[0] += 7 * h2
        out[1:22] += 2 * h2 * np.cos(arg)
        out[22:] -= 2 * h2 * np.sin(arg)
    out = np.einsum("kiajb,a,b->kij", out.reshape(43, ny, 6, nx, 6), wq, wq)
    return out * sx * sy / (7 * np.sqrt(3.0) / 2.0 * geom.flat_to_flat**2)


@pytest.mark.slow
def test_basis_is_the_model_psf_and_shifts_exactly():
    geom = splodge_geometry((69, 69), PS, "F480M")
    # envelope + cosines at unit visibility = the extraction's point-source model
    big = fringes.centred_basis(geom)
    p = fringes.PAD
    psf = big[0, p:-p, p:-p] + big[fringes.COS, p:-p, p:-p].sum(axis=0)
    assert np.abs(psf - model_point_source(geom)).max() < 1e-7 * psf.max()
    # the Fourier-shifted basis against brute force at a sub-pixel centre (5 band samples
    # for speed; measured 2e-5 of each image's peak with 41, from the light beyond PAD)
    c = (0.3, -0.2)
    moved = fringes.shifted_basis(geom, c, n_wavelengths=5)[:43]
    direct = _direct_basis(geom, c, 5)
    err = np.abs(moved - direct).max(axis=(1, 2)) / np.abs(direct).max(axis=(1, 2))
    assert err.max() < 1e-4, err.max()
    # and a wrong shift (sign flipped) is far off
    wrong = fringes.shifted_basis(geom, (-0.3, 0.2), n_wavelengths=5)[:43]
    assert (np.abs(wrong - direct).max(axis=(1, 2)) / np.abs(direct).max(axis=(1, 2))).min() > 1e-2


@pytest.mark.parametrize("reach", [0.0, 6.0])
def test_point_source_noiseless_offset(tmp_path, reach):
    """The fringe fit, plain and exact within 6 pixels, on a noiseless point source off the
    pixel centre: it gives CP ~ 0 and closure amplitudes ~ 1 (measured <= 1e-4 deg, and
    2.7e-4 plain, 6.3e-4 with the reach: the simulator's 11 band samples against the
    basis's 41), its centre to 1e-5 pixel and |V| ~ 1 by construction."""
    _, _, clean = _sim(tmp_path, "pt", nints=2, noiseless=True, offset_px=(0.3, -0.2),
                       photons=1e7)
    m = extract_raw(clean, PS, "F480M",
                    options=ExtractOptions(method="fringe", fringe_reach=reach))
    assert np.abs(m.cp).max() <= 0.01
    assert np.abs(m.ca - 1).max() <= 1e-3
    assert np.allclose(m.centres, [0.3, -0.2], atol=1e-4)
    assert np.allclose(np.abs(m.vis), 1.0, atol=1e-3)


@pytest.fixture(scope="module")
def point(tmp_path_factory):
    _, _, clean = _sim(tmp_path_factory.mktemp("pt"), "pt", nints=1, noiseless=True,
                       photons=1e7, offset_px=(0.2, 0.1))
    return clean


def test_cp_noise_beats_dft_under_read_noise(point):
    """The point of the method: with the real target's read noise (19 e-) at 1e6 photons
    the fringe fit's per-integration CP scatter is well below the windowed DFT's, whose
    calibrated noise is 1.03 of AMICAL's (benchmarks/vs_amical.py). Measured: 0.84 for
    the plain fit, 0.92 when made exact for companions within 6 pixels (``fringe_reach``;
    the estimator's own covariance predicts 0.92). The noise weights matter: they take
    14 % off either (against uniform weights: 0.864 and 0.865)."""
    imgs = _noisy(point, 1e6, 200, seed=21, read_e=19.0)

    def scatter(**kw):
        m = extract_raw(imgs, PS, "F480M", options=ExtractOptions(**kw))
        return np.sqrt(np.mean(np.var(m.cp, axis=0, ddof=1)))

    dft = scatter()
    fit = scatter(method="fringe")
    faithful = scatter(method="fringe", fringe_reach=6.0)
    assert fit < 0.9 * dft, fit / dft
    assert faithful < 0.95 * dft, faithful / dft
    assert fit < 0.95 * scatter(method="fringe", fringe_weights="uniform")
    assert faithful < 0.9 * scatter(method="fringe", fringe_weights="uniform",
                                    fringe_reach=6.0)


def test_cp_noise_reaches_photon_floor(point):
    """At 1e8 photons and no read noise the fit goes below the Ireland (2013) floor of
    the photons in the cut, the limit of the Fourier estimators (the DFT: measured 1.05),
    to near the Cramer-Rao bound of the pixel-level likelihood, 0.906 of that floor
    (computed for this PSF while sizing the method): measured 0.90."""
    m = extract_raw(_noisy(point, 1e8, 60, seed=11), PS, "F480M", options=FRINGE)
    rms = np.sqrt(np.mean(np.var(m.cp, axis=0, ddof=1)))
    ratio = rms / np.rad2deg(sigma_cp_photon(1e8))
    assert 0.85 <= ratio <= 0.97, ratio


@pytest.mark.parametrize("reach", [0.0, 6.0])
def test_cp_noise_scales_without_floor(point, reach):
    """Per-integration CP scatter of the fringe fit falls as 1/sqrt(photons) from 1e6 to 1e9."""
    photons = np.array([1e6, 1e7, 1e8, 1e9])
    opts = ExtractOptions(method="fringe", fringe_reach=reach)
    rms = []
    for k, n in enumerate(photons):
        m = extract_raw(_noisy(point, n, 40, seed=100 + k), PS, "F480M", options=opts)
        rms.append(np.median(np.std(m.cp, axis=0, ddof=1)))
    scaled = np.array(rms) * np.sqrt(photons)
    assert np.all(np.abs(scaled / scaled[0] - 1) < 0.2), scaled / scaled[0]


@pytest.mark.slow
@pytest.mark.parametrize("reach", [0.0, 6.0])
def test_errors_are_honest(point, reach):
    """The scatter of the fringe fit's mean CP over 20 realisations matches its errors."""
    means, errs = [], []
    for k in range(20):
        m = extract_raw(_noisy(point, 1e6, 25, seed=k, read_e=18.3), PS, "F480M",
                        options=ExtractOptions(method="fringe", fringe_reach=reach))
        avg = mean_observables(m.vis, m.v2, m.bispectrum)
        means.append(avg.cp)
        errs.append(avg.cp_err)
    ratio = np.median(np.std(np.array(means), axis=0, ddof=1)) / np.median(np.array(errs))
    assert 0.8 <= ratio <= 1.25, ratio


def test_noise_model_recovers_photon_and_read_noise(point):
    """The noise model fitted to the residuals is the truth (a = 1 e- per e-, b = 19^2):
    measured a = 0.98, b = 362 (without the residuals' leverage correction a was 0.77)."""
    geom = splodge_geometry(point.shape[1:], PS, "F480M")
    basis = fringes.shifted_basis(geom, (0.2, 0.1))
    noise, _ = fringes.fit_noise(_noisy(point, 1e6, 64, seed=4, read_e=19.0), basis)
    assert abs(noise.a - 1.0) < 0.07, noise
    assert abs(noise.b / 19.0**2 - 1.0) < 0.05, noise


def test_result_does_not_depend_on_chunk(point):
    """The noise weights come from the first NOISE_SAMPLE integrations whatever ``chunk``
    (they came from the first chunk: 0.04 deg of CP apart at chunk = 16)."""
    imgs = _noisy(point, 1e6, 100, seed=8, read_e=19.0)
    ref = extract_raw(imgs, PS, "F480M", options=FRINGE)
    small = extract_raw(imgs, PS, "F480M", options=FRINGE, chunk=16)
    assert small.read_ratio == ref.read_ratio
    assert np.abs(small.cp - ref.cp).max() < 1e-3


@pytest.mark.parametrize("weights,reach", [("noise", 0.0), ("uniform", 0.0), ("noise", 6.0)])
def test_v2_bias_is_removed(point, weights, reach):
    """The V2 bias from the fit's own noise model (the coefficients' covariance, to second
    order in the noise of theta_E): at 1e4 photons under 18 e- of read noise a point
    source's mean V2 over 400 integrations stays at its noiseless value (mean pull over
    the 21 correlated baselines, measured -0.25 at seed 3, 0.02 and -0.05 at seeds 4 and
    5), where |V|^2 is biased high by many errors (measured 5.3-5.6); with uniform
    weights too, whose bias comes from the same noise model, and with the rows made exact
    within 6 pixels (their own covariance; measured -0.32, -0.15, 0.40 at seeds 3-5, and
    1.9-2.6 with the plain fit's covariance instead)."""
    opts = ExtractOptions(method="fringe", fringe_weights=weights, fringe_reach=reach)
    v2_true = np.abs(extract_raw(point, PS, "F480M", options=opts).vis[0]) ** 2
    m = extract_raw(_noisy(point, 1e4, 400, seed=3, read_e=18.3), PS, "F480M",
                    options=opts)
    err = np.std(m.v2, axis=0, ddof=1) / np.sqrt(len(m.v2))
    assert abs(np.mean((m.v2.mean(axis=0) - v2_true) / err)) < 0.66
    assert np.mean((np.mean(np.abs(m.vis) ** 2, axis=0) - v2_true) / err) > 3.0


def test_header_says_fringe_fit(tmp_path):
    """Products of the fringe fit say so, so that modelling applies the envelope
    attenuation and no window (``ami3.modelling.data.window_from_header``)."""
    from ami3.modelling.data import window_from_header
    from ami3.steps.extract import ExtractStep

    res = _sim(tmp_path, "hd", nints=3, noiseless=False, photons=1e6)[1]
    step = ExtractStep(method="fringe", save_oi=False, save_results=False)
    raw = step.run(res)
    h = raw.header
    assert h["AMI3EXTR"] == "FRINGEFIT" and h["AMI3SMR"] and h["AMI3FWGT"] == "noise"
    assert h["AMI3FRDR"] > 0
    win = window_from_header(h)
    assert win.envelope and win.kind == "none"


def test_real_data_agrees_with_the_dft(shared_data):
    """The fringe fit on the real data of program 1093 (F480M): HD 37093's closure phases are
    small, AB Dor minus HD 37093 shows AB Dor C, and that signal is the DFT's: the two
    methods' calibrated closure phases correlate (measured 0.994), with a slope of about
    the plain fit's hole-envelope attenuation of a 325 mas companion (0.90 in F480M;
    measured 0.953). Made exact within 6 pixels (``fringe_reach``) the slope is about 1 /
    the DFT window's own response there (~1.02; measured 1.050 +- 0.016)."""
    from test_extract_real import CAL, SCI, _mean

    fit = [_mean(shared_data / p, method="fringe") for p in (CAL, SCI)]
    dft = [_mean(shared_data / p) for p in (CAL, SCI)]
    assert np.sqrt(np.mean(fit[0].cp ** 2)) < 1.0
    diff, ref = fit[1].cp - fit[0].cp, dft[1].cp - dft[0].cp
    err = np.hypot(fit[1].cp_err, fit[0].cp_err)
    assert np.sum((diff / err) ** 2) / len(diff) > 10.0
    assert np.corrcoef(diff, ref)[0, 1] > 0.9
    slope = np.dot(diff, ref) / np.dot(ref, ref)
    assert 0.85 < slope < 1.02, slope
    exact = [_mean(shared_data / p, method="fringe", fringe_reach=6.0) for p in (CAL, SCI)]
    assert np.sqrt(np.mean(exact[0].cp ** 2)) < 1.0
    slope = np.dot(exact[1].cp - exact[0].cp, ref) / np.dot(ref, ref)
    assert 0.98 < slope < 1.10, slope


@pytest.mark.slow
def test_fit_recovers_a_faint_companion_from_fringe_products(tmp_path):
    """Through the pipeline with ``method = "fringe"`` and ``ami3 fit``: a dmag-5
    companion at 250 mas comes back within 0.03 mag and 1.5 mas (measured 0.013 mag and
    1.0 mas; the DFT: 0.002 mag and 0.6 mas), because the products carry the fit's own
    response (AMI3_RESPONSE) and the model uses it. With the scalar envelope attenuation
    instead it was 0.050 mag too bright and 1.8 mas off."""
    from ami3.instrument.orientation import sep_pa_to_radec
    from ami3.modelling import FitOptions, fit_companion, load_fitdata
    from ami3.pipeline import build_pipeline
    from ami3.simulate import SimParams, simulate_exposure

    common = dict(filter="F480M", nints=100, photons=1e7, visit_seed=5, piston_rms_nm=10.0,
                  roll_deg=11.0, offset_px=(0.2, -0.1))
    cal, sci = tmp_path / "cal_calints.fits", tmp_path / "sci_calints.fits"
    simulate_exposure(SimParams(scene="point", seed=6, is_psf=True, target_name="C",
                                **common)).write(cal)
    simulate_exposure(SimParams(seed=7, target_name="S", scene="binary", sep_mas=250.0,
                                pa_deg=250.0, dmag=5.0, **common)).write(sci)
    steps = {a: {"save_results": False} for a in ("badpix", "crop")}
    steps["extract"] = {"save_results": False, "method": "fringe"}
    res = build_pipeline({"output_dir": str(tmp_path / "prod"), "steps": steps}).run_inputs(
        [sci], [cal], progress=False)
    assert not res.failed, res.failed
    data = load_fitdata(tmp_path / "prod" / "sci_caloi.fits")
    assert data.response is not None  # carried from extract through clip and calibrate
    fit = fit_companion([data],
                        FitOptions(observables=frozenset({"cp"}), sep_range=(50, 500),
                                   residual_search=False))
    b = fit.best
    dra, ddec = sep_pa_to_radec(250.0, 250.0)
    assert np.hypot(b.dra_mas - dra, b.ddec_mas - ddec) < 1.5
    assert abs(float(np.ravel(b.dmag)[0]) - 5.0) < 0.03


def test_jitter_is_followed():
    """Frames of the exact point-source image moved by up to 0.08 pixel: each frame's
    centre comes back to 1e-3 pixel and its phases stay near zero (measured: centres to
    1e-4 pixel, |phase| <= 0.075 deg, |CP| <= 0.052 deg). The envelope-gradient tilt terms
    see only ~2/3 of a move; without ``FringeOperator.tilt_gain`` the centres were a third
    short and the phases up to 3.5 deg off."""
    geom = splodge_geometry((69, 69), PS, "F480M")
    offsets = np.array([(0.0, 0.0), (0.05, -0.04), (-0.05, 0.04), (0.08, 0.06)])
    frames = []
    for c in offsets:
        b = fringes.shifted_basis(geom, tuple(c))
        frames.append(1e6 * (b[0] + b[fringes.COS].sum(axis=0)))
    m = extract_raw(np.array(frames), PS, "F480M", options=FRINGE)
    assert np.allclose(m.centres, offsets, atol=1e-3), m.centres
    assert np.abs(np.angle(m.vis, deg=True)).max() < 0.1
    assert np.abs(m.cp).max() < 0.1


def test_response_maps_are_exact():
    """The maps the products carry are the fit's exact response: at integer offsets they
    equal the operator applied to the moved point-source image (to 1e-12), and to the
    point source evaluated directly there (brute force, to 1e-6: the band-limited shift;
    measured 1.7e-7); on axis rho = gain = 1."""
    import torch

    from ami3.core.response import RESPONSE_REACH, response_maps
    from ami3.core.windows import centred_windows

    geom = splodge_geometry((69, 69), PS, "F480M")
    c = (0.23, -0.31)
    b = fringes.shifted_basis(geom, c)
    on_axis = b[0] + b[fringes.COS].sum(axis=0)
    op = fringes.fringe_operator(geom, c, on_axis[None] * 1e6, weighted=False)
    window = centred_windows((69, 69), torch.tensor([c], dtype=torch.float64), "supergauss",
                             24.0)[0].numpy()
    kernels = op.operator[:1 + 2 * fringes.N_BASELINES].reshape(-1, 69, 69)
    maps = response_maps(fringes.centred_point_source(geom), kernels, window, c, geom.freq)
    o = RESPONSE_REACH
    assert np.allclose(maps.rho[:, o, o], 1.0) and maps.gain[o, o] == pytest.approx(1.0)
    th0 = op.operator @ on_axis.ravel()
    z0 = th0[fringes.COS] + 1j * th0[fringes.SIN]
    worst = 0.0
    for d in ((3, -2), (-5, 4), (16, 16), (o, -o)):
        moved = fringes.shifted_basis(geom, (c[0] + d[0], c[1] + d[1]))
        th = op.operator @ (moved[0] + moved[fringes.COS].sum(axis=0)).ravel()
        ramp = np.exp(2j * np.pi * (geom.freq[:, 0] * d[0] + geom.freq[:, 1] * d[1]))
        rho = (th[fringes.COS] + 1j * th[fringes.SIN]) / z0 * ramp
        worst = max(worst, np.abs(rho - maps.rho[:, o + d[1], o + d[0]]).max())
        assert th[0] / th0[0] == pytest.approx(maps.gain[o + d[1], o + d[0]], abs=1e-12)
        direct = op.operator @ _direct_model_psf(geom, fringes.MODEL_WAVELENGTHS, True,
                                                 at=(c[0] + d[0], c[1] + d[1])).ravel()
        rho = (direct[fringes.COS] + 1j * direct[fringes.SIN]) / z0 * ramp
        assert np.abs(rho - maps.rho[:, o + d[1], o + d[0]]).max() < 1e-6
    assert worst < 1e-12, worst


@pytest.mark.parametrize("sep,dmag,pa,roll,reach", [
    *(b + (0.0,) for b in BINARIES), (350.0, 5.0, 60.0, 40.0, 0.0),
    (600.0, 4.0, 150.0, 40.0, 0.0), (300.0, 2.0, 250.0, 200.0, 6.0)])
def test_binary_cp_matches_the_products_response(tmp_path, sep, dmag, pa, roll, reach):
    """Fringe-fit CP of a simulated binary against the analytic binary seen through the product's
    own response (``ami3.modelling``'s SceneModel with the AMI3_RESPONSE maps): target CP
    minus the point source's within max(0.02 deg, 3 % of |CP|): the plain fit out to 600
    mas, where the maps record its attenuation, and the fit made exact within 6 pixels
    inside that reach. Against the bare analytic model: test_extract's binary test."""
    from dataclasses import replace

    from ami3.instrument.orientation import sep_pa_to_radec
    from ami3.modelling.data import fitdata_from_oifits
    from ami3.modelling.models import SceneModel
    from ami3.steps.extract import ExtractStep

    common = dict(nints=2, noiseless=True, photons=1e7, roll_deg=roll, offset_px=(0.2, 0.1))
    opts = ExtractOptions(method="fringe", fringe_reach=reach)
    point = extract_raw(_sim(tmp_path, "p", **common)[2], PS, "F480M", options=opts)
    _, exp, _ = _sim(tmp_path, "b", scene="binary", sep_mas=sep, pa_deg=pa, dmag=dmag,
                     **common)
    step = ExtractStep(method="fringe", fringe_reach=reach, save_results=False,
                       save_oi=False)
    step.run(exp)
    cp = step.mean.cp - np.rad2deg(np.angle(point.bispectrum.mean(axis=0)))
    ones = {k: np.ones_like(getattr(step.mean, k)) for k in
            ("vis_amp_err", "vis_phi_err", "v2_err", "t3amp_err", "cp_err", "ca_err")}
    noiseless = replace(step.mean, cp_cov=np.eye(35), **ones)  # errors of 0 are unusable
    model = SceneModel(fitdata_from_oifits(noiseless.to_oifits()))
    assert model.response is not None and not model.smear
    dra, ddec = sep_pa_to_radec(sep, pa)
    expected = np.rad2deg(model.binary(dra, ddec, 10 ** (-0.4 * dmag))[1])
    tol = np.maximum(0.02, 0.03 * np.abs(expected))
    assert np.abs(expected).max() > 0.5
    assert np.all(np.abs(cp - expected) <= tol), (np.abs(cp - expected) / tol).max()


def test_foreign_response_table_is_ignored_with_a_warning(caplog):
    """A table that is named AMI3_RESPONSE but lacks ami3's columns or cards (another
    tool's) does not stop a fit: it is ignored, with a warning naming the file."""
    from astropy.table import Table
    from test_calibrate_step import synthetic

    from ami3.datamodels.observables import RESPONSE_EXTNAME
    from ami3.modelling.data import fitdata_from_oifits

    oi = synthetic(np.random.default_rng(0), "sci", is_psf=False).to_oifits()
    oi.extra[RESPONSE_EXTNAME] = Table({"X": np.arange(3.0)}, meta={"EXTNAME": RESPONSE_EXTNAME})
    with caplog.at_level("WARNING"):
        data = fitdata_from_oifits(oi, name="foreign_oi.fits")
    assert data.response is None
    assert "foreign_oi.fits: unreadable AMI3_RESPONSE" in caplog.text


def _direct_centred_basis(geom, n_wavelengths: int) -> np.ndarray:
    """Centred basis (43, Ny, Nx) on the padded grid by brute force: every band sample's
    7 H^2, 2 H^2 cos, -2 H^2 sin on the whole node grid of ``splodges.pixel_nodes``, no
    symmetry, no interpolation in wavelength."""
    from ami3.core.response import padded_shape
    from ami3.core.splodges import pixel_nodes, pixel_sum

    ny, nx = padded_shape(geom.shape)
    x, wq = pixel_nodes(nx)
    y, _ = pixel_nodes(ny)
    sx, sy = (p * MAS for p in geom.pixel_scale)
    pairs = np.array(baseline_pairs(7))
    d = geom.holes[pairs[:, 1]] - geom.holes[pairs[:, 0]]
    env = np.zeros((len(y), len(x)))
    fringe = np.zeros((21, len(y), len(x)), dtype=complex)
    for lk, wk in zip(*get_filter(geom.filter_name).transmission(n_wavelengths), strict=True):
        ux, uy = x * sx / lk, y * sy / lk
        h2 = hexagon_transform(ux[None, :], uy[:, None], geom.flat_to_flat,
                               geom.rotation_deg) ** 2 * wk / lk**2
        env += h2
        fringe += h2 * (np.exp(2j * np.pi * np.outer(d[:, 1], uy))[:, :, None]
                        * np.exp(2j * np.pi * np.outer(d[:, 0], ux))[:, None, :])
    out = np.concatenate([7 * env[None], 2 * fringe.real, -2 * fringe.imag])
    return pixel_sum(out, wq) * sx * sy / (7 * np.sqrt(3.0) / 2.0 * geom.flat_to_flat**2)


@pytest.mark.slow
@pytest.mark.parametrize("shape, filt, rot", [((11, 11), "F277W", 1.5), ((10, 10), "F480M", 0.0)])
def test_centred_basis_matches_direct_band_sum(shape, filt, rot):
    """The centred basis (half the grid by symmetry, the envelope and each baseline's
    phasors interpolated in wavelength from a few band nodes) equals the direct float64 sum
    over all 41 band samples, image by image."""
    geom = splodge_geometry(shape, PS, filt, rotation_deg=rot)
    fast = fringes.centred_basis(geom)
    direct = _direct_centred_basis(geom, fringes.MODEL_WAVELENGTHS)
    assert fast.shape == direct.shape
    peak = np.abs(direct).max(axis=(1, 2))
    assert (np.abs(fast - direct).max(axis=(1, 2)) / peak).max() < 1e-10  # <= 2.6e-11
    # the comparison resolves the band sampling: 40 samples instead of 41 is far off
    coarse = _direct_centred_basis(geom, 40)
    assert (np.abs(coarse - direct).max(axis=(1, 2)) / peak).max() > 1e-7


@pytest.mark.slow
def test_reach_makes_the_fit_exact_within_it_and_products_say_where_it_stops(tmp_path,
                                                                              caplog):
    """``fringe_reach``: the flux and visibility rows are exact (an ideal Fourier sample,
    V_b = exp(-2 pi i k_b . d)) for point sources moved by integer d within the reach,
    checked on images evaluated by brute force (to 5e-6; measured 1.3e-6 at 6 px, the
    light the basis's band-limited shift loses beyond its padded grid), and close to it
    between those offsets (measured |rho - 1| <= 3e-3 at these points within 5 px, 7e-3
    at worst on a 0.25 px grid, 1.4e-2 at 5.5 px); the plain fit passes 0.84-0.91 of them
    at 6 px. Beyond the reach the response varies within a pixel, so the product's maps
    carry SMOOTHR (the reach less 1 pixel, ~327 mas) and a fit searching farther warns."""
    import logging

    from ami3.modelling import make_grid, make_terms
    from ami3.modelling.data import fitdata_from_oifits
    from ami3.steps.extract import ExtractStep

    geom = splodge_geometry((69, 69), PS, "F480M")
    c = (0.23, -0.31)
    b = fringes.shifted_basis(geom, c)
    on_axis = b[0] + b[fringes.COS].sum(axis=0)

    def rho(op, d):  # the baselines' and the flux's response, over their values on axis
        th = [op.operator @ _direct_model_psf(geom, fringes.MODEL_WAVELENGTHS, True,
                                              at=(c[0] + x, c[1] + y)).ravel()
              for x, y in ((0, 0), d)]
        z0, z = (t[fringes.COS] + 1j * t[fringes.SIN] for t in th)
        ramp = np.exp(2j * np.pi * geom.freq @ np.asarray(d, float))
        return np.append(z / z0 * ramp, th[1][0] / th[0][0])

    exact = fringes.fringe_operator(geom, c, on_axis[None] * 1e6, weighted=False, reach=6.0)
    plain = fringes.fringe_operator(geom, c, on_axis[None] * 1e6, weighted=False)
    for d in ((6, 0), (-4, 4), (1, -5)):
        assert np.abs(rho(exact, d) - 1).max() < 5e-6
    for d in ((0.5, 0.5), (2.5, 1.5), (3.5, -2.5), (3.5, 3.5), (0.3, 4.7)):
        assert np.abs(rho(exact, d) - 1).max() < 5e-3, d
    assert np.all(np.abs(rho(plain, (6, 0))) < 0.95)

    _, exp, _ = _sim(tmp_path, "p", nints=2, photons=1e7, offset_px=(0.2, 0.1), seed=3)
    step = ExtractStep(method="fringe", fringe_reach=6.0, save_results=False, save_oi=False)
    step.run(exp)
    data = fitdata_from_oifits(step.mean.to_oifits(), name="p_oi.fits")
    assert data.response.smooth_px == 5.0
    assert 320 < data.response.smooth_mas < 330
    terms = make_terms([data], {"cp"})
    with caplog.at_level(logging.WARNING, logger="ami3.modelling.search"):
        make_grid(terms, sep_range=(30.0, 320.0))
        assert not any("fringe_reach" in r.getMessage() for r in caplog.records)
        make_grid(terms)
        assert any("p_oi.fits" in r.getMessage() and "fringe_reach" in r.getMessage()
                   for r in caplog.records)


def test_reach_constraints_hold_at_the_largest_reach():
    """At the largest reach (12 px, F430M, uniform weights) the Gram matrix of the
    constraints is ill-conditioned (~1e17): the refined Cholesky solve alone left
    residuals of 1e-7 and rows 3 % above their minimum variance, so the solve falls back
    to QR (measured 6e-15)."""
    geom = splodge_geometry((69, 69), PS, "F430M")
    c = (0.19, -0.21)
    b = fringes.shifted_basis(geom, c)
    psf = b[0] + b[fringes.COS].sum(axis=0)
    op = fringes.fringe_operator(geom, c, psf[None] * 1e6, weighted=False, reach=12.0)
    offsets = fringes.reach_offsets(12.0)
    th = fringes.moved_point_sources(geom, c, offsets).reshape(len(offsets), -1) @ op.operator.T
    v = th[:, fringes.COS] + 1j * th[:, fringes.SIN]
    assert np.abs(v - np.exp(-2j * np.pi * offsets @ geom.freq.T)).max() < 1e-12
    assert np.abs(th[:, 0] - 1).max() < 1e-12
