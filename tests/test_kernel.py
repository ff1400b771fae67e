"""The CLEARP kernel model and kernel-phase extraction against truth: linear algebra
identities, the simulator's pupil phases, a binary's analytic phases and Monte-Carlo noise."""

from __future__ import annotations

import numpy as np
import pytest

from ami3.core import kernel as kmod
from ami3.core.kernel import build_kernel, discrete_pupil, load_or_build_kernel, phase_transfer
from ami3.core.kpextract import (
    fourier_at_uv,
    kernel_phases,
    kp_covariance,
    kp_plan,
    uv_frequencies,
)
from ami3.errors import InputDataError
from ami3.instrument import PIXEL_SCALE_MAS, get_filter
from ami3.instrument.clearp import ClearPupil
from ami3.simulate import SimParams, simulate_exposure

F = "F480M"
CUT = (slice(None), slice(5, 76), slice(5, 76))  # 71 x 71 about the star at (40, 40)


@pytest.fixture(scope="module")
def model():
    return build_kernel(F)


@pytest.fixture(scope="module")
def plan(model):
    return kp_plan(model, (71, 71), get_filter(F).pivot, PIXEL_SCALE_MAS)


def _sim(**kw):
    base = dict(pupil="CLEARP", filter=F, nints=1, photons=1e8, noiseless=True,
                n_wavelengths=5, pupil_samples=48)
    res = simulate_exposure(SimParams(**{**base, **kw}))
    return res, res.noiseless[CUT] * res.electrons_per_dn_s


def test_kernel_is_the_orthonormal_left_null_space(model):
    assert np.abs(model.K @ model.A).max() < 1e-12
    assert np.allclose(model.K @ model.K.T, np.eye(model.n_kp), atol=1e-12)
    rank = np.linalg.matrix_rank(model.A)
    assert model.n_kp == len(model.uv_index) - rank
    # a phase ramp across the pupil (a pointing offset) is in the range of A
    ramp = model.uv @ np.array([0.3, -0.7])
    assert np.abs(model.K @ ramp).max() < 1e-10 * np.abs(ramp).max()


def test_redundancy_counts_every_pair_once():
    xy, t = discrete_pupil(0.4)
    _, red, a = phase_transfer(xy, t, 0.4)
    assert red.sum() == pytest.approx((t.sum() ** 2 - (t**2).sum()) / 2.0, rel=1e-12)
    assert np.allclose(a.sum(axis=1), 0.0)  # a common piston has no effect
    assert np.all(np.abs(a).sum(axis=1) <= 2.0 + 1e-12)  # rows normalised by redundancy


@pytest.mark.slow
def test_discrete_pupil_has_the_clearp_area():
    xy, t = discrete_pupil(0.3, min_transmission=0.0)
    assert t.sum() * 0.09 == pytest.approx(ClearPupil.measure(1400).clearp_area, rel=0.015)
    # the PAR's disc is a hole in the model: no sub-aperture at the centre
    keep, _ = discrete_pupil(0.3)
    assert np.hypot(*keep.T).min() > 0.6


def _aberrated_image(pist: np.ndarray) -> np.ndarray:
    """A noiseless CLEARP cut (71, 71) e- with segment pistons ``pist`` (18,) nm."""
    from ami3.simulate import exposure as ex
    from ami3.simulate.pupil import make_full_pupil

    params = SimParams(pupil="CLEARP", filter=F, nints=1, photons=1e8, noiseless=True,
                       n_wavelengths=5, pupil_samples=48)
    pupil = make_full_pupil(samples=4 * params.pupil_samples, pistons_nm=pist)
    src = ex.place_sources((40.0, 40.0), (), 0.0, params.v3i_yang_deg, params.pixel_scale_mas)
    light = ex.scene_light(pupil, params, src, np.zeros((1, 2)))[0] * params.photons
    return light[CUT[1:]]


@pytest.mark.slow
def test_phase_transfer_sign_matches_the_simulated_segment_piston(model, plan):
    # one segment pistoned by 25 nm: the measured Fourier phases follow A phi to first order
    from ami3.simulate.pupil import make_full_pupil

    pist = np.zeros(18)
    pist[4] = 25.0
    centre = make_full_pupil(samples=64).segment_centres[4]
    on = np.hypot(*(model.xy - centre).T) < 0.6  # inside the segment's inscribed circle
    assert on.sum() >= 9
    phi = np.where(on, 2 * np.pi * 25e-9 / get_filter(F).pivot, 0.0)
    predicted = model.A @ phi
    flat = kernel_phases(_aberrated_image(np.zeros(18))[None], plan, n_iter=0).phases[0]
    measured = kernel_phases(_aberrated_image(pist)[None], plan, n_iter=0).phases[0] - flat
    slope = (measured @ predicted) / (predicted @ predicted)
    assert np.corrcoef(measured, predicted)[0, 1] > 0.9
    assert slope == pytest.approx(1.0, abs=0.3)


