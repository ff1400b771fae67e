"""Kernel phase through the pipeline: CLEARP exposures take badpix -> crop -> kpextract ->
kpcalibrate, NRM ones the AMI steps, from one configuration; KPFITS products; bad input.

Truth: simulator inputs (point sources, a binary's analytic phases, defect-free twins)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from astropy.io import fits

from ami3.cli import main
from ami3.datamodels.kpfits import read_kpfits
from ami3.errors import InputDataError
from ami3.instrument import DQ, get_filter
from ami3.instrument.orientation import sep_pa_to_radec
from ami3.pipeline import build_pipeline, render_kernel_config
from ami3.simulate import SimParams, simulate_exposure
from ami3.steps.kpcalibrate import KernelCalibrateStep

pytestmark = pytest.mark.slow  # simulations and whole runs (quick ones: test_kernel.py)

MAS = np.pi / 180.0 / 3.6e6
VISIT = dict(pupil="CLEARP", filter="F480M", nints=12, photons=1e7, visit_seed=5,
             piston_rms_nm=10.0, drift_rms_nm=0.0, n_wavelengths=5, pupil_samples=48)
BINARY = dict(scene="binary", sep_mas=250.0, pa_deg=60.0, dmag=2.5)
EXTENSIONS = {"APERTURE", "UV-PLANE", "KER-MAT", "BLM-MAT", "KP-DATA", "KP-SIGM", "KP-COV",
              "CWAVEL", "DETPA", "CVIS-DATA"}


def _sim(folder: Path, name: str, **kw) -> Path:
    path = folder / f"{name}_calints.fits"
    simulate_exposure(SimParams(**{**VISIT, **kw})).write(path)
    return path


@pytest.fixture(scope="module")
def visit(tmp_path_factory):
    folder = tmp_path_factory.mktemp("kpvisit")
    paths = {"cal": _sim(folder, "cal", seed=1, is_psf=True, target_name="CAL"),
             "point": _sim(folder, "point", seed=2, target_name="PT"),
             "binary": _sim(folder, "binary", seed=3, target_name="BIN", **BINARY),
             "defects": _sim(folder, "defects", seed=3, target_name="BIN", bad_pixels=4,
                             hot_pixels=3, defect_radius_px=12.0, **BINARY)}
    quiet = {a: {"save_results": False} for a in ("badpix", "crop", "kpextract")}
    pipe = build_pipeline({"output_dir": str(folder), "steps": quiet})
    science = [paths[k] for k in ("point", "binary", "defects")]
    result = pipe.run_inputs(science, [paths["cal"]], progress=False)
    assert not result.failed, result.failed
    return folder, paths


def _calkp(folder: Path, name: str):
    return read_kpfits(folder / f"{name}_calkp.fits")


def test_calibrated_point_source_is_consistent_with_zero(visit):
    folder, _ = visit
    p = _calkp(folder, "point")
    chi2 = p.kp @ np.linalg.solve(p.cov, p.kp) / len(p.kp)
    assert 0.75 < chi2 < 1.25  # 253 dof: sd 0.09
    assert p.calibrated and p.header["CALSTAT"] == "CALIBRATED" and p.header["NCALUSED"] == 1


def test_kpfits_layout_and_round_trip(visit):
    folder, _ = visit
    path = folder / "point_calkp.fits"
    with fits.open(path) as hdul:
        names = {h.name for h in hdul[1:]}
        assert hdul[0].header["CONTENT"] == "KPFITS1"
        n_kp, n_uv = hdul["KER-MAT"].data.shape
        assert hdul["KP-DATA"].data.shape == (1, 1, n_kp)
        assert hdul["KP-COV"].data.shape == (1, 1, n_kp, n_kp)
        assert len(hdul["UV-PLANE"].data) == n_uv
    assert EXTENSIONS <= names
    p = read_kpfits(path)
    again = folder / "again_calkp.fits"
    p.write(again)
    q = read_kpfits(again)
    assert np.array_equal(p.kp, q.kp) and np.array_equal(p.cov, q.cov)
    assert np.array_equal(p.K, q.K) and np.allclose(p.uv_sky, q.uv_sky)


def test_calibrated_binary_matches_its_analytic_kernel_phases(visit):
    folder, _ = visit
    p = _calkp(folder, "binary")
    dra, ddec = sep_pa_to_radec(BINARY["sep_mas"], BINARY["pa_deg"])
    ratio = 10 ** (-0.4 * BINARY["dmag"])
    # the image's transform at a fixed frequency f = uv / CWAVEL: OTF(f) (1 + r e^{-2 pi i f.d})
    assert p.wavelength == get_filter("F480M").pivot
    vis = 1 + ratio * np.exp(-2j * np.pi * (p.uv_sky @ [dra * MAS, ddec * MAS]) / p.wavelength)
    model = p.K @ np.angle(vis)
    resid = p.kp - model
    chi2 = resid @ np.linalg.solve(p.cov, resid) / len(resid)
    chi2_null = p.kp @ np.linalg.solve(p.cov, p.kp) / len(resid)
    assert chi2_null > 100 * chi2  # the signal is there, and it is this binary
    assert chi2 < 2.0


def test_badpix_step_repairs_clearp_defects(visit):
    folder, _ = visit
    clean, dirty = _calkp(folder, "binary"), _calkp(folder, "defects")
    # same seed, same photons: only the defects differ
    z = (dirty.kp - clean.kp) / clean.sigma
    assert np.sqrt(np.mean(z**2)) < 0.5


def test_kpcalibrate_refuses_another_kernel(visit):
    folder, _ = visit
    p = read_kpfits(folder / "point_calkp.fits")
    other = p.replace(header=p.header.copy())
    other.header["KPHASH"] = "0000000000000000"
    with pytest.raises(InputDataError, match="KPHASH"):
        KernelCalibrateStep({"save_results": False}).run((p, [other]))


def test_one_toml_drives_both_roads(tmp_path, visit):
    folder, paths = visit
    nrm = dict(filter="F480M", nints=6, photons=1e6, n_wavelengths=3, pupil_samples=32)
    simulate_exposure(SimParams(seed=7, is_psf=True, target_name="NCAL", **nrm)).write(
        tmp_path / "ncal_calints.fits")
    simulate_exposure(SimParams(seed=8, target_name="NPT", **nrm)).write(
        tmp_path / "npt_calints.fits")
    config = tmp_path / "run.toml"
    config.write_text(render_kernel_config().replace(
        "science = []", f'science = ["npt_calints.fits", "{paths["point"]}"]', 1).replace(
        "calibrators = []", f'calibrators = ["ncal_calints.fits", "{paths["cal"]}"]', 1))
    rc = main(["run", str(config), "--output-dir", str(tmp_path / "out"), "--set",
               "steps.crop.size=69"])
    assert rc == 0
    out = tmp_path / "out"
    assert (out / "npt_caloi.fits").exists() and (out / "point_calkp.fits").exists()
    assert read_kpfits(out / "point_calkp.fits").calibrated


def test_kernel_config_is_the_shipped_file():
    from importlib import resources

    text = resources.files("ami3.configs").joinpath("kernel.toml").read_text()
    assert text == render_kernel_config(), "ami3/configs/kernel.toml is out of date"


def test_unknown_pupil_is_one_line_naming_the_file(tmp_path, capsys):
    path = _sim(tmp_path, "grism", seed=1, nints=2)
    with fits.open(path, mode="update") as hdul:
        hdul[0].header["PUPIL"] = "GR700XD"
    out = tmp_path / "out"
    rc = main(["step", "badpix", str(path), "--output-dir", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and len(err) == 1
    assert str(path) in err[0] and "GR700XD" in err[0] and "CLEARP" in err[0]
    assert not out.exists() or not any(out.iterdir())


def test_saturated_core_is_one_line_and_nothing_written(tmp_path, capsys):
    path = _sim(tmp_path, "bright", seed=1, nints=3)
    with fits.open(path, mode="update") as hdul:
        hdul["DQ"].data[1, 40, 40] |= int(DQ.SATURATED)
    cal = _sim(tmp_path, "cal", seed=2, nints=3, is_psf=True)
    config = tmp_path / "run.toml"
    config.write_text(f'[inputs]\nscience = ["{path.name}"]\ncalibrators = ["{cal.name}"]\n')
    out = tmp_path / "out"
    rc = main(["run", str(config), "--output-dir", str(out)])
    text = capsys.readouterr()
    assert rc == 1
    lines = [ln for ln in (text.out + text.err).splitlines() if "saturated PSF core" in ln]
    assert lines and all(str(path) in ln or path.name in ln for ln in lines)
    assert not list(out.glob("bright_*.fits"))


def test_fit_recovers_the_binary_from_its_kernel_phases(visit, tmp_path, capsys):
    folder, _ = visit
    out = tmp_path / "fit"
    assert main(["fit", str(folder / "binary_calkp.fits"), "--output-dir", str(out)]) == 0
    text = capsys.readouterr().out
    assert "companion: sep" in text and (out / "binary_fit.json").exists()
    import json

    best = json.loads((out / "binary_fit.json").read_text())
    assert best["observables"] == ["kp"]
    for key, err, truth in (("sep_mas", "sep_err_mas", BINARY["sep_mas"]),
                            ("pa_deg", "pa_err_deg", BINARY["pa_deg"]),
                            ("dmag", "dmag_err", BINARY["dmag"])):
        assert abs(best[key] - truth) < 4 * best[err], (key, best[key], best[err])
    assert 0.7 < best["chi2_red"] < 1.5
