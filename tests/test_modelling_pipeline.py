"""Binary fits through the real pipeline: simulated NIRISS binaries (simulator ->
badpix -> crop -> extract -> clip -> calibrate) fitted by ami3.modelling, with the
field-of-view attenuation of the extraction window modelled from the product header."""

from __future__ import annotations

import numpy as np
import pytest

PA, DMAG = 45.0, 3.0
SEPS = (300.0, 500.0)


@pytest.fixture(scope="module")
def caloi(tmp_path_factory):
    from ami3.pipeline import build_pipeline
    from ami3.simulate import SimParams, simulate_exposure

    out = tmp_path_factory.mktemp("fit_e2e")
    common = dict(filter="F480M", nints=10, photons=1e7, visit_seed=7, piston_rms_nm=10.0,
                  roll_deg=120.0)
    cal = out / "jw09999002001_01101_00001_nis_calints.fits"
    simulate_exposure(SimParams(scene="point", seed=2, target_name="C", is_psf=True,
                                **common)).write(cal)
    sci = []
    for k, sep in enumerate(SEPS):
        sci.append(out / f"jw09999001001_01101_0000{k + 1}_nis_calints.fits")
        simulate_exposure(SimParams(scene="binary", sep_mas=sep, pa_deg=PA, dmag=DMAG,
                                    seed=1, target_name="B", **common)).write(sci[-1])
    pipe = build_pipeline({"output_dir": str(out / "prod"),
                           "steps": {"calibrate": {"save_results": True}}})
    pipe.run_inputs(sci, [cal], progress=False)
    return {sep: out / "prod" / f"{p.name.replace('_calints.fits', '')}_caloi.fits"
            for sep, p in zip(SEPS, sci, strict=False)}


def _box(sep: float, half: float = 150.0):
    x, y = sep * np.sin(np.deg2rad(PA)), sep * np.cos(np.deg2rad(PA))
    return (x - half, x + half, y - half, y + half)


@pytest.mark.slow
@pytest.mark.parametrize("sep", SEPS)
def test_simulated_binary_recovered_and_fov_unbiased(caloi, sep):
    from ami3.modelling import FitOptions, fit_companion, load_fitdata

    data = load_fitdata(caloi[sep])  # an ami3 product: its window is in the header
    assert data.window.kind != "none"
    # a search box (prior) around the truth: one filter cannot tell it from its aliases
    b = fit_companion([data], FitOptions(box=_box(sep), residual_search=False)).best
    assert abs(b.sep_mas - sep) < 2 * b.sep_err + 0.5
    assert abs((b.pa_deg - PA + 180) % 360 - 180) < 2 * b.pa_err + 0.1
    assert abs(b.dmag[0] - DMAG) < 0.05  # unbiased with the FoV attenuation modelled
    assert b.nsigma > 10


@pytest.mark.slow
def test_single_filter_search_lists_the_alias(caloi):
    from ami3.modelling import FitOptions, fit_companion, load_fitdata

    sep = SEPS[0]
    r = fit_companion([load_fitdata(caloi[sep])],
                      FitOptions(sep_range=(50, 700), residual_search=False))
    t = np.array([sep * np.sin(np.deg2rad(PA)), sep * np.cos(np.deg2rad(PA))])
    pos = np.array([[m.dra, m.ddec] for m in r.minima])
    d = np.hypot(*(pos - t).T)
    assert d.min() < 5, "the truth must be among the listed minima"
    spacing = 4.817e-6 / 1.14315 / (np.pi / 180 / 3.6e6)  # ~869 mas (ami-facts)
    chi = np.array([m.chi2 for m in r.minima])
    alias = np.abs(d - spacing) < 0.03 * spacing
    assert alias.any(), "an alias one lattice spacing from the truth must be listed"
    # exact-frequency extraction in one filter: the alias is (nearly) as good as the truth
    assert abs(chi[alias].min() - chi[d < 5].min()) < 0.1 * chi[d < 5].min() + 10


@pytest.fixture(scope="module")
def abdor(shared_data, tmp_path_factory):
    from ami3.pipeline import build_pipeline

    d = shared_data / "jwst-1093"
    sci = sorted(d.glob("corr_jw01093012001_0310[234]_00001_nis_calints.fits"))
    cal = sorted(d.glob("corr_jw01093015001_0310[234]_00001_nis_calints.fits"))
    if len(sci) != 3 or len(cal) != 3:
        pytest.skip("program-1093 AB Dor / HD 37093 calints not all present")
    out = tmp_path_factory.mktemp("abdor")
    pipe = build_pipeline({"output_dir": str(out),
                           "steps": {"calibrate": {"save_results": True}}})
    pipe.run_inputs(sci, cal, progress=False)
    return sorted(out.glob("corr_jw01093012001_*_caloi.fits"))  # 03102 F480M first


