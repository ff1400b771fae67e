"""The extract step, its products (rawoi, oi) and the per-exposure averaging."""

from __future__ import annotations

import numpy as np
import pytest

from ami3.core.averaging import complex_mean, mean_observables
from ami3.datamodels.calints import read_calints
from ami3.datamodels.observables import FRAME_COLUMNS, MeanObservables, RawObservables
from ami3.datamodels.oifits import read_oifits
from ami3.errors import ConfigError
from ami3.instrument import Mask
from ami3.simulate import SimParams, simulate_exposure
from ami3.steps.extract import ExtractStep, extract


# -- averaging against known distributions --------------------------------------------------
def test_complex_mean_errors_match_sampling_scatter():
    rng = np.random.default_rng(1)
    truth_phase = np.deg2rad([10.0, -40.0, 75.0])
    sigma, n, reps = 0.05, 50, 400
    phases, errs = [], []
    for _ in range(reps):
        noise = rng.normal(size=(n, 3)) + 1j * rng.normal(size=(n, 3))
        z = np.exp(1j * truth_phase) + sigma * noise
        amp, amp_err, ph, cov = complex_mean(z)
        phases.append(ph)
        errs.append(np.sqrt(np.diag(cov)))
    phases = np.array(phases)
    assert np.allclose(phases.mean(0), truth_phase, atol=3e-3)
    assert np.allclose(phases.std(0) / np.mean(errs, 0), 1.0, atol=0.1)
    assert np.allclose(np.mean(errs, 0), sigma / np.sqrt(n), rtol=0.05)


def test_mean_observables_keep_mask_and_covariance():
    rng = np.random.default_rng(2)
    vis = np.exp(1j * rng.normal(0, 0.3, (40, 21))) * 0.9
    v2 = np.abs(vis) ** 2
    bis = np.exp(1j * rng.normal(0.2, 0.05, (40, 35)))
    keep = np.ones(40, bool)
    keep[::4] = False
    m = mean_observables(vis, v2, bis, keep=keep)
    assert m.n_used == 30
    assert np.allclose(m.v2, v2[keep].mean(0))
    assert np.allclose(np.sqrt(np.diag(m.cp_cov)), m.cp_err)
    assert np.allclose(m.cp, np.rad2deg(np.angle(bis[keep].mean(0))))
    # bias-free power: mean of the per-frame bias-corrected V2
    assert np.allclose(m.v2_err, v2[keep].std(0, ddof=1) / np.sqrt(30))
    with pytest.raises(ValueError, match="selects no"):
        mean_observables(vis, v2, bis, keep=np.zeros(40, bool))


# -- the step ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cut_exposure(tmp_path_factory):
    d = tmp_path_factory.mktemp("extract")
    res = simulate_exposure(SimParams(nints=12, photons=1e7, scene="binary", sep_mas=250.0,
                                      pa_deg=70.0, dmag=3.0, roll_deg=25.0, seed=3))
    exp = read_calints(res.write(d / "jw_sim_nis_calints.fits"))
    cut = (slice(None), slice(6, 75), slice(6, 75))
    return exp.replace(sci=exp.sci[cut], dq=exp.dq[cut], err=exp.err[cut], origin=(6, 6)), d


