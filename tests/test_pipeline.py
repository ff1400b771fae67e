"""Calibrated products against the simulator's truth (point source, binaries, defects) and
the ``ami3 run`` contract, through the whole pipeline.

Every exposure is simulated (``ami3.simulate``), written as calints and run through
badpix -> crop -> extract -> clip -> calibrate (``build_pipeline(...).run_inputs`` or
``ami3 run``); the calibrated products are read back from the ``*_caloi.fits`` files and
compared with the simulator's truth: a point source (CP = 0, V2 = 1) and a binary whose
closure phases are written here from first principles (``binary_cp_deg``), seen through the
extraction's documented image-plane window (``windowed_binary_cp_deg``).

The window. The extract step multiplies each image by a super-Gaussian window centred on
the measured PSF centre (radius and order in the AMI3W* header cards). An off-axis
companion is weighted less than the primary (to first order by int w(x + r) P(x) dx /
int w(x) P(x) dx, P the single-hole envelope: 1.8 % at 300 mas in F480M, 0.5 % at 150
mas), so the calibrated CP are those of the analytic binary *seen through that window*.
ami3.modelling models this from the header (``FovWindow``, ``SceneModel``); the binary
tests compare with that model (``windowed_binary_cp_deg``), as any fit of these products must.
On noiseless simulations of the two binaries below, calibrated CP minus the windowed model
leave rms < 0.011 deg (300 mas / dmag 3; 0.077 deg without the window) and < 0.0003 deg
(150 mas / dmag 5), against errors of 0.025 deg at 1e7 x 100 photons.

Closure-phase chi-square. The 35 closure phases hold 15 independent ones; the test uses
those 15 with their OI_CORR covariance. That covariance is *estimated* from the
integrations (sample covariance of the bispectrum, science plus calibrator, nu =
n_sci + n_cal - 2 degrees of freedom), so with p = 15 and a few tens of integrations
d^T C^-1 d is Hotelling-inflated: E = p nu / (nu - p - 1) (1.26 for 40 + 40 frames). The
tests divide that factor out (``hotelling``).

Noise scale: the nominal 1e7 photons x 100 integrations are scaled down to 1.8e6 x 40
(14x fewer photons; calibrated CP errors ~0.10 deg); the dmag-5 binary still shows CP of
up to 1.3 deg, >10x the errors, so a wrong model (sign, orientation, wavelength) fails.

Wavefront: 30 nm rms static pistons (+5 nm tilts) per visit, and a per-exposure piston
drift of 1 nm rms ("slightly different"). The simulator's default drift (10 %, 3 nm) leaves
a real calibration error in the CP (polychromatic piston residual): for visit 5 the point
source's reduced chi2 is 2.4 with 3 nm drift and 0.5 with none, so 3 nm is not a
"consistent with 0" case at these errors - it is a calibration floor, not photon noise.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pytest

from ami3.datamodels.oifits import covariance_from_corr, read_oifits
from ami3.instrument.mask import independent_triangles
from ami3.instrument.orientation import sep_pa_to_radec
from ami3.modelling import SceneModel, fitdata_from_oifits
from ami3.pipeline import build_pipeline
from ami3.simulate import SimParams, simulate_exposure

NINTS, PHOTONS = 40, 1.8e6
VISIT = dict(filter="F480M", nints=NINTS, photons=PHOTONS, piston_rms_nm=30.0,
             tilt_rms_nm=5.0, drift_rms_nm=1.0, roll_deg=37.0, offset_px=(0.2, -0.1))
BINARIES = {"b150": (150.0, 45.0, 5.0), "b300": (300.0, 250.0, 3.0)}
REALISATIONS = 2
DEFECTS = dict(bad_pixels=6, hot_pixels=4, defect_radius_px=15.0)
IND = list(independent_triangles())
MAS = math.pi / 180.0 / 3.6e6


# --------------------------------------------------------------------------- helpers
def simulate(folder: Path, name: str, **params) -> Path:
    """Simulate one exposure and write it as ``<name>_calints.fits``."""
    path = folder / f"{name}_calints.fits"
    simulate_exposure(SimParams(**params)).write(path)
    return path


def pipeline(folder: Path):
    """The default pipeline writing only the caloi products into ``folder``."""
    quiet = {a: {"save_results": False} for a in ("badpix", "crop", "extract", "clip")}
    return build_pipeline({"output_dir": str(folder), "steps": quiet})


def caloi(folder: Path, science: Path, suffix: str = "caloi"):
    return read_oifits(folder / science.name.replace("_calints.fits", f"_{suffix}.fits"))


def cp_block(oi) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(T3PHI deg (35,), covariance deg^2 (35, 35), uv (35, 3, 2) m) of a caloi file."""
    t3 = oi.t3[0]
    col = lambda name: np.asarray(t3[name], float).ravel()  # noqa: E731 (one channel)
    err = col("T3PHIERR")
    cov = covariance_from_corr(oi.corr[0], err, int(t3["CORRINDX_T3PHI"][0]))
    u1, v1, u2, v2 = (col(c) for c in ("U1COORD", "V1COORD", "U2COORD", "V2COORD"))
    uv = np.stack([np.stack([u1, v1], -1), np.stack([u2, v2], -1),
                   np.stack([-(u1 + u2), -(v1 + v2)], -1)], axis=1)
    return col("T3PHI"), cov, uv


