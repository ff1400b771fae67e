"""Search, errors, significance and aliases on synthetic NIRISS-like data whose truth is
the brute-force model of test_modelling_util (simulator input)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_modelling_util import F430M, F480M, synthetic_oifits

from ami3.instrument.orientation import radec_to_sep_pa, sep_pa_to_radec
from ami3.modelling import FitOptions, fit_companion, fitdata_from_oifits

SEP, PA, DMAG = 150.0, 250.0, 5.0
FLUX = 10 ** (-DMAG / 2.5)


def _truth(sep=SEP, pa=PA, flux=FLUX):
    dra, ddec = sep_pa_to_radec(sep, pa)
    return [(float(dra), float(ddec), flux)]


def _data(rng, truth, filt=F480M, sigma_cp=0.25, sigma_v2=0.004, noise="baseline", **kw):
    return fitdata_from_oifits(synthetic_oifits(truth, filt=filt, sigma_v2=sigma_v2,
                                                sigma_cp_deg=sigma_cp, rng=rng, noise=noise,
                                                **kw), "syn")


def test_binary_recovered_within_errors_default_search():
    rng = np.random.default_rng(10)
    r = fit_companion([_data(rng, _truth())], FitOptions(sep_range=(40, 600)))
    b = r.best
    assert abs(b.sep_mas - SEP) < 2 * b.sep_err
    assert abs((b.pa_deg - PA + 180) % 360 - 180) < 2 * b.pa_err
    assert abs(b.dmag[0] - DMAG) < 2 * b.dmag_err[0]
    assert b.nsigma > 5
    assert r.ndof == 36 - 1  # 21 V2 + 15 independent CP, less the profiled V2 scale
    assert 0 <= b.pa_deg < 360


@pytest.mark.slow
def test_one_sigma_intervals_are_honest():
    """Coverage of the reported 1-sigma intervals over N = 200 noise realisations.

    An honest interval holds the truth with probability P = 0.683, so the number of hits
    of one parameter is Binomial(N, P): its fraction has sd sqrt(P (1 - P) / N) = 0.033,
    and each fraction must lie within 4 sd of P ([0.55, 0.81]). The three hits of one
    realisation are nearly independent (|r| < 0.06 over 1400 realisations), so their
    pooled fraction has sd sqrt(P (1 - P) / 3N) = 0.019 and must lie within 4 of those
    ([0.61, 0.76]). The four checks together fail an honest estimator with probability
    ~3e-4, whichever realisation a CPU's arithmetic draws. (1400 realisations gave 0.71,
    0.68, 0.72: the sep and dmag errors are a little conservative, well inside.)
    """
    rng = np.random.default_rng(11)
    dra, ddec = sep_pa_to_radec(SEP, PA)
    box = (dra - 60, dra + 60, ddec - 60, ddec + 60)
    hits = {"sep": 0, "pa": 0, "dmag": 0}
    n, p = 200, 0.6827
    for _ in range(n):
        r = fit_companion([_data(rng, _truth())],
                          FitOptions(box=box, step=12.0, nrefine=2, residual_search=False))
        b = r.best
        hits["sep"] += abs(b.sep_mas - SEP) < b.sep_err
        hits["pa"] += abs((b.pa_deg - PA + 180) % 360 - 180) < b.pa_err
        hits["dmag"] += abs(b.dmag[0] - DMAG) < b.dmag_err[0]
    cover = {k: v / n for k, v in hits.items()}
    sd = np.sqrt(p * (1 - p) / n)
    assert all(abs(c - p) <= 4 * sd for c in cover.values()), (cover, 4 * sd)
    pooled = sum(hits.values()) / (3 * n)
    assert abs(pooled - p) <= 4 * sd / np.sqrt(3), (pooled, cover)


@pytest.mark.slow
def test_single_star_gives_no_false_detections():
    """The search significance (look-elsewhere corrected) of single stars stays below
    3 sigma in >= 95 % of cases. The local one (chi2(3) at the best of the whole grid)
    does so only while the absolute V2 level ties all positions together: with the V2
    scale profiled the positions are more independent (N_eff ~11 instead of ~3), and
    the best of them is locally above 3 sigma in ~13 % of cases, as the trials predict."""
    rng = np.random.default_rng(12)
    sig, sig_global, sig_abs = [], [], []
    for _ in range(30):
        d = _data(rng, [])
        opts = FitOptions(sep_range=(60, 800), nrefine=3, residual_search=False)
        r = fit_companion([d], opts)
        sig.append(r.best.nsigma)
        sig_global.append(r.best.nsigma_global)
        sig_abs.append(fit_companion([d], replace(opts, v2_scale=False)).best.nsigma)
    sig_global, sig_abs = np.array(sig_global), np.array(sig_abs)
    assert np.mean(sig_global > 3) <= 0.05, np.round(sig_global, 2)
    assert np.mean(sig_abs > 3) <= 0.05, np.round(sig_abs, 2)
    assert np.all(np.array(sig) >= sig_global - 1e-9)


def _alias_offsets(wave):
    """Hexagonal alias lattice vectors (mas) of the NIRISS holes (ami-facts)."""
    a = wave / 1.14315 / (np.pi / 180 / 3.6e6)
    return [np.array([a, 0.0]), np.array([a / 2, a * np.sqrt(3) / 2]),
            np.array([-a / 2, a * np.sqrt(3) / 2])]


def test_single_wavelength_cp_fit_lists_aliases_and_joint_fit_picks_truth():
    rng = np.random.default_rng(13)
    truth = _truth(200.0, 60.0, 10 ** (-3 / 2.5))
    mono480 = (F480M[0], 1e-6 * F480M[0])
    mono430 = (F430M[0], 1e-6 * F430M[0])
    d480 = _data(rng, truth, filt=mono480, sigma_cp=0.3)
    opts = FitOptions(observables=frozenset({"cp"}), sep_range=(60, 1300), nrefine=20,
                      residual_search=False)
    r = fit_companion([d480], opts)
    t = np.array(truth[0][:2])
    pos = np.array([[m.dra, m.ddec] for m in r.minima])
    chi = np.array([m.chi2 for m in r.minima])
    near_truth = np.hypot(*(pos - t).T) < 15
    assert near_truth.any()
    aliases = [t + s * v for v in _alias_offsets(mono480[0]) for s in (1, -1)]
    aliases = [a for a in aliases if 80 < np.hypot(*a) < 1250]
    found = [np.flatnonzero(np.hypot(*(pos - a).T) < 15) for a in aliases]
    assert all(f.size for f in found), "every in-field alias must be listed"
    c_truth = chi[near_truth].min()
    assert all(abs(chi[f].min() - c_truth) < 3.0 for f in found)  # degenerate in one filter
    # joint fit over two filters: one position, one flux per filter -> the truth wins
    d430 = _data(rng, truth, filt=mono430, sigma_cp=0.3)
    rj = fit_companion([d480, d430], opts)
    assert np.hypot(rj.best.dra_mas - t[0], rj.best.ddec_mas - t[1]) < 5
    others = [m for m in rj.minima[1:] if np.hypot(m.dra - t[0], m.ddec - t[1]) > 30]
    assert min(m.chi2 for m in others) - rj.minima[0].chi2 > 25
    assert rj.best.flux_ratio.shape == (2,)


def test_oi_corr_is_used_when_present():
    """Same noise, errors from OI_CORR vs the baseline model: identical statistics."""
    d1 = _data(np.random.default_rng(14), _truth(), write_corr=True)
    d2 = _data(np.random.default_rng(14), _truth(), write_corr=False)
    assert d1.corr is not None and d2.corr is None
    box = (*(sep_pa_to_radec(SEP, PA)[0] + np.array([-40, 40])),
           *(sep_pa_to_radec(SEP, PA)[1] + np.array([-40, 40])))
    o = FitOptions(box=box, step=10.0, nrefine=1, residual_search=False)
    r1, r2 = fit_companion([d1], o), fit_companion([d2], o)
    assert r1.best.chi2 == pytest.approx(r2.best.chi2, rel=1e-6)
    assert r1.ndof == r2.ndof == 36 - 1  # less the profiled V2 scale


def test_v2_calibration_scale_is_profiled_exactly():
    """A common V2 calibration factor (transfer-function drift) changes nothing with the
    profiled scale; without it the fit sees it; the profiled chi2 is the minimum over the
    factor of the plain chi2."""
    from scipy.optimize import minimize_scalar

    from ami3.modelling import make_terms

    d = _data(np.random.default_rng(16), _truth())
    off = replace(d, v2=d.v2 * 1.02, v2_err=d.v2_err * 1.02)
    dra, ddec = sep_pa_to_radec(SEP, PA)
    o = FitOptions(box=(dra - 40, dra + 40, ddec - 40, ddec + 40), step=10.0, nrefine=1,
                   residual_search=False)
    r1, r2 = fit_companion([d], o), fit_companion([off], o)
    assert r2.best.chi2 == pytest.approx(r1.best.chi2, rel=1e-6)
    assert r2.best.flux_ratio == pytest.approx(r1.best.flux_ratio, rel=1e-5)
    assert r2.best.dmag_err == pytest.approx(r1.best.dmag_err, rel=1e-5)
    r3 = fit_companion([off], replace(o, v2_scale=False))
    assert r3.best.chi2 > r2.best.chi2 + 100  # 2 % of V2 with errors ~0.4 %
    (t1,), (t0,) = make_terms([off]), make_terms([off], v2_scale=False)
    b = r2.best
    vis = t1.model.scene(t1.base, np.array([b.dra_mas]), np.array([b.ddec_mas]),
                         np.array([b.flux_ratio[0]]))
    v2m, cpm = t1.model.split(vis)

    def plain(s: float) -> float:
        return float(np.sum(t0.whitener.whiten(t0.residual(s * v2m, cpm)) ** 2))

    best = minimize_scalar(plain, bounds=(0.9, 1.1), method="bounded",
                           options={"xatol": 1e-10})
    assert float(np.sum(t1.whitened(vis) ** 2)) == pytest.approx(best.fun, rel=1e-8)
    assert float(np.ravel(t1.profiled(vis).scale)[0]) == pytest.approx(best.x, abs=1e-7)
    assert t1.ndof == t0.ndof - 1


def test_second_companion_found_by_residual_search():
    rng = np.random.default_rng(15)
    a = _truth(150.0, 250.0, 0.05)[0]
    b = _truth(280.0, 40.0, 0.02)[0]  # F480M aliases (869 mas lattice) lie beyond 500 mas
    r = fit_companion([_data(rng, [a, b], sigma_cp=0.2)], FitOptions(sep_range=(60, 400)))
    # the one-companion fit is pulled by the unmodelled second companion: loose check
    assert r.best.sep_mas == pytest.approx(150.0, abs=12)
    assert r.second.sep_mas == pytest.approx(280.0, abs=3 * r.second.sep_err + 1)
    assert r.second.pa_deg == pytest.approx(40.0, abs=3 * r.second.pa_err + 0.5)
    assert r.second.nsigma > 5


def test_mcmc_and_limits_run_and_agree_with_least_squares():
    rng = np.random.default_rng(16)
    r = fit_companion([_data(rng, _truth())],
                      FitOptions(sep_range=(60, 500), mcmc=True, mcmc_steps=400, limits=True,
                                 residual_search=False))
    mc = r.mcmc
    sep_med = mc.median[mc.derived_names.index("sep_mas")]
    assert abs(sep_med - r.best.sep_mas) < r.best.sep_err
    width = mc.hi[0] - mc.lo[0]
    assert 0.5 < width / (2 * r.best.sep_err) < 2.0
    assert np.all(np.isfinite(mc.tau))
    lim = r.limits
    dm = lim.dmag(lim.absil_curve[0])
    assert np.nanmedian(dm) > DMAG  # dmag 5 companion detected: limits deeper than it
    inj = lim.dmag(lim.injection_curve[0])
    assert np.nanmedian(np.abs(inj - dm)) < 1.0
    sep, _ = radec_to_sep_pa(1.0, 1.0)
    assert sep > 0


def test_fit_step_recovers_the_binary_and_writes_its_products(tmp_path):
    """The pipeline's ``fit`` step on a calibrated (synthetic) product: the simulated
    companion within 3 sigma, and its JSON and chi2-map products written."""
    import json

    from ami3.steps.fit import FitStep

    dra, ddec = sep_pa_to_radec(SEP, PA)
    oif = synthetic_oifits(_truth(), sigma_v2=0.004, sigma_cp_deg=0.25,
                           rng=np.random.default_rng(14), noise="baseline")
    step = FitStep(skip=False, output_dir=str(tmp_path), observables="cp",
                   search_box=[dra - 60, dra + 60, ddec - 60, ddec + 60], step=12.0)
    b = step.run(oif).best
    assert abs(b.sep_mas - SEP) < 3 * b.sep_err and abs(b.dmag[0] - DMAG) < 3 * b.dmag_err[0]
    written = sorted(p.name for p in tmp_path.iterdir())
    assert [n.split("_", 1)[-1] for n in written] == ["chi2map.png", "fit.json"], written
    saved = json.loads(next(tmp_path.glob("*_fit.json")).read_text())
    assert saved["sep_mas"] == pytest.approx(b.sep_mas) and saved["observables"] == ["cp"]
