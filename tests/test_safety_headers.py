"""Header values that cannot be right (an invalid observation time) are one line naming
the file and the card, at the inventory, at the reader and through ``ami3 run``; never an
internal error from writing NaN into a product header."""

from __future__ import annotations

from pathlib import Path

import batch_fakes as bf
import pytest
from astropy.io import fits

from ami3.batch.inventory import read_record
from ami3.cli import main
from ami3.datamodels.calints import exposure_mjd, read_calints, time_problem
from ami3.errors import InputDataError


def _retime(path: Path, **cards) -> None:
    with fits.open(path, mode="update") as hdul:
        header = hdul[0].header
        for key in ("EXPMID", "EXPSTART"):
            header.remove(key, ignore_missing=True)
        for key, value in cards.items():
            header[key] = value


@pytest.mark.parametrize("cards, card", [
    ({"DATE-OBS": "2022-06-05", "TIME-OBS": "26:00:00"}, "TIME-OBS"),  # hour 26
    ({"DATE-OBS": "2022-13-05"}, "DATE-OBS"),                            # month 13
    ({"EXPSTART": "soon"}, "EXPSTART"),
    ({}, "no observation time"),
])
def test_an_invalid_observation_time_is_one_line_naming_the_card(tmp_path, cards, card):
    path = tmp_path / "bad_calints.fits"
    bf.write_calints(path, seed=1, target="SCI")
    _retime(path, **cards)
    with fits.open(path) as hdul:
        header = hdul[0].header
    assert card in time_problem(header)
    assert exposure_mjd(header) != exposure_mjd(header)  # NaN
    record = read_record(path, "science")
    assert record.error is not None and str(path) in record.error and card in record.error
    with pytest.raises(InputDataError, match=card) as info:
        read_calints(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_valid_times_are_read_as_utc_mjd(tmp_path):
    path = tmp_path / "ok_calints.fits"
    bf.write_calints(path, seed=1, target="SCI")
    _retime(path, **{"DATE-OBS": "2022-06-05", "TIME-OBS": "12:00:00"})
    with fits.open(path) as hdul:
        header = hdul[0].header
    assert time_problem(header) is None
    assert exposure_mjd(header) == pytest.approx(59735.5, abs=1e-9)  # 2022-06-05 = MJD 59735


def test_run_reports_the_card_not_an_internal_error(tmp_path, capsys):
    sci, cal = tmp_path / "sci_calints.fits", tmp_path / "cal_calints.fits"
    bf.write_calints(sci, seed=1, target="SCI")
    bf.write_calints(cal, seed=2, target="CAL", is_psf=True)
    _retime(sci, **{"DATE-OBS": "2022-06-05", "TIME-OBS": "26:00:00"})
    cfg = tmp_path / "run.toml"
    cfg.write_text('[inputs]\nscience = ["sci_calints.fits"]\ncalibrators = ["cal_calints.fits"]\n'
                   '[pipeline]\noutput_dir = "out"\n')
    code = main(["run", str(cfg), "--no-progress", "--allow-uncalibrated"])
    err = capsys.readouterr().err
    assert code == 1
    assert "TIME-OBS = '26:00:00' is not a valid UTC date and time" in err
    assert "internal error" not in err and "Traceback" not in err