def wavelength(oi) -> float:
    (tab,) = oi.wavelength.values()
    return float(np.asarray(tab["EFF_WAVE"])[0])


def binary_cp_deg(uv: np.ndarray, lam: float, sep_mas: float, pa_deg: float,
                  dmag: float) -> np.ndarray:
    """Closure phases (deg) of a binary: V = (1 + f exp(-2 pi i (u dRA + v dDec)/lam))/(1+f).

    uv (ntri, 3, 2) m, u east, v north; PA east of north; the closing baseline is
    -(b1 + b2), so CP = arg V(b1) V(b2) V(-(b1 + b2)).
    """
    f = 10.0 ** (-0.4 * dmag)
    dra = sep_mas * MAS * math.sin(math.radians(pa_deg))
    ddec = sep_mas * MAS * math.cos(math.radians(pa_deg))
    vis = 1.0 + f * np.exp(-2j * np.pi * (uv[..., 0] * dra + uv[..., 1] * ddec) / lam)
    return np.rad2deg(np.angle(np.prod(vis, axis=-1)))


def windowed_binary_cp_deg(oi, sep_mas: float, pa_deg: float, dmag: float) -> np.ndarray:
    """Closure phases (deg, OI_T3 row order) of the analytic binary seen through the
    extraction window the product documents: ami3.modelling's first-principles window
    model (``FovWindow`` from the AMI3W* cards, ``SceneModel.binary``) and its band
    smearing (none for exact-frequency extraction, AMI3SMR = F)."""
    data = fitdata_from_oifits(oi)
    assert data.window.kind == "supergauss" and data.window.radius_mas > 0, data.window
    cp, _, _ = cp_block(oi)
    assert np.allclose(np.rad2deg(data.cp), cp)  # the same 35 rows, in order
    dra, ddec = sep_pa_to_radec(sep_mas, pa_deg)
    model = SceneModel(data, smear=data.band_smeared)
    return np.rad2deg(model.binary(dra, ddec, 10.0 ** (-0.4 * dmag))[1])


def wrap_deg(x: np.ndarray) -> np.ndarray:
    return (np.asarray(x) + 180.0) % 360.0 - 180.0


def hotelling(p: int, nu: int) -> float:
    """E[d^T S^-1 d] / p for a covariance S estimated with nu degrees of freedom."""
    return nu / (nu - p - 1.0)


def cp_chi2(cp: np.ndarray, cov: np.ndarray, model: np.ndarray) -> float:
    """d^T C^-1 d over the 15 independent closure phases."""
    d = wrap_deg(cp - model)[IND]
    return float(d @ np.linalg.solve(cov[np.ix_(IND, IND)], d))


