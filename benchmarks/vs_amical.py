"""ami3 against AMICAL on the same simulated F480M cubes: speed, memory and CP precision.

Usage: ``PYTHONPATH=. python benchmarks/vs_amical.py [--nints 1000] [--files 4]
[--skip-speed] [--skip-amical] [--realisations 10] [--photons 1e6 1e8] [--noiseless]
[--tgt-offset DX DY] [--cal-offset DX DY] [--jitter PX] [--read-noise TGT CAL]
[--piston-nm NM] [--drift-nm NM] [--flat-error F] [--response] [--no-cache]
[--method dft fringe fringe:6]
[--json PATH]``, or
``... --measure-real [DIR]`` to re-measure the realistic defaults below from the real
program-1093 calints (``../shared/data/jwst-1093``).

AMICAL runs in its own virtual environment ``benchmarks/.venv-amical`` (created here with
``pip install amical`` when missing; never a dependency of ami3), in a separate process, with
``select_clean_data(clip=False, isz=69)`` + ``extract_bs(peakmethod='fft')``. ami3 runs
crop + extract (default ``dft`` method; ``--method dft fringe`` gives a row per method).
(AMICAL's ``fft`` peak method is its best here: on noiseless pairs at the default offsets
``square`` and ``gauss`` leave 2x and 30x larger calibrated CP residuals.) Printed, side
by side:

- per-integration time of cleaning + extraction and the memory above the post-import
  footprint, for ``--files`` cubes of ``--nints`` integrations (in one process);
- the whole-process wall time (imports included) for those files;
- the calibrated CP rms (target point source minus an independent point-source
  calibrator, 35 triangles, deg) for 100 integrations of each ``--photons`` level
  (photons per integration), mean +- scatter (standard deviation) over
  ``--realisations`` independent pairs; with ``--noiseless`` also for noiseless pairs,
  whose rms is each tool's systematic floor under the chosen conditions. Next to them:
  the mean +- standard error over pairs of the per-pair ratio ami3/AMICAL, and the
  photon-noise floor of the calibrated closure phases (``ami3.modelling.floor.
  sigma_cp_photon`` of 100 x photons, times sqrt(2) for target and calibrator; read
  noise and the light outside the 69 x 69 cut not included);
- with ``--response``: each tool's companion response, the calibrated closure phases of
  noiseless dmag-5 binaries (65-390 mas, the target's conditions) against the noiseless
  calibrator, rms over the truth's rms (analytic band-smeared binary at ami3's u, v). A
  point-source CP rms can be lowered by an extraction that also shrinks a companion's
  signal (a narrow image-plane window); noise / response is the fair comparison.

AMICAL's closure phases of a file are cached in ``_work/amical_cache.json`` (keyed by the
worker code and the file's name, size and mtime; ``--no-cache`` ignores it): AMICAL does
not change between runs, ami3 does and always runs.

Observing conditions of the precision pairs. The defaults are what the real F480M
commissioning cubes show (ami3's Fourier centring, ``--measure-real``); the old idealised
case is ``--tgt-offset 0 0 --cal-offset 0 0``:

- ``--tgt-offset 0.19 -0.21`` and ``--cal-offset 0.28 -0.09``: PSF centre (x, y) minus
  the pixel centre (40, 40), pixels, of AB Dor (obs 012) and of HD 37093 (obs 015), 1.5 h
  apart in one visit. Target and calibrator differ by (0.09, 0.12) px, the same in all
  three filters (F430M: (-0.08, -0.24) / (0.00, -0.14); F380M: (0.25, -0.45) /
  (0.35, -0.33), close to a pixel edge in y) -- target-acquisition repeatability.
- ``--jitter 0.02``: rms per axis of the per-integration pointing jitter. The real cubes
  scatter by 0.018-0.039 px in x and 0.011-0.015 px in y per integration, white (the
  frame-to-frame differences give the same rms), of which 0.006-0.009 px per axis is
  centring noise (jitter-free simulation at the same photons): true jitter 0.016-0.038 px
  in x and 0.006-0.012 px in y (larger in the shorter integrations), i.e. 0.013-0.028 px
  as one isotropic rms (the simulator's jitter is isotropic).
- ``--read-noise 19 12.5``: read noise per pixel per integration, e-, of target and
  calibrator: the real F480M cubes show 19.5 (AB Dor, NGROUPS 5) and 12.6 (HD 37093,
  NGROUPS 12) e- (12.6-31.4 e- over all six cubes, from the faint pixels' scatter).
- ``--piston-nm 20``: static hole pistons shared by target and calibrator (one visit);
  ``--drift-nm``: per-exposure piston drift, independent between them (default: the
  simulator's 10 % of the static piston). Not measurable from these data: sensitivity only.
- ``--flat-error 0``: static multiplicative pixel-flat error, shared by both (fraction).
  The real cubes are flat-fielded; the residual is not measurable here: sensitivity only.
  The simulator has no intra-pixel response or charge migration.

Real photon levels: the real cubes hold 1.0-1.5e6 detected photons per integration
(brightest pixel ~2.2e4 e-, near the charge-migration limit) in 61-160 integrations, so
1e6 x 100 is a real exposure and 1e8 x 100 stands for ~100 such exposures.

Timings on a shared machine are noisy; say so when quoting them.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
WORK = HERE / "_work"
VENV = HERE / ".venv-amical"
REAL_DATA = HERE.parent.parent / "shared" / "data" / "jwst-1093"

#: Realistic defaults measured on the real F480M cubes (see the module docstring), pixels.
REAL_TGT_OFFSET = (0.19, -0.21)
REAL_CAL_OFFSET = (0.28, -0.09)
REAL_JITTER_PX = 0.02
#: Per-integration read noise (e-) of the real F480M target (NGROUPS 5) and calibrator (12).
REAL_READ_NOISE_E = (19.0, 12.5)
PREC_NINTS = 100

AMICAL_WORKER = r'''
import json, resource, sys, time, warnings
t_start = time.perf_counter()
warnings.filterwarnings("ignore")
import numpy as np
import amical
def rss():
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return float(line.split()[1]) / 1024.0
base = rss()
out = {"files": [], "import_s": time.perf_counter() - t_start}
for path in sys.argv[1:]:
    t0 = time.perf_counter()
    cube = amical.select_clean_data(path, clip=False, isz=69, r1=32, dr=2, apod=True, ihdu=1,
                                    window=32, f_kernel=None, display=False)
    t1 = time.perf_counter()
    bs = amical.extract_bs(cube, path, targetname="sim", bs_multi_tri=False, maskname="g7",
                           fw_splodge=0.7, display=False, peakmethod="fft")
    dt = time.perf_counter() - t0
    out["files"].append({"path": path, "seconds": dt, "clean_s": t1 - t0,
                         "extract_s": t0 + dt - t1, "nints": int(len(cube)),
                         "cp": np.asarray(bs.cp).tolist(), "e_cp": np.asarray(bs.e_cp).tolist(),
                         "rss_above_import_mb": rss() - base})
out["wall_s"] = time.perf_counter() - t_start
print("AMICAL_JSON " + json.dumps(out))
'''

AMI3_WORKER = r'''
import json, logging, os, sys, time
t_start = time.perf_counter()
import numpy as np
from ami3.datamodels.calints import open_calints
from ami3.steps.crop import CropStep
from ami3.steps.extract import ExtractStep
logging.basicConfig(level=logging.ERROR)
def rss():
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return float(line.split()[1]) / 1024.0
base = rss()
out = {"files": [], "import_s": time.perf_counter() - t_start}
for path in sys.argv[1:]:
    t0 = time.perf_counter()
    exp = open_calints(path)  # streamed: the cube is read block by block by crop
    crop = CropStep.call(exp)
    t1 = time.perf_counter()
    method, _, reach = os.environ.get("AMI3_METHOD", "dft").partition(":")
    step = ExtractStep(method=method, **({"fringe_reach": float(reach)} if reach else {}))
    step.run(crop)
    t2 = time.perf_counter()
    m = step.mean
    out["files"].append({"path": path, "seconds": t2 - t0, "crop_s": t1 - t0, "extract_s": t2 - t1,
                         "nints": exp.nints, "cp": m.cp.tolist(), "e_cp": m.cp_err.tolist(),
                         "u": m.u.tolist(), "v": m.v.tolist(), "wave": m.wavelength,
                         "band": m.bandwidth, "rss_above_import_mb": rss() - base})
out["wall_s"] = time.perf_counter() - t_start
print("AMI3_JSON " + json.dumps(out))
'''

def ensure_amical() -> Path:
    py = VENV / "bin" / "python"
    if not py.exists():
        subprocess.run([sys.executable, "-m", "venv", str(VENV)], check=True)
    probe = subprocess.run([str(py), "-c", "import amical"], capture_output=True)
    if probe.returncode != 0:
        subprocess.run([str(py), "-m", "pip", "install", "-q", "amical"], check=True)
    return py


@dataclass(frozen=True)
class Conditions:
    """Observing conditions of a target/calibrator pair (offsets and jitter in pixels)."""

    tgt_offset: tuple[float, float] = REAL_TGT_OFFSET
    cal_offset: tuple[float, float] = REAL_CAL_OFFSET
    jitter_px: float = REAL_JITTER_PX
    piston_rms_nm: float = 20.0
    drift_rms_nm: float | None = None
    flat_error: float = 0.0
    read_noise_e: tuple[float, float] = REAL_READ_NOISE_E

    def sim_params(self, role: str, photons: float, k: int, *, noiseless: bool = False):
        """SimParams of realisation ``k`` of the target (``role='tgt'``) or calibrator."""
        from ami3.simulate import SimParams

        tgt = role == "tgt"
        return SimParams(nints=PREC_NINTS, photons=photons, seed=(100 if tgt else 200) + k,
                         offset_px=self.tgt_offset if tgt else self.cal_offset,
                         jitter_px=self.jitter_px, piston_rms_nm=self.piston_rms_nm,
                         drift_rms_nm=self.drift_rms_nm, flat_error=self.flat_error,
                         read_noise_e=self.read_noise_e[0 if tgt else 1], visit_seed=1,
                         is_psf=not tgt, noiseless=noiseless)


def speed_cubes(nints: int, files: int) -> list[Path]:
    """Point-source cubes of 1e7 photons per integration for the speed/memory rows."""
    from ami3.simulate import SimParams, simulate_exposure

    WORK.mkdir(parents=True, exist_ok=True)
    speed = []
    for k in range(files):
        p = WORK / f"speed{k}_nints{nints}_calints.fits"
        if not p.exists():
            simulate_exposure(SimParams(nints=nints, photons=1e7, seed=10 + k, jitter_px=0.02,
                                        piston_rms_nm=20.0, visit_seed=1)).write(p)
        speed.append(p)
    return speed


def precision_pair(cond: Conditions, level: str, k: int) -> tuple[Path, Path]:
    """(target, calibrator) cubes of realisation ``k``; ``level`` photons or 'noiseless'.

    Cached under ``_work`` by a hash of the full SimParams (noiseless pairs use 1e6
    photons: their rms does not depend on the scale).
    """
    import logging

    from ami3.simulate import simulate_exposure

    # >~2e6 photons per integration exceed the charge-migration limit in the brightest
    # pixel (the simulator warns): such levels stand for many more real integrations.
    logging.getLogger("ami3.simulate").setLevel(logging.ERROR)
    WORK.mkdir(parents=True, exist_ok=True)
    noiseless = level == "noiseless"
    photons = 1e6 if noiseless else float(level)
    pair = []
    for role in ("tgt", "cal"):
        params = cond.sim_params(role, photons, k, noiseless=noiseless)
        key = hashlib.sha1(json.dumps(params.to_dict(), sort_keys=True).encode()).hexdigest()
        p = WORK / f"prec_{role}_{level}_r{k}_{key[:10]}_calints.fits"
        if not p.exists():
            simulate_exposure(params).write(p)
        pair.append(p)
    return pair[0], pair[1]


def run_worker(python: str, code: str, tag: str, paths: list[Path], env=None) -> dict:
    script = WORK / f"{tag.lower()}_worker.py"
    script.write_text(code)
    t0 = time.perf_counter()
    proc = subprocess.run([python, str(script), *map(str, paths)], capture_output=True,
                          text=True, env=env)
    wall = time.perf_counter() - t0
    line = [x for x in proc.stdout.splitlines() if x.startswith(tag + "_JSON ")]
    if proc.returncode != 0 or not line:
        raise RuntimeError(f"{tag} worker failed:\n{proc.stderr[-3000:]}")
    out = json.loads(line[0].split(" ", 1)[1])
    out["process_wall_s"] = wall
    return out


CACHE = WORK / "amical_cache.json"


def _cache_key(code: str, path: Path) -> str:
    st = path.stat()
    return hashlib.sha1(f"{code}|{path.name}|{st.st_size}|{st.st_mtime_ns}".encode()).hexdigest()


def run_cached(python: str, code: str, tag: str, paths: list[Path], env=None,
               use_cache: bool = True) -> dict:
    """:func:`run_worker` that reuses the per-file results cached under ``_work``."""
    cache = json.loads(CACHE.read_text()) if use_cache and CACHE.exists() else {}
    keys = [_cache_key(code, Path(p)) for p in paths]
    todo = [p for p, k in zip(paths, keys, strict=True) if k not in cache]
    if todo:
        res = run_worker(python, code, tag, todo, env=env)
        for p, f in zip(todo, res["files"], strict=True):
            cache[_cache_key(code, Path(p))] = f
        if use_cache:
            CACHE.write_text(json.dumps(cache))
    return {"files": [cache[k] for k in keys]}


def summary(res: dict) -> tuple[float, float, float]:
    files = res["files"]
    n = sum(f["nints"] for f in files)
    per_int = 1e3 * sum(f["seconds"] for f in files) / n
    mem = max(f["rss_above_import_mb"] for f in files)
    return per_int, mem, res["process_wall_s"]


def calibrated_rms(res: dict) -> list[float]:
    """CP rms (deg) of target minus calibrator for each (target, calibrator) file pair."""
    cps = [np.asarray(f["cp"], float) for f in res["files"]]
    return [float(np.sqrt(np.mean((t - c) ** 2))) for t, c in zip(cps[::2], cps[1::2],
                                                                  strict=True)]


def pair_ratio(num: list[float], den: list[float]) -> str:
    """'mean +- standard error' over pairs of the per-pair ratio num / den."""
    r = np.asarray(num) / np.asarray(den)
    return f"{r.mean():.3f} +- {r.std(ddof=1) / np.sqrt(len(r)) if len(r) > 1 else 0:.3f}"


def photon_floor_deg(photons: float) -> float:
    """Calibrated CP photon floor (deg): target and calibrator, PREC_NINTS integrations."""
    from ami3.modelling.floor import sigma_cp_photon

    return float(np.rad2deg(sigma_cp_photon(photons * PREC_NINTS)) * np.sqrt(2.0))


#: (sep mas, PA deg) of the noiseless dmag-5 binaries of the companion-response row.
RESPONSE_POSITIONS = ((100, 20), (100, 200), (150, 75), (200, 130), (200, 310), (250, 10),
                      (300, 250), (350, 160))
RESPONSE_DMAG = 5.0


def response_files(cond: Conditions) -> list[Path]:
    """Noiseless calibrator (realisation 0), then the binary targets (10 integrations)."""
    from ami3.simulate import simulate_exposure

    files = [precision_pair(cond, "noiseless", 0)[1]]
    for sep, pa in RESPONSE_POSITIONS:
        params = cond.sim_params("tgt", 1e6, 0, noiseless=True).replace(
            scene="binary", sep_mas=float(sep), pa_deg=float(pa), dmag=RESPONSE_DMAG, nints=10)
        key = hashlib.sha1(json.dumps(params.to_dict(), sort_keys=True).encode()).hexdigest()
        p = WORK / f"resp_bin_{sep}_{pa}_{key[:10]}_calints.fits"
        if not p.exists():
            simulate_exposure(params).write(p)
        files.append(p)
    return files


def truth_cp(u: np.ndarray, v: np.ndarray, wave: float, band: float) -> np.ndarray:
    """Closure phases (npos, 35) deg of the response binaries at baselines u, v (21,) m."""
    from ami3.instrument.mask import triangle_baselines
    from ami3.modelling.models import companion_phasor

    idx, _ = triangle_baselines(7)
    out = []
    for sep, pa in RESPONSE_POSITIONS:
        e = companion_phasor(u, v, np.full(21, wave), np.full(21, band),
                             sep * np.sin(np.deg2rad(pa)), sep * np.cos(np.deg2rad(pa)))
        ph = np.angle(1 + 10 ** (-0.4 * RESPONSE_DMAG) * e)
        out.append(np.rad2deg(ph[idx[:, 0]] + ph[idx[:, 1]] - ph[idx[:, 2]]))
    return np.array(out)


def companion_response(res: dict, truth: np.ndarray) -> float:
    """rms over binaries and triangles of (binary - calibrator) CP over the truth's rms.

    Triangle order and sign conventions drop out of the rms, so any tool compares."""
    cps = [np.asarray(f["cp"], float) for f in res["files"]]
    d = np.array([c - cps[0] for c in cps[1:]])
    return float(np.sqrt(np.mean(d**2)) / np.sqrt(np.mean(truth**2)))


def mean_scatter(values: list[float]) -> str:
    """'mean +- std' (ddof=1; 0 for a single value) of per-pair rms values, deg."""
    r = np.asarray(values)
    return f"{r.mean():.4f} +- {r.std(ddof=1) if len(r) > 1 else 0:.4f}"


def faint_pixel_noise(electrons: np.ndarray, centre: tuple[float, float]) -> float:
    """Read noise (e- per pixel per integration) of a cube (nints, ny, nx), e-.

    The faintest 30 % of the pixels 14-20 px from ``centre`` (x, y): median over pixels
    of their variance over integrations minus their mean (photon noise), square-rooted.
    """
    ny, nx = electrons.shape[1:]
    yy, xx = np.mgrid[:ny, :nx]
    r = np.hypot(xx - centre[0], yy - centre[1])
    pix = electrons[:, (r > 14) & (r < 20)]
    mean, var = pix.mean(axis=0), pix.var(axis=0, ddof=1)
    faint = mean < np.percentile(mean, 30)
    return float(np.sqrt(max(np.median(var[faint] - np.maximum(mean[faint], 0.0)), 0.0)))


def measure_real(data_dir: Path) -> list[dict]:
    """PSF centres and jitter of the real calints, the source of the realistic defaults.

    Per file: median centre minus the pixel centre (40, 40), pixels (ami3 Fourier
    centring); per-integration rms per axis and frame-to-frame rms / sqrt(2) (equal for
    white jitter, smaller for a slow drift); the centring noise, from a jitter-free
    simulation at the file's filter, photons, integrations and read noise; the jitter
    with that noise removed in quadrature; and the read noise per integration (e-), from
    the scatter over integrations of the faintest 30 % of the pixels 14-20 px from the
    star, less their photon noise.
    """
    import logging

    from ami3.core.centring import find_centres
    from ami3.datamodels.calints import read_calints
    from ami3.instrument.detector import GAIN
    from ami3.simulate import SimParams, simulate_exposure

    logging.basicConfig(level=logging.ERROR)
    rows = []
    for path in sorted(data_dir.glob("corr_*_calints.fits")):
        exp = read_calints(path)
        kw = {"filter_name": exp.meta.filter, "pixel_scale_mas": exp.meta.pixel_scale}
        c = find_centres(exp.sci, **kw)
        xy = np.stack([c.x + exp.origin[0], c.y + exp.origin[1]], axis=1) - 40.0
        off = np.median(xy, axis=0)
        electrons = exp.sci * (GAIN * exp.meta.ngroups * exp.meta.tframe)
        photons = float(np.nanmean(np.nansum(electrons, axis=(1, 2))))
        read_noise = faint_pixel_noise(electrons, (40.0 + off[0], 40.0 + off[1]))
        sim = simulate_exposure(SimParams(filter=exp.meta.filter, nints=exp.nints,
                                          photons=photons, offset_px=tuple(off), seed=1,
                                          read_noise_e=read_noise))
        n = find_centres(sim.sci, **kw)
        noise = np.array([n.x.std(), n.y.std()])
        rms = xy.std(axis=0)
        rows.append({"file": path.name, "target": exp.meta.target, "filter": exp.meta.filter,
                     "nints": exp.nints, "photons": photons, "offset": off.tolist(),
                     "rms": rms.tolist(),
                     "diff_rms": (np.diff(xy, axis=0).std(axis=0) / np.sqrt(2)).tolist(),
                     "noise": noise.tolist(), "read_noise_e": read_noise,
                     "jitter": np.sqrt(np.maximum(rms**2 - noise**2, 0)).tolist()})
    print(f"{'file':<40} {'target':<9} {'filt':<5} {'nints':>5} {'photons':>8} "
          f"{'offset x, y (px)':>17} {'rms x, y':>13} {'diff x, y':>13} {'noise x, y':>13} "
          f"{'jitter x, y':>13} {'RN e-':>6}")
    for r in rows:
        cells = " ".join(f"{r[k][0]:6.3f},{r[k][1]:6.3f}"
                         for k in ("offset", "rms", "diff_rms", "noise", "jitter"))
        print(f"{r['file'][:40]:<40} {r['target'][:9]:<9} {r['filter']:<5} {r['nints']:>5} "
              f"{r['photons']:>8.2e}    {cells} {r['read_noise_e']:6.1f}")
    return rows


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nints", type=int, default=1000, help="integrations per speed cube")
    ap.add_argument("--files", type=int, default=4, help="speed cubes")
    ap.add_argument("--skip-speed", action="store_true", help="precision rows only")
    ap.add_argument("--skip-amical", action="store_true")
    ap.add_argument("--method", nargs="+", default=["dft"],
                    help="ami3 extraction methods, one row each (dft, fringe, fft, ...; "
                         "fringe:R sets fringe_reach = R pixels)")
    ap.add_argument("--realisations", type=int, default=10,
                    help="independent target/calibrator pairs per photon level")
    ap.add_argument("--photons", type=float, nargs="*", default=[1e6, 1e8],
                    help="photons per integration of the precision pairs (100 integrations; "
                    "none with --noiseless: the floor only)")
    ap.add_argument("--noiseless", action="store_true",
                    help="also run noiseless pairs (each tool's systematic floor)")
    ap.add_argument("--tgt-offset", type=float, nargs=2, default=REAL_TGT_OFFSET,
                    metavar=("DX", "DY"), help="target PSF offset from the pixel centre, px")
    ap.add_argument("--cal-offset", type=float, nargs=2, default=REAL_CAL_OFFSET,
                    metavar=("DX", "DY"), help="calibrator PSF offset from the pixel centre")
    ap.add_argument("--jitter", type=float, default=REAL_JITTER_PX,
                    help="per-integration pointing jitter, rms per axis, px")
    ap.add_argument("--piston-nm", type=float, default=20.0, help="static piston rms, nm")
    ap.add_argument("--drift-nm", type=float, default=None,
                    help="per-exposure piston drift rms, nm (default 10%% of --piston-nm)")
    ap.add_argument("--flat-error", type=float, default=0.0, help="static flat error rms")
    ap.add_argument("--read-noise", type=float, nargs=2, default=REAL_READ_NOISE_E,
                    metavar=("TGT", "CAL"), help="read noise per pixel per integration, e-")
    ap.add_argument("--response", action="store_true",
                    help="also measure each tool's companion response (noiseless binaries)")
    ap.add_argument("--no-cache", action="store_true",
                    help="rerun AMICAL on every file (ignore _work/amical_cache.json)")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    ap.add_argument("--measure-real", type=Path, nargs="?", const=REAL_DATA, default=None,
                    metavar="DIR", help="measure centres/jitter of the real calints and exit")
    return ap.parse_args(argv)


def print_precision(cond: Conditions, results: dict[str, dict[str, list[float]]],
                    n: int) -> None:
    print(f"calibrated CP rms (deg), {PREC_NINTS} integrations, point-source target and "
          f"calibrator, mean +- scatter over {n} pairs; conditions: {asdict(cond)}")
    tools = list(next(iter(results.values())))
    ours = [t for t in tools if t != "AMICAL"] if "AMICAL" in tools else []
    print(f"{'photons/int':<12}" + "".join(f"{t:>22}" for t in tools)
          + "".join(f"  {t + '/AMICAL (pairs)':>26}" for t in ours)
          + f"  {'photon floor':>12}")
    for level, res in results.items():
        line = f"{level:<12}" + "".join(f"{mean_scatter(res[t]):>22}" for t in tools)
        line += "".join(f"  {pair_ratio(res[t], res['AMICAL']):>26}" for t in ours)
        floor = "" if level == "noiseless" else f"{photon_floor_deg(float(level)):.5f}"
        print(line + f"  {floor:>12}")


def main() -> None:
    args = parse_args()
    if args.measure_real is not None:
        rows = measure_real(args.measure_real)
        if args.json:
            args.json.write_text(json.dumps(rows, indent=1))
        return
    cond = Conditions(tuple(args.tgt_offset), tuple(args.cal_offset), args.jitter,
                      args.piston_nm, args.drift_nm, args.flat_error, tuple(args.read_noise))
    env = {**os.environ, "PYTHONPATH": str(HERE.parent)}
    rows = {("ami3" if m == "dft" else f"ami3 {m}"):
            (sys.executable, AMI3_WORKER, "AMI3", {**env, "AMI3_METHOD": m})
            for m in args.method}
    if not args.skip_amical:
        rows["AMICAL"] = (str(ensure_amical()), AMICAL_WORKER, "AMICAL", None)

    def precision_run(name: str, files: list[Path]) -> dict:
        py, code, tag, e = rows[name]
        if name == "AMICAL":
            return run_cached(py, code, tag, files, env=e, use_cache=not args.no_cache)
        return run_worker(py, code, tag, files, env=e)

    out: dict = {"conditions": asdict(cond), "realisations": args.realisations}
    if not args.skip_speed:
        speed = speed_cubes(args.nints, args.files)
        print(f"{args.files} files x {args.nints} integrations, F480M, 69x69")
        print(f"{'tool':<8} {'ms/int':>8} {'MB above imports':>17} {'wall s (process)':>17}")
        for name, (py, code, tag, e) in rows.items():
            per_int, mem, wall = summary(run_worker(py, code, tag, speed, env=e))
            out.setdefault("speed", {})[name] = {"ms_per_int": per_int, "mb": mem,
                                                 "wall_s": wall}
            print(f"{name:<8} {per_int:>8.3f} {mem:>17.1f} {wall:>17.2f}")
    levels = [f"{p:.0e}" for p in args.photons] + (["noiseless"] if args.noiseless else [])
    results: dict[str, dict[str, list[float]]] = {}
    for level in levels:
        files = [p for k in range(args.realisations) for p in precision_pair(cond, level, k)]
        results[level] = {name: calibrated_rms(precision_run(name, files)) for name in rows}
    if results:
        print_precision(cond, results, args.realisations)
    out["cp_rms_deg"] = results
    if args.response:
        files = response_files(cond)
        res = {name: precision_run(name, files) for name in rows}
        f0 = res[next(iter(rows))]["files"][1]
        truth = truth_cp(np.asarray(f0["u"]), np.asarray(f0["v"]), f0["wave"], f0["band"])
        out["response"] = {name: companion_response(r, truth) for name, r in res.items()}
        print(f"companion response (noiseless dmag {RESPONSE_DMAG:g} binaries, "
              f"{len(RESPONSE_POSITIONS)} positions 100-350 mas; CP rms over the truth's "
              f"rms {np.sqrt(np.mean(truth**2)):.3f} deg): "
              + ", ".join(f"{k} {v:.4f}" for k, v in out["response"].items()))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
