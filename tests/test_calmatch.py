"""Calibrators matched by pointing, dither, counts, NGROUPS and time (ami3.batch.grouping),
the keywords the inventory reads for it, and how the product header and run table say it."""

from __future__ import annotations

import logging
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from astropy.io import fits
from test_calibrate_step import synthetic

from ami3.batch.grouping import make_groups, match_calibrators, parse_overrides
from ami3.batch.inventory import InputRecord, read_record, scan_inputs
from ami3.cli.run import batch_table
from ami3.datamodels.calibrators import pointing_status
from ami3.datamodels.calints import POINTING_TOL_ARCSEC
from ami3.steps.calibrate import CalibrateStep

NAN = float("nan")
DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "jwst-1093"


def rec(name, role="calibrator", *, x=0.0, y=0.0, patt=1, ngroups=9, peak=1e4, mjd=0.0,
        target="C", obs="1", filt="F480M", program="1093") -> InputRecord:
    return InputRecord(Path(name), role, filt, "NRM", target, role == "calibrator", program,
                       obs, mjd, "0" * 64, None, xoffset=x, yoffset=y, patt_num=patt,
                       ngroups=ngroups, peak=peak)


def names(choice) -> list[str]:
    return [c.name for c in choice.calibrators]


# -- synthetic headers ------------------------------------------------------------------
def test_every_calibrator_at_the_pointing_is_used_not_the_nearest_visit_across_it():
    """The nearest in time is at the other pointing: the old rule took it (one visit)."""
    sci = rec("sci", "science", mjd=10.0)
    cals = [rec("near_other_pointing", x=-0.915, y=0.924, mjd=10.01, target="A", obs="16"),
            rec("a_same", mjd=9.0, target="A", obs="15"),
            rec("b_same", mjd=11.0, target="B", obs="18"),
            rec("b_dither", x=0.02, mjd=11.5, target="B", obs="20", patt=2)]
    choice = match_calibrators(sci, cals)
    assert choice.pointing == "matched"
    assert sorted(names(choice)) == ["a_same", "b_dither", "b_same"]  # all stars, all visits
    assert "2 star(s)" in choice.reason and "same pointing" in choice.reason


def test_pointing_tolerance():
    sci = rec("sci", "science", x=0.3, y=-0.2)
    inside = rec("inside", x=0.3 + 0.6 * POINTING_TOL_ARCSEC, y=-0.2 + 0.6 * POINTING_TOL_ARCSEC)
    outside = rec("outside", x=0.3 + 1.2 * POINTING_TOL_ARCSEC, y=-0.2)
    assert np.hypot(0.6, 0.6) * POINTING_TOL_ARCSEC < POINTING_TOL_ARCSEC
    assert names(match_calibrators(sci, [inside, outside])) == ["inside"]


def test_order_offset_dither_counts_ngroups_time_then_name():
    sci = rec("sci", "science", patt=3, ngroups=5, peak=1e4, mjd=100.0)
    cals = [rec("offset", x=0.02, mjd=100.0, patt=3, ngroups=5, peak=1e4),  # nearest first
            rec("t_far", mjd=90.0, patt=1, ngroups=5, peak=1e4),
            rec("t_near", mjd=99.0, patt=1, ngroups=5, peak=1e4),
            rec("ng_far", mjd=100.0, patt=1, ngroups=12, peak=1e4),
            rec("bright", mjd=100.0, patt=1, ngroups=5, peak=3e4),   # 3x: not similar
            rec("dither", mjd=50.0, patt=3, ngroups=13, peak=5e3),   # same PATT_NUM first
            rec("tie_b", mjd=95.0, patt=1, ngroups=5, peak=1.2e4),
            rec("tie_a", mjd=105.0, patt=1, ngroups=5, peak=0.8e4)]  # |dt| = 5 both
    assert names(match_calibrators(sci, cals)) == [
        "dither", "t_near", "tie_a", "tie_b", "t_far", "ng_far", "bright", "offset"]