def test_step_products(cut_exposure, tmp_path):
    exp, _ = cut_exposure
    step = ExtractStep(save_results=True, output_dir=str(tmp_path), save_plots=True)
    raw = step.run(exp)
    assert isinstance(raw, RawObservables) and extract is ExtractStep
    assert raw.vis.shape == (12, 21) and raw.bispectrum.shape == (12, 35)
    assert raw.ca.shape == (12, 35) and raw.cp.shape == (12, 35)
    assert set(FRAME_COLUMNS) <= set(raw.frames.colnames)
    assert raw.header["AMI3WTYP"] == "supergauss" and raw.header["AMI3WSIZ"] == 24.0
    stem = "jw_sim_nis"
    rawoi = read_oifits(tmp_path / f"{stem}_rawoi.fits")
    oi = read_oifits(tmp_path / f"{stem}_oi.fits")
    assert len(rawoi.vis2[0]) == 12 * 21 and len(rawoi.t3[0]) == 12 * 35
    assert "AMI3_FRAMES" in rawoi.extra
    assert len(np.unique(rawoi.vis2[0]["MJD"])) == 12
    assert len(oi.vis2[0]) == 21 and len(oi.t3[0]) == 35 and len(oi.q4[0]) == 35
    assert oi.corr and oi.corr[0].meta["NDATA"] == 35
    assert np.all(np.isfinite(oi.t3[0]["T3AMP"]))
    arr = oi.array
    assert np.allclose(arr["DIAMETER"], 0.82)
    assert np.allclose(arr["FOV"], 24.0 * np.mean(exp.meta.pixel_scale) / 1000.0)
    # station positions reproduce the baselines, whose lengths are the mask's
    assert np.allclose(np.hypot(oi.vis2[0]["UCOORD"], oi.vis2[0]["VCOORD"]),
                       Mask().baseline_lengths, rtol=0.01)
    for tag in ("power", "v2", "cp"):
        assert (tmp_path / f"{stem}_extract_{tag}.png").is_file()
    from ami3.datamodels.oifits_validate import validate_oifits

    assert validate_oifits(oi) == [] and validate_oifits(rawoi) == []


def test_products_load_in_an_independent_reader(cut_exposure, tmp_path):
    oifits = pytest.importorskip("oifits")
    exp, _ = cut_exposure
    ExtractStep.call(exp, save_results=True, output_dir=str(tmp_path))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        o = oifits.open(str(tmp_path / "jw_sim_nis_oi.fits"), quiet=True)
    assert len(o.vis2) == 21 and len(o.t3) == 35


def test_products_round_trip(cut_exposure, tmp_path):
    exp, _ = cut_exposure
    raw = ExtractStep.call(exp, save_results=True, output_dir=str(tmp_path))
    back = RawObservables.from_oifits(read_oifits(tmp_path / "jw_sim_nis_rawoi.fits"))
    assert np.allclose(back.vis, raw.vis, rtol=1e-6, atol=1e-9)
    assert np.allclose(back.cp, raw.cp, atol=1e-6)
    assert np.allclose(back.u, raw.u) and np.allclose(back.v, raw.v)
    assert np.array_equal(back.usable, raw.usable)
    mean = MeanObservables.from_oifits(read_oifits(tmp_path / "jw_sim_nis_oi.fits"))
    ref = mean_observables(raw.vis, raw.v2, raw.bispectrum, keep=raw.usable)
    assert np.allclose(mean.cp, ref.cp, atol=1e-6)
    assert np.allclose(mean.cp_cov, ref.cp_cov, rtol=1e-5, atol=1e-12)
    assert mean.n_frames == 12


@pytest.mark.slow
def test_step_with_crop_centres_and_mask_search(cut_exposure):
    exp, _ = cut_exposure
    from astropy.table import Table

    t = Table({"DX": np.zeros(exp.nints), "DY": np.zeros(exp.nints)})
    with_table = exp.replace(tables={**exp.tables, "CENTRES": t})
    a = ExtractStep.call(with_table, mask_search=True)
    b = ExtractStep.call(exp)
    assert abs(a.header["AMI3MROT"]) < 0.2 and abs(a.header["AMI3MSCL"] - 1) < 0.003
    assert np.abs(a.cp - b.cp).max() < 0.5


def test_cuda_request_without_gpu(cut_exposure):
    import torch

    if torch.cuda.is_available():
        exp, _ = cut_exposure
        a = ExtractStep.call(exp, device="cuda")
        b = ExtractStep.call(exp)
        assert np.allclose(a.cp, b.cp, atol=1e-3)
    else:
        with pytest.raises(ConfigError, match="cuda"):
            ExtractStep.call(cut_exposure[0], device="cuda")
