"""``ami3 run`` on the real commissioning data of program 1093.

AB Dor (obs 012) calibrated by HD 37093 (obs 015) in F480M, F430M and F380M: one caloi
per filter, each science exposure calibrated by the calibrator of its own filter, each
with a closure-phase signal (AB Dor C, ~0.4 arcsec, dmag ~4) of at least 5x its median
error; the products open with astropy and with the independent ``oifits`` package.
"""

from __future__ import annotations

import numpy as np
import pytest
from astropy.io import fits

from ami3.datamodels.oifits import read_oifits

SCIENCE = "corr_jw01093012001_0310[234]_00001_nis_calints.fits"
CALIBRATORS = "corr_jw01093015001_0310[234]_00001_nis_calints.fits"


@pytest.mark.slow
def test_ami3_run_on_ab_dor_by_hd37093_all_filters(shared_data, tmp_path, capsys):
    from ami3.cli import main

    root = shared_data / "jwst-1093"
    science, cals = sorted(root.glob(SCIENCE)), sorted(root.glob(CALIBRATORS))
    if len(science) != 3 or len(cals) != 3:
        pytest.skip(f"AB Dor / HD 37093 calints (3 + 3 files) absent from {root}")
    out = tmp_path / "out"
    cfg = tmp_path / "run.toml"
    cfg.write_text(f"[inputs]\nscience = [{str(root / SCIENCE)!r}]\n"
                   f"calibrators = [{str(root / CALIBRATORS)!r}]\n"
                   f"[pipeline]\noutput_dir = {str(out)!r}\n")
    rc = main(["run", str(cfg), "--no-progress"])
    text = capsys.readouterr().out
    assert rc == 0, text
    # CALFILEn names the calibrator's product (<stem>_oi.fits) or its calints
    cal_filter = {p.name.removesuffix("_calints.fits"): fits.getheader(p)["FILTER"] for p in cals}
    products = sorted(out.glob("*_caloi.fits"))
    assert [p.name for p in products] == [
        p.name.replace("_calints.fits", "_caloi.fits") for p in science]
    filters = set()
    oifits = pytest.importorskip("oifits")
    for path in products:
        oi = read_oifits(path)
        f = oi.primary["FILTER"]
        filters.add(f)
        assert oi.primary["AMI3CAL"] is True and oi.primary["OBJECT"] == "AB DOR"
        used = [v for k, v in oi.primary.items() if k.startswith("CALFILE")]
        stems = [name.rsplit("_", 1)[0] for name in used]
        assert used and all(cal_filter.get(s) == f for s in stems), (path.name, used)
        cp = np.asarray(oi.t3[0]["T3PHI"], float).ravel()
        err = np.asarray(oi.t3[0]["T3PHIERR"], float).ravel()
        print(f"{f}: max |CP| {np.max(np.abs(cp)):.3f} deg = "
              f"{np.max(np.abs(cp)) / np.median(err):.1f} x median error {np.median(err):.3f}")
        assert np.max(np.abs(cp)) >= 5 * np.median(err), (
            f"{path.name}: max |CP| {np.max(np.abs(cp)):.3f} < 5 x median error "
            f"{np.median(err):.3f} deg")
        with fits.open(path) as hdul:  # astropy: standard tables present and readable
            names = {h.name for h in hdul}
            assert {"OI_TARGET", "OI_ARRAY", "OI_WAVELENGTH", "OI_VIS2", "OI_T3"} <= names
            assert hdul["OI_T3"].data["T3PHI"].size == 35
        other = oifits.open(str(path), quiet=True)
        assert len(other.vis2) == 21 and len(other.t3) == 35
    assert filters == {"F380M", "F430M", "F480M"}
