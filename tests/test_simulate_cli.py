"""The ``ami3 simulate`` and ``ami3 plan`` commands and the TOML configuration format."""

from __future__ import annotations

import numpy as np
import pytest
from astropy.io import fits

from ami3.cli import main
from ami3.errors import ConfigError
from ami3.simulate import load_config, read_truth

FAST = "n_wavelengths = 3\npupil_samples = 32\n"


def test_simulate_flags_write_a_calints_with_the_requested_scene(tmp_path, capsys):
    out = tmp_path / "bin_calints.fits"
    rc = main(["simulate", "--out", str(out), "--filter", "F430M", "--nints", "3",
               "--photons", "1e6", "--scene", "binary", "--sep", "180", "--pa", "75",
               "--dmag", "2", "--roll", "33", "--offset", "0.5", "-0.25", "--jitter", "0.02",
               "--piston-rms", "10", "--visit-seed", "9", "--bad-pixels", "3",
               "--hot-pixels", "2", "--cosmic-rays", "1", "--seed", "4"])
    assert rc == 0 and "wrote" in capsys.readouterr().out
    truth = read_truth(out)
    p = truth.params
    assert (p.filter, p.nints, p.scene, p.sep_mas, p.pa_deg, p.dmag, p.roll_deg) == (
        "F430M", 3, "binary", 180.0, 75.0, 2.0, 33.0)
    assert (p.offset_px, p.jitter_px, p.piston_rms_nm, p.visit_seed, p.seed) == (
        (0.5, -0.25), 0.02, 10.0, 9, 4)
    assert len(truth.defects.bad_pixels) == 3 and len(truth.defects.hot_pixels) == 2
    with fits.open(out) as hdul:
        assert hdul[0].header["FILTER"] == "F430M" and hdul["SCI"].data.shape == (3, 80, 80)
        assert np.count_nonzero(hdul["DQ"].data & 4) == 1


@pytest.mark.parametrize("scene", ["disk", "gaussian", "ring"])
def test_simulate_extended_scenes(tmp_path, scene):
    out = tmp_path / f"{scene}.fits"
    assert main(["simulate", "--out", str(out), "--nints", "1", "--scene", scene,
                 "--size", "80"]) == 0
    assert read_truth(out).params.size_mas == 80.0


def test_config_file_with_several_exposures_of_one_visit(tmp_path, capsys):
    cfg = tmp_path / "visit.toml"
    cfg.write_text(
        "[defaults]\nnints = 2\nphotons = 1e5\nvisit_seed = 21\npiston_rms_nm = 25.0\n" + FAST
        + '[[exposure]]\nout = "sci_calints.fits"\nscene = "binary"\nsep_mas = 150.0\n'
        + 'companions = [[600.0, 200.0, 4.0]]\noffset_px = [0.1, 0.2]\n'
        + '[[exposure]]\nout = "cal_calints.fits"\nis_psf = true\ntarget_name = "CAL"\n')
    specs = load_config(cfg)
    assert [s.out.name for s in specs] == ["sci_calints.fits", "cal_calints.fits"]
    assert [s.params.seed for s in specs] == [0, 1]
    assert {s.params.visit_seed for s in specs} == {21}
    assert main(["simulate", str(cfg)]) == 0
    assert capsys.readouterr().out.count("wrote") == 2
    sci, cal = read_truth(tmp_path / "sci_calints.fits"), read_truth(tmp_path / "cal_calints.fits")
    assert len(sci.sources) == 3 and cal.params.is_psf
    spread = np.std(sci.pistons_nm - cal.pistons_nm)
    assert spread < 0.5 * np.std(cal.pistons_nm)  # shared static wavefront


def test_config_errors_are_collected(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[defaults]\nnintz = 2\n[[exposure]]\nscene = "point"\n'
                   '[[exposure]]\nout = "a.fits"\nphotons = -1\n')
    with pytest.raises(ConfigError) as err:
        load_config(cfg)
    msg = str(err.value)
    assert "bad.toml" in msg and "missing 'out'" in msg and "nintz" in msg
    assert main(["simulate", str(cfg)]) == 2
    assert main(["simulate"]) == 2
    assert main(["simulate", str(cfg), "--nints", "3"]) == 2


def test_plan_prints_photons_and_integrations(capsys):
    assert main(["plan", "--contrast", "1e-4", "--rate", "1e7"]) == 0
    out = capsys.readouterr().out
    photons = 1.5 * 49 / 1e-8  # ami-facts: N_p = 1.5 N_h^2 / sigma_CP^2
    assert f"{photons:.4g}" in out
    nints = int(np.ceil(photons / (1e7 * 5 * 0.07544)))
    assert f"integrations    {nints} " in out
    assert main(["plan", "--dmag", "10", "--sigma", "3"]) == 0
    out = capsys.readouterr().out
    assert f"{1.5 * 49 * 9 / 10 ** (-8.0):.4g}" in out