@pytest.mark.slow
def test_real_ab_dor_c_detected_and_joint_fit_resolves_aliases(abdor):
    """AB Dor C (~4-4.5 mag, data README) > 10 sigma in the F480M pair, the
    alias ambiguity reported there; the joint three-filter fit selects one solution."""
    from ami3.modelling import FitOptions, fit_companion, load_fitdata

    datas = [load_fitdata(p) for p in abdor]
    assert [d.filter_name for d in datas] == ["F480M", "F430M", "F380M"]
    opts = FitOptions(observables=frozenset({"cp"}), sep_range=(50, 1000),
                      residual_search=False)
    single = fit_companion(datas[:1], opts)
    assert single.best.nsigma > 10
    joint = fit_companion(datas, opts)
    jb = joint.best
    assert np.all((jb.dmag > 4.0) & (jb.dmag < 4.6))
    assert joint.minima[1].chi2 - joint.minima[0].chi2 > 100  # aliases decisively rejected
    # in F480M alone the joint solution is one of several (near-)equal minima: aliases
    chi = np.array([m.chi2 for m in single.minima])
    near = [m for m in single.minima if np.hypot(m.dra - jb.dra_mas, m.ddec - jb.ddec_mas) < 10]
    assert near and near[0].chi2 - chi.min() < 3.0
    assert np.sum(chi - chi.min() < 3.0) >= 2


ABDOR_C = (328.0, 280.5)  # sep mas, PA deg (data README, the three filters jointly)


def _is_c(dra: float, ddec: float) -> bool:
    from ami3.instrument.orientation import sep_pa_to_radec

    c = sep_pa_to_radec(*ABDOR_C)
    return bool(np.hypot(dra - c[0], ddec - c[1]) < 30.0)


@pytest.mark.slow
def test_real_ab_dor_one_file_says_ambiguous_and_lists_c(abdor, tmp_path, capsys):
    """One F480M AB Dor file, default ``ami3 fit``: splodge-centre observables put ~1
    arcsec lattice equivalents level with AB Dor C, so the headline, the JSON and the
    plot say ambiguous, C is among the listed positions, and no significance is given
    to one position; the three filters fitted together decide for C."""
    import json

    from ami3.cli import main
    from ami3.modelling import FitOptions, fit_companion, load_fitdata
    from ami3.modelling.plots import chi2_map_figure
    from ami3.modelling.products import result_dict

    assert main(["fit", str(abdor[0]), "--output-dir", str(tmp_path), "--name", "f"]) == 0
    out = json.loads((tmp_path / "f_fit.json").read_text())
    printed = capsys.readouterr().out
    assert out["ambiguous"] is True and out["nsigma"] is None
    assert all(m["nsigma"] is None for m in out["minima"])
    assert printed.startswith("ambiguous: the data cannot decide")
    cands = [out] + [a for a in out["alternatives"] if a["delta_chi2_scaled"] < 25]
    assert any(_is_c(c["dra_mas"], c["ddec_mas"]) for c in cands)
    c_line = [ln for ln in printed.splitlines() if "sep 32" in ln and "PA 280." in ln]
    assert c_line and " sigma" not in printed.split("wrote")[0]
    assert sum(a["lattice_equivalent"] for a in out["alternatives"]) >= 6
    assert (tmp_path / "f_chi2map.png").stat().st_size > 0

    opts = FitOptions(residual_search=False)
    single = fit_companion([load_fitdata(abdor[0])], opts)
    assert chi2_map_figure(single).axes[0].get_title().startswith("AMBIGUOUS")
    joint = fit_companion([load_fitdata(p) for p in abdor], opts)
    assert not joint.ambiguous and _is_c(joint.best.dra_mas, joint.best.ddec_mas)
    assert all(a.dchi2_scaled >= 25 for a in joint.alternatives)
    d = result_dict(joint)
    assert d["ambiguous"] is False and d["nsigma"] > 10
    assert not chi2_map_figure(joint).axes[0].get_title().startswith("AMBIGUOUS")


