"""The binary fit on the real PIONIER AX Cir file (against the published solution), and the
``ami3 fit`` command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ami3.cli import main
from ami3.modelling import FitOptions, fit_companion, load_fitdata

PIONIER = "oifits/real/pionier_axcir.oifits"


@pytest.fixture(scope="module")
def axcir(shared_data):
    return load_fitdata(shared_data / PIONIER)


@pytest.mark.slow
def test_pionier_axcir_matches_published_candid_fouriever(axcir):
    """Flux ratio 0.93 % +- 0.1, sep 29.2 +- 0.5 mas, PA 167.6 +- 1.5 deg, UD ~0.82 mas."""
    r = fit_companion([axcir], FitOptions(sep_range=(5, 50), step=1.5, nrefine=4,
                                          residual_search=False))
    b = r.best
    assert b.flux_ratio[0] * 100 == pytest.approx(0.93, abs=0.1)
    assert b.sep_mas == pytest.approx(29.2, abs=0.5)
    assert b.pa_deg == pytest.approx(167.6, abs=1.5)
    assert b.diameter_mas == pytest.approx(0.82, abs=0.1)
    assert b.nsigma > 10
    assert r.ndof == 900 + 450  # 900 V2 + 200 snapshots x 3 wavelengths x rank 3 / 4 CP


def test_cli_fit_writes_products_with_the_issue_keys(shared_data, tmp_path, capsys):
    rc = main(["fit", str(shared_data / PIONIER), "--output-dir", str(tmp_path),
               "--search-box", "0", "12", "-34", "-22", "--step", "2", "--limits"])
    assert rc == 0
    out = json.loads((tmp_path / "pionier_axcir_fit.json").read_text())
    keys = ("sep_mas sep_err_mas pa_deg pa_err_deg flux_ratio flux_ratio_err dmag dmag_err "
            "dra_mas ddec_mas nsigma chi2_red ndof observables dmag_per_file minima").split()
    assert all(k in out for k in keys)
    assert out["sep_mas"] == pytest.approx(29.2, abs=0.5)
    assert 0 <= out["pa_deg"] < 360
    assert out["observables"] == ["cp", "v2"]
    assert out["dmag"] == pytest.approx(-2.5 * np.log10(out["flux_ratio"]))
    for suffix in ("chi2map.png", "limits.fits", "limits.csv", "limits.png"):
        assert (tmp_path / f"pionier_axcir_{suffix}").stat().st_size > 0
    assert not list(tmp_path.glob(".*tmp*"))  # atomic writes leave no temporaries
    printed = capsys.readouterr().out
    assert "sep 29." in printed and "ambiguous" not in printed  # a clear detection
    assert out["ambiguous"] is False and out["nsigma"] > 10
    assert all(a["delta_chi2_scaled"] >= 25 for a in out["alternatives"])


def test_cli_fit_says_when_positions_compete(tmp_path, capsys, monkeypatch):
    """An ambiguous result prints every competing position with its delta chi2 and no
    significance of one position (as for a single F480M file of AB Dor: AB Dor C 0.9
    behind ~1 arcsec aliases)."""
    from types import SimpleNamespace

    import ami3.modelling
    import ami3.modelling.products as products
    from ami3.modelling.aliases import Alternative

    best = SimpleNamespace(sep_mas=988.0, sep_err=1.5, pa_deg=221.0, pa_err=0.1,
                           dmag=[4.17], dmag_err=[0.03], flux_ratio=[0.0216], nsigma=40.0)
    c = Alternative(-322.0, 60.0, np.array([0.02]), 74.2, 0.9, 0.9 / 2.09, True)
    far = Alternative(400.0, -500.0, np.array([0.02]), 140.0, 66.7, 66.7 / 2.09, False)
    result = SimpleNamespace(best=best, chi2_red=2.09, ndof=35, ambiguous=True,
                             alternatives=[c, far])
    monkeypatch.setattr(ami3.modelling, "fit_companion", lambda datas, opts: result)
    monkeypatch.setattr(ami3.modelling, "load_fitdata", lambda f: None)
    monkeypatch.setattr(products, "write_products", lambda *a: [])
    assert main(["fit", str(tmp_path / "x.fits"), "--output-dir", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("ambiguous: the data cannot decide")
    assert "1 other position(s) within delta chi2 25" in printed
    assert "2: sep 327.54 mas, PA 280.56 deg, dmag 4.247, delta chi2 0.9 (lattice" in printed
    assert "sigma" not in printed and "66.7" not in printed  # no position's significance


def test_cli_fit_rejects_bad_observables(shared_data, tmp_path):
    rc = main(["fit", str(shared_data / PIONIER), "--output-dir", str(tmp_path),
               "--observables", "cp,t4"])
    assert rc == 2


@pytest.mark.slow
def test_cli_fit_v2_scale_switch(shared_data, tmp_path):
    """``--v2-scale on`` fits one V2 factor per file (one dof fewer than ``off``; the
    PIONIER default, auto, leaves it off for a resolved primary)."""
    ndof = {}
    for mode in ("auto", "on", "off"):
        rc = main(["fit", str(shared_data / PIONIER), "--output-dir", str(tmp_path / mode),
                   "--search-box", "0", "12", "-34", "-22", "--step", "2",
                   "--v2-scale", mode])
        assert rc == 0
        ndof[mode] = json.loads((tmp_path / mode / "pionier_axcir_fit.json").read_text())["ndof"]
    assert ndof["auto"] == ndof["off"] == ndof["on"] + 1
