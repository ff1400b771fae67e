"""``ami3 compare``: products compared table by table, column by column, header by keys."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from astropy.io import fits

from ami3.batch.compare import compare, compare_files, format_report
from ami3.cli import main
from ami3.datamodels.oifits import (
    ObsContext,
    OIFits,
    make_array_table,
    make_t3_table,
    make_target_table,
    make_vis2_table,
    make_wavelength_table,
    primary_header,
    write_oifits,
)
from ami3.errors import InputDataError
from ami3.instrument import Mask, baseline_pairs, closure_triangles

T3 = "OI_T3[NIRISS_F380M]"


def _oifits(seed: int = 3, cp_shift: dict[int, float] | None = None, obj: str = "HD 1",
            u_scale: float = 1.0) -> OIFits:
    """A per-exposure OIFITS product: CP with error 0.5 deg; rows of ``cp_shift`` moved."""
    rng = np.random.default_rng(seed)
    xy = Mask().hole_centres
    pairs, tris = np.array(baseline_pairs(7)), np.array(closure_triangles(7))
    uv = (xy[pairs[:, 1]] - xy[pairs[:, 0]]) * u_scale
    uv_t3 = np.stack([xy[tris[:, 1]] - xy[tris[:, 0]], xy[tris[:, 2]] - xy[tris[:, 1]]], 1)
    ctx = ObsContext(date_obs="2022-08-14T06:00:00", insname="NIRISS_F380M", mjd=59805.25,
                     int_time_s=30.0)
    cp = rng.normal(0, 2, (1, 35))
    cperr = np.full((1, 35), 0.5)
    for row, shift in (cp_shift or {}).items():
        cp[0, row] += shift
    return OIFits(
        primary=primary_header(object=obj, date_obs="2022-08-14T06:00:00", mjd_obs=59805.25,
                               insmode="NRM_F380M", ra_deg=82.3, dec_deg=-5.4),
        target=make_target_table(obj, 82.3, -5.4),
        array=make_array_table(xy, diameter_m=0.82, fov_arcsec=1.4),
        wavelength={"NIRISS_F380M": make_wavelength_table("NIRISS_F380M", [3.8e-6], [0.2e-6])},
        vis2=[make_vis2_table(rng.uniform(0.2, 1, (1, 21)), np.full((1, 21), 0.02), uv_m=uv,
                              sta_index=pairs + 1, ctx=ctx)],
        t3=[make_t3_table(None, None, cp, cperr, uv_m=uv_t3, sta_index=tris + 1, ctx=ctx)])


@pytest.fixture
def ref(tmp_path):
    return write_oifits(_oifits(), tmp_path / "ref" / "x_caloi.fits")


def test_identical_products_pass(tmp_path, ref, monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1")  # another DATE: not a compared key
    again = write_oifits(_oifits(), tmp_path / "new" / "x_caloi.fits")
    result = compare_files(again, ref)
    assert result.ok, result.report()
    assert compare_files(again, ref, nsigma=0.0, rtol=0.0).ok
    assert main(["compare", str(again), str(ref)]) == 0


def test_cp_shifted_by_two_sigma_fails_naming_table_column_rows(tmp_path, ref, capsys):
    shifted = write_oifits(_oifits(cp_shift={4: 1.0, 9: -1.0}), tmp_path / "s_caloi.fits")
    result = compare_files(shifted, ref, nsigma=1.0)
    assert not result.ok
    (diff,) = result.differences
    assert (diff.hdu, diff.column, diff.rows) == (T3, "T3PHI", (4, 9))
    assert "2 sigma" in diff.message
    assert compare_files(shifted, ref, nsigma=2.5).ok
    assert main(["compare", str(shifted), str(ref), "--nsigma", "1.0"]) == 1
    out = capsys.readouterr().out
    assert "FAIL" in out and f"{T3} T3PHI rows [4, 9]" in out


def test_phases_compare_modulo_360(tmp_path, ref):
    wrapped = write_oifits(_oifits(cp_shift={0: 360.0}), tmp_path / "w_caloi.fits")
    assert compare_files(wrapped, ref, nsigma=0.01).ok


def test_other_numbers_by_relative_tolerance(tmp_path, ref):
    moved = write_oifits(_oifits(u_scale=1 + 1e-4), tmp_path / "u_caloi.fits")
    result = compare_files(moved, ref, rtol=1e-6)
    cols = {(d.hdu, d.column) for d in result.differences}
    assert ("OI_VIS2[NIRISS_F380M]", "UCOORD") in cols and ("OI_VIS2[NIRISS_F380M]",
                                                            "VCOORD") in cols
    assert compare_files(moved, ref, rtol=1e-3).ok


def test_headers_by_documented_keys(tmp_path, ref):
    other = write_oifits(_oifits(obj="HD 2"), tmp_path / "o_caloi.fits")
    result = compare_files(other, ref)
    assert ("PRIMARY", "OBJECT") in {(d.hdu, d.column) for d in result.differences}


def test_zero_tolerance_sees_one_ulp(tmp_path, ref):
    copy = tmp_path / "c_caloi.fits"
    with fits.open(ref) as hdul:
        col = hdul["OI_T3"].data["T3PHI"]
        col[2] = np.nextafter(col[2], 9)
        hdul.writeto(copy)
    assert compare_files(copy, ref).ok
    bad = compare_files(copy, ref, nsigma=0.0, rtol=0.0)
    assert [(d.column, d.rows) for d in bad.differences] == [("T3PHI", (2,))]


def test_images_and_missing_hdus(tmp_path):
    a, b = tmp_path / "a.fits", tmp_path / "b.fits"
    sci = np.arange(2 * 4 * 4, dtype=np.float32).reshape(2, 4, 4)
    fits.HDUList([fits.PrimaryHDU(), fits.ImageHDU(sci, name="SCI")]).writeto(b)
    sci2 = sci.copy()
    sci2[1, 2, 3] += 1.0
    fits.HDUList([fits.PrimaryHDU(), fits.ImageHDU(sci2, name="SCI"),
                  fits.ImageHDU(np.zeros(3), name="EXTRA")]).writeto(a)
    diffs = {(d.hdu, d.message.split(" ")[0] if "only" not in d.message else "only")
             for d in compare_files(a, b).differences}
    assert ("SCI", "1") in diffs and ("EXTRA", "only") in diffs


def test_folders_pair_products_by_name(tmp_path, ref, capsys):
    mine = tmp_path / "mine"
    mine.mkdir()
    shutil.copy(ref, mine / ref.name)
    shutil.copy(ref, mine / "extra_caloi.fits")
    assert all(c.ok for c in compare(mine, ref.parent))
    assert "not in the reference (ignored): extra_caloi.fits" in format_report(
        compare(mine, ref.parent))
    shutil.copy(ref, ref.parent / "y_caloi.fits")
    result = compare(mine, ref.parent)
    assert [c.ok for c in result] == [True, False]
    assert main(["compare", str(mine), str(ref.parent)]) == 1
    assert "missing from the product folder" in capsys.readouterr().out
    with pytest.raises(InputDataError, match="no such file"):
        compare(tmp_path / "nothing", ref)


def _tables(path, *, err_scale=1.0, corr_shift=0.0, z_shift=0.0, offset_shift=0.0):
    """A product with an observable and its error, OI_CORR and a frame-selection table;
    the error column scaled, CORR / OFFSET_Z / OFFSET of row 1 moved as asked."""
    vis2 = fits.BinTableHDU.from_columns([
        fits.Column("VIS2DATA", "D", array=np.array([0.5, 0.6, 0.7])),
        fits.Column("VIS2ERR", "D", array=np.array([0.01, 0.02, 0.04]) * err_scale)],
        name="OI_VIS2")
    corr = fits.BinTableHDU.from_columns([
        fits.Column("IINDX", "J", array=np.array([1, 1, 2])),
        fits.Column("CORR", "D", array=np.array([0.9, -0.2 + corr_shift, 0.001]))],
        name="OI_CORR")
    clip = fits.BinTableHDU.from_columns([
        fits.Column("INT", "J", array=np.arange(1, 5)),
        fits.Column("OFFSET", "D", array=np.array([0.004, 0.012 + offset_shift, 0.008, 0.006])),
        fits.Column("OFFSET_Z", "D", array=np.array([0.2, 0.57 + z_shift, 0.4, 0.3]))],
        name="AMI3_CLIP")
    fits.HDUList([fits.PrimaryHDU(), vis2, corr, clip]).writeto(path)
    return path


def _moved(result):
    return {(d.hdu, d.column, d.rows) for d in result.differences}


def test_errors_correlations_and_z_scores_in_units_of_errors(tmp_path):
    """What another CPU changes (float32 sums in another order: errors by ~1e-4 of
    themselves, correlations by ~1e-4, offsets by ~1e-3 of their scatter) is within
    nsigma = 0.01 of each quantity's error; moves of 2 x nsigma are differences."""
    ref = _tables(tmp_path / "ref.fits")
    tiny = _tables(tmp_path / "tiny.fits", err_scale=1 + 2e-4, corr_shift=1e-4, z_shift=1e-3,
                   offset_shift=4e-6)
    assert compare_files(tiny, ref, nsigma=0.01, rtol=1e-5).ok
    assert not compare_files(tiny, ref, nsigma=0.0, rtol=0.0).ok  # not bit-identical
    for kw, hdu, col, rows in [
            (dict(err_scale=1.02), "OI_VIS2", "VIS2ERR", (0, 1, 2)),
            (dict(corr_shift=0.02), "OI_CORR", "CORR", (1,)),
            (dict(z_shift=0.02), "AMI3_CLIP", "OFFSET_Z", (1,)),
            (dict(offset_shift=0.02 * 0.003), "AMI3_CLIP", "OFFSET", (1,))]:
        moved = _tables(tmp_path / f"{col}.fits", **kw)
        assert _moved(compare_files(moved, ref, nsigma=0.01, rtol=1e-5)) == {(hdu, col, rows)}
        assert compare_files(moved, ref, nsigma=0.05, rtol=1e-5).ok