def frames(result, path: Path) -> int:
    (o,) = [o for o in result.exposures if o.path == path]
    return int(o.product.n_frames)


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def visit(tmp_path_factory):
    """One visit: a calibrator, a point source, two realisations of each binary, the first
    300 mas one again with defects (same seed: the same photon and read noise), and an
    F430M point source without a calibrator of its filter, all in one pipeline run."""
    folder = tmp_path_factory.mktemp("visit")
    v = dict(visit_seed=5, **VISIT)
    paths = {"cal": simulate(folder, "cal", seed=1, is_psf=True, target_name="SIM-CAL", **v),
             "point": simulate(folder, "point", seed=2, target_name="SIM-PT", **v)}
    for i, (key, (sep, pa, dmag)) in enumerate(BINARIES.items()):
        for r in range(REALISATIONS):  # independent noise (and drift) per realisation
            paths[f"{key}_r{r}"] = simulate(folder, f"{key}_r{r}", seed=3 + i + 2 * r,
                                            scene="binary", sep_mas=sep, pa_deg=pa, dmag=dmag,
                                            target_name="SIM-BIN", **v)
    sep, pa, dmag = BINARIES["b300"]
    paths["b300_defects"] = simulate(folder, "b300_defects", seed=4, scene="binary",
                                     sep_mas=sep, pa_deg=pa, dmag=dmag, target_name="SIM-BIN",
                                     **DEFECTS, **v)
    # another filter and no calibrator of it: must come out uncalibrated
    paths["f430"] = simulate(folder, "f430", seed=30, target_name="SIM-PT",
                             **{**v, "filter": "F430M", "nints": 12})
    science = [p for k, p in paths.items() if k != "cal"]
    logger, handler = logging.getLogger("ami3"), _Records()
    level = logger.level
    logger.setLevel(logging.WARNING)
    logger.addHandler(handler)
    try:
        result = pipeline(folder).run_inputs(science, [paths["cal"]], progress=False)
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)
    assert not result.failed, result.failed
    result.log_records = handler.records
    return folder, paths, result


