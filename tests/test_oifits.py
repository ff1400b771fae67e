"""OIFITS v2 reader/writer: round trips, real and conformance files, errors, validation."""

from __future__ import annotations

import logging
import shutil
import time
import warnings
from pathlib import Path

import astropy.units as u
import numpy as np
import pytest
from astropy.io import fits

from ami3.datamodels.oifits import (
    DEFAULT_ARRNAME,
    ObsContext,
    OIFits,
    covariance_from_corr,
    make_array_table,
    make_corr_table,
    make_extra_table,
    make_q4_table,
    make_t3_table,
    make_target_table,
    make_vis2_table,
    make_vis_table,
    make_wavelength_table,
    primary_header,
    read_oifits,
    summary_lines,
    write_oifits,
)
from ami3.datamodels.oifits_validate import validate_oifits
from ami3.errors import InputDataError, ProcessingError
from ami3.instrument import Mask, baseline_pairs, closure_quads, closure_triangles

REAL = ["gravity_2016-06-23_calibrated.fits", "niriss_ami_wr137_f380m_sampip.oifits",
        "niriss_ami_wr137_f480m_sampip.oifits", "pionier_axcir.oifits"]
CONFORMANCE = ["2008-Contest_Binary.oifits", "TEST_CreateOIFileV2.fits", "bigtest2.fits",
               "testdata_opt.fits"]
DATA_EXT = ("OI_VIS", "OI_VIS2", "OI_T3", "OI_FLUX")
ATTR = {"OI_VIS": "vis", "OI_VIS2": "vis2", "OI_T3": "t3", "OI_FLUX": "flux"}
FIRST_DATA_COLUMN = {"OI_VIS": "VISAMP", "OI_VIS2": "VIS2DATA", "OI_T3": "T3PHI"}


# --------------------------------------------------------------------------- a product

def _product(nints: int = 3, seed: int = 1) -> tuple[OIFits, dict]:
    """A NIRISS multi-integration product built from random observables (the truth)."""
    rng = np.random.default_rng(seed)
    mask = Mask()
    xy = mask.hole_centres
    pairs = np.array(baseline_pairs(7))
    tris = np.array(closure_triangles(7))
    quads = np.array(closure_quads(7))
    uv = xy[pairs[:, 1]] - xy[pairs[:, 0]]
    uv_t3 = np.stack([xy[tris[:, 1]] - xy[tris[:, 0]], xy[tris[:, 2]] - xy[tris[:, 1]]], axis=1)
    uv_q4 = np.stack([xy[quads[:, k + 1]] - xy[quads[:, k]] for k in range(3)], axis=1)
    mjd = 59805.25 + np.arange(nints) * 1e-3
    ctx = ObsContext(date_obs="2022-08-14T06:00:00", insname="NIRISS_F480M", mjd=mjd,
                     int_time_s=2.5)
    truth = {
        "visamp": rng.uniform(0.3, 1, (nints, 21)), "visphi": rng.normal(0, 5, (nints, 21)),
        "vis2": rng.uniform(0.1, 1, (nints, 21)), "cp": rng.normal(0, 2, (nints, 35)),
        "q4": rng.uniform(0.8, 1.2, (nints, 35)), "mjd": mjd,
    }
    ndata = nints * 35
    a = rng.normal(size=(ndata, ndata)) * (rng.uniform(size=(ndata, ndata)) < 0.05)
    truth["cov"] = a @ a.T + np.diag(rng.uniform(0.5, 1.0, ndata))
    truth["cperr"] = np.sqrt(np.diag(truth["cov"])).reshape(nints, 35)
    flag = np.zeros((nints, 35), dtype=bool)
    flag[0, 3] = True
    oi = OIFits(
        primary=primary_header(object="HD 37093", date_obs="2022-08-14T06:00:00",
                               mjd_obs=mjd[0], mjd_end=mjd[-1] + 3e-5, insmode="NRM_F480M",
                               ra_deg=82.3, dec_deg=-5.4, prog_id="1093"),
        target=make_target_table("HD 37093", 82.3, -5.4, category="CAL"),
        array=make_array_table(xy, diameter_m=0.82, fov_arcsec=1.4),
        wavelength={"NIRISS_F480M": make_wavelength_table("NIRISS_F480M", [4.817e-6],
                                                          [0.298e-6])},
        vis=[make_vis_table(truth["visamp"], 0.01 * truth["visamp"], truth["visphi"],
                            np.full((nints, 21), 0.5), uv_m=uv, sta_index=pairs + 1, ctx=ctx)],
        vis2=[make_vis2_table(truth["vis2"], np.full((nints, 21), 0.02), uv_m=uv,
                              sta_index=pairs + 1, ctx=ctx)],
        t3=[make_t3_table(None, None, truth["cp"], truth["cperr"], uv_m=uv_t3,
                          sta_index=tris + 1, ctx=ctx, flag=flag, corrname="CP_COV",
                          corrindx={"T3PHI": np.arange(ndata) + 1})],
        corr=[make_corr_table("CP_COV", truth["cov"])],
        q4=[make_q4_table(truth["q4"], np.full((nints, 35), 0.01), uv_m=uv_q4,
                          sta_index=quads + 1, ctx=ctx, q4phi_deg=np.zeros((nints, 35)))],
        extra={"AMI3_FRAMES": make_extra_table(
            "AMI3_FRAMES", {"INTEGRATION": np.arange(1, nints + 1, dtype=np.int32),
                            "MJD": mjd, "PEAK": rng.uniform(1e4, 2e4, nints)},
            units={"MJD": "d", "PEAK": "electron"}, comment="per-integration metrics")},
    )
    return oi, truth


