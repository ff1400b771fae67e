"""Extraction on the real commissioning data of program 1093 (F480M)."""

from __future__ import annotations

import numpy as np
import pytest

from ami3.datamodels.calints import read_calints
from ami3.steps.extract import ExtractStep

CAL = "jwst-1093/corr_jw01093015001_03102_00001_nis_calints.fits"  # HD 37093
SCI = "jwst-1093/corr_jw01093012001_03102_00001_nis_calints.fits"  # AB Dor


def _mean(path, **kw):
    exp = read_calints(path)
    cut = (slice(None), slice(6, 75), slice(6, 75))  # 69 x 69 around the star at (40, 40)
    step = ExtractStep(**kw)
    step.run(exp.replace(sci=exp.sci[cut], dq=exp.dq[cut]))
    return step.mean


@pytest.fixture(scope="module")
def means(shared_data):
    return _mean(shared_data / CAL, mask_search=True), _mean(shared_data / SCI)


def test_calibrator_closure_phases_are_small(means):
    cal, _ = means
    assert cal.n_frames == 61
    assert np.sqrt(np.mean(cal.cp**2)) < 1.0
    assert np.all(np.isfinite(cal.cp_err)) and np.median(cal.cp_err) < 0.3


def test_mask_orientation_is_measured_and_small(means):
    cal, _ = means
    # the data decide (ami-facts); the commissioning mask sits within a degree of nominal
    assert abs(cal.header["AMI3MROT"]) < 1.0
    assert abs(cal.header["AMI3MSCL"] - 1.0) < 0.01


def test_ab_dor_shows_a_companion_signal(means):
    cal, sci = means
    diff = sci.cp - cal.cp
    err = np.hypot(sci.cp_err, cal.cp_err)
    chi2 = np.sum((diff / err) ** 2)
    assert chi2 / len(diff) > 10.0  # far from the 1 of a point source
    assert np.sqrt(np.mean(diff**2)) > 0.5