@pytest.mark.slow
def test_kernel_phases_reject_most_of_a_small_pupil_aberration(plan):
    _, flat = _sim()
    _, aberr = _sim(piston_rms_nm=10.0, visit_seed=5)
    a, b = kernel_phases(flat, plan), kernel_phases(aberr, plan)
    dphase = (b.phases - a.phases).std()
    dkp = (b.kp - a.kp).std()
    assert dphase > 2e-3
    # the 0.3 m grid model leaves ~1/4 of a segment piston's first-order phase (measured
    # 0.27; 0.09 on a 0.15 m grid); the calibrator's kernel phases remove the static part
    assert dkp < 0.35 * dphase


def test_binary_kernel_phases_match_the_analytic_binary(model, plan):
    res, img = _sim(scene="binary", sep_mas=300.0, pa_deg=30.0, dmag=2.0)
    prim, comp = res.truth.sources
    dx, dy = comp.x - prim.x, comp.y - prim.y
    ratio = comp.flux_fraction / prim.flux_fraction
    # at a fixed frequency the binary multiplies the OTF by 1 + r e^{-2 pi i f.d}
    f = uv_frequencies(model.uv, get_filter(F).pivot, PIXEL_SCALE_MAS)
    vis = 1 + ratio * np.exp(-2j * np.pi * (f @ np.array([dx, dy])))
    expected = model.K @ np.angle(vis)
    got = kernel_phases(img, plan).kp[0]
    assert np.std(got - expected) < 0.01 * np.std(expected)


@pytest.mark.slow
def test_covariance_matches_monte_carlo_noise(model, plan):
    _, img = _sim(photons=1e6)
    var = img[0] + 100.0
    rng = np.random.default_rng(3)
    cube = img[0] + np.sqrt(var) * rng.standard_normal((300,) + img.shape[1:])
    kp = kernel_phases(cube, plan).kp
    cov = kp_covariance(fourier_at_uv(img, plan)[0], var, plan)
    ratio = kp.var(axis=0, ddof=1) / np.diag(cov)
    assert np.median(ratio) == pytest.approx(1.0, abs=0.06)
    # the whole matrix: chi2 of the draws about their mean, per degree of freedom
    d = kp - kp.mean(axis=0)
    chi2 = np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d).mean() / model.n_kp
    assert chi2 == pytest.approx(1.0, abs=0.1)


def test_kernel_is_cached_with_provenance(tmp_path, monkeypatch):
    monkeypatch.setenv("AMI3_CACHE", str(tmp_path))
    first = load_or_build_kernel(F, pitch=0.5)
    files = list((tmp_path / "kernel").glob("CLEARP_F480M_*.npz"))
    assert len(files) == 1

    def no_build(*a, **k):
        raise AssertionError("rebuilt instead of read from the cache")

    monkeypatch.setattr(kmod, "build_kernel", no_build)
    again = load_or_build_kernel(F, pitch=0.5)
    assert again.provenance == first.provenance and np.array_equal(again.K, first.K)
    assert again.provenance["pupil"] == "CLEARP" and again.provenance["pitch_m"] == 0.5
    monkeypatch.undo()
    monkeypatch.setenv("AMI3_CACHE", str(tmp_path))
    files[0].write_bytes(b"not a cache file")
    rebuilt = load_or_build_kernel(F, pitch=0.5)
    assert np.array_equal(rebuilt.K, first.K)


# -- products, calibration and the step (quick) ---------------------------------------------

def _product(model, kp, cov, **header):
    from astropy.io import fits

    from ami3.datamodels.kpfits import KernelPhaseProduct

    h = fits.Header({"FILTER": F, "KPHASH": model.provenance["hash"], **header})
    n = len(model.uv)
    return KernelPhaseProduct(kp=kp, cov=cov, K=model.K, A=model.A, uv=model.uv,
                              redundancy=model.redundancy, xy=model.xy,
                              transmission=model.transmission, wavelength=4.8e-6,
                              bandwidth=3e-7, pa_aper=12.5, cvis=np.ones(n, complex),
                              header=h, filename="x_kp.fits", uv_sky=model.uv[:, ::-1])


