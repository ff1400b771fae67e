"""Frame selection and clipping: injected bad frames, Gaussian false rejections, truth."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from astropy.table import Table
from scipy.stats import norm

from ami3.core.averaging import mean_observables
from ami3.core.clipping import ClipOptions, FrameMetrics, select_frames
from ami3.datamodels.observables import ObservationInfo, RawObservables
from ami3.errors import InputDataError
from ami3.instrument import Mask
from ami3.instrument.mask import closure_amplitude_operator, triangle_baselines
from ami3.steps.clip import ClipStep

TRI_INDEX, TRI_SIGN = triangle_baselines()


class Truth:
    """Known visibilities of a synthetic exposure."""

    def __init__(self, seed: int = 0):
        rng = np.random.default_rng([seed, 99])
        self.amp = rng.uniform(0.4, 0.9, 21)
        self.phi = rng.uniform(-0.4, 0.4, 21)  # rad
        self.cp = np.rad2deg((TRI_SIGN * self.phi[TRI_INDEX]).sum(axis=1))
        self.v2 = self.amp ** 2


def synthetic_raw(nints: int = 80, seed: int = 1, phase_noise: float = 0.03,
                  amp_noise: float = 0.02) -> tuple[RawObservables, Truth]:
    """Per-integration observables with random hole pistons (which cancel in the CP) and
    Gaussian noise around a known truth."""
    truth = Truth()
    rng = np.random.default_rng(seed)
    pairs = np.array([(m, n) for m in range(7) for n in range(m + 1, 7)])
    piston = rng.normal(0.0, 0.7, (nints, 7))
    phi = truth.phi + piston[:, pairs[:, 1]] - piston[:, pairs[:, 0]]
    phi = phi + phase_noise * rng.standard_normal((nints, 21))
    amp = truth.amp * (1 + amp_noise * rng.standard_normal((nints, 21)))
    vis = amp * np.exp(1j * phi)
    bis = vis[:, TRI_INDEX[:, 0]] * vis[:, TRI_INDEX[:, 1]] * np.conj(vis[:, TRI_INDEX[:, 2]])
    ca = np.exp(np.log(amp) @ closure_amplitude_operator().T)
    frames = Table()
    frames["INT"] = np.arange(nints, dtype=np.int32)
    frames["MJD"] = 60000.0 + np.arange(nints) * 1e-5
    frames["FLUX"] = 1e7 * (1 + 3e-4 * rng.standard_normal(nints))
    frames["FRINGE_POWER"] = np.mean(amp ** 2, axis=1)
    frames["DX"] = 0.01 * rng.standard_normal(nints)
    frames["DY"] = 0.01 * rng.standard_normal(nints)
    frames["BADFRAC"] = np.zeros(nints)
    frames["USABLE"] = np.ones(nints, dtype=bool)
    b = Mask().baselines
    raw = RawObservables(vis=vis, v2=amp ** 2, v2_bias=np.zeros(nints), bispectrum=bis,
                         cp=np.angle(bis, deg=True), ca=ca, frames=frames, u=-b[:, 0],
                         v=-b[:, 1], wavelength=4.817e-6, bandwidth=0.302e-6,
                         info=ObservationInfo(target="SYNTH", filter="F480M", mjd=60000.0,
                                              int_time=0.377, date_obs="2023-01-01"),
                         filename="synth_calints.fits")
    return raw, truth


def inject(raw: RawObservables) -> dict[int, str]:
    """Corrupt a few frames in place; return {integration: expected reason}."""
    f = raw.frames
    f["FLUX"][5] *= 0.6
    f["DX"][12] += 1.5
    raw.bispectrum[20, 7] *= np.exp(1j * np.deg2rad(40.0))
    raw.cp[20, 7] = np.angle(raw.bispectrum[20, 7], deg=True)
    f["USABLE"][30] = False
    f["BADFRAC"][33] = 0.2
    raw.v2[40] *= 0.5
    raw.vis[40] *= np.sqrt(0.5)
    f["FRINGE_POWER"][40] *= 0.5
    return {5: "flux", 12: "offset", 20: "cp", 30: "unusable", 33: "bad_pixels",
            40: "fringe_power"}


def metrics_of(raw: RawObservables) -> FrameMetrics:
    f = raw.frames
    return FrameMetrics(flux=np.asarray(f["FLUX"]), fringe_power=np.asarray(f["FRINGE_POWER"]),
                        dx=np.asarray(f["DX"]), dy=np.asarray(f["DY"]),
                        bad_fraction=np.asarray(f["BADFRAC"]), usable=np.asarray(f["USABLE"]))


def test_injected_frames_are_rejected_for_the_right_reason():
    raw, _ = synthetic_raw()
    expected = inject(raw)
    sel = select_frames(metrics_of(raw), cp=raw.cp, v2=raw.v2, ca=raw.ca)
    reasons = sel.reasons()
    for i, why in expected.items():
        assert not sel.keep[i], f"integration {i} ({why}) was kept"
        assert why in reasons[i].split(","), f"integration {i}: {reasons[i]!r}, not {why}"
    clean = np.setdiff1d(np.arange(raw.nints), list(expected))
    assert sel.keep[clean].all(), [reasons[i] for i in clean if not sel.keep[i]]
    assert reasons[5] == "flux" and reasons[12] == "offset" and reasons[20] == "cp"


def gaussian_inputs(nints: int, seed: int) -> tuple[FrameMetrics, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    m = FrameMetrics(flux=1e7 * (1 + 0.05 * rng.standard_normal(nints)),
                     fringe_power=0.3 * (1 + 0.05 * rng.standard_normal(nints)),
                     dx=0.05 * rng.standard_normal(nints), dy=0.05 * rng.standard_normal(nints),
                     bad_fraction=np.zeros(nints), usable=np.ones(nints, dtype=bool))
    cp = 179.0 + 2.0 * rng.standard_normal((nints, 35))  # straddles the +-180 wrap
    v2 = 0.5 + 0.01 * rng.standard_normal((nints, 21))
    return m, wrap(cp), v2


def wrap(x):
    return (x + 180) % 360 - 180


def test_false_rejection_rate_is_sane_for_gaussian_data():
    m, cp, v2 = gaussian_inputs(3000, seed=4)
    sel = select_frames(m, cp=cp, v2=v2)
    # expected with 56 observables at 4.5 sigma (plus ~1e-6 from the metrics): 3.8e-4
    assert 1 - sel.keep.mean() < 3e-3
    # at 3 sigma the rate follows the Gaussian tail: 1 - (1 - 2 Phi(-3))^56 = 14 %
    sel3 = select_frames(m, cp=cp, v2=v2, options=ClipOptions(clip_sigma=3.0))
    expected = 1 - (1 - 2 * norm.sf(3.0)) ** 56
    assert 0.7 * expected < 1 - sel3.keep.mean() < 1.4 * expected


def test_few_frames_do_not_cascade_into_false_rejections():
    # with 16 frames the MAD is a poor sigma; the t-matched thresholds keep the rate sane
    rates = []
    for seed in range(30):
        m, cp, v2 = gaussian_inputs(16, seed=seed)
        rates.append(1 - select_frames(m, cp=cp, v2=v2).keep.mean())
    assert np.mean(rates) < 0.01


def test_reaveraged_means_agree_with_truth():
    raw, truth = synthetic_raw(nints=100)
    expected = inject(raw)
    product = ClipStep.call(raw)
    assert product.n_frames == raw.nints - len(expected)
    dcp = wrap(product.cp - truth.cp)
    chi2_cp = np.sum((dcp / product.cp_err) ** 2) / 35
    assert 0.4 < chi2_cp < 1.8 and np.abs(dcp / product.cp_err).max() < 4
    dv2 = (product.v2 - truth.v2) / product.v2_err
    assert np.abs(dv2).max() < 4.5
    # the covariance is the averaging's, on the kept frames
    ref = mean_observables(raw.vis, raw.v2, raw.bispectrum, keep=product.keep)
    np.testing.assert_allclose(product.cp_cov, ref.cp_cov)
    # without clipping, the corrupted frame (+40 deg) drags triangle 7 by ~40/95 deg
    naive = mean_observables(raw.vis, raw.v2, raw.bispectrum, keep=raw.usable)
    assert 0.25 < wrap(naive.cp[7] - product.cp[7]) < 0.6
    t = product.clip_table
    assert list(t["INT"][~t["KEEP"]]) == sorted(expected)
    assert t["REASON"][5] == "flux" and t["REASON"][0] == ""


def test_keep_fraction_keeps_the_best_fringe_power():
    raw, _ = synthetic_raw(nints=40)
    sel = select_frames(metrics_of(raw), cp=raw.cp, v2=raw.v2,
                        options=ClipOptions(keep_fraction=0.25))
    assert sel.n_kept == 10
    passing = select_frames(metrics_of(raw), cp=raw.cp, v2=raw.v2).keep
    power = np.asarray(raw.frames["FRINGE_POWER"])
    assert sel.keep[passing].sum() == 10 and not sel.keep[~passing].any()
    assert power[sel.keep].min() >= np.sort(power[passing])[-10]
    assert all(r == "keep_fraction" for r, k, p in zip(sel.reasons(), sel.keep, passing)
               if p and not k)


def test_nothing_usable_is_a_clear_error():
    raw, _ = synthetic_raw(nints=10)
    raw.frames["USABLE"][:] = False
    with pytest.raises(InputDataError, match="synth_calints.fits"):
        ClipStep.call(raw)


def test_bad_observable_name_is_a_config_error():
    from ami3.errors import ConfigError

    raw, _ = synthetic_raw(nints=10)
    with pytest.raises(ConfigError, match="observables"):
        ClipStep.call(raw, observables=["cp", "visphi"])


def test_clip_step_files_and_plot(tmp_path, caplog):
    from ami3.datamodels.oifits import read_oifits

    raw, _ = synthetic_raw(nints=50)
    expected = inject(raw)
    raw_path = tmp_path / "synth_rawoi.fits"
    raw.write(raw_path)
    with caplog.at_level(logging.INFO):
        product = ClipStep.call(raw_path, save_results=True, output_dir=str(tmp_path),
                                save_plots=True)
    assert product.n_frames == 50 - len(expected)
    out = tmp_path / "synth_oi.fits"
    oi = read_oifits(out)
    t = oi.extra["AMI3_CLIP"]
    assert len(t) == 50 and int(np.sum(~np.asarray(t["KEEP"], bool))) == len(expected)
    assert str(t["REASON"][12]).strip() == "offset"
    assert oi.primary["AMI3NREJ"] == len(expected)
    assert (tmp_path / "synth_clip.png").stat().st_size > 10000


def test_end_to_end_on_simulated_frames(tmp_path):
    """Simulator -> crop -> extract -> clip: a dimmed frame and a mis-pointed frame."""
    from ami3.datamodels.calints import read_calints
    from ami3.simulate import SimParams, simulate_exposure
    from ami3.steps.crop import CropStep
    from ami3.steps.extract import ExtractStep

    logging.getLogger("ami3.simulate").setLevel(logging.ERROR)
    sim = simulate_exposure(SimParams(nints=16, photons=1e7, jitter_px=0.02, seed=5,
                                      n_wavelengths=5, oversample=2))
    exposure = read_calints(sim.write(tmp_path / "e2e_calints.fits"))
    exposure.sci[3] *= 0.7                                     # lost 30 % of the light
    exposure.sci[9] = np.roll(exposure.sci[9], (1, 2), axis=(0, 1))  # pointing glitch
    raw = ExtractStep.call(CropStep.call(exposure))
    product = ClipStep.call(raw)
    reasons = list(product.clip_table["REASON"])
    assert "flux" in reasons[3].split(",") and "offset" in reasons[9].split(",")
    assert product.n_frames == 14, reasons
    assert np.sqrt(np.mean(product.cp ** 2)) < 5 * np.median(product.cp_err) + 0.05


def test_real_calibrator_keeps_nearly_every_frame(shared_data):
    from ami3.steps.crop import CropStep
    from ami3.steps.extract import ExtractStep

    path = shared_data / "jwst-1093" / "corr_jw01093015001_03102_00001_nis_calints.fits"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    raw = ExtractStep.call(CropStep.call(path))
    product = ClipStep.call(raw)
    # HD 37093 is a clean, stable point source: the selection must not throw data away
    assert product.n_frames >= 0.95 * raw.nints
    assert np.sqrt(np.mean(product.cp ** 2)) < 1.0  # |mean CP| rms of a point source, deg
