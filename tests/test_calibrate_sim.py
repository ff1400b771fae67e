"""A simulated point source calibrated by another point source of the
same visit (same static wavefront, a different piston drift) is a point source within
the reported errors and closure-phase covariance."""

from __future__ import annotations

import numpy as np
import pytest

simulate = pytest.importorskip("ami3.simulate")
extract = pytest.importorskip("ami3.steps.extract")

from ami3.instrument.mask import independent_triangles  # noqa: E402
from ami3.steps.calibrate import CalibrateStep  # noqa: E402
from ami3.steps.crop import CropStep  # noqa: E402

NINTS, PHOTONS = 100, 1e6
VISITS = (0, 1, 2)


def observables(tmp_path, *, seed: int, visit: int, is_psf: bool):
    """Simulate one exposure, write it as calints, crop and extract it (RawObservables)."""
    params = simulate.SimParams(
        nints=NINTS, photons=PHOTONS, piston_rms_nm=30.0, tilt_rms_nm=5.0, seed=seed,
        visit_seed=visit, is_psf=is_psf, offset_px=(0.2, -0.1),
        target_name="SIM-CAL" if is_psf else "SIM-PT")
    path = tmp_path / f"sim_{seed}_calints.fits"
    simulate.simulate_exposure(params).write(path)
    return extract.ExtractStep.call(CropStep.call(path))


@pytest.mark.slow
def test_point_source_calibrated_by_point_source(tmp_path):
    idx = list(independent_triangles())
    cp_chi2 = v2_chi2 = 0.0
    n_cp = n_v2 = 0
    for visit in VISITS:
        sci = observables(tmp_path, seed=100 + 2 * visit, visit=visit, is_psf=False)
        cal = observables(tmp_path, seed=101 + 2 * visit, visit=visit, is_psf=True)
        out = CalibrateStep().run_with(sci, [cal])  # raw inputs: averaged by the step
        assert out.header["AMI3CAL"] is True and out.n_frames == NINTS
        d = out.cp[idx]
        cp_chi2 += float(d @ np.linalg.solve(out.cp_cov[np.ix_(idx, idx)], d))
        n_cp += len(idx)
        v2_chi2 += float(np.sum(((out.v2 - 1.0) / out.v2_err) ** 2))
        n_v2 += out.v2.size
        assert abs(np.mean(out.v2) - 1.0) < 0.005
        assert np.sqrt(np.mean(out.cp**2)) < 3 * np.median(out.cp_err)
    # pooled over the visits: 45 CP dof (sd of chi2/dof 0.21), 63 V2 dof
    assert 0.6 < cp_chi2 / n_cp < 1.6
    assert 0.5 < v2_chi2 / n_v2 < 1.8


@pytest.mark.slow
def test_ab_dor_calibrated_by_hd37093_shows_a_closure_phase_signal(shared_data, tmp_path):
    """Real F480M data: AB Dor (obs 012) by HD 37093 (obs 015); AB Dor C gives CP >> errors."""
    root = shared_data / "jwst-1093"
    sci, cal = (root / f"corr_jw01093{obs}001_03102_00001_nis_calints.fits"
                for obs in ("012", "015"))
    if not (sci.is_file() and cal.is_file()):
        pytest.skip("AB Dor / HD 37093 F480M files absent")
    raw = [extract.ExtractStep.call(CropStep.call(p)) for p in (sci, cal)]
    out = CalibrateStep(save_results=True, output_dir=str(tmp_path)).run_with(raw[0], [raw[1]])
    assert np.max(np.abs(out.cp)) > 5 * np.median(out.cp_err)
    from ami3.datamodels.oifits import read_oifits

    oi = read_oifits(tmp_path / "corr_jw01093012001_03102_00001_nis_caloi.fits")
    assert oi.primary["CALFILE1"] == cal.name and oi.primary["OBJECT"] == "AB DOR"
    assert list(oi.target["CATEGORY"]) == ["SCI"] and len(oi.corr) == 1
