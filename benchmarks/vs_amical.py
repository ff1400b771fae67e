"""ami3 against AMICAL on the same simulated F480M cubes: speed, memory and CP precision.

Usage: ``PYTHONPATH=. python benchmarks/vs_amical.py [--nints 1000] [--files 4]
[--skip-amical]``.

AMICAL runs in its own virtual environment ``benchmarks/.venv-amical`` (created here with
``pip install amical`` when missing; never a dependency of ami3), in a separate process, with
``select_clean_data(clip=False, isz=69)`` + ``extract_bs(peakmethod='fft')``. ami3 runs
crop + extract (default ``dft`` method). Printed, side by side:

- per-integration time of cleaning + extraction and the memory above the post-import
  footprint, for ``--files`` cubes of ``--nints`` integrations (in one process);
- the whole-process wall time (imports included) for those files;
- the calibrated CP rms (target point source minus an independent point-source
  calibrator, 35 triangles) for 100 integrations of 1e6 and of 1e8 photons.

Timings on a shared machine are noisy; say so when quoting them.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
WORK = HERE / "_work"
VENV = HERE / ".venv-amical"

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
    bs = amical.extract_bs(cube, path, targetname="sim", bs_multi_tri=False, maskname="g7",
                           fw_splodge=0.7, display=False, peakmethod="fft")
    dt = time.perf_counter() - t0
    out["files"].append({"path": path, "seconds": dt, "nints": int(len(cube)),
                         "cp": np.asarray(bs.cp).tolist(), "e_cp": np.asarray(bs.e_cp).tolist(),
                         "rss_above_import_mb": rss() - base})
out["wall_s"] = time.perf_counter() - t_start
print("AMICAL_JSON " + json.dumps(out))
'''

AMI3_WORKER = r'''
import json, logging, sys, time
t_start = time.perf_counter()
import numpy as np
from ami3.datamodels.calints import read_calints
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
    exp = read_calints(path)
    t0 = time.perf_counter()
    crop = CropStep.call(exp)
    t1 = time.perf_counter()
    step = ExtractStep()
    step.run(crop)
    t2 = time.perf_counter()
    m = step.mean
    out["files"].append({"path": path, "seconds": t2 - t0, "crop_s": t1 - t0, "extract_s": t2 - t1,
                         "nints": exp.nints, "cp": m.cp.tolist(), "e_cp": m.cp_err.tolist(),
                         "rss_above_import_mb": rss() - base})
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


def simulate(nints: int, files: int, realisations: int = 1
             ) -> tuple[list[Path], dict[tuple[str, int], tuple[Path, Path]]]:
    """Speed cubes (point sources) and calibrated-precision pairs (1e6, 1e8 photons)."""
    from ami3.simulate import SimParams, simulate_exposure

    WORK.mkdir(parents=True, exist_ok=True)
    speed = []
    for k in range(files):
        p = WORK / f"speed{k}_nints{nints}_calints.fits"
        if not p.exists():
            simulate_exposure(SimParams(nints=nints, photons=1e7, seed=10 + k, jitter_px=0.02,
                                        piston_rms_nm=20.0, visit_seed=1)).write(p)
        speed.append(p)
    pairs = {}
    for photons in (1e6, 1e8):
        for k in range(realisations):
            pair = []
            for role, seed in (("tgt", 100 + k), ("cal", 200 + k)):
                p = WORK / f"prec_{role}_{photons:.0e}_r{k}_calints.fits"
                if not p.exists():
                    simulate_exposure(SimParams(nints=100, photons=photons, seed=seed,
                                                jitter_px=0.02, piston_rms_nm=20.0,
                                                visit_seed=1, is_psf=role == "cal")).write(p)
                pair.append(p)
            pairs[(f"{photons:.0e}", k)] = tuple(pair)
    return speed, pairs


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nints", type=int, default=1000)
    ap.add_argument("--files", type=int, default=4)
    ap.add_argument("--realisations", type=int, default=5,
                    help="independent target/calibrator pairs per photon level")
    ap.add_argument("--skip-amical", action="store_true")
    args = ap.parse_args()
    speed, pairs = simulate(args.nints, args.files, args.realisations)
    env = {**os.environ, "PYTHONPATH": str(HERE.parent)}
    rows = {"ami3": (sys.executable, AMI3_WORKER, "AMI3", env)}
    if not args.skip_amical:
        rows["AMICAL"] = (str(ensure_amical()), AMICAL_WORKER, "AMICAL", None)
    print(f"{args.files} files x {args.nints} integrations, F480M, 69x69; precision: 100 "
          "integrations, target and calibrator point sources (independent noise), mean +- "
          f"scatter over {args.realisations} pairs")
    print(f"{'tool':<8} {'ms/int':>8} {'MB above imports':>17} {'wall s (process)':>17} "
          f"{'cal CP rms 1e6 (deg)':>22} {'cal CP rms 1e8 (deg)':>22}")
    for name, (py, code, tag, e) in rows.items():
        s = run_worker(py, code, tag, speed, env=e)
        per_int, mem, wall = summary(s)
        cells = []
        for level in ("1e+06", "1e+08"):
            files = [p for k in range(args.realisations) for p in pairs[(level, k)]]
            r = np.array(calibrated_rms(run_worker(py, code, tag, files, env=e)))
            cells.append(f"{r.mean():.4f} +- {r.std(ddof=1) if len(r) > 1 else 0:.4f}")
        print(f"{name:<8} {per_int:>8.3f} {mem:>17.1f} {wall:>17.2f} {cells[0]:>22} "
              f"{cells[1]:>22}")


if __name__ == "__main__":
    main()