# -------------------------------------------------- simulated binaries and single stars
def _simulate_and_reduce(out, sci_params: dict, *, photons: float, nints: int, seed: int):
    """One science exposure and its own calibrator (same visit) through the pipeline;
    returns the paths of the calibrated and the uncalibrated science products."""
    from ami3.pipeline import build_pipeline
    from ami3.simulate import SimParams, simulate_exposure

    common = dict(filter="F480M", nints=nints, photons=photons, visit_seed=seed,
                  piston_rms_nm=10.0, roll_deg=11.0, offset_px=(0.2, -0.1))
    cal, sci = out / "cal_calints.fits", out / "sci_calints.fits"
    simulate_exposure(SimParams(scene="point", seed=seed + 1, is_psf=True, target_name="C",
                                **common)).write(cal)
    simulate_exposure(SimParams(seed=seed + 2, target_name="S", **sci_params,
                                **common)).write(sci)
    quiet = {a: {"save_results": False} for a in ("badpix", "crop", "extract")}
    res = build_pipeline({"output_dir": str(out / "prod"), "steps": quiet}).run_inputs(
        [sci], [cal], progress=False)
    assert not res.failed, res.failed
    return out / "prod" / "sci_caloi.fits", out / "prod" / "sci_oi.fits"


@pytest.mark.slow
def test_single_star_errors_and_limit_at_the_photon_floor(tmp_path):
    """A single star at 1e7 photons x 100 integrations, one realisation: the closure-phase errors
    sit at (or just above) the facts-page floor, the search finds nothing above 3 sigma,
    and the Absil 3-sigma CP limit at 200 mas is within 0.5 mag of the photon-noise
    estimate of ``floor`` (formula + mask geometry, no fitting code)."""
    from ami3.datamodels.oifits import read_oifits
    from ami3.modelling import (
        FitOptions,
        detection_limits,
        fit_companion,
        load_fitdata,
        make_grid,
        make_terms,
    )
    from ami3.modelling.floor import photon_noise_limit, sigma_cp_photon

    caloi, oi = _simulate_and_reduce(tmp_path, {"scene": "point"}, photons=1e7, nints=100,
                                     seed=600)
    floor = np.rad2deg(sigma_cp_photon(1e9))

    def err(p):
        return float(np.median(np.asarray(read_oifits(p).t3[0]["T3PHIERR"], float)))

    assert 1.0 < err(oi) / floor < 1.25  # science exposure alone (measured 1.09)
    assert 1.0 < err(caloi) / (np.sqrt(2) * floor) < 1.25  # minus an equal calibrator
    data = load_fitdata(caloi)
    assert fit_companion([data], FitOptions(residual_search=False)).best.nsigma < 3
    terms = make_terms([data], {"cp"})
    r = detection_limits(terms, make_grid(terms, sep_range=(185, 215), step=5.0),
                         ndof=terms[0].whitener.ndof, chi2_base=terms[0].chi2_base())
    lim = r.dmag(np.nanmedian(r.absil_map[0]))
    est = photon_noise_limit(200.0, photons=1e9, calibrator_photons=1e9, wave=4.817e-6,
                             rel_band=0.063).dmag_median
    assert abs(lim - est) < 0.5, f"Absil {lim:.2f} mag vs photon-noise estimate {est:.2f}"


@pytest.mark.slow
def test_bright_binary_unbiased_through_the_window(tmp_path):
    """The dmag-3 binary at 300 mas with 40x more photons than 1e7 x 100 (errors then
    ~20x below its ~0.07 mas and ~0.001 mag): the fit is unbiased at the 1e-4 level only
    with the extraction window's per-baseline response and photocentre centring modelled
    (the scalar attenuation alone gave -0.09 mas and -0.0015 mag)."""
    from ami3.modelling import FitOptions, fit_companion, load_fitdata

    sep, pa, dmag = 300.0, 250.0, 3.0
    caloi, _ = _simulate_and_reduce(tmp_path, {"scene": "binary", "sep_mas": sep,
                                               "pa_deg": pa, "dmag": dmag},
                                    photons=1e11, nints=4, seed=700)
    x, y = sep * np.sin(np.deg2rad(pa)), sep * np.cos(np.deg2rad(pa))
    b = fit_companion([load_fitdata(caloi)], FitOptions(
        box=(x - 150, x + 150, y - 150, y + 150), residual_search=False)).best
    assert abs(b.sep_mas - sep) < 0.06
    assert abs((b.pa_deg - pa + 180) % 360 - 180) < 0.01
    assert abs(b.dmag[0] - dmag) < 5e-4
