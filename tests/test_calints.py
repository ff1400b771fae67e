"""calints reader: both layouts, metadata and the refusals."""

import logging

import numpy as np
import pytest
from astropy.io import fits

from ami3.datamodels.calints import read_calints
from ami3.errors import InputDataError
from ami3.instrument import DQ


def _write(path, *, single=False, sci=None, **cards):
    sci = np.ones((3, 80, 80), np.float32) if sci is None else sci
    h = fits.Header({"INSTRUME": "NIRISS", "EXP_TYPE": "NIS_AMI", "PUPIL": "NRM",
                     "FILTER": "F430M", "NINTS": sci.shape[0], "ROLL_REF": 10.0,
                     "TARGPROP": "STAR", "DATE-OBS": "2022-06-05", "TIME-OBS": "12:00:00"})
    for k, v in cards.items():
        h[k] = v
    if single:
        fits.PrimaryHDU(sci, header=h).writeto(path)
    else:
        dq = np.zeros(sci.shape, np.uint32)
        dq[0, 5, 5] = DQ.JUMP_DET
        fits.HDUList([fits.PrimaryHDU(header=h), fits.ImageHDU(sci, name="SCI"),
                      fits.ImageHDU(sci * 0.1, name="ERR"), fits.ImageHDU(dq, name="DQ")]
                     ).writeto(path)
    return path


def test_extension_layout(tmp_path):
    e = read_calints(_write(tmp_path / "a_calints.fits", V3I_YANG=0.5, VPARITY=-1))
    assert e.meta.layout == "extensions" and e.err is not None
    assert e.dq[0, 5, 5] == DQ.JUMP_DET and e.meta.pa_aper == pytest.approx(10.5)
    assert e.meta.filter == "F430M" and e.meta.nints == 3
    assert e.meta.mjd == pytest.approx(59735.5)


def test_single_hdu_layout_defaults_and_warns(tmp_path, caplog):
    sci = np.ones((2, 80, 80), np.float32)
    sci[1, 3, 4] = np.nan
    with caplog.at_level(logging.WARNING):
        e = read_calints(_write(tmp_path / "b.fits", single=True, sci=sci))
    assert e.meta.layout == "single-hdu" and e.err is None
    assert e.dq[1, 3, 4] & DQ.DO_NOT_USE and e.dq.sum() == DQ.DO_NOT_USE
    assert e.meta.v3i_yang == pytest.approx(0.5613) and e.meta.vparity == -1
    assert "V3I_YANG" in caplog.text
    assert e.meta.pixel_scale == (65.3249, 65.7226)


def test_cd_matrix_gives_pixel_scale(tmp_path):
    from ami3.instrument import cd_matrix

    cd = cd_matrix(30.0, (65.0, 66.0))
    cards = {f"CD{i + 1}_{j + 1}": cd[i, j] for i in range(2) for j in range(2)}
    e = read_calints(_write(tmp_path / "c.fits", **cards))
    assert e.meta.pixel_scale == pytest.approx((65.0, 66.0))


@pytest.mark.parametrize("cards,msg", [({"INSTRUME": "NIRCAM"}, "not NIRISS"),
                                       ({"EXP_TYPE": "NIS_IMAGE"}, "not an AMI exposure"),
                                       ({"PUPIL": "GR700XD"}, "needs NRM .* or CLEARP")])
def test_wrong_mode_refused(tmp_path, cards, msg):
    path = _write(tmp_path / "d.fits", **cards)
    with pytest.raises(InputDataError, match=f"d.fits.*{msg}"):
        read_calints(path)


def test_bad_files_refused(tmp_path):
    with pytest.raises(InputDataError, match="3 dimensions|2 dimensions"):
        read_calints(_write(tmp_path / "e.fits", single=True, sci=np.ones((80, 80), np.float32)))
    with pytest.raises(InputDataError, match="entirely NaN"):
        read_calints(_write(tmp_path / "f.fits", single=True,
                            sci=np.full((2, 8, 8), np.nan, np.float32)))
    junk = tmp_path / "g.fits"
    junk.write_text("not a fits file at all")
    with pytest.raises(InputDataError, match="g.fits"):
        read_calints(junk)
    good = _write(tmp_path / "h.fits")
    trunc = tmp_path / "trunc.fits"
    trunc.write_bytes(good.read_bytes()[:20000])
    with pytest.raises(InputDataError, match="trunc.fits: truncated"):
        read_calints(trunc)
    with pytest.raises(InputDataError, match="no such file"):
        read_calints(tmp_path / "missing.fits")


def test_real_commissioning_and_mirage_files(shared_data):
    d = shared_data / "jwst-1093"
    e = read_calints(d / "corr_jw01093015001_03102_00001_nis_calints.fits")
    assert e.meta.layout == "single-hdu" and e.sci.shape == (61, 80, 80)
    assert e.meta.is_psf and e.meta.filter == "F480M" and e.meta.target == "HD 37093"
    m = read_calints(d / "mirage_sim_ab_dor_f480m_calints.fits")
    assert m.meta.layout == "extensions" and m.meta.cd is not None
    # facts page: ROLL_REF 158.478 + V3I_YANG 0.570 = 159.05 deg
    assert m.meta.pa_aper == pytest.approx(159.05, abs=0.01)


def test_write_read_round_trip(tmp_path):
    e = read_calints(_write(tmp_path / "r_calints.fits"))
    e2 = e.replace(origin=(5, 6))
    e2.write(tmp_path / "r_crop.fits")
    back = read_calints(tmp_path / "r_crop.fits")
    assert back.origin == (5, 6) and np.array_equal(back.sci, e.sci)
    assert np.array_equal(back.dq, e.dq) and np.array_equal(back.err, e.err)