class _Records(logging.Handler):
    """Collects the log records of a module-scoped run (caplog is function-scoped)."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


# ---------------------------------------------------------------------- point source
@pytest.mark.slow
def test_point_source_calibrated_by_point_source_is_a_point_source(visit, tmp_path):
    """CP consistent with 0 (reduced chi2 0.6-1.6, pooled over 3 visits, 45 dof,
    Hotelling-corrected) and V2 consistent with 1."""
    folder, paths, result = visit
    pairs = [(folder, paths["point"], paths["cal"], result)]
    for vs in (11, 12):  # two more visits: other static wavefronts, other noise
        p = simulate(tmp_path, f"pt{vs}", seed=10 * vs, visit_seed=vs, target_name="SIM-PT",
                     **VISIT)
        c = simulate(tmp_path, f"cal{vs}", seed=10 * vs + 1, visit_seed=vs, is_psf=True,
                     target_name="SIM-CAL", **VISIT)
        r = pipeline(tmp_path).run_inputs([p], [c], progress=False)
        assert not r.failed, r.failed
        pairs.append((tmp_path, p, c, r))
    chi2_cp = chi2_v2 = 0.0
    n_cp = n_v2 = 0
    for out, sci, cal, r in pairs:
        oi = caloi(out, sci)
        assert oi.primary["AMI3CAL"] is True and oi.primary["CALFILE1"] == cal.name
        cp, cov, _ = cp_block(oi)
        nu = frames(r, sci) + frames(r, cal) - 2
        chi2_cp += cp_chi2(cp, cov, np.zeros_like(cp)) / hotelling(len(IND), nu)
        n_cp += len(IND)
        v2 = np.asarray(oi.vis2[0]["VIS2DATA"], float).ravel()
        v2e = np.asarray(oi.vis2[0]["VIS2ERR"], float).ravel()
        chi2_v2 += float(np.sum(((v2 - 1.0) / v2e) ** 2))
        n_v2 += v2.size
        assert abs(np.mean(v2) - 1.0) < 3 * np.sqrt(np.mean(v2e**2)), "V2 not ~1"
    assert 0.6 < chi2_cp / n_cp < 1.6, f"CP reduced chi2 {chi2_cp / n_cp:.2f} ({n_cp} dof)"
    assert 0.5 < chi2_v2 / n_v2 < 1.8, f"V2 reduced chi2 {chi2_v2 / n_v2:.2f} ({n_v2} dof)"


# -------------------------------------------------------------------------- binaries
@pytest.mark.parametrize("key", list(BINARIES))
def test_binary_closure_phases_match_the_analytic_model(visit, key):
    """Calibrated CP against the analytic binary seen through the documented extraction
    window (``windowed_binary_cp_deg``), reduced chi2 <= 1.6 pooled over two noise
    realisations (30 dof: one realisation's 15 dof would fail a true model ~8 % of the
    time); the model is not trivially satisfied (a point source is rejected)."""
    folder, paths, result = visit
    chi2 = chi2_0 = 0.0
    for r in range(REALISATIONS):
        path = paths[f"{key}_r{r}"]
        oi = caloi(folder, path)
        assert oi.primary.get("AMI3SMR", False) is False  # exact splodge frequencies
        assert oi.primary["AMI3CAL"] is True
        cp, cov, _ = cp_block(oi)
        model = windowed_binary_cp_deg(oi, *BINARIES[key])
        h = hotelling(len(IND), frames(result, path) + frames(result, paths["cal"]) - 2)
        chi2 += cp_chi2(cp, cov, model) / h
        chi2_0 += cp_chi2(cp, cov, np.zeros_like(cp)) / h
        assert np.max(np.abs(model)) > 10 * np.median(np.sqrt(np.diag(cov)))
    red, red0 = chi2 / (REALISATIONS * len(IND)), chi2_0 / (REALISATIONS * len(IND))
    assert red <= 1.6, f"{key}: CP reduced chi2 vs the model {red:.2f}"
    assert red0 > 20 * max(red, 1.0), f"{key}: no CP signal (chi2 vs 0: {red0:.1f})"


# --------------------------------------------------------------------------- defects
def test_defects_do_not_change_the_calibrated_products(visit):
    """Bad (NaN, DO_NOT_USE) and unflagged hot pixels near the PSF core; the same
    exposure without them (same noise) gives the same CP and V2 within the errors."""
    folder, paths, _ = visit
    clean, dirty = caloi(folder, paths["b300_r0"]), caloi(folder, paths["b300_defects"])
    cp0, cov0, _ = cp_block(clean)
    cp1, _, _ = cp_block(dirty)
    err = np.sqrt(np.diag(cov0))
    d_cp = wrap_deg(cp1 - cp0) / err
    v0, v1 = (np.asarray(o.vis2[0]["VIS2DATA"], float).ravel() for o in (clean, dirty))
    d_v2 = (v1 - v0) / np.asarray(clean.vis2[0]["VIS2ERR"], float).ravel()
    assert np.max(np.abs(d_cp)) < 1.0, f"CP moved by up to {np.max(np.abs(d_cp)):.2f} sigma"
    assert np.max(np.abs(d_v2)) < 1.0, f"V2 moved by up to {np.max(np.abs(d_v2)):.2f} sigma"


# --------------------------------------------------------------------------- ami3 run
def _cli_inputs(folder: Path) -> dict[str, Path]:
    """F480M science + F480M and F380M calibrators; an F430M science without a calibrator."""
    small = dict(nints=12, photons=1e6, piston_rms_nm=20.0, visit_seed=9, program="01234",
                 date_obs="2023-03-01")
    return {
        "sci480": simulate(folder, "jw01234001001_01101_00001_nis", filter="F480M", seed=21,
                           observation="001", time_obs="01:00:00.000", target_name="SIM-SCI",
                           **small),
        "sci430": simulate(folder, "jw01234001001_01102_00001_nis", filter="F430M", seed=22,
                           observation="001", time_obs="01:10:00.000", target_name="SIM-SCI",
                           **small),
        "cal480": simulate(folder, "jw01234002001_01101_00001_nis", filter="F480M", seed=23,
                           observation="002", time_obs="02:00:00.000", is_psf=True,
                           target_name="SIM-CAL", **small),
        "cal380": simulate(folder, "jw01234002001_01103_00001_nis", filter="F380M", seed=24,
                           observation="002", time_obs="02:10:00.000", is_psf=True,
                           target_name="SIM-CAL", **small),
    }


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """`ami3 run` once on the inputs of ``_cli_inputs``: (paths, output folder, rc, stdout)."""
    import contextlib
    import io

    from ami3.cli import main

    folder = tmp_path_factory.mktemp("cli")
    paths = _cli_inputs(folder)
    out = folder / "out"
    cfg = folder / "run.toml"
    cfg.write_text(
        "[inputs]\n"
        f"science = [{', '.join(repr(str(paths[k])) for k in ('sci480', 'sci430'))}]\n"
        f"calibrators = [{', '.join(repr(str(paths[k])) for k in ('cal480', 'cal380'))}]\n"
        f"[pipeline]\noutput_dir = {str(out)!r}\n")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["run", str(cfg), "--no-progress"])
    return paths, out, rc, buf.getvalue()


@pytest.mark.slow
def test_ami3_run_prints_the_summary_and_matches_each_science_to_its_filter(cli_run):
    """`ami3 run`: a summary table naming every science file; the F480M science is
    calibrated by the F480M calibrator only (the F380M one is of another filter)."""
    paths, out, rc, text = cli_run
    assert "file" in text and "CP rms" in text and "product" in text, text
    for key in ("sci480", "sci430"):
        assert paths[key].name in text
    oi480 = caloi(out, paths["sci480"])
    assert oi480.primary["AMI3CAL"] is True and oi480.primary["INSMODE"] == "NRM_F480M"
    used = [v for k, v in oi480.primary.items() if k.startswith("CALFILE")]
    stem = paths["cal480"].name.removesuffix("_calints.fits")
    assert len(used) == 1 and used[0].startswith(stem + "_"), used  # its calints or oi


@pytest.mark.slow
def test_ami3_run_without_calibrator_of_the_filter_exits_4_with_uncalibrated_product(cli_run):
    """Finished, but a science product is UNCALIBRATED: exit 4, saved as _uncaloi."""
    paths, out, rc, text = cli_run
    assert rc == 4, text
    assert not (out / paths["sci430"].name.replace("_calints", "_caloi")).exists()
    oi430 = caloi(out, paths["sci430"], "uncaloi")
    assert oi430.primary["AMI3CAL"] is False
    assert oi430.primary["CALSTAT"] == "UNCALIBRATED"
    assert "FILTER=F430M" in oi430.primary["CALREASN"]


def test_pipeline_without_calibrator_of_the_filter_writes_uncalibrated_product(visit):
    """run_inputs: an F430M science with only an F480M calibrator at hand is not
    calibrated by it; its product is written UNCALIBRATED, with a warning."""
    folder, paths, result = visit
    (sci,) = [s for s in result.science if s.path == paths["f430"]]
    assert sci.filter == "F430M" and sci.calibrators == [] and sci.error is None
    oi = caloi(folder, paths["f430"], "uncaloi")
    assert oi.primary["AMI3CAL"] is False and oi.primary["CALSTAT"] == "UNCALIBRATED"
    assert not [k for k in oi.primary if k.startswith("CALFILE")]
    assert any("NO CALIBRATOR" in r.getMessage() for r in result.log_records), [
        r.getMessage() for r in result.log_records]


# ---------------------------------------------- binaries at 1e7 photons x 100 integrations
@pytest.mark.slow
@pytest.mark.parametrize("key", list(BINARIES))
def test_binaries_at_the_issue_photon_count_match_the_analytic_model(tmp_path, key):
    """The binaries at the full 1e7 photons x 100 integrations (calibrated CP
    errors ~0.025 deg); the model is the analytic binary seen through the documented
    extraction window (``windowed_binary_cp_deg``), reduced chi2 <= 1.6 over 30 dof.
    Measured: 1.27 (b150) and 0.91-0.96 (b300). The test has teeth: without the window the
    300 mas / dmag 3 binary gives 12.0 (its companion term is 1.8 % weaker than the plain
    analytic model), so the window and the sky orientation are tested at the photon-noise
    level."""
    full = dict(VISIT, nints=100, photons=1e7)
    cal = simulate(tmp_path, "cal", seed=101, visit_seed=5, is_psf=True, target_name="C", **full)
    sep, pa, dmag = BINARIES[key]
    chi2 = chi2_plain = 0.0
    for r in range(REALISATIONS):
        sci = simulate(tmp_path, f"{key}{r}", seed=200 + 10 * (key == "b300") + r,
                       visit_seed=5, scene="binary", sep_mas=sep, pa_deg=pa, dmag=dmag,
                       target_name="B", **full)
        res = pipeline(tmp_path).run_inputs([sci], [cal], progress=False)
        assert not res.failed, res.failed
        oi = caloi(tmp_path, sci)
        cp, cov, uv = cp_block(oi)
        h = hotelling(len(IND), frames(res, sci) + frames(res, cal) - 2)
        chi2 += cp_chi2(cp, cov, windowed_binary_cp_deg(oi, sep, pa, dmag)) / h
        chi2_plain += cp_chi2(cp, cov, binary_cp_deg(uv, wavelength(oi), sep, pa, dmag)) / h
    red, red_plain = chi2 / (REALISATIONS * len(IND)), chi2_plain / (REALISATIONS * len(IND))
    assert red <= 1.6, f"{key} at 1e7 x 100: CP reduced chi2 vs the windowed model {red:.2f}"
    if key == "b300":  # the window's attenuation is resolved at this depth
        assert red_plain > 4.0, f"unwindowed model not rejected (reduced chi2 {red_plain:.2f})"
