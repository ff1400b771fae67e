"""A file never calibrates itself; roles the user controls; honest calibration status.

Batch runs use the fake steps of tests/batch_fakes.py: an exposure's "closure phases" are
the block values written into its SCI cube, so a calibrated product must equal the
science values less the mean of its calibrators' and an uncalibrated one the science
values themselves (independent truth from the inputs alone).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path

import batch_fakes as bf
import numpy as np
import pytest
from astropy.io import fits

from ami3.cli import main
from ami3.errors import ConfigError

REFERENCE = Path(__file__).resolve().parent / "reference"
CALOI = REFERENCE / "jw09990001001_01101_00001_nis_caloi.fits"
OI = REFERENCE / "jw09990001001_01101_00001_nis_oi.fits"


@pytest.fixture
def fakes(monkeypatch):
    """Point ``ami3 run`` at the fake steps."""
    import ami3.batch.tasks as tasks

    monkeypatch.setattr(tasks, "DEFAULT_ADAPTER", "batch_fakes")
    return "batch_fakes"


def _config(path: Path, science: list[Path], calibrators: list[Path], extra: str = "",
            execution: str = "") -> Path:
    path.write_text(
        f"[inputs]\nscience = {json.dumps([str(p) for p in science])}\n"
        f"calibrators = {json.dumps([str(p) for p in calibrators])}\n{extra}\n"
        f"[pipeline]\noutput_dir = {json.dumps(str(path.parent / 'out'))}\n"
        f"[execution]\n{execution}\n")
    return path


def _cp(path: Path) -> np.ndarray:
    return bf.read_fake(path).cp


def _report(tmp_path: Path) -> dict:
    return json.loads((tmp_path / "out" / "run-report.json").read_text())


def _science_and_copy(folder: Path) -> tuple[Path, Path, np.ndarray]:
    """A science exposure and a copy of it renamed and flagged IS_PSF = T."""
    sci = folder / "jw01sci_calints.fits"
    vals = bf.write_calints(sci, seed=11, target="SCI", mjd=60000.0)
    copy = folder / "jw01copy_calints.fits"
    shutil.copyfile(sci, copy)
    fits.setval(copy, "IS_PSF", value=True)
    fits.setval(copy, "TARGPROP", value="CAL")
    return sci, copy, vals


# -- a file never calibrates itself -------------------------------------------------------
def test_a_copy_listed_as_calibrator_does_not_calibrate_its_original(tmp_path, fakes):
    """The copy (IS_PSF = T, other name) is nearer in time than the real calibrator, yet
    the science is calibrated by the real one only; the report says why."""
    sci, copy, vals = _science_and_copy(tmp_path / "in")
    cal = tmp_path / "in/jw02cal_calints.fits"
    cal_vals = bf.write_calints(cal, seed=22, target="CAL", is_psf=True, mjd=60000.5)
    cfg = _config(tmp_path / "run.toml", [sci], [copy, cal])
    assert main(["run", str(cfg)]) == 0
    np.testing.assert_allclose(_cp(tmp_path / "out/jw01sci_caloi.fits"), vals - cal_vals,
                               atol=1e-4)
    (group,) = [g for g in _report(tmp_path)["processed"] if g["kind"] == "group"]
    assert group["calibrators"] == ["jw02cal_calints.fits"]
    assert any("jw01copy_calints.fits not used" in n and "pixel data" in n
               for n in group["notes"]), group


def test_a_copy_as_the_only_calibrator_leaves_the_science_uncalibrated(tmp_path, fakes,
                                                                        capsys):
    sci, copy, vals = _science_and_copy(tmp_path / "in")
    cfg = _config(tmp_path / "run.toml", [sci], [copy])
    assert main(["run", str(cfg)]) == 4
    out = tmp_path / "out"
    assert not (out / "jw01sci_caloi.fits").exists()
    np.testing.assert_allclose(_cp(out / "jw01sci_uncaloi.fits"), vals, atol=1e-4)
    header = fits.getheader(out / "jw01sci_uncaloi.fits")
    assert header["CALSTAT"] == "UNCALIBRATED" and "jw01copy" in header["CALREASN"]
    assert "UNCALIBRATED jw01sci_calints.fits" in capsys.readouterr().err


def _with_cards(path: Path, **cards) -> None:
    with fits.open(path, mode="update") as hdul:
        for key, value in cards.items():
            hdul[0].header[key] = value


@pytest.mark.parametrize("how", ["symlink", "filename", "exposure"])
def test_copies_are_recognised_by_path_filename_and_exposure_identity(tmp_path, how):
    """Other pixel values (so no checksum can tell), but the same file, FILENAME card, or
    exposure identity and start time: never a calibrator of the science."""
    from ami3.batch.grouping import make_groups
    from ami3.batch.inventory import scan_inputs

    folder = tmp_path / "in"
    sci, other = folder / "a_calints.fits", folder / "b_calints.fits"
    bf.write_calints(sci, seed=1, target="SCI", mjd=60000.0)
    genuine = folder / "z_calints.fits"
    bf.write_calints(genuine, seed=3, target="CAL", is_psf=True, mjd=60003.0,
                     observation="009")
    identity = dict(EXPOSURE="00001", VISIT="001", ACT_ID="02", EXPSTART=60000.0)
    if how == "symlink":
        os.symlink(sci, other)
    else:
        bf.write_calints(other, seed=2, target="CAL", is_psf=True, mjd=60000.0)
        if how == "filename":
            _with_cards(sci, FILENAME="jw_orig_calints.fits")
            _with_cards(other, FILENAME="jw_orig_calints.fits")
        else:
            _with_cards(sci, **identity)
            _with_cards(other, **identity)
            _with_cards(genuine, **{**identity, "EXPSTART": 60003.0})
    if how == "symlink":  # the same file listed twice is one input: no copy to calibrate by
        records = scan_inputs([sci, other], [genuine])
        assert sorted(r.name for r in records) == ["a_calints.fits", "z_calints.fits"]
        _, (group,) = make_groups(records)
        assert [c.name for c in group.calibrators] == ["z_calints.fits"]
        return
    records = scan_inputs([sci], [other, genuine])
    _, (group,) = make_groups(records)
    assert [c.name for c in group.calibrators] == ["z_calints.fits"]
    assert [n for n, _ in group.excluded] == ["b_calints.fits"]


def test_override_naming_the_science_as_its_own_calibrator_is_refused(tmp_path, fakes,
                                                                     capsys):
    sci = tmp_path / "in/jw01sci_calints.fits"
    bf.write_calints(sci, seed=11, target="SCI")
    cal = tmp_path / "in/jw02cal_calints.fits"
    bf.write_calints(cal, seed=22, target="CAL", is_psf=True)
    extra = ('[[inputs.groups]]\nscience = "jw01sci_*"\n'
             'calibrators = ["jw01sci_*", "jw02cal_*"]\n')
    cfg = _config(tmp_path / "run.toml", [sci], [cal], extra)
    assert main(["run", str(cfg)]) == 2
    assert "would calibrate itself" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_override_with_a_copy_drops_the_copy(tmp_path, fakes):
    sci, copy, vals = _science_and_copy(tmp_path / "in")
    cal = tmp_path / "in/jw02cal_calints.fits"
    cal_vals = bf.write_calints(cal, seed=22, target="CAL", is_psf=True)
    extra = '[[inputs.groups]]\nscience = "jw01sci_*"\ncalibrators = ["jw01copy_*", "jw02*"]\n'
    cfg = _config(tmp_path / "run.toml", [sci], [copy, cal], extra)
    assert main(["run", str(cfg)]) == 0
    np.testing.assert_allclose(_cp(tmp_path / "out/jw01sci_caloi.fits"), vals - cal_vals,
                               atol=1e-4)


# -- roles the user controls ----------------------------------------------------------------
def _psf_science(folder: Path) -> tuple[list[Path], Path, dict]:
    """Two science files that say IS_PSF = T and a calibrator; their block values."""
    truth, science = {}, []
    for i in range(2):
        path = folder / f"jw0{i}sci_calints.fits"
        truth[path.name] = bf.write_calints(path, seed=40 + i, target="STAR", is_psf=True,
                                            mjd=60000.0 + i)
        science.append(path)
    cal = folder / "jw09cal_calints.fits"
    truth[cal.name] = bf.write_calints(cal, seed=49, target="REF", is_psf=True, mjd=60000.5,
                                       observation="002")
    return science, cal, truth


def test_header_roles_refuse_a_science_list_of_psf_stars_before_writing(tmp_path, fakes,
                                                                        capsys):
    science, cal, _ = _psf_science(tmp_path / "in")
    cfg = _config(tmp_path / "run.toml", science, [cal])
    assert main(["run", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert 'roles = "listed"' in err and "jw00sci_calints.fits" in err
    assert not (tmp_path / "out").exists()


def test_listed_roles_use_the_lists_and_report_every_decision(tmp_path, fakes, caplog):
    science, cal, truth = _psf_science(tmp_path / "in")
    cfg = _config(tmp_path / "run.toml", science, [cal], 'roles = "listed"')
    with caplog.at_level(logging.WARNING):
        assert main(["run", str(cfg)]) == 0
    assert "IS_PSF = T overruled" in caplog.text
    for path in science:
        np.testing.assert_allclose(
            _cp(tmp_path / "out" / path.name.replace("calints", "caloi")),
            truth[path.name] - truth[cal.name], atol=1e-4)
    roles = {r["file"]: r for r in _report(tmp_path)["roles"]}
    assert roles["jw00sci_calints.fits"]["listed"] == "science"
    assert roles["jw00sci_calints.fits"]["is_psf"] is True
    assert roles["jw00sci_calints.fits"]["role"] == "science"
    assert "roles" in roles["jw00sci_calints.fits"]["why"]
    assert roles["jw09cal_calints.fits"]["role"] == "calibrator"


def test_dry_run_plan_shows_the_roles(tmp_path, fakes, capsys):
    science, cal, _ = _psf_science(tmp_path / "in")
    cfg = _config(tmp_path / "run.toml", science, [cal], 'roles = "listed"')
    assert main(["run", str(cfg), "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "science    jw00sci_calints.fits  (listed as science; IS_PSF = T" in text
    assert not (tmp_path / "out").exists()


def test_roles_value_is_validated(tmp_path):
    from ami3.runconfig import load_run_config

    cfg = tmp_path / "run.toml"
    cfg.write_text('[inputs]\nroles = "lists"\n')
    with pytest.raises(ConfigError, match="inputs.roles: 'lists' is not one of"):
        load_run_config(cfg)
    assert main(["config", "validate", str(cfg)]) == 2


# -- honest status -----------------------------------------------------------------------
def test_science_whose_only_calibrator_is_of_another_program_is_uncalibrated(
        tmp_path, fakes, capsys):
    sci = tmp_path / "in/jw01sci_calints.fits"
    vals = bf.write_calints(sci, seed=11, target="SCI", program="1093")
    cal = tmp_path / "in/jw02cal_calints.fits"
    bf.write_calints(cal, seed=22, target="CAL", is_psf=True, program="4478")
    cfg = _config(tmp_path / "run.toml", [sci], [cal])
    assert main(["run", str(cfg)]) == 4
    captured = capsys.readouterr()
    out = tmp_path / "out"
    product = out / "jw01sci_uncaloi.fits"
    assert not (out / "jw01sci_caloi.fits").exists()
    np.testing.assert_allclose(_cp(product), vals, atol=1e-4)
    header = fits.getheader(product)
    assert header["CALSTAT"] == "UNCALIBRATED" and "program 1093" in header["CALREASN"]
    row = next(line for line in captured.out.splitlines() if line.startswith("jw01sci"))
    assert "UNCALIBRATED" in row and "jw01sci_uncaloi.fits" in row
    assert _report(tmp_path)["uncalibrated"][0]["name"] == "jw01sci_calints.fits"
    # the rerun finds it up to date, still uncalibrated; opting in exits 0
    assert main(["run", str(cfg)]) == 4
    assert main(["run", str(cfg), "--allow-uncalibrated"]) == 0
    opted = _config(tmp_path / "run.toml", [sci], [cal], execution="allow_uncalibrated = true")
    assert main(["run", str(opted)]) == 0


def _broken(path: Path, **kw) -> None:
    """A file whose header is fine but whose cube the fake extract cannot use."""
    bf.write_calints(path, **kw)
    with fits.open(path, mode="update") as hdul:
        hdul["SCI"].data = np.zeros((2, 69, 71), np.float32)
        hdul["ERR"].data = np.zeros((2, 69, 71), np.float32)
        hdul["DQ"].data = np.zeros((2, 69, 71), np.uint32)


def test_every_calibrator_failed_gives_an_uncalibrated_product_and_every_input_a_row(
        tmp_path, fakes, capsys):
    folder = tmp_path / "in"
    sci = folder / "jw01sci_calints.fits"
    vals = bf.write_calints(sci, seed=11, target="SCI")
    cal = folder / "jw02cal_calints.fits"
    _broken(cal, seed=22, target="CAL", is_psf=True)
    lost = folder / "jw03sci_calints.fits"
    _broken(lost, seed=33, target="SCI3")
    cfg = _config(tmp_path / "run.toml", [sci, lost], [cal])
    assert main(["run", str(cfg)]) == 1
    text = capsys.readouterr().out
    product = tmp_path / "out/jw01sci_uncaloi.fits"
    np.testing.assert_allclose(_cp(product), vals, atol=1e-4)
    assert "every calibrator failed (jw02cal_calints.fits)" in fits.getval(product, "CALREASN")
    rows = {line.split()[0]: line for line in text.splitlines()[1:] if line.startswith("jw0")}
    assert set(rows) == {sci.name, cal.name, lost.name}, text
    assert "FAILED" in rows[lost.name] and "FAILED" in rows[cal.name]
    assert "UNCALIBRATED" in rows[sci.name]


def test_calibrate_step_without_calibrator_writes_uncaloi_with_reason(tmp_path):
    from ami3.steps.calibrate import CalibrateStep

    product = CalibrateStep({"output_dir": str(tmp_path), "save_results": True}).run_with(
        str(OI), [])
    assert product.header["CALSTAT"] == "UNCALIBRATED"
    assert not list(tmp_path.glob("*_caloi.fits"))
    (path,) = tmp_path.glob("*_uncaloi.fits")
    assert fits.getval(path, "CALREASN") == "no calibrator given"


@pytest.mark.parametrize("calstat", ["UNCALIBRATED", None])
def test_fit_warns_on_input_that_is_not_calibrated(tmp_path, caplog, calstat):
    from ami3.modelling import load_fitdata

    path = tmp_path / "x_caloi.fits"
    shutil.copyfile(CALOI, path)
    with fits.open(path, mode="update") as hdul:
        if calstat is None:
            del hdul[0].header["CALSTAT"]
        else:
            hdul[0].header["CALSTAT"] = calstat
    with caplog.at_level(logging.WARNING):
        load_fitdata(path)
    assert "not calibrated" in caplog.text and "x_caloi.fits" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        load_fitdata(CALOI)
    assert "not calibrated" not in caplog.text


def test_info_shows_calibration_status_calibrators_steps_and_versions(capsys):
    from ami3 import __version__

    header = fits.getheader(CALOI)
    assert main(["info", str(CALOI)]) == 0
    text = capsys.readouterr().out
    assert "calibration   CALIBRATED" in text
    assert f"{header['NCALUSED']} of {header['NCALIB']} used" in text
    assert f"1: {header['CALFILE1']} ({header['CALNAME1']})" in text
    assert "calibrate COMPLETE" in text and "extract COMPLETE" in text
    assert f"ami3 {header['AMI3VER']}" in text and header["AMI3VER"] == __version__
