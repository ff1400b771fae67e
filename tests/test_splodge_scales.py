"""Splodges sampled at several frequency scales, written as OI_WAVELENGTH channels."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ami3.core.averaging import channel_cp_covariance, mean_observables
from ami3.datamodels.calints import read_calints
from ami3.datamodels.observables import MeanObservables, RawObservables, channel_list
from ami3.datamodels.oifits import read_oifits
from ami3.datamodels.oifits_validate import validate_oifits
from ami3.errors import ConfigError
from ami3.instrument.orientation import sep_pa_to_radec
from ami3.modelling.models import MAS
from ami3.simulate.exposure import simulate_point_and_binary
from ami3.steps.calibrate import CalibrateStep
from ami3.steps.extract import ExtractStep

SCALES = [0.95, 1.0, 1.05]
SEP, PA, DMAG = 250.0, 70.0, 2.0


def test_joint_covariance_blocks_and_shared_noise():
    rng = np.random.default_rng(4)
    b1 = np.exp(1j * rng.normal(0.1, 0.05, (30, 35)))
    b2 = b1 * np.exp(1j * rng.normal(0.0, 0.05, (30, 35)))  # half its noise shared with b1
    keep = np.ones(30, bool)
    keep[::5] = False
    joint = channel_cp_covariance([b1, b2], keep=keep)
    assert joint.shape == (70, 70)
    for k, b in enumerate((b1, b2)):  # diagonal blocks: each channel's own covariance
        ref = mean_observables(np.ones((30, 21)), np.ones((30, 21)), b, keep=keep).cp_cov
        assert np.allclose(joint[35 * k:35 * (k + 1), 35 * k:35 * (k + 1)], ref)
    # the shared noise: corr(cp1, cp2) ~ sigma1 / sigma2 = 1 / sqrt(2) per triangle
    d = np.sqrt(np.diag(joint))
    rho = np.diag(joint[:35, 35:]) / (d[:35] * d[35:])
    assert abs(np.median(rho) - 1 / math.sqrt(2)) < 0.1
    # identical channels: the cross block is the diagonal block
    same = channel_cp_covariance([b1, b1], keep=keep)
    assert np.allclose(same[:35, 35:], same[:35, :35])


def _cut(res, folder, name):
    exp = read_calints(res.write(folder / f"jw_{name}_nis_calints.fits"))
    cut = (slice(None), slice(6, 75), slice(6, 75))
    return exp.replace(sci=exp.sci[cut], dq=exp.dq[cut], err=exp.err[cut], origin=(6, 6))


@pytest.fixture(scope="module")
def bright(tmp_path_factory):
    """A bright binary and its point-source calibrator (one visit), extracted at three
    splodge scales; the calibrated product written and read back."""
    d = tmp_path_factory.mktemp("scales")
    cal, sci = simulate_point_and_binary(sep_mas=SEP, pa_deg=PA, dmag=DMAG, nints=6,
                                         photons=1e7, seed=7, piston_rms_nm=100.0)
    raws = {}
    for name, res in (("cal", cal), ("sci", sci)):
        raws[name] = ExtractStep.call(_cut(res, d, name), splodge_scales=SCALES,
                                      save_results=True, output_dir=str(d))
    step = CalibrateStep(save_results=True, output_dir=str(d))
    product = step.run_with(str(d / "jw_sci_nis_oi.fits"), [str(d / "jw_cal_nis_oi.fits")])
    return d, raws, product


def _binary_cp(oi, k: int) -> tuple[np.ndarray, np.ndarray, float]:
    """(measured CP of channel k, analytic binary CP at that channel's EFF_WAVE, EFF_WAVE)."""
    t3 = oi.t3[0]
    lam = float(np.asarray(next(iter(oi.wavelength.values()))["EFF_WAVE"])[k])
    u1, v1, u2, v2 = (np.asarray(t3[c], float) for c in ("U1COORD", "V1COORD", "U2COORD",
                                                          "V2COORD"))
    uv = np.stack([np.stack([u1, v1], -1), np.stack([u2, v2], -1),
                   np.stack([-(u1 + u2), -(v1 + v2)], -1)], axis=1)
    dra, ddec = (x * MAS for x in sep_pa_to_radec(SEP, PA))
    f = 10.0 ** (-0.4 * DMAG)
    vis = 1.0 + f * np.exp(-2j * np.pi * (uv[..., 0] * dra + uv[..., 1] * ddec) / lam)
    return np.asarray(t3["T3PHI"], float)[:, k], np.rad2deg(np.angle(np.prod(vis, -1))), lam


def _wrap(x):
    return (np.asarray(x) + 180.0) % 360.0 - 180.0


def test_channels_are_the_binary_at_lambda_over_s(bright):
    d, raws, product = bright
    oi = read_oifits(d / "jw_sci_nis_caloi.fits")
    assert validate_oifits(oi) == []
    wave = np.asarray(next(iter(oi.wavelength.values()))["EFF_WAVE"], float)
    lam = raws["sci"].wavelength
    assert np.allclose(wave, [lam / s for s in SCALES], rtol=1e-6)  # float32 column
    assert oi.primary["AMI3CHAN"] == 2 and oi.vis2[0]["VIS2DATA"].shape == (21, 3)
    centre_model = _binary_cp(oi, 1)[1]
    for k in range(3):
        cp, model, _ = _binary_cp(oi, k)
        amp = np.max(np.abs(model))
        rms = np.sqrt(np.mean(_wrap(cp - model) ** 2))
        assert amp > 5.0 and rms < 0.03 * amp, k
        if k != 1:  # the channel is the binary at lambda / s, not at lambda
            assert np.sqrt(np.mean(_wrap(cp - centre_model) ** 2)) > 3 * rms, k


def _binary_v2(oi, k: int) -> np.ndarray:
    t = oi.vis2[0]
    lam = float(np.asarray(next(iter(oi.wavelength.values()))["EFF_WAVE"])[k])
    dra, ddec = (x * MAS for x in sep_pa_to_radec(SEP, PA))
    f = 10.0 ** (-0.4 * DMAG)
    ph = -2j * np.pi * (np.asarray(t["UCOORD"], float) * dra
                        + np.asarray(t["VCOORD"], float) * ddec) / lam
    return np.abs((1.0 + f * np.exp(ph)) / (1.0 + f)) ** 2


def test_each_channel_calibrated_by_its_own(bright):
    d, raws, product = bright
    oi = read_oifits(d / "jw_sci_nis_caloi.fits")
    raw_sci = read_oifits(d / "jw_sci_nis_oi.fits")
    for k in range(3):
        truth = _binary_v2(oi, k)
        v2 = np.asarray(oi.vis2[0]["VIS2DATA"], float)[:, k]
        raw = np.asarray(raw_sci.vis2[0]["VIS2DATA"], float)[:, k]
        assert np.sqrt(np.mean((v2 - truth) ** 2)) < 0.01, k
        if k != 1:  # off centre the instrument's transfer is lower: its own calibration
            assert np.sqrt(np.mean((raw - truth) ** 2)) > 0.1, k
    chans = channel_list(product)
    assert [c.wavelength for c in chans] == sorted((c.wavelength for c in chans), reverse=True)
    cov = product.channel_cp_cov
    assert cov.shape == (105, 105) and np.all(np.linalg.eigvalsh(cov) > -1e-9 * cov.max())
    for k, c in enumerate(chans):
        assert np.allclose(cov[35 * k:35 * (k + 1), 35 * k:35 * (k + 1)], c.cp_cov)


def test_multichannel_products_round_trip(bright):
    d, raws, _ = bright
    raw = raws["sci"]
    rawoi = read_oifits(d / "jw_sci_nis_rawoi.fits")
    assert validate_oifits(rawoi) == [] and rawoi.t3[0]["T3PHI"].shape == (raw.nints * 35, 3)
    back = RawObservables.from_oifits(rawoi)
    assert len(back.side_channels) == 2 and back.response is not None
    for a, b in zip(channel_list(raw), channel_list(back), strict=True):
        assert np.allclose(a.vis, b.vis, rtol=1e-6, atol=1e-9)
        assert np.allclose(a.cp, b.cp, atol=1e-6)
        assert math.isclose(a.wavelength, b.wavelength, rel_tol=1e-6)
    mean = MeanObservables.from_oifits(read_oifits(d / "jw_sci_nis_oi.fits"))
    ref = channel_cp_covariance([c.bispectrum for c in channel_list(raw)], keep=raw.usable)
    assert np.allclose(mean.channel_cp_cov, ref, rtol=1e-5, atol=1e-12)
    for c, b in zip(channel_list(mean), [c.bispectrum for c in channel_list(raw)], strict=True):
        assert np.allclose(c.cp, np.rad2deg(np.angle(b[raw.usable].mean(0))), atol=1e-6)
    # written again: the same file contents
    again = MeanObservables.from_oifits(mean.to_oifits())
    assert np.allclose(again.channel_cp_cov, mean.channel_cp_cov)


def test_bad_scales_are_refused():
    for bad in ([0.95, 1.05], [1.0, 1.0], [1.0, 1.5]):
        with pytest.raises(ConfigError, match="splodge_scales"):
            ExtractStep(splodge_scales=bad)


@pytest.fixture(scope="module")
def alias_case(tmp_path_factory):
    """A F480M binary one alias-lattice spacing from its star (dmag 3) and its
    calibrator, through the default pipeline with three splodge scales."""
    from ami3.instrument import FILTERS
    from ami3.instrument.mask import HOLE_CENTRES_M, baseline_pairs
    from ami3.modelling.aliases import lattice_vectors
    from ami3.pipeline import build_pipeline
    from ami3.simulate import SimParams, simulate_exposure

    d = tmp_path_factory.mktemp("alias")
    b = np.array([HOLE_CENTRES_M[n] - HOLE_CENTRES_M[m] for m, n in baseline_pairs()])
    sep = float(np.hypot(*lattice_vectors(b[:, 0], b[:, 1], FILTERS["F480M"].pivot,
                                          3000.0)[0]))
    common = dict(filter="F480M", nints=8, photons=1e7, visit_seed=11, piston_rms_nm=10.0,
                  roll_deg=30.0)
    cal = d / "jw09999002001_01101_00001_nis_calints.fits"
    sci = d / "jw09999001001_01101_00001_nis_calints.fits"
    simulate_exposure(SimParams(scene="point", seed=12, target_name="CAL", is_psf=True,
                                **common)).write(cal)
    simulate_exposure(SimParams(scene="binary", sep_mas=sep, pa_deg=140.0, dmag=3.0, seed=11,
                                target_name="BIN", **common)).write(sci)
    build_pipeline({"output_dir": str(d), "steps": {
        "extract": {"splodge_scales": SCALES}, "calibrate": {"save_results": True}}}
    ).run_inputs([sci], [cal], progress=False)
    return d / "jw09999001001_01101_00001_nis_caloi.fits", sep


def test_fit_decides_an_alias_the_centre_channel_cannot(alias_case):
    from ami3.modelling import FitOptions, fit_companion, load_fitdata
    from ami3.modelling.models import SceneModel

    path, sep = alias_case
    data = load_fitdata(path)
    assert data.centre_wave is not None and len(np.unique(data.cp_wave)) == 3
    assert SceneModel(data, smear=False).response is not None  # the product's maps
    truth = np.array(sep_pa_to_radec(sep, 140.0))
    opts = FitOptions(residual_search=False)
    centre = fit_companion([data.centre_channel()], opts)  # = the default extraction
    assert centre.ambiguous
    fit = fit_companion([data], opts)
    assert not fit.ambiguous
    assert np.hypot(fit.best.dra_mas - truth[0], fit.best.ddec_mas - truth[1]) < 10.0
    assert abs(fit.best.dmag[0] - 3.0) < 0.3
    assert min(a.dchi2_scaled for a in fit.alternatives if a.lattice) > 25.0


def test_an_independent_reader_sees_three_channels(bright):
    oifits = pytest.importorskip("oifits")
    import warnings

    d, _, _ = bright
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        o = oifits.open(str(d / "jw_sci_nis_caloi.fits"), quiet=True)
    assert len(o.t3) == 35 and len(o.vis2) == 21
    assert np.asarray(o.t3[0].t3phi).shape == (3,)
