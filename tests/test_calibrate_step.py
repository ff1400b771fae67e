"""The calibrate step on synthetic MeanObservables with known noise, through real files."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from astropy.io import fits
from astropy.table import Table

from ami3.core.averaging import mean_observables
from ami3.datamodels.observables import MeanObservables, ObservationInfo, RawObservables
from ami3.datamodels.oifits import covariance_from_corr, read_oifits
from ami3.datamodels.oifits_validate import validate_oifits
from ami3.errors import InputDataError
from ami3.instrument.mask import (
    Mask,
    closure_phase_operator,
    independent_triangles,
    triangle_baselines,
)
from ami3.steps.calibrate import CalibrateStep, CalibrationInput

NBL, NTRI, NQUAD = 21, 35, 35
OP = closure_phase_operator()
UV = Mask().baselines * np.array([-1.0, 1.0])
CP_TRANSFER = np.linspace(-2.0, 2.0, NTRI)  # deg, shared by every exposure
V2_TRANSFER = np.linspace(0.4, 0.9, NBL)


def cp_covariance(phase_sd_deg: float, tri_sd_deg: float = 0.05) -> np.ndarray:
    """deg^2: independent baseline-phase noise through the closure operator, plus a bit."""
    return OP @ OP.T * phase_sd_deg**2 + np.eye(NTRI) * tri_sd_deg**2


def synthetic(rng, name: str, *, filt="F480M", pupil="NRM", is_psf=True, phase_sd=0.3,
              v2_rel=0.01, cp_true=0.0) -> MeanObservables:
    """A point source (plus optional closure phases cp_true, deg) with Gaussian noise."""
    cov = cp_covariance(phase_sd)
    cp = CP_TRANSFER + cp_true + np.linalg.cholesky(cov) @ rng.standard_normal(NTRI)
    amp = np.sqrt(V2_TRANSFER)
    v2_err = v2_rel * V2_TRANSFER
    header = fits.Header({"PUPIL": pupil, "FILTER": filt})
    info = ObservationInfo(target=name.split("_")[0].upper(), ra=83.0, dec=-65.4, mjd=59700.1,
                           int_time=0.1, filter=filt, is_psf=is_psf, date_obs="2022-05-01")
    t3amp = amp[:NTRI % NBL + 1].mean() * np.ones(NTRI)
    return MeanObservables(
        vis_amp=amp * (1 + 0.005 * rng.standard_normal(NBL)), vis_amp_err=0.005 * amp,
        vis_phi=0.2 * rng.standard_normal(NBL), vis_phi_err=np.full(NBL, 0.2),
        v2=V2_TRANSFER + v2_err * rng.standard_normal(NBL), v2_err=v2_err,
        t3amp=t3amp * (1 + 0.01 * rng.standard_normal(NTRI)), t3amp_err=0.01 * t3amp,
        cp=cp, cp_err=np.sqrt(np.diag(cov)), cp_cov=cov,
        ca=1 + 0.01 * rng.standard_normal(NQUAD), ca_err=np.full(NQUAD, 0.01),
        n_frames=50, u=UV[:, 0].copy(), v=UV[:, 1].copy(), wavelength=4.817e-6,
        bandwidth=0.3e-6, info=info, header=header, filename=f"{name}_oi.fits")


def reduced_cp_chi2(product: MeanObservables) -> float:
    """Chi2 / dof of calibrated CP against 0 over the 15 independent triangles."""
    idx = list(independent_triangles())
    d = product.cp[idx]
    return float(d @ np.linalg.solve(product.cp_cov[np.ix_(idx, idx)], d)) / len(idx)


def test_point_source_by_point_source_through_the_step():
    """CP consistent with 0 (reduced chi2 ~1 with the propagated covariance), V2 with 1."""
    step = CalibrateStep()
    chi2, v2 = [], []
    for seed in range(80):
        rng = np.random.default_rng(seed)
        target = synthetic(rng, "sci", is_psf=False, phase_sd=0.5, v2_rel=0.02)
        out = step.run_with(target, [synthetic(rng, "cal1"), synthetic(rng, "cal2", phase_sd=0.6)])
        chi2.append(reduced_cp_chi2(out))
        v2.append(np.mean(((out.v2 - 1.0) / out.v2_err) ** 2))
    # sd of the mean of 80 reduced chi2 with 15 dof: sqrt(2 / 15 / 80) = 0.04
    assert 0.85 < np.mean(chi2) < 1.15
    assert 0.8 < np.mean(v2) < 1.2


def test_caloi_file_reads_back_with_category_sci_and_oi_corr(tmp_path):
    rng = np.random.default_rng(1)
    target = synthetic(rng, "jw01093012001_03102_00001_nis", is_psf=False)
    cals = [synthetic(rng, "hd37093a"), synthetic(rng, "hd37093b", phase_sd=0.6)]
    paths = []
    for obs in (target, *cals):
        paths.append(tmp_path / obs.filename)
        obs.write(paths[-1])
    out = CalibrateStep.call(paths[0], calibrators=[str(p) for p in paths[1:]],
                             save_results=True, output_dir=str(tmp_path / "out"))
    caloi = tmp_path / "out" / "jw01093012001_03102_00001_nis_caloi.fits"
    assert caloi.is_file()
    oi = read_oifits(caloi)
    assert validate_oifits(oi) == []
    assert oi.version == 2 and list(oi.target["CATEGORY"]) == ["SCI"]
    assert len(oi.corr) == 1 and oi.t3[0].meta["CORRNAME"] == oi.corr[0].meta["CORRNAME"]
    h = oi.primary
    assert h["AMI3CAL"] is True and h["CALSTAT"] == "CALIBRATED"
    assert h["NCALIB"] == 2 and h["NCALUSED"] == 2
    assert h["CALFILE1"] == "hd37093a_oi.fits" and h["CALFILE2"] == "hd37093b_oi.fits"
    assert h["CALNAME1"] == "HD37093A" and h["CALUSED2"] is True
    from ami3.stpipe.provenance import file_checksum

    assert h["CALSUM2"] == file_checksum(paths[2])[:16]
    assert h["S_CALIBR"] == "COMPLETE"
    # the file holds the target CP minus the inverse-variance weighted calibrator CP
    w = np.stack([1 / c.cp_err**2 for c in cals])
    cal_cp = (w * np.stack([c.cp for c in cals])).sum(0) / w.sum(0)
    np.testing.assert_allclose(oi.t3[0]["T3PHI"][:, 0], target.cp - cal_cp, atol=1e-9)
    np.testing.assert_allclose(oi.vis2[0]["VIS2DATA"][:, 0], out.v2, rtol=1e-12)
    # OI_CORR + T3PHIERR give back the propagated covariance
    cov = covariance_from_corr(oi.corr[0], oi.t3[0]["T3PHIERR"][:, 0], 1)
    np.testing.assert_allclose(cov, out.cp_cov, rtol=1e-9, atol=1e-12)
    # ... and so does a third-party-style reader (modelling reads only standard columns)
    from ami3.modelling.data import load_fitdata

    fd = load_fitdata(caloi)
    sd = np.deg2rad(oi.t3[0]["T3PHIERR"][:, 0])
    np.testing.assert_allclose(fd.corr * np.outer(sd, sd), np.deg2rad(np.deg2rad(out.cp_cov)),
                               rtol=1e-9, atol=1e-15)
    oifits = pytest.importorskip("oifits")
    data = oifits.open(str(caloi), quiet=True)
    assert len(data.t3) == NTRI and data.getoifitsver() == 2 and data.isvalid()


def test_interfaces_agree(tmp_path):
    rng = np.random.default_rng(2)
    target, cal = synthetic(rng, "sci", is_psf=False), synthetic(rng, "cal")
    a = CalibrateStep().run_with(target, [cal])
    b = CalibrateStep().run((target, [cal]))
    c = CalibrateStep().run(CalibrationInput(target, (cal,)))
    d = CalibrateStep(calibrators=[]).run_with(target, [cal])
    for other in (b, c, d):
        np.testing.assert_array_equal(a.cp, other.cp)
        np.testing.assert_array_equal(a.cp_cov, other.cp_cov)
    assert a.filename == "sci_oi.fits" and a.info.is_psf is False


def test_filter_mismatch_names_both_files():
    rng = np.random.default_rng(3)
    target = synthetic(rng, "sci", is_psf=False, filt="F480M")
    with pytest.raises(InputDataError, match=r"cal430_oi\.fits.*sci_oi\.fits"):
        CalibrateStep().run_with(target, [synthetic(rng, "cal430", filt="F430M")])
    with pytest.raises(InputDataError, match=r"calclr_oi\.fits.*CLEARP.*sci_oi\.fits.*NRM"):
        CalibrateStep().run_with(target, [synthetic(rng, "calclr", pupil="CLEARP")])


def test_extraction_mismatch_names_both_files():
    """A calibrator extracted by another method or window cannot calibrate the target."""
    rng = np.random.default_rng(4)
    target = synthetic(rng, "sci", is_psf=False)
    target.header["AMI3MTHD"] = "fringe"
    cal = synthetic(rng, "caldft")
    cal.header["AMI3MTHD"] = "dft"
    with pytest.raises(InputDataError, match=r"caldft_oi\.fits.*AMI3MTHD.*sci_oi\.fits"):
        CalibrateStep().run_with(target, [cal])
    cal.header["AMI3MTHD"] = "fringe"
    CalibrateStep().run_with(target, [cal])  # the same extraction: fine
    target.header["AMI3FRCH"], cal.header["AMI3FRCH"] = 6.0, 0.0  # exact within 6 px or not
    with pytest.raises(InputDataError, match=r"caldft_oi\.fits.*AMI3FRCH.*sci_oi\.fits"):
        CalibrateStep().run_with(target, [cal])
    del cal.header["AMI3FRCH"]  # a fringe product from before the card: reach 0
    with pytest.raises(InputDataError, match=r"AMI3FRCH"):
        CalibrateStep().run_with(target, [cal])


def test_no_calibrator_writes_flagged_uncalibrated_product(tmp_path, caplog):
    rng = np.random.default_rng(4)
    target = synthetic(rng, "sci", is_psf=False)
    with caplog.at_level(logging.WARNING):
        out = CalibrateStep(save_results=True, output_dir=str(tmp_path)).run_with(target, [])
    assert any(r.levelno == logging.WARNING and "UNCALIBRATED" in r.getMessage()
               for r in caplog.records)
    assert not (tmp_path / "sci_caloi.fits").exists()  # named apart from calibrated ones
    oi = read_oifits(tmp_path / "sci_uncaloi.fits")
    assert oi.primary["AMI3CAL"] is False and oi.primary["CALSTAT"] == "UNCALIBRATED"
    assert oi.primary["NCALIB"] == 0 and "CALFILE1" not in oi.primary
    np.testing.assert_allclose(oi.t3[0]["T3PHI"][:, 0], target.cp, atol=1e-9)
    assert list(oi.target["CATEGORY"]) == ["SCI"]
    np.testing.assert_array_equal(out.v2, target.v2)


def test_discrepant_calibrator_is_clipped_by_the_step(caplog):
    rng = np.random.default_rng(5)
    target = synthetic(rng, "sci", is_psf=False)
    cals = [synthetic(rng, f"cal{k}") for k in range(3)]
    cals.insert(2, synthetic(rng, "binary", cp_true=3.0 * np.sin(np.arange(NTRI))))
    with caplog.at_level(logging.WARNING):
        out = CalibrateStep(clip_calibrators=True).run_with(target, cals)
    assert any("binary_oi.fits rejected" in r.getMessage() for r in caplog.records)
    assert out.header["NCALIB"] == 4 and out.header["NCALUSED"] == 3
    assert out.header["CALUSED3"] is False and out.header["CALZ3"] > 5
    ref = CalibrateStep().run_with(target, [cals[0], cals[1], cals[3]])
    np.testing.assert_allclose(out.cp, ref.cp, atol=1e-12)


def test_raw_calibrator_is_averaged_first():
    """A RawObservables calibrator gives what its mean (usable frames) gives."""
    rng = np.random.default_rng(6)
    nints = 30
    vis = np.sqrt(V2_TRANSFER) * np.exp(1j * rng.normal(0, 0.01, (nints, NBL)))
    vis *= 1 + 0.01 * rng.standard_normal((nints, NBL))
    index, sign = triangle_baselines()
    bis = np.prod(np.where(sign > 0, vis[:, index], np.conj(vis[:, index])), axis=-1)
    frames = Table({"INT": np.arange(nints), "MJD": np.full(nints, 59700.0),
                    "FLUX": np.ones(nints), "FRINGE_POWER": np.ones(nints),
                    "DX": np.zeros(nints), "DY": np.zeros(nints), "BADFRAC": np.zeros(nints),
                    "USABLE": np.arange(nints) != 3})
    target = synthetic(rng, "sci", is_psf=False)
    raw = RawObservables(vis=vis, v2=np.abs(vis) ** 2, v2_bias=np.zeros(nints), bispectrum=bis,
                         cp=np.rad2deg(np.angle(bis)), ca=np.ones((nints, NQUAD)),
                         frames=frames, u=UV[:, 0], v=UV[:, 1], wavelength=4.817e-6,
                         bandwidth=0.3e-6, info=target.info, header=target.header.copy(),
                         filename="cal_rawoi.fits")
    mean = MeanObservables.from_raw(raw, mean_observables(vis, raw.v2, bis, keep=raw.usable))
    assert mean.n_frames == nints - 1
    a = CalibrateStep().run_with(target, [raw])
    b = CalibrateStep().run_with(target, [mean])
    np.testing.assert_allclose(a.cp, b.cp, atol=1e-12)
    np.testing.assert_allclose(a.v2, b.v2, rtol=1e-12)


def test_skip_passes_the_target_through():
    rng = np.random.default_rng(7)
    target = synthetic(rng, "sci", is_psf=False)
    out = CalibrateStep(skip=True).run_with(target, [synthetic(rng, "cal")])
    assert out is target and out.header["S_CALIBR"] == "SKIPPED"


def test_calibrators_from_the_configuration_inside_a_pipeline(tmp_path):
    from ami3.stpipe import Pipeline

    class OnlyCalibrate(Pipeline):
        class_alias = "onlycal"
        step_defs = {"calibrate": CalibrateStep}

    rng = np.random.default_rng(8)
    target, cal = synthetic(rng, "sci", is_psf=False), synthetic(rng, "cal")
    cal.write(tmp_path / "cal_oi.fits")
    cfg = {"steps": {"calibrate": {"calibrators": [str(tmp_path / "cal_oi.fits")],
                                   "save_results": True}}, "output_dir": str(tmp_path)}
    out = OnlyCalibrate(cfg).run(target)
    assert out.header["CALFILE1"] == "cal_oi.fits"
    assert (tmp_path / "sci_caloi.fits").is_file()
    np.testing.assert_allclose(out.cp, CalibrateStep().run_with(target, [cal]).cp, atol=1e-9)


def test_many_calibrators_get_valid_keywords(tmp_path):
    rng = np.random.default_rng(9)
    target = synthetic(rng, "sci", is_psf=False)
    cals = [synthetic(rng, f"c{k}") for k in range(11)]
    out = CalibrateStep(save_results=True, output_dir=str(tmp_path)).run_with(target, cals)
    h = read_oifits(tmp_path / "sci_caloi.fits").primary
    assert h["NCALIB"] == 11 and h["CALFILE9"] == "c8_oi.fits"
    assert h["CALFI010"] == "c9_oi.fits" and h["CALNA011"] == "C10" and h["CALUS011"] is True
    assert out.header["NCALUSED"] == 11