def _assert_tables_equal(a, b):
    assert a.colnames == b.colnames
    for name in a.colnames:
        x, y = np.asarray(a[name]), np.asarray(b[name])
        assert x.dtype == y.dtype, name
        assert x.shape == y.shape, name
        assert np.array_equal(x, y, equal_nan=x.dtype.kind in "fc"), name
        assert a[name].unit == b[name].unit, name
    assert dict(a.meta) == dict(b.meta)


@pytest.fixture
def product():
    return _product()


@pytest.fixture
def written(tmp_path, product, monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    oi, truth = product
    return write_oifits(oi, tmp_path / "prod_oi.fits"), oi, truth


# --------------------------------------------------------------------------- round trip

def test_round_trip_is_exact(written):
    path, oi, _ = written
    back = read_oifits(path)
    assert back.version == 2 and back.filename == str(path)
    _assert_tables_equal(oi.target, back.target)
    _assert_tables_equal(oi.array, back.array)
    assert back.wavelength.keys() == oi.wavelength.keys()
    _assert_tables_equal(oi.wavelength["NIRISS_F480M"], back.wavelength["NIRISS_F480M"])
    for attr in ("vis", "vis2", "t3", "corr", "q4"):
        assert len(getattr(back, attr)) == 1
        _assert_tables_equal(getattr(oi, attr)[0], getattr(back, attr)[0])
    assert back.flux == []
    _assert_tables_equal(oi.extra["AMI3_FRAMES"], back.extra["AMI3_FRAMES"])
    for key in oi.primary:
        if key != "DATE":
            assert back.primary[key] == oi.primary[key], key


def test_multi_integration_rows_checked_with_astropy(written):
    """Rows are integration-major with per-row MJD; checked on the raw FITS file."""
    path, _, truth = written
    nints = len(truth["mjd"])
    with fits.open(path) as hdul:
        vis2 = hdul["OI_VIS2"].data
        assert len(vis2) == nints * 21
        np.testing.assert_array_equal(vis2["VIS2DATA"].ravel(), truth["vis2"].ravel())
        np.testing.assert_array_equal(vis2["MJD"], np.repeat(truth["mjd"], 21))
        expected_time = (truth["mjd"] - 59805.0) * 86400.0  # 2022-08-14 is MJD 59805
        np.testing.assert_allclose(hdul["OI_T3"].data["TIME"], np.repeat(expected_time, 35))
        np.testing.assert_array_equal(vis2["STA_INDEX"][21], [1, 2])
        assert hdul["OI_T3"].data["FLAG"].sum() == 1 and hdul["OI_T3"].data["FLAG"][3]
        assert np.all(np.isnan(hdul["OI_T3"].data["T3AMP"]))
        assert len(hdul["AMI3_FRAMES"].data) == nints


def test_written_file_keywords_and_units(written):
    path, _, _ = written
    with fits.open(path) as hdul:
        p = hdul[0].header
        for key in ("ORIGIN", "DATE", "DATE-OBS", "TELESCOP", "INSTRUME", "OBSERVER", "OBJECT",
                    "INSMODE", "REFERENC", "PROG_ID", "PROCSOFT", "OBSTECH", "RA", "DEC",
                    "EQUINOX", "MJD-OBS", "MJD-END", "WAVELMIN", "WAVELMAX", "NUM_CHAN"):
            assert key in p, key
        assert p["CONTENT"] == "OIFITS2" and p["TELESCOP"] == "JWST"
        assert p["PROCSOFT"].startswith("ami3 ") and p["NUM_CHAN"] == 1
        assert p["DATE"] == "2023-11-14T22:13:20"  # SOURCE_DATE_EPOCH 1700000000
        assert [h.name for h in hdul[1:]] == ["OI_TARGET", "OI_ARRAY", "OI_WAVELENGTH",
                                              "OI_CORR", "OI_VIS", "OI_VIS2", "OI_T3",
                                              "OI_Q4", "AMI3_FRAMES"]
        revn = {h.name: h.header.get("OI_REVN") for h in hdul[1:]}
        assert revn == {"OI_TARGET": 2, "OI_ARRAY": 2, "OI_WAVELENGTH": 2, "OI_CORR": 1,
                        "OI_VIS": 2, "OI_VIS2": 2, "OI_T3": 2, "OI_Q4": 2, "AMI3_FRAMES": None}
        for h in hdul["OI_VIS"], hdul["OI_VIS2"], hdul["OI_T3"], hdul["OI_Q4"]:
            assert h.header["DATE-OBS"] == "2022-08-14"
            assert h.header["ARRNAME"] == DEFAULT_ARRNAME
            assert h.header["INSNAME"] == "NIRISS_F480M"
            units = {c.name: c.unit for c in h.columns}
            assert units["TIME"] == "s" and units["MJD"] == "d" and units["INT_TIME"] == "s"
        q4 = hdul["OI_Q4"]
        assert "NON-STANDARD" in str(q4.header["COMMENT"])
        q4_units = {c.name: c.unit for c in q4.columns}
        assert all(q4_units[f"{c}{k}COORD"] == "m" for c in "UV" for k in (1, 2, 3))
        assert q4_units["Q4PHI"] == "deg" and q4.data["STA_INDEX"].shape == (105, 4)
        arr = hdul["OI_ARRAY"]
        assert list(arr.data["STA_NAME"]) == ["B4", "C2", "B5", "B2", "C1", "B6", "C6"]
        assert arr.data["STAXYZ"].shape == (7, 3) and arr.header["FRAME"] == "SKY"
        assert {c.name: c.unit for c in arr.columns}["FOV"] == "arcsec"
        tgt = {c.name: c.unit for c in hdul["OI_TARGET"].columns}
        assert tgt["PMRA"] == "deg/yr" and tgt["SYSVEL"] == "m/s"
        assert hdul["OI_TARGET"].data["CATEGORY"][0] == "CAL"
        assert hdul["OI_T3"].header["CORRNAME"] == "CP_COV"


@pytest.mark.slow
def test_byte_identical_with_source_date_epoch(tmp_path, product, monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    oi, _ = product
    a = write_oifits(oi, tmp_path / "a.fits")
    time.sleep(1.1)  # astropy's own checksum comments would carry the wall-clock second
    b = write_oifits(oi, tmp_path / "b.fits")
    assert a.read_bytes() == b.read_bytes()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a checksum mismatch would warn
        with fits.open(a, checksum=True) as hdul:
            assert all("CHECKSUM" in h.header and "DATASUM" in h.header for h in hdul)
            for h in hdul:
                _ = h.data


def test_never_overwrites_unless_asked(written):
    path, oi, _ = written
    before = path.read_bytes()
    with pytest.raises(ProcessingError, match="exists"):
        write_oifits(oi, path)
    assert path.read_bytes() == before
    write_oifits(oi, path, overwrite=True)
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary left


def test_corr_rebuilds_the_covariance(written):
    path, _, truth = written
    back = read_oifits(path)
    corr, t3 = back.corr[0], back.t3[0]
    assert corr.meta["NDATA"] == truth["cov"].shape[0]
    start = int(t3["CORRINDX_T3PHI"][35])  # first triangle of integration 2
    cov = covariance_from_corr(corr, t3["T3PHIERR"][35:70, 0], start)
    np.testing.assert_allclose(cov, truth["cov"][35:70, 35:70], rtol=1e-12, atol=1e-12)
    full = covariance_from_corr(corr, truth["cperr"].ravel(), 1)
    np.testing.assert_allclose(full, truth["cov"], rtol=1e-12, atol=1e-12)


def test_oifits_package_reads_our_file(written):
    oifits = pytest.importorskip("oifits")
    path, _, truth = written
    data = oifits.open(str(path), quiet=True)
    assert len(data.vis2) == truth["vis2"].size and len(data.t3) == truth["cp"].size
    np.testing.assert_array_equal([v.vis2data[0] for v in data.vis2], truth["vis2"].ravel())
    np.testing.assert_array_equal([np.ma.getdata(t.t3phi)[0] for t in data.t3],
                                  truth["cp"].ravel())
    assert [bool(np.ma.getmaskarray(t.t3phi)[0]) for t in data.t3].count(True) == 1  # FLAG
    assert data.vis2[0].station[1].sta_name == "C2"
    assert data.target[0].target == "HD 37093"
    assert "CP_COV" in data.corr and data.getoifitsver() == 2
    assert data.isvalid()


# --------------------------------------------------------------------------- third-party files

def _files(shared_data, names, folder):
    root = shared_data / "oifits" / folder
    assert sorted(p.name for p in root.iterdir()) == sorted(names), "new files: list them here"
    return [root / n for n in names]


@pytest.mark.parametrize("folder,names", [("real", REAL), ("conformance", CONFORMANCE)])
def test_third_party_files_load_and_match_astropy(shared_data, folder, names):
    for path in _files(shared_data, names, folder):
        oi = read_oifits(path)
        with fits.open(path) as hdul:
            content = hdul[0].header.get("CONTENT", "")
            assert oi.version == (2 if content == "OIFITS2" else 1), path.name
            nwave = {h.header["INSNAME"]: h.header["NAXIS2"] for h in hdul
                     if h.name == "OI_WAVELENGTH"}
            assert {k: len(t) for k, t in oi.wavelength.items()} == nwave
            assert len(oi.target) == hdul["OI_TARGET"].header["NAXIS2"]
            for ext in DATA_EXT:
                raw = [h for h in hdul if h.name == ext]
                ours = getattr(oi, ATTR[ext])
                assert [len(t) for t in ours] == [h.header["NAXIS2"] for h in raw], path.name
                for h, tab in zip(raw, ours, strict=True):
                    _spot_check(ext, h, tab, nwave[h.header["INSNAME"]])


def _spot_check(ext, hdu, tab, nwave):
    assert tab.meta["INSNAME"] == hdu.header["INSNAME"]
    assert tab["FLAG"].dtype == bool and tab["FLAG"].shape == (len(tab), nwave)
    np.testing.assert_array_equal(np.asarray(tab["FLAG"]).ravel(),
                                  np.asarray(hdu.data["FLAG"]).ravel().astype(bool))
    if ext in FIRST_DATA_COLUMN:
        col = FIRST_DATA_COLUMN[ext]
        assert tab[col].shape == (len(tab), nwave)
        np.testing.assert_array_equal(np.asarray(tab[col])[-1],
                                      np.atleast_1d(hdu.data[col][-1]))
        width = 3 if ext == "OI_T3" else 2
        assert tab["STA_INDEX"].shape == (len(tab), width)
        assert tab["STA_INDEX"].dtype.kind == "i"
        np.testing.assert_array_equal(tab["MJD"], hdu.data["MJD"])


def test_niriss_sampip_units_and_values(shared_data):
    path = shared_data / "oifits" / "real" / "niriss_ami_wr137_f480m_sampip.oifits"
    oi = read_oifits(path)
    with fits.open(path) as hdul:
        assert hdul["OI_T3"].columns["T3PHI"].unit == "DEGREES"  # non-standard spelling
        wave = hdul["OI_WAVELENGTH"].data["EFF_WAVE"][0]
        cp = hdul["OI_T3"].data["T3PHI"]
    assert oi.version == 1 and oi.array.meta["ARRNAME"] == "JWST_DATA"
    assert oi.t3[0]["T3PHI"].unit == u.deg and oi.vis[0]["UCOORD"].unit == u.m
    assert oi.vis2[0]["MJD"].unit == u.d and oi.target["PMRA"].unit == u.deg / u.yr
    assert oi.wavelength["JWST"]["EFF_WAVE"][0] == wave
    np.testing.assert_array_equal(oi.t3[0]["T3PHI"][:, 0], cp)
    assert oi.t3[0]["T3PHI"].shape == (35, 1) and oi.vis2[0]["VIS2DATA"].shape == (21, 1)


def test_gravity_revision_deviation_is_logged(shared_data, caplog):
    path = shared_data / "oifits" / "real" / "gravity_2016-06-23_calibrated.fits"
    with caplog.at_level(logging.WARNING, logger="ami3.datamodels.oifits"):
        oi = read_oifits(path)
    assert oi.version == 2
    assert any("OI_REVN" in r.getMessage() and path.name in r.getMessage() for r in caplog.records)
    sc = [t for t in oi.vis2 if t.meta["INSNAME"] == "GRAVITY_SC"][0]
    assert sc["VIS2DATA"].shape == (6, 210)
    assert oi.flux[0]["FLUXDATA"].shape[1] == 5  # GRAVITY's FLUX column, standard name


@pytest.mark.parametrize("name", ["TEST_CreateOIFileV2.fits", "testdata_opt.fits"])
def test_conformance_v2_file_survives_write_and_read(tmp_path, shared_data, name):
    """A third-party OIFITS2 file (complex VISDATA, OI_FLUX, OI_INSPOL) re-written exactly."""
    oi = read_oifits(shared_data / "oifits" / "conformance" / name)
    assert validate_oifits(oi) == []
    back = read_oifits(write_oifits(oi, tmp_path / name))
    _assert_tables_equal(oi.target, back.target)
    _assert_tables_equal(oi.array, back.array)
    for attr in ("vis", "vis2", "t3", "flux", "corr"):
        assert len(getattr(oi, attr)) == len(getattr(back, attr))
        for a, b in zip(getattr(oi, attr), getattr(back, attr), strict=True):
            _assert_tables_equal(a, b)
    for key, tab in oi.extra.items():
        _assert_tables_equal(tab, back.extra[key])


def test_bigtest2_second_array_and_corr(shared_data):
    path = shared_data / "oifits" / "conformance" / "bigtest2.fits"
    oi = read_oifits(path)
    with fits.open(path) as hdul:
        arrnames = [h.header["ARRNAME"] for h in hdul if h.name == "OI_ARRAY"]
        ndata = hdul["OI_CORR"].header["NDATA"]
    assert sorted(oi.arrays()) == sorted(arrnames)
    assert oi.corr[0].meta["NDATA"] == ndata
    assert "CORRINDX_VIS2DATA" in oi.vis2[0].colnames
    assert "OI_INSPOL" in oi.extra


# --------------------------------------------------------------------------- errors

def test_corrupted_files_are_rejected(shared_data):
    root = shared_data / "oifits" / "corrupted"
    with pytest.raises(InputDataError) as exc:
        read_oifits(root / "testdata_opt_TRUNC.fits")
    msg = str(exc.value)
    assert "testdata_opt_TRUNC.fits" in msg and "truncated" in msg and "\n" not in msg
    with pytest.raises(InputDataError) as exc:
        read_oifits(root / "V1_with_V2_Tables.fits")
    msg = str(exc.value)
    assert "V1_with_V2_Tables.fits" in msg and "v1" in msg and "OI_CORR" in msg
    assert "\n" not in msg


def test_truncated_inside_data_is_rejected(tmp_path, shared_data):
    src = shared_data / "oifits" / "real" / "pionier_axcir.oifits"
    cut = tmp_path / "cut.fits"
    cut.write_bytes(src.read_bytes()[: 2880 * 30])
    with pytest.raises(InputDataError, match=r"cut\.fits.*truncated"):
        read_oifits(cut)


def test_not_fits_and_missing_tables(tmp_path, product):
    text = tmp_path / "notes.fits"
    text.write_text("hello\n")
    with pytest.raises(InputDataError, match=r"notes\.fits: not a FITS file"):
        read_oifits(text)
    with pytest.raises(InputDataError, match=r"nothere\.fits: no such file"):
        read_oifits(tmp_path / "nothere.fits")
    oi, _ = product
    only_target = tmp_path / "only_target.fits"
    hdu = fits.BinTableHDU(fits.BinTableHDU.from_columns(
        [fits.Column(name="TARGET_ID", format="I", array=np.array([1]))]).data, name="OI_TARGET")
    fits.HDUList([fits.PrimaryHDU(), hdu]).writeto(only_target)
    with pytest.raises(InputDataError, match=r"only_target\.fits.*OI_WAVELENGTH.*data table"):
        read_oifits(only_target)


# --------------------------------------------------------------------------- validation

def test_valid_product_has_no_problems(product):
    assert validate_oifits(product[0]) == []


def test_validation_catches_missing_wavelength_and_bad_sta_index(tmp_path, product):
    oi, _ = product
    oi.wavelength = {}
    oi.vis2[0]["STA_INDEX"][0, 1] = 9
    problems = validate_oifits(oi)
    assert "missing mandatory table OI_WAVELENGTH" in problems
    assert any("INSNAME 'NIRISS_F480M' has no OI_WAVELENGTH" in p for p in problems)
    assert any("OI_VIS2" in p and "STA_INDEX values [9]" in p for p in problems)
    with pytest.raises(ProcessingError, match="STA_INDEX values") as exc:
        write_oifits(oi, tmp_path / "bad.fits")
    assert "\n" not in str(exc.value)
    assert not (tmp_path / "bad.fits").exists()


def test_validation_catches_shapes_targets_units_and_corr(product):
    oi, _ = product
    oi.wavelength["NIRISS_F480M"] = make_wavelength_table("NIRISS_F480M", [4.7e-6, 4.9e-6],
                                                          [1e-7, 1e-7])
    oi.t3[0]["TARGET_ID"][0] = 5
    oi.vis[0]["UCOORD"].unit = u.km
    oi.t3[0]["CORRINDX_T3PHI"][-1] = 10_000
    problems = validate_oifits(oi)
    assert any("VIS2DATA has shape (63, 1), expected (nrows, NWAVE) = (63, 2)" in p
               for p in problems)
    assert any("TARGET_ID [5] not in OI_TARGET" in p for p in problems)
    assert any("UCOORD has unit km, must be m" in p for p in problems)
    assert any("CORRINDX_T3PHI outside" in p for p in problems)


def test_multi_integration_with_several_channels():
    """(nints, nobs, nwave) data become integration-major (nints * nobs, nwave) rows."""
    nints, nwave = 2, 3
    ctx = ObsContext(date_obs="2022-08-14", insname="X", mjd=[59805.1, 59805.2],
                     int_time_s=[1.0, 2.0])
    pairs = np.array(baseline_pairs(7))
    vis2 = np.arange(nints * 21 * nwave, dtype=float).reshape(nints, 21, nwave)
    tab = make_vis2_table(vis2, vis2 / 10, uv_m=np.ones((21, 2)), sta_index=pairs + 1, ctx=ctx)
    assert tab["VIS2DATA"].shape == (42, 3) and tab["FLAG"].shape == (42, 3)
    np.testing.assert_array_equal(tab["VIS2DATA"][21], vis2[1, 0])
    np.testing.assert_array_equal(tab["STA_INDEX"][21], pairs[0] + 1)
    assert tab["MJD"][20] == 59805.1 and tab["MJD"][21] == 59805.2
    assert tab["INT_TIME"][41] == 2.0
    np.testing.assert_allclose(tab["TIME"][0], 0.1 * 86400.0)


def test_builders_reject_bad_shapes():
    ctx = ObsContext(date_obs="2022-08-14", insname="X", mjd=[1.0, 2.0], int_time_s=1.0)
    pairs = np.array(baseline_pairs(7)) + 1
    with pytest.raises(ValueError, match="nints=2"):
        make_vis2_table(np.ones(21), np.ones(21), uv_m=np.zeros((21, 2)), sta_index=pairs, ctx=ctx)
    with pytest.raises(ValueError, match="sta_index"):
        make_t3_table(None, None, np.ones((2, 21)), np.ones((2, 21)), uv_m=np.zeros((21, 2, 2)),
                      sta_index=pairs, ctx=ctx)


def test_long_values_drop_comments_instead_of_warning(tmp_path, product):
    oi, _ = product
    name = "NIRISS_F480M_" + "X" * 50  # value + keyword comment overflow one card
    oi.wavelength = {name: make_wavelength_table(name, [4.8e-6], [3e-7])}
    for tab in oi.data_tables():
        tab.meta["INSNAME"] = name
    oi.primary = primary_header(object="A" * 60, date_obs="2022-08-14", mjd_obs=59805.0,
                                insmode="NRM_F480M")
    back = read_oifits(write_oifits(oi, tmp_path / "long.fits"))  # warnings are errors
    assert back.vis2[0].meta["INSNAME"] == name and back.primary["OBJECT"] == "A" * 60


def test_summary_lines(written):
    path, _, truth = written
    text = "\n".join(summary_lines(read_oifits(path)))
    nints = len(truth["mjd"])
    assert "OIFITS v2" in text and "HD 37093" in text and "nwave=1" in text
    assert f"OI_VIS2 [NIRISS_F480M]: {nints * 21} rows" in text
    assert f"OI_Q4 [NIRISS_F480M]: {nints * 35} rows" in text
    assert "AMI3_FRAMES: 3 rows" in text


def test_reads_a_copy_with_other_suffix(tmp_path, shared_data):
    """The file name does not matter, only the content (``.oifits`` vs ``.fits``)."""
    src = shared_data / "oifits" / "conformance" / "testdata_opt.fits"
    dst = Path(shutil.copy(src, tmp_path / "copy.oifits"))
    assert len(read_oifits(dst).vis2[0]) == len(read_oifits(src).vis2[0])
