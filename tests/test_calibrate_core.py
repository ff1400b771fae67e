"""Calibration arithmetic (ami3.core.calibration) against analytic truth.

Synthetic exposures: a point source seen through a fixed instrumental transfer (closure
phase offsets, V2 transfer) with Gaussian noise of known covariance; closure-phase noise
comes from independent baseline-phase noise (so the 35 closure phases are correlated
through the closure operator) plus a small independent part.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import pytest

from ami3.core.calibration import (
    Measured,
    ObservableSet,
    apply_calibration,
    calibrate,
    combine_calibrators,
    find_discrepant,
    wrap_phase,
)
from ami3.instrument.mask import closure_phase_operator

NBL, NTRI = 21, 35
OP = closure_phase_operator()
#: Instrumental (transfer) closure phases, rad, and V2 transfer shared by all exposures.
CP_TRANSFER = np.deg2rad(np.linspace(-3.0, 3.0, NTRI))
V2_TRANSFER = np.linspace(0.35, 0.9, NBL)


@dataclass
class NoiseModel:
    """Baseline-phase sigmas (nbl,) rad, triangle-only sigma rad, V2 relative sigma."""

    phase_sigma: np.ndarray
    tri_sigma: float
    v2_rel: float

    @property
    def cp_cov(self) -> np.ndarray:
        return (OP * self.phase_sigma**2) @ OP.T + np.eye(NTRI) * self.tri_sigma**2


def exposure(rng, noise: NoiseModel, *, cp_true=0.0, v2_true=1.0, cp_sys=None) -> ObservableSet:
    """One synthetic exposure of a source with closure phases cp_true and V2 v2_true."""
    cov = noise.cp_cov
    cp = CP_TRANSFER + cp_true + np.linalg.cholesky(cov) @ rng.standard_normal(NTRI)
    if cp_sys is not None:
        cp = cp + cp_sys
    v2_mean = V2_TRANSFER * v2_true
    v2_err = noise.v2_rel * v2_mean
    v2 = v2_mean + v2_err * rng.standard_normal(NBL)
    return ObservableSet(v2=Measured(v2, v2_err),
                         cp=Measured(wrap_phase(cp), np.sqrt(np.diag(cov)), cov))


def cp_chi2(m: Measured, truth=0.0) -> float:
    d = wrap_phase(m.value - truth)
    return float(d @ np.linalg.solve(m.cov, d))


QUIET = NoiseModel(np.deg2rad(np.full(NBL, 0.5)), np.deg2rad(0.1), 0.01)


def test_point_source_by_point_source_chi2_is_one():
    """One calibrator: reduced chi2 of CP (full covariance) and V2 near 1 over 300 seeds."""
    noisy = NoiseModel(np.deg2rad(np.linspace(0.3, 1.2, NBL)), np.deg2rad(0.2), 0.02)
    rcp, rv2, cps, v2s = [], [], [], []
    for seed in range(300):
        rng = np.random.default_rng(seed)
        target, cal = exposure(rng, noisy), exposure(rng, QUIET)
        out = calibrate(target, [cal]).observables
        rcp.append(cp_chi2(out.cp) / NTRI)
        rv2.append(np.mean(((out.v2.value - 1.0) / out.v2.err) ** 2))
        cps.append(out.cp.value)
        v2s.append(out.v2.value)
    # sd of the mean reduced chi2 is sqrt(2 / (35 * 300)) = 0.014
    assert abs(np.mean(rcp) - 1.0) < 0.06
    assert abs(np.mean(rv2) - 1.0) < 0.08
    # CP consistent with 0 and V2 with 1 on average (bias below 3 standard errors)
    sem_cp = np.std(cps, axis=0) / np.sqrt(len(cps))
    assert np.all(np.abs(np.mean(cps, axis=0)) < 4 * sem_cp)
    assert abs(np.mean(v2s) - 1.0) < 3 * np.std(v2s) / np.sqrt(np.size(v2s))


def test_two_calibrators_covariance_is_exact():
    """Two calibrators of different, triangle-dependent noise: weights vary per element and
    the propagated covariance still gives a reduced chi2 of 1 (scatter term off)."""
    a = NoiseModel(np.deg2rad(np.linspace(0.2, 1.5, NBL)), np.deg2rad(0.1), 0.01)
    b = NoiseModel(np.deg2rad(np.linspace(1.5, 0.2, NBL)), np.deg2rad(0.1), 0.03)
    r = []
    for seed in range(300):
        rng = np.random.default_rng(1000 + seed)
        target, c1, c2 = exposure(rng, QUIET), exposure(rng, a), exposure(rng, b)
        res = calibrate(target, [c1, c2], scatter="none")
        w = res.combined["cp"].weights
        r.append(cp_chi2(res.observables.cp) / NTRI)
    assert np.ptp(w[0]) > 0.3  # the weights really differ between triangles
    assert abs(np.mean(r) - 1.0) < 0.06


def test_inverse_variance_weights_match_analytic_formula():
    c = np.array([[0.10, -0.3, 2.0], [0.16, 0.5, 1.0]])
    s = np.array([[0.02, 0.1, 0.5], [0.04, 0.1, 0.25]])
    comb = combine_calibrators(c, s, kind="ratio", scatter="element")
    w = 1 / s**2
    np.testing.assert_allclose(comb.value, (w * c).sum(0) / w.sum(0), rtol=1e-12)
    np.testing.assert_allclose(comb.var_stat, 1 / w.sum(0), rtol=1e-12)
    # two calibrators: tau2 = max(0, ((c1 - c2)^2 - s1^2 - s2^2) / 2)
    tau2 = np.maximum(0, ((c[0] - c[1]) ** 2 - s[0] ** 2 - s[1] ** 2) / 2)
    np.testing.assert_allclose(comb.tau2, tau2, rtol=1e-12, atol=1e-15)
    assert comb.tau2[0] > 0 and comb.tau2[1] > 0
    # calibrated ratio: var = (s_t^2 + r^2 (1/S1 + tau2 (1 + sum W^2))) / c^2
    t, st = np.array([0.05, 0.4, 1.5]), np.array([0.01, 0.02, 0.1])
    out = apply_calibration(Measured(t, st), comb, kind="ratio")
    cbar = comb.value
    r = t / cbar
    sw2 = ((w / w.sum(0)) ** 2).sum(0)
    var = (st**2 + r**2 * (1 / w.sum(0) + tau2 * (1 + sw2))) / cbar**2
    np.testing.assert_allclose(out.value, r, rtol=1e-12)
    np.testing.assert_allclose(out.err, np.sqrt(var), rtol=1e-12)
    # phase: var = s_t^2 + 1/S1 + tau2 (1 + sum W^2); no scatter: s_t^2 + 1/S1
    comb0 = combine_calibrators(c, s, kind="phase", scatter="none")
    out0 = apply_calibration(Measured(t, st), comb0, kind="phase")
    np.testing.assert_allclose(out0.err, np.sqrt(st**2 + 1 / w.sum(0)), rtol=1e-12)
    np.testing.assert_allclose(out0.value, t - (w * c).sum(0) / w.sum(0), atol=1e-12)


def test_phase_combination_wraps():
    c = np.deg2rad(np.array([[179.0], [-179.0]]))
    comb = combine_calibrators(c, np.full((2, 1), 0.01), kind="phase")
    assert abs(abs(np.rad2deg(comb.value[0])) - 180.0) < 1e-9
    out = apply_calibration(Measured(np.deg2rad([-178.0]), [0.01]), comb, kind="phase")
    np.testing.assert_allclose(np.rad2deg(out.value), [2.0], atol=1e-9)


def test_bad_values_get_no_weight():
    c = np.array([[1.0, np.nan], [3.0, 5.0]])
    s = np.array([[1.0, 1.0], [1.0, 0.0]])  # cal 2, element 1: zero error -> unusable
    comb = combine_calibrators(c, s, kind="ratio", scatter="none")
    np.testing.assert_allclose(comb.value[0], 2.0)
    assert np.isnan(comb.value[1])


def test_pooled_scatter_matches_analytic_formula():
    """Two calibrators with equal errors sigma: pooled tau2 = mean(d^2) / 2 - sigma^2."""
    rng = np.random.default_rng(11)
    d = rng.normal(0.0, 0.3, 35)
    c = np.stack([np.zeros(35), d])
    sigma = 0.05
    comb = combine_calibrators(c, np.full((2, 35), sigma), kind="phase")
    np.testing.assert_allclose(comb.tau2, np.mean(d**2) / 2 - sigma**2, rtol=1e-12)
    # ratio: pooled in relative terms, tau2_k = tau2_rel * cbar_k^2
    v = np.stack([np.full(35, 0.5), 0.5 * (1 + d)])
    comb = combine_calibrators(v, 0.5 * np.full((2, 35), sigma), kind="ratio")
    cbar = 0.5 * (1 + d / 2)
    rel = np.sum((0.5 * d) ** 2 / 2 / (0.5 * sigma) ** 2 - 1) / np.sum(cbar**2 / (0.5 * sigma) ** 2)
    np.testing.assert_allclose(comb.tau2, rel * cbar**2, rtol=1e-12)


def test_scatter_term_makes_errors_honest():
    """Every exposure (target too) carries an extra systematic (CP: sd 1.5 deg = 3 sigma;
    V2: 3 % relative): the pooled scatter term gives a reduced chi2 of ~1, none far more."""
    tau_cp, tau_v2 = np.deg2rad(1.5), 0.03
    noise = NoiseModel(np.zeros(NBL), np.deg2rad(0.5), 0.01)
    red = {"pooled": [], "element": [], "none": []}
    red_v2 = []
    for seed in range(150):
        rng = np.random.default_rng(5000 + seed)

        def one():
            e = exposure(rng, noise, cp_sys=tau_cp * rng.standard_normal(NTRI))
            v2 = Measured(e.v2.value * (1 + tau_v2 * rng.standard_normal(NBL)), e.v2.err)
            return ObservableSet(v2=v2, cp=e.cp)

        target, cals = one(), [one() for _ in range(5)]
        for mode, store in red.items():
            out = calibrate(target, cals, scatter=mode).observables
            store.append(np.mean((wrap_phase(out.cp.value) / out.cp.err) ** 2))
            if mode == "pooled":
                red_v2.append(np.mean(((out.v2.value - 1) / out.v2.err) ** 2))
    assert 0.85 < np.mean(red["pooled"]) < 1.15
    assert 0.85 < np.mean(red_v2) < 1.2
    assert np.mean(red["element"]) > 1.2  # few-calibrator noise of a per-element estimate
    assert np.mean(red["none"]) > 5.0


def test_discrepant_calibrator_is_clipped_and_logged(caplog):
    rng = np.random.default_rng(7)
    target = exposure(rng, QUIET)
    good = [exposure(rng, QUIET) for _ in range(3)]
    binary = exposure(rng, QUIET, cp_true=np.deg2rad(2.0) * np.sin(np.arange(NTRI)))
    cals = [good[0], binary, good[1], good[2]]
    with caplog.at_level(logging.WARNING, logger="ami3.core.calibration"):
        res = calibrate(target, cals, clip=True, clip_sigma=5.0)
    assert res.decision.rejected == (1,)
    assert res.decision.kept == (0, 2, 3)
    assert any("calibrator 1 rejected" in r.getMessage() for r in caplog.records)
    ref = calibrate(target, good).observables.cp
    np.testing.assert_allclose(res.observables.cp.value, ref.value, atol=1e-12)
    # without clipping the binary calibrator biases the result
    assert not np.allclose(calibrate(target, cals).observables.cp.value, ref.value, atol=1e-3)


def test_consistent_calibrators_are_kept():
    rejected = 0
    for seed in range(30):
        rng = np.random.default_rng(900 + seed)
        d = find_discrepant([exposure(rng, QUIET) for _ in range(4)], sigma=5.0)
        rejected += len(d.rejected)
        assert np.all(np.isfinite(d.z))
    assert rejected == 0


def test_two_calibrators_cannot_be_clipped():
    rng = np.random.default_rng(3)
    cals = [exposure(rng, QUIET), exposure(rng, QUIET, cp_true=0.5)]
    d = find_discrepant(cals)
    assert d.kept == (0, 1) and d.rejected == ()


def test_measured_checks_shapes():
    with pytest.raises(ValueError, match="one shape"):
        Measured(np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="cov"):
        Measured(np.zeros(3), np.ones(3), np.eye(2))
    with pytest.raises(ValueError, match="kind"):
        combine_calibrators(np.zeros((1, 3)), np.ones((1, 3)), kind="amplitude")
    with pytest.raises(ValueError, match="at least one"):
        calibrate(ObservableSet(), [])
