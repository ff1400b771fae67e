"""Issue 7 checks through the real pipeline: simulated NIRISS binaries (simulator ->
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
    """Check 4: AB Dor C (~4-4.5 mag, data README) > 10 sigma in the F480M pair, the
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