def test_no_calibrator_at_the_pointing_warns_and_marks_the_group(caplog):
    sci = rec("sci_far", "science", x=-0.915, y=0.924, mjd=1.0)
    cals = [rec("c1", mjd=1.0, target="A"), rec("c2", x=0.03, mjd=2.0, target="B"),
            rec("c3", x=2.0, y=2.0, mjd=1.0, target="D")]
    with caplog.at_level(logging.WARNING):
        _, (group,) = make_groups([sci] + cals)
    assert group.pointing == "mismatched"
    assert sorted(c.name for c in group.calibrators) == ["c1", "c2"]  # the nearest pointing
    assert "sci_far" in caplog.text and "NO calibrator at the science pointing" in caplog.text
    assert '(+0.000", +0.000")' in caplog.text and '(+2.000", +2.000")' in caplog.text


def test_missing_pointing_keywords_fall_back_to_time_order_and_say_so(caplog):
    sci = rec("sci", "science", x=NAN, y=NAN, mjd=10.0)
    cals = [rec("v1a", mjd=10.1, target="A", obs="1"), rec("v1b", mjd=10.2, target="A", obs="1"),
            rec("v2", x=-0.9, mjd=10.05, target="B", obs="2")]
    choice = match_calibrators(sci, cals)
    assert choice.pointing == "unknown" and names(choice) == ["v2"]  # nearest visit in time
    assert "NOT checked" in choice.reason and "sci's header" in choice.reason
    # calibrators without them: the same fallback
    nopoint = [rec("n1", x=NAN, y=NAN, mjd=3.0, obs="1"), rec("n2", x=NAN, y=NAN, mjd=9.0,
                                                              obs="2")]
    choice = match_calibrators(rec("s", "science", mjd=10.0), nopoint)
    assert choice.pointing == "unknown" and names(choice) == ["n2"]
    # mixed: the ones that say where they are win, the others are left out, and said so
    choice = match_calibrators(rec("s", "science", mjd=10.0), nopoint + [rec("p", mjd=0.0)])
    assert names(choice) == ["p"] and "2 without XOFFSET/YOFFSET left out" in choice.reason
    with caplog.at_level(logging.WARNING):
        make_groups([sci] + cals)
    assert "NOT checked" in caplog.text


def test_filter_program_and_the_file_itself_are_never_candidates():
    sci = rec("sci", "science")
    cals = [sci, rec("f430", filt="F430M"), rec("prog", program="9999"), rec("ok")]
    assert names(match_calibrators(sci, cals)) == ["ok"]
    empty = match_calibrators(sci, cals[:3])
    assert not empty.calibrators and "FILTER=F480M" in empty.reason


def test_override_still_wins_across_pointings():
    records = [rec("sci", "science"), rec("here"), rec("there", x=-0.915, y=0.924)]
    _, (group,) = make_groups(records, parse_overrides([{"science": "sci",
                                                          "calibrators": "there"}]))
    assert group.how == "override" and [c.name for c in group.calibrators] == ["there"]


def _calints(path: Path, cube: np.ndarray, **cards) -> Path:
    h = fits.Header()
    for key, value in {"INSTRUME": "NIRISS", "EXP_TYPE": "NIS_AMI", "PUPIL": "NRM",
                       "FILTER": "F480M", "EFFINTTM": 0.5, "EXPSTART": 59735.5,
                       **cards}.items():
        h[key] = value
    fits.PrimaryHDU(cube.astype(np.float32), header=h).writeto(path)
    return path


def test_inventory_reads_pointing_dither_ngroups_and_peak_counts(tmp_path):
    cube = np.ones((5, 8, 8))
    cube[:, 3, 4] = [100.0, 900.0, 200.0, 300.0, 250.0]  # median 250 (a cosmic ray at 900)
    path = _calints(tmp_path / "a_calints.fits", cube, XOFFSET=-0.915, YOFFSET=0.924,
                    PATT_NUM=3, NGROUPS=7)
    r = read_record(path, "science")
    assert (r.xoffset, r.yoffset, r.patt_num, r.ngroups) == (-0.915, 0.924, 3, 7)
    assert r.peak == pytest.approx(250.0 * 0.5)
    bare = read_record(_calints(tmp_path / "b_calints.fits", cube), "science")
    assert not bare.has_pointing and bare.patt_num == 0 and bare.ngroups == 0


# -- what the product header and the run table say -------------------------------------
def _with_pointing(obs, x, y):
    obs.header["XOFFSET"], obs.header["YOFFSET"] = x, y
    return obs


