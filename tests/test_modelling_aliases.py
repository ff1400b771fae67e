"""Alias lattice of the NIRISS mask and honest verdicts on competing companion positions:
constructed lattices, and simulated exposures through the whole pipeline (simulator ->
badpix -> crop -> extract -> clip -> calibrate -> fit)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ami3.instrument.mask import HOLE_CENTRES_M, baseline_pairs
from ami3.instrument.orientation import sep_pa_to_radec
from ami3.modelling.aliases import Alternative, is_ambiguous, lattice_vectors

MAS = np.pi / 180 / 3.6e6


def _mask_baselines(rot_deg: float = 0.0) -> np.ndarray:
    b = np.array([HOLE_CENTRES_M[n] - HOLE_CENTRES_M[m] for m, n in baseline_pairs()])
    t = np.deg2rad(rot_deg)
    return b @ np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]]).T


@pytest.mark.parametrize("rot", [0.0, 23.0, 131.5])
def test_lattice_of_the_mask_is_hexagonal_with_spacing_lambda_over_1p14_m(rot):
    """ami-facts: x multiples of 1.14315 m, y of 0.66 m -> hexagonal dual lattice of
    spacing lambda / 1.14315 m; the next shells are sqrt(3) and 2 times it."""
    wave = 4.3e-6
    b = _mask_baselines(rot)
    a = wave / 1.14315 / MAS
    vec = lattice_vectors(b[:, 0], b[:, 1], wave, 2.05 * a)
    r = np.hypot(*vec.T)
    assert np.allclose(r[:6], a, rtol=1e-4)
    assert np.allclose(r[6:12], np.sqrt(3) * a, rtol=1e-4)
    assert np.allclose(r[12:18], 2 * a, rtol=1e-4) and len(r) == 18
    six = np.exp(6j * np.arctan2(vec[:6, 1], vec[:6, 0]))
    # six directions 60 degrees apart; every baseline moves by whole turns (the hole
    # table is a lattice to its rounding: 2.28631 m = 2 x 1.14315 m to 1e-5 m)
    assert np.allclose(six, six[0], atol=1e-4)
    turns = vec @ b.T * MAS / wave
    assert np.allclose(turns, np.rint(turns), atol=1e-3)


def test_incommensurate_baselines_have_no_alias():
    rng = np.random.default_rng(3)
    b = rng.uniform(-40, 40, (6, 2))  # a long-baseline array
    assert lattice_vectors(b[:, 0], b[:, 1], 1.6e-6, 200.0).shape == (0, 2)


def test_verdict_rule():
    alt = [Alternative(1.0, 2.0, np.array([0.1]), 130.0, 30.0, 26.0, True)]
    assert not is_ambiguous(10.5, alt)
    assert is_ambiguous(9.9, alt)  # below 10 sigma no position is the answer
    alt.append(Alternative(5.0, 2.0, np.array([0.1]), 120.0, 30.0, 24.0, True))
    assert is_ambiguous(50.0, alt)


# ----------------------------------------------------------------- simulated exposures
def _reduce(out, sep, pa, dmag, *, seed=1, extract=None, filt="F480M"):
    from ami3.pipeline import build_pipeline
    from ami3.simulate import SimParams, simulate_exposure

    out.mkdir(parents=True, exist_ok=True)
    common = dict(filter=filt, nints=10, photons=1e7, visit_seed=7, piston_rms_nm=10.0,
                  roll_deg=120.0)
    cal = out / "jw09999002001_01101_00001_nis_calints.fits"
    sci = out / "jw09999001001_01101_00001_nis_calints.fits"
    simulate_exposure(SimParams(scene="point", seed=seed + 1, target_name="C", is_psf=True,
                                **common)).write(cal)
    simulate_exposure(SimParams(scene="binary", sep_mas=sep, pa_deg=pa, dmag=dmag,
                                seed=seed, target_name="B", **common)).write(sci)
    steps = {"calibrate": {"save_results": True}}
    if extract:
        steps["extract"] = extract
    build_pipeline({"output_dir": str(out / "prod"), "steps": steps}).run_inputs(
        [sci], [cal], progress=False)
    return out / "prod" / "jw09999001001_01101_00001_nis_caloi.fits"


def _fit_cli(caloi, tmp_path, capsys):
    from ami3.cli import main

    assert main(["fit", str(caloi), "--output-dir", str(tmp_path), "--name", "f"]) == 0
    return json.loads((tmp_path / "f_fit.json").read_text()), capsys.readouterr().out


def _near(a, dra, ddec, tol=15.0):
    return np.hypot(a["dra_mas"] - dra, a["ddec_mas"] - ddec) < tol


@pytest.mark.slow
def test_faint_companion_near_lambda_over_d_is_ambiguous_not_wrong(tmp_path, capsys):
    """dmag 5 at 150 mas, one F480M exposure, default dft extraction: the splodge-centre
    observables put ~1 arcsec lattice equivalents as low as the truth (one of them
    lowest), so the answer is 'ambiguous' and the truth is among the candidates."""
    caloi = _reduce(tmp_path / "sim", 150.0, 45.0, 5.0)
    out, printed = _fit_cli(caloi, tmp_path, capsys)
    dra, ddec = sep_pa_to_radec(150.0, 45.0)
    assert out["ambiguous"] is True and out["nsigma"] is None
    assert printed.startswith("ambiguous: the data cannot decide")
    cands = [out] + [a for a in out["alternatives"] if a["delta_chi2_scaled"] < 25]
    assert any(_near(c, dra, ddec) for c in cands), "the truth must be a candidate"
    lat = [a for a in out["alternatives"] if a["lattice_equivalent"]]
    assert len(lat) >= 6  # every lattice equivalent in the field, each with its delta chi2
    for a in out["alternatives"]:
        assert {"sep_mas", "pa_deg", "flux_ratio", "dmag", "delta_chi2"} <= a.keys()
    assert (tmp_path / "f_chi2map.png").stat().st_size > 0


@pytest.mark.slow
def test_bright_companion_never_wrong_and_scaled_samples_decide(tmp_path, capsys):
    """dmag 2 at 420 mas, one F480M exposure. Splodge-centre samples (default dft) are
    lattice-periodic: the fit is right or says ambiguous with the truth listed. The same
    exposure also sampled at 0.95 and 1.05 times each splodge's centre frequency (the
    mask scale: triangles still close) and fitted with it breaks the lattice: decided,
    right, every alternative >= 25 (scaled) behind."""
    from ami3.modelling import FitOptions, fit_companion, load_fitdata

    caloi = _reduce(tmp_path / "sim", 420.0, 300.0, 2.0, seed=5)
    out, printed = _fit_cli(caloi, tmp_path, capsys)
    dra, ddec = sep_pa_to_radec(420.0, 300.0)
    cands = [out] + [a for a in out["alternatives"] if a["delta_chi2_scaled"] < 25]
    assert any(_near(c, dra, ddec) for c in (cands if out["ambiguous"] else [out])), printed
    scaled = [_reduce(tmp_path / f"s{s}", 420.0, 300.0, 2.0, seed=5, extract={"scale": s})
              for s in (0.95, 1.05)]
    r = fit_companion([load_fitdata(p) for p in (scaled[0], caloi, scaled[1])],
                      FitOptions(residual_search=False))
    assert not r.ambiguous and r.best.nsigma >= 10
    assert np.hypot(r.best.dra_mas - dra, r.best.ddec_mas - ddec) < 5.0
    assert all(a.dchi2_scaled >= 25 for a in r.alternatives)


@pytest.mark.slow
def test_companion_at_the_alias_distance_is_still_found(tmp_path, capsys):
    """A true companion one lattice spacing out (~869 mas in F480M, dmag 3): the default
    search reaches it, and it is the answer or one of the candidates, never lost."""
    sep = 4.817e-6 / 1.14315 / MAS
    caloi = _reduce(tmp_path / "sim", sep, 200.0, 3.0, seed=9)
    out, _ = _fit_cli(caloi, tmp_path, capsys)
    dra, ddec = sep_pa_to_radec(sep, 200.0)
    if out["ambiguous"]:
        cands = [out] + [a for a in out["alternatives"] if a["delta_chi2_scaled"] < 25]
        assert any(_near(c, dra, ddec) for c in cands)
    else:
        assert _near(out, dra, ddec, 5.0)
