"""The ami3 command line: stable forms, exit codes and one-line errors."""

import subprocess
import sys

import pytest

from ami3 import __version__
from ami3._toml import tomllib
from ami3.cli import main
from ami3.pipeline import render_default_config


def test_version_and_help(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0 and __version__ in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    assert "--output-dir" in capsys.readouterr().out


def test_entry_point_exit_code_for_missing_config(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "ami3", "run", str(tmp_path / "no.toml")],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "no.toml" in lines[0] and "no such configuration" in lines[0]


def test_config_show_is_complete_toml_and_matches_shipped(capsys):
    assert main(["config", "show"]) == 0
    text = capsys.readouterr().out
    data = tomllib.loads(text)
    assert set(data["steps"]) == {"badpix", "crop", "extract", "clip", "kpextract", "calibrate",
                                  "kpcalibrate", "fit"}
    assert text == render_default_config(), "ami3/configs/ami3.toml is out of date"


def test_config_validate_lists_every_problem(tmp_path, capsys):
    good = tmp_path / "good.toml"
    assert main(["config", "show"]) == 0
    good.write_text(capsys.readouterr().out)
    assert main(["config", "validate", str(good)]) == 0
    bad = tmp_path / "bad.toml"
    bad.write_text(good.read_text().replace("[steps.crop]", "[steps.crop]\nsizee = 3", 1)
                   + "\n[stepz]\n")
    assert main(["config", "validate", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "sizee" in err and "stepz" in err and len(err.strip().splitlines()) == 1


def test_run_without_science_is_a_usage_error(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[inputs]\nscience = []\n")
    assert main(["run", str(cfg)]) == 2
    assert "no science exposures" in capsys.readouterr().err


def test_run_glob_matching_nothing_is_named(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[inputs]\nscience = ['nothing_*.fits']\n")
    assert main(["run", str(cfg)]) == 2
    assert "nothing_*.fits" in capsys.readouterr().err


def test_info_on_simulated_calints_shows_layout_and_truth(tmp_path, capsys):
    from ami3.simulate import SimParams, simulate_exposure

    path = tmp_path / "jw0_nis_calints.fits"
    simulate_exposure(SimParams(nints=2, photons=1e5, scene="binary", sep_mas=200.0,
                                pa_deg=30.0, dmag=2.0, roll_deg=45.0,
                                n_wavelengths=3)).write(path)
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "layout        extensions" in out and "F480M / NRM" in out
    assert "PA_APER 45.561" in out and "table TRUTH" in out


def test_info_on_third_party_oifits(shared_data, capsys):
    path = shared_data / "oifits" / "real" / "pionier_axcir.oifits"
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "OI_VIS2" in out and "OI_T3" in out


def test_info_refuses_bad_file_with_one_line(tmp_path, capsys):
    bad = tmp_path / "junk.fits"
    bad.write_text("junk")
    assert main(["info", str(bad)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "junk.fits" in err[0]


@pytest.mark.slow
def test_shown_config_runs_as_is_given_inputs(tmp_path, capsys):
    """`ami3 config show` output, unchanged, drives a real run once inputs are named."""
    from ami3.simulate import SimParams, simulate_exposure

    common = dict(nints=6, photons=1e6, n_wavelengths=5, visit_seed=3)
    sci, cal = tmp_path / "jw1_nis_calints.fits", tmp_path / "jw2_nis_calints.fits"
    simulate_exposure(SimParams(scene="binary", sep_mas=200.0, dmag=2.0, seed=1,
                                **common)).write(sci)
    simulate_exposure(SimParams(seed=2, is_psf=True, **common)).write(cal)
    assert main(["config", "show"]) == 0
    cfg = tmp_path / "shown.toml"
    cfg.write_text(capsys.readouterr().out)
    rc = main(["run", str(cfg), "--output-dir", str(tmp_path / "out"),
               "--set", f'inputs.science=["{sci}"]', "--set", f'inputs.calibrators=["{cal}"]'])
    assert rc == 0, capsys.readouterr().err
    assert (tmp_path / "out" / "jw1_nis_caloi.fits").is_file()
    assert (tmp_path / "out" / "jw1_nis_oi.fits").is_file()
    assert not (tmp_path / "out" / "jw1_nis_rawoi.fits").exists()  # intermediates off


def test_default_saves_final_products_only():
    """The shipped configuration saves _oi, _caloi, _kp, _calkp (and the fit when it runs); each
    intermediate is one ``save_results = true`` away."""
    from ami3.pipeline import build_pipeline

    pipe = build_pipeline({})
    saved = {alias for alias, step in pipe.steps.items() if step.params["save_results"]}
    assert saved == {"clip", "calibrate", "fit", "kpextract", "kpcalibrate"}
    on = build_pipeline({"steps": {"badpix": {"save_results": True}}})
    assert on.steps["badpix"].params["save_results"] is True
