"""The badpix step end to end: calints file in, *_badpix.fits out."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from astropy.io import fits

from ami3.datamodels.calints import read_calints
from ami3.errors import ConfigError
from ami3.instrument import DQ
from ami3.simulate import SimParams, simulate_exposure
from ami3.steps.badpix import BadPixStep


@pytest.fixture(scope="module")
def calints(tmp_path_factory):
    """A binary with flagged bad pixels, unflagged hits and one integration with a 14x14
    hole in the core (too few constraints: cannot be corrected)."""
    p = SimParams(scene="binary", nints=4, photons=1e7, seed=21, bad_pixels=10,
                  unflagged_cosmic_rays=6, cosmic_ray_e=20000.0, defect_radius_px=15.0)
    sim = simulate_exposure(p)
    sim.sci[3, 33:47, 33:47] = np.nan
    sim.dq[3, 33:47, 33:47] |= np.uint32(DQ.DO_NOT_USE)
    path = tmp_path_factory.mktemp("badpix") / "sim_nis_calints.fits"
    sim.write(path)
    return path, sim


def test_step_writes_corrected_product(calints, tmp_path, caplog):
    path, sim = calints
    with caplog.at_level(logging.WARNING):
        out = BadPixStep.call(path, save_results=True, output_dir=str(tmp_path),
                              save_plots=True)
    written = tmp_path / "sim_nis_badpix.fits"
    assert written.is_file() and list(tmp_path.glob("sim_nis_badpix_int*.png"))
    assert any("integration 3" in r.message for r in caplog.records)
    back = read_calints(written)
    table = fits.getdata(written, "BADPIX")
    assert table["USABLE"].tolist() == [True, True, True, False]
    assert table["N_FLAGGED"][:3].tolist() == [10] * 3
    win = (slice(6, 75), slice(6, 75))
    # flagged pixels corrected: finite, within a few sigma of the truth
    conv = sim.electrons_per_dn_s
    for x, y in sim.truth.defects.bad_pixels:
        for i in range(3):
            sig = np.sqrt(max(sim.noiseless[i, y, x], 0) * conv + 18.3 ** 2) / conv
            assert abs(back.sci[i, y, x] - sim.noiseless[i, y, x]) < 5 * sig
            assert back.err[i, y, x] > 0 and np.isfinite(back.err[i, y, x])
    # every strong unflagged hit in a usable integration is found and marked OUTLIER
    hits = [(i, y, x) for i, x, y in sim.truth.defects.unflagged_cosmic_rays if i < 3]
    assert all(back.dq[h] & DQ.OUTLIER for h in hits)
    assert int(table["N_NEW"][:3].sum()) >= len(hits)
    assert (back.dq[3] & DQ.DO_NOT_USE).all() and np.isnan(back.sci[3]).all()
    assert "ill-posed" in " ".join(r.message for r in caplog.records)
    assert np.isfinite(back.sci[:3][(slice(None),) + win]).all()
    assert out.tables["BADPIX"].meta["WINSIZE"] == 69


def test_step_rejects_unknown_dq_flag(calints):
    with pytest.raises(ConfigError, match="unknown DQ flag"):
        BadPixStep.call(calints[0], dq_bits=["DO_NOT_USE", "NOPE"])


def test_step_rejects_unavailable_device(calints):
    bad = "cuda" if not __import__("torch").cuda.is_available() else "nonsense"
    with pytest.raises(ConfigError, match="device"):
        BadPixStep.call(calints[0], device=bad)


def test_noise_model_without_err_matches_the_simulator(tmp_path):
    from ami3.steps.badpix import expected_noise

    sim = simulate_exposure(SimParams(nints=2, photons=1e6, seed=4, noiseless=True,
                                      n_wavelengths=3, oversample=2))
    sim.write(tmp_path / "quiet_calints.fits")
    exposure = read_calints(tmp_path / "quiet_calints.fits").replace(err=None)
    win = (slice(6, 75), slice(6, 75))
    model = expected_noise(exposure, win)
    assert np.allclose(model, sim.err[0][win], rtol=1e-4)