def test_product_header_marks_calibrators_across_pointings(caplog):
    rng = np.random.default_rng(3)
    target = _with_pointing(synthetic(rng, "sci", is_psf=False), 0.0, 0.0)
    here = _with_pointing(synthetic(rng, "here"), 0.02, 0.0)
    there = _with_pointing(synthetic(rng, "there"), -0.915, 0.924)
    step = CalibrateStep()
    h = step.run_with(target, [here]).header
    assert (h["CALPOINT"], h["NCALUSED"], h["CALDPT1"]) == ("MATCHED", 1, 0.02)
    with caplog.at_level(logging.WARNING):
        h = step.run_with(target, [here, there]).header
    assert h["CALPOINT"] == "MISMATCHED" and h["NCALUSED"] == 2
    assert h["CALDPT2"] == pytest.approx(np.hypot(0.915, 0.924), abs=1e-4)
    assert "ACROSS POINTINGS" in caplog.text and "there_oi.fits" in caplog.text
    h = step.run_with(target, [synthetic(rng, "nokeys")]).header
    assert h["CALPOINT"] == "UNKNOWN" and "CALDPT1" not in h


def test_pointing_status():
    assert pointing_status(np.array([0.0, 0.04]), [0, 1]) == "MATCHED"
    assert pointing_status(np.array([0.0, 1.3]), [0]) == "MATCHED"  # only used ones count
    assert pointing_status(np.array([0.0, 1.3]), [0, 1]) == "MISMATCHED"
    assert pointing_status(np.array([0.0, NAN]), [0, 1]) == "UNKNOWN"


def test_run_table_counts_what_the_header_says_were_used():
    item = SimpleNamespace(kind="group", name="sci", status="processed", calibrators=["a", "b"],
                           summary={"filter": "F480M", "frames": "9/9", "cp_rms_deg": 0.1,
                                    "used": 1, "pointing": "MISMATCHED"},
                           pointing="mismatched", products=["p.fits"], reason="",
                           role="science", uncalibrated="")
    table = batch_table(SimpleNamespace(items=[item], plan=SimpleNamespace(records=[])))
    row = table.splitlines()[1].split()
    assert row[-3:] == ["1/2", "MISMATCHED", "p.fits"]  # calibrators, pointing, product


# -- the real program-1093 files --------------------------------------------------------
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason="../shared/data/jwst-1093 absent "
                                "(real NIRISS AMI files; see ../shared/data/README.md)")


@needs_data
def test_real_files_are_calibrated_only_at_their_own_pointing():
    records = scan_inputs(sorted(DATA.glob("corr_jw01093*_calints.fits")), [])
    by = {r.name[5:26]: r for r in records}
    # README: 016 at (-0.915", +0.924"), 020 a dither grid PATT_NUM 1-4 near (0, 0)
    assert by["jw01093016001_03102_0"].xoffset == pytest.approx(-0.915, abs=1e-3)
    assert by["jw01093016001_03102_0"].yoffset == pytest.approx(0.924, abs=1e-3)
    assert {r.patt_num for r in records if "93020" in r.name} == {1, 2, 3, 4}
    assert by["jw01093015001_03102_0"].ngroups == 12
    cals = [r for r in records if r.role == "calibrator"]
    both = 0
    for sci in records:
        others = [c for c in cals if c.filter == sci.filter and c.path != sci.path]
        own = [c for c in others if np.hypot(c.xoffset - sci.xoffset,
                                             c.yoffset - sci.yoffset) < 0.5]
        choice = match_calibrators(sci, cals)
        if own and len(own) < len(others):  # calibrators at both pointings
            both += 1
            assert choice.pointing == "matched", sci.name
            assert sorted(names(choice)) == sorted(c.name for c in own), sci.name
    assert both >= 10
    abdor = next(r for r in records if "93012001_03102" in r.name)
    assert sorted(n[10:33] for n in names(match_calibrators(abdor, cals))) == [
        "93015001_03102_00001_ni", "93018001_03102_00001_ni", "93020001_03102_00001_ni",
        "93020001_03102_00002_ni", "93020001_03102_00003_ni", "93020001_03102_00004_ni"]


@needs_data
def test_real_peak_counts_are_the_median_frame_peak():
    path = DATA / "corr_jw01093015001_03102_00001_nis_calints.fits"
    with fits.open(path) as hdul:
        truth = float(np.median(hdul[0].data, axis=0).max()) * hdul[0].header["EFFINTTM"]
    assert read_record(path, "calibrator").peak == pytest.approx(truth, rel=0.02)