def test_kpfits_round_trip_keeps_every_array(tmp_path, capsys):
    from astropy.io import fits

    from ami3.datamodels.kpfits import is_kpfits, read_kpfits

    m = build_kernel(F, pitch=0.5)
    rng = np.random.default_rng(0)
    a = rng.standard_normal((m.n_kp, m.n_kp))
    p = _product(m, rng.standard_normal(m.n_kp), a @ a.T)
    path = p.write(tmp_path / "x_kp.fits")
    assert is_kpfits(path) and not is_kpfits(tmp_path / "missing.fits")
    q = read_kpfits(path)
    for name in ("kp", "cov", "K", "A", "uv", "redundancy", "xy", "transmission", "uv_sky"):
        assert np.array_equal(getattr(p, name), getattr(q, name)), name
    assert q.pa_aper == 12.5 and q.wavelength == 4.8e-6 and np.allclose(q.sigma, p.sigma)
    with fits.open(path) as hdul:
        assert hdul[0].header["CONTENT"] == "KPFITS1"
        assert {"KP-DATA", "KP-SIGM", "KP-COV", "KER-MAT", "UV-PLANE", "APERTURE"} <= {
            h.name for h in hdul}
    from ami3.cli import main

    assert main(["info", str(path)]) == 0
    assert f"KPFITS kernel phases: {m.n_kp} over {len(m.uv)} uv points" in capsys.readouterr().out


def test_kpcalibrate_subtracts_the_calibrators_mean():
    from ami3.steps.kpcalibrate import KernelCalibrateStep

    m = build_kernel(F, pitch=0.5)
    rng = np.random.default_rng(1)
    eye = np.eye(m.n_kp)
    t, c1, c2 = (rng.standard_normal(m.n_kp) for _ in range(3))
    out = KernelCalibrateStep({"save_results": False}).run(
        (_product(m, t, eye), [_product(m, c1, 2 * eye), _product(m, c2, 4 * eye)]))
    assert np.allclose(out.kp, t - (c1 + c2) / 2)
    assert np.allclose(out.cov, eye + (2 + 4) / 4 * eye)
    assert out.calibrated and out.header["NCALUSED"] == 2
    other = _product(m, c1, eye)
    other.header["KPHASH"] = "0" * 16
    with pytest.raises(InputDataError, match="KPHASH"):
        KernelCalibrateStep({"save_results": False}).run((_product(m, t, eye), [other]))


def test_kpextract_step_on_a_small_exposure(tmp_path, monkeypatch):
    from ami3.steps.kpextract import KernelPhaseStep

    monkeypatch.setenv("AMI3_CACHE", str(tmp_path / "cache"))
    path = tmp_path / "s_calints.fits"
    simulate_exposure(SimParams(pupil="CLEARP", filter=F, nints=3, photons=1e6,
                                n_wavelengths=3, pupil_samples=32)).write(path)
    from ami3.steps.crop import CropStep

    cut = CropStep({"save_results": False}).run(str(path))
    prod = KernelPhaseStep({"save_results": False, "pitch": 0.5}).run(cut)
    assert prod.header["KPNFRAME"] == 3 and len(prod.kp) == prod.K.shape[0]
    assert np.all(np.linalg.eigvalsh(prod.cov) > 0)
    nrm = tmp_path / "n_calints.fits"
    simulate_exposure(SimParams(filter=F, nints=3, n_wavelengths=1, pupil_samples=16)).write(nrm)
    with pytest.raises(InputDataError, match="n_calints.fits: PUPIL is 'NRM'"):
        KernelPhaseStep({"save_results": False, "pitch": 0.5}).run(str(nrm))


@pytest.mark.slow
def test_kernel_phase_limits_by_injection_agree_with_absil(tmp_path):
    # a null product (white kernel-phase noise): the two independent limit methods agree
    from ami3.cli import main

    m = build_kernel(F, pitch=0.5)
    rng = np.random.default_rng(4)
    sigma = 1e-3
    prod = _product(m, sigma * rng.standard_normal(m.n_kp), sigma**2 * np.eye(m.n_kp))
    path = prod.write(tmp_path / "null_calkp.fits")
    assert main(["fit", str(path), "--output-dir", str(tmp_path), "--limits",
                 "--sep-range", "150", "600"]) == 0
    table = np.genfromtxt(tmp_path / "null_limits.csv", delimiter=",", names=True)
    diff = table["dmag_injection_0"] - table["dmag_absil_0"]
    assert np.all(np.isfinite(diff)) and np.median(np.abs(diff)) < 0.3
