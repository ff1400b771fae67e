"""Search, errors, significance and aliases on synthetic NIRISS-like data whose truth is
the brute-force model of test_modelling_util (simulator input)."""

from __future__ import annotations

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
    assert r.ndof == 36
    assert 0 <= b.pa_deg < 360


def test_one_sigma_intervals_are_honest():
    """Coverage of the reported 1-sigma intervals over 40 noise realisations."""
    rng = np.random.default_rng(11)
    dra, ddec = sep_pa_to_radec(SEP, PA)
    box = (dra - 60, dra + 60, ddec - 60, ddec + 60)
    hits = {"sep": 0, "pa": 0, "dmag": 0}
    n = 40
    for _ in range(n):
        r = fit_companion([_data(rng, _truth())],
                          FitOptions(box=box, step=12.0, nrefine=2, residual_search=False))
        b = r.best
        hits["sep"] += abs(b.sep_mas - SEP) < b.sep_err
        hits["pa"] += abs((b.pa_deg - PA + 180) % 360 - 180) < b.pa_err
        hits["dmag"] += abs(b.dmag[0] - DMAG) < b.dmag_err[0]
    cover = {k: v / n for k, v in hits.items()}
    assert all(0.55 <= c <= 0.80 for c in cover.values()), cover
    pooled = sum(hits.values()) / (3 * n)
    assert 0.58 <= pooled <= 0.78, cover


def test_single_star_gives_no_false_detections():
    rng = np.random.default_rng(12)
    sig = []
    for _ in range(30):
        r = fit_companion([_data(rng, [])],
                          FitOptions(sep_range=(60, 800), nrefine=3, residual_search=False))
        sig.append(r.best.nsigma)
    sig = np.array(sig)
    assert np.mean(sig > 3) <= 0.05, np.round(sig, 2)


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
    assert r1.ndof == r2.ndof == 36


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
