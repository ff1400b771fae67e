"""ami3 and AMICAL side by side on the real program-1093 pairs.

Usage: ``PYTHONPATH=. .venv/bin/python benchmarks/real_vs_amical.py [--data DIR]
[--filters F480M,F430M,F380M]``.

For each filter: AB Dor (obs 012) calibrated by HD 37093 (obs 015), by both tools, and
calibrator against calibrator (HD 37093 split into the first and second half of its
integrations, one half calibrated by the other). ami3 runs its default pipeline
(``build_pipeline``: badpix -> crop -> extract -> clip -> calibrate); AMICAL runs in its own
venv ``benchmarks/.venv-amical`` (made by ``benchmarks/vs_amical.py``, or here when missing)
with ``select_clean_data(isz=69, r1=32, dr=2, apod=True, window=32, clip=False)``,
``extract_bs(maskname='g7', instrum='NIRISS', peakmethod='fft', fw_splodge=0.7)`` and
``calibrate``.

Matching: both tools number the holes the same way (AMICAL's NIRISS ``g7`` holes are the
table of ami-facts.md), so baselines and triangles are matched by their hole numbers; a
triangle whose holes come in another order has its CP sign flipped by the permutation's
parity. A remaining global CP sign (the tools' Fourier sign conventions) is found from
the data (the sign that minimises the difference) and printed. Printed per filter:
rms of the CP difference (deg) and of the difference in units of the combined error,
the same for V2 (relative), the ratio of the error bars, and the cal-vs-cal residual CP
rms of each tool (the calibration floor).
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
WORK = HERE / "_work" / "real"
VENV = HERE / ".venv-amical"
FILTER_EXP = {"F480M": "03102", "F430M": "03103", "F380M": "03104"}

AMICAL_WORKER = r'''
import json, sys, warnings
warnings.filterwarnings("ignore")
import numpy as np
import amical
pairs = json.loads(sys.argv[1])
out = []
done = {}
def extract(path, filt):
    """(raw observables, integrations used) of one file, extracted once per run."""
    if path not in done:
        cube = amical.select_clean_data(path, clip=False, isz=69, r1=32, dr=2, apod=True,
                                        window=32, f_kernel=None, ihdu=0, display=False)
        bs = amical.extract_bs(cube, path, maskname="g7", filtname=filt, instrum="NIRISS",
                               targetname="x", bs_multi_tri=False, peakmethod="fft",
                               fw_splodge=0.7, display=False)
        done[path] = (bs, int(len(cube)))
    return done[path]
for label, filt, sci, cal in pairs:
    (bs_t, n_t), (bs_c, n_c) = extract(sci, filt), extract(cal, filt)
    c = amical.calibrate(bs_t, bs_c)
    m = bs_t.mask
    bl = (np.asarray(m.bl2h_ix).T + 1).tolist()
    b2 = np.asarray(m.bs2bl_ix)
    h = np.asarray(m.bl2h_ix)
    tri = [[int(h[0, b1]) + 1, int(h[1, b1]) + 1, int(h[1, b2]) + 1] for b1, b2 in b2[:2].T]
    out.append({"label": label, "filter": filt, "cp": np.ravel(c.cp).tolist(),
                "e_cp": np.ravel(c.e_cp).tolist(), "v2": np.ravel(c.vis2).tolist(),
                "e_v2": np.ravel(c.e_vis2).tolist(), "bl": bl, "tri": tri,
                "frames": [n_t, n_c]})
print("AMICAL_JSON " + json.dumps(out))
'''


def ensure_amical() -> Path:
    py = VENV / "bin" / "python"
    if not py.exists():
        subprocess.run([sys.executable, "-m", "venv", str(VENV)], check=True)
    if subprocess.run([str(py), "-c", "import amical"], capture_output=True).returncode:
        subprocess.run([str(py), "-m", "pip", "install", "-q", "amical"], check=True)
    return py


def split_halves(path: Path) -> tuple[Path, Path]:
    """Two primary-HDU calints files: the first and the second half of the integrations."""
    from astropy.io import fits

    WORK.mkdir(parents=True, exist_ok=True)
    with fits.open(path) as hdul:
        data, header = np.asarray(hdul[0].data), hdul[0].header.copy()
    n = data.shape[0] // 2
    out = []
    for k, part in enumerate((data[:n], data[n:2 * n]), start=1):
        p = WORK / path.name.replace("_calints.fits", f"_half{k}_calints.fits")
        h = header.copy()
        h["NINTS"] = n
        h["FILENAME"] = p.name
        fits.PrimaryHDU(part, h).writeto(p, overwrite=True)
        out.append(p)
    return out[0], out[1]


def _holes(sta_index) -> list[tuple[int, ...]]:
    """STA_INDEX rows -> hole numbers (ami3's OI_ARRAY: STA_INDEX n is HOLEn)."""
    return [tuple(int(i) for i in row) for row in np.asarray(sta_index)]


def run_ami3(pairs: list[tuple[str, str, Path, Path]]) -> list[dict]:
    from ami3.pipeline import build_pipeline

    out = []
    for label, filt, sci, cal in pairs:
        folder = WORK / "ami3" / label / filt
        pipe = build_pipeline({"output_dir": str(folder)})
        res = pipe.run_inputs([sci], [cal], progress=False)
        if res.failed:
            raise RuntimeError(f"ami3 failed on {label} {filt}: {res.failed}")
        out.append({"label": label, "filter": filt, **read_caloi(res.science[0].product_path)})
    return out


def read_caloi(path: Path) -> dict:
    """CP, V2 (with errors) and their hole numbers from an ami3 caloi file."""
    from ami3.datamodels.oifits import read_oifits

    oi = read_oifits(path)
    t3, v2 = oi.t3[0], oi.vis2[0]
    return {"cp": np.ravel(t3["T3PHI"]).tolist(), "e_cp": np.ravel(t3["T3PHIERR"]).tolist(),
            "v2": np.ravel(v2["VIS2DATA"]).tolist(), "e_v2": np.ravel(v2["VIS2ERR"]).tolist(),
            "bl": _holes(v2["STA_INDEX"]), "tri": _holes(t3["STA_INDEX"])}


def amical_copy(path: Path) -> Path:
    """A copy with V3I_YANG (0.5613 deg, the NIRISS value) added: the commissioning files
    lack it and AMICAL's NIRISS position-angle code requires it (it only rotates u, v)."""
    from astropy.io import fits

    out = WORK / "amical_inputs" / path.name
    out.parent.mkdir(parents=True, exist_ok=True)
    with fits.open(path) as hdul:
        hdul[0].header.setdefault("V3I_YANG", 0.5613)
        hdul.writeto(out, overwrite=True)
    return out


def run_amical(pairs) -> list[dict]:
    py = ensure_amical()
    WORK.mkdir(parents=True, exist_ok=True)
    pairs = [(lbl, f, amical_copy(s), amical_copy(c)) for lbl, f, s, c in pairs]
    script = WORK / "amical_real_worker.py"
    script.write_text(AMICAL_WORKER)
    arg = json.dumps([[lbl, f, str(s), str(c)] for lbl, f, s, c in pairs])
    proc = subprocess.run([str(py), str(script), arg], capture_output=True, text=True)
    line = [x for x in proc.stdout.splitlines() if x.startswith("AMICAL_JSON ")]
    if proc.returncode or not line:
        raise RuntimeError(f"AMICAL worker failed:\n{proc.stderr[-3000:]}")
    return json.loads(line[0].split(" ", 1)[1])


def _parity(order: tuple[int, ...]) -> int:
    """+1 for an even permutation of sorted(order), -1 for an odd one."""
    ref = sorted(order)
    perm = [ref.index(x) for x in order]
    sign = 1
    for i in range(len(perm)):
        for j in range(i + 1, len(perm)):
            if perm[i] > perm[j]:
                sign = -sign
    return sign


def aligned(a: dict, b: dict) -> dict[str, np.ndarray]:
    """b's CP and V2 re-ordered onto a's triangles and baselines (parity applied)."""
    tri_b = {tuple(sorted(t)): (k, _parity(tuple(t))) for k, t in enumerate(b["tri"])}
    bl_b = {tuple(sorted(t)): k for k, t in enumerate(b["bl"])}
    it = [tri_b[tuple(sorted(t))] for t in a["tri"]]
    ib = [bl_b[tuple(sorted(t))] for t in a["bl"]]
    par = np.array([p * _parity(tuple(t)) for (_, p), t in zip(it, a["tri"], strict=True)])
    k = [i for i, _ in it]
    return {"cp": par * np.asarray(b["cp"])[k], "e_cp": np.asarray(b["e_cp"])[k],
            "v2": np.asarray(b["v2"])[ib], "e_v2": np.asarray(b["e_v2"])[ib]}


def wrap(x):
    return (np.asarray(x) + 180.0) % 360.0 - 180.0


def compare(a: dict, b: dict) -> dict[str, float]:
    """ami3 (a) vs AMICAL (b) for one pair: rms differences, absolute and in sigmas."""
    bb = aligned(a, b)
    cp_a, e_a = np.asarray(a["cp"]), np.asarray(a["e_cp"])
    v2_a, ev_a = np.asarray(a["v2"]), np.asarray(a["e_v2"])
    diffs = {s: wrap(cp_a - s * bb["cp"]) for s in (1, -1)}
    sign = min(diffs, key=lambda s: float(np.sum(diffs[s] ** 2)))
    d = diffs[sign]
    dv = v2_a - bb["v2"]
    return {"sign": sign, "cp_rms_a": float(np.sqrt(np.mean(cp_a**2))),
            "cp_rms_b": float(np.sqrt(np.mean(bb["cp"] ** 2))),
            "dcp_rms": float(np.sqrt(np.mean(d**2))),
            "dcp_sig": float(np.sqrt(np.mean(d**2 / (e_a**2 + bb["e_cp"] ** 2)))),
            "dcp_sig1": float(np.sqrt(np.mean((d / e_a) ** 2))),
            "ecp_ratio": float(np.median(bb["e_cp"] / e_a)),
            "dv2_rel": float(np.sqrt(np.mean((dv / v2_a) ** 2))),
            "dv2_sig": float(np.sqrt(np.mean(dv**2 / (ev_a**2 + bb["e_v2"] ** 2)))),
            "dv2_sig1": float(np.sqrt(np.mean((dv / ev_a) ** 2))),
            "ev2_ratio": float(np.median(bb["e_v2"] / ev_a)),
            "mean_v2_a": float(np.mean(v2_a)), "mean_v2_b": float(np.mean(bb["v2"]))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(HERE.parent.parent / "shared/data/jwst-1093"))
    ap.add_argument("--filters", default="F480M,F430M,F380M")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    root = Path(args.data)
    pairs = []
    for filt in args.filters.split(","):
        e = FILTER_EXP[filt]
        sci = root / f"corr_jw01093012001_{e}_00001_nis_calints.fits"
        cal = root / f"corr_jw01093015001_{e}_00001_nis_calints.fits"
        h1, h2 = split_halves(cal)
        pairs += [("abdor", filt, sci, cal), ("calcal", filt, h1, h2)]
    report(run_ami3(pairs), run_amical(pairs))


def report(ours: list[dict], theirs: list[dict]) -> None:
    """Print the side-by-side tables."""
    print("AB Dor / HD 37093: ami3 vs AMICAL over the 35 triangles and 21 baselines (CP in deg;"
          " dX/sig: rms of the difference over the combined error sqrt(e1^2 + e2^2), dX/e1: "
          "over ami3's error alone - the tools' errors share the same photons, so /e1 is the "
          "stricter one; e ratio = median AMICAL / ami3 error)")
    print(f"{'filter':<7}{'sign':>5}{'CP rms ami3':>12}{'CP rms AMICAL':>14}{'dCP rms':>9}"
          f"{'dCP/sig':>9}{'dCP/e1':>8}{'eCP ratio':>10}{'dV2 rel':>9}{'dV2/sig':>9}"
          f"{'dV2/e1':>8}{'eV2 ratio':>10}{'<V2> ami3':>10}{'<V2> AMICAL':>12}")
    floor = []
    for a, b in zip(ours, theirs, strict=True):
        c = compare(a, b)
        if a["label"] == "calcal":
            floor.append((a["filter"], c, np.median(a["e_cp"]), np.median(b["e_cp"])))
            continue
        print(f"{a['filter']:<7}{c['sign']:>+5d}{c['cp_rms_a']:>12.3f}{c['cp_rms_b']:>14.3f}"
              f"{c['dcp_rms']:>9.3f}{c['dcp_sig']:>9.2f}{c['dcp_sig1']:>8.2f}"
              f"{c['ecp_ratio']:>10.2f}{c['dv2_rel']:>9.4f}{c['dv2_sig']:>9.2f}"
              f"{c['dv2_sig1']:>8.2f}{c['ev2_ratio']:>10.2f}"
              f"{c['mean_v2_a']:>10.3f}{c['mean_v2_b']:>12.3f}")
    print("\nCalibrator against calibrator (HD 37093, first half of the integrations "
          "calibrated by the second): residual CP rms (deg) and median formal CP error")
    print(f"{'filter':<7}{'ami3 rms':>10}{'ami3 med err':>13}{'AMICAL rms':>12}"
          f"{'AMICAL med err':>15}{'dCP rms':>9}")
    for filt, c, ea, eb in floor:
        print(f"{filt:<7}{c['cp_rms_a']:>10.3f}{ea:>13.3f}{c['cp_rms_b']:>12.3f}{eb:>15.3f}"
              f"{c['dcp_rms']:>9.3f}")


if __name__ == "__main__":
    main()
