"""Readers: ami3's caloi files through third-party OIFITS loaders.

Usage: ``PYTHONPATH=. .venv/bin/python benchmarks/oifits_loaders.py [FILE_OR_DIR ...]``
(default: the ``*_caloi.fits`` under ``benchmarks/_work/real/ami3``, as written by
``benchmarks/real_vs_amical.py``, else those of ``demo-output``).

The loaders run in their own virtual environments, never imported by ami3:
``benchmarks/.venv-amical`` for AMICAL (made by ``benchmarks/vs_amical.py``; reused if
present, else ``amical`` is installed into the loaders venv) and
``benchmarks/.venv-loaders`` (created here: ``pip install fouriever oifits``). Each loader
reads every file; printed: file, loader, ok/error, number of V2 and of CP it found.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
VENV_LOADERS = HERE / ".venv-loaders"
VENV_AMICAL = HERE / ".venv-amical"

WORKER = r'''
import json, sys, warnings, io, contextlib
warnings.filterwarnings("ignore")
import numpy as np

def count(x):
    return int(np.size(x))

def amical_load(path):
    import amical
    d = amical.load(path)
    return count(d["OI_VIS2"]["VIS2DATA"]), count(d["OI_T3"]["T3PHI"])

def amical_loadc(path):
    import amical
    d = amical.loadc(path)
    return count(d.vis2), count(d.cp)

def fouriever_load(path):
    import os
    from fouriever import uvfit
    d = uvfit.data(idir=os.path.dirname(path) + "/", fitsfiles=[os.path.basename(path)])
    dat = d.data_list[0][0] if hasattr(d, "data_list") else d
    v2 = dat.get("v2", []) if isinstance(dat, dict) else []
    cp = dat.get("cp", []) if isinstance(dat, dict) else []
    return count(v2), count(cp)

def oifits_open(path):
    import oifits
    d = oifits.open(path, quiet=True)
    return len(d.vis2), len(d.t3)

LOADERS = {"amical.load": amical_load, "amical.loadc": amical_loadc,
           "fouriever uvfit.data": fouriever_load, "oifits.open": oifits_open}
names, paths = sys.argv[1].split(","), sys.argv[2:]
rows = []
for path in paths:
    for name in names:
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                nv2, ncp = LOADERS[name](path)
            rows.append([path, name, "ok", nv2, ncp])
        except Exception as exc:  # report, do not stop
            rows.append([path, name, f"error: {type(exc).__name__}: {exc}"[:120], "-", "-"])
print("LOADERS_JSON " + json.dumps(rows))
'''


def _has(py: Path, module: str) -> bool:
    return py.exists() and subprocess.run([str(py), "-c", f"import {module}"],
                                          capture_output=True).returncode == 0


def ensure_venvs() -> dict[str, Path]:
    """{loader group: python}; creates .venv-loaders (fouriever, oifits[, amical])."""
    py = VENV_LOADERS / "bin" / "python"
    if not py.exists():
        subprocess.run([sys.executable, "-m", "venv", str(VENV_LOADERS)], check=True)
    amical_py = VENV_AMICAL / "bin" / "python"
    wanted = ["fouriever", "oifits"] + ([] if _has(amical_py, "amical") else ["amical"])
    missing = [m for m in wanted if not _has(py, m)]
    if missing:
        subprocess.run([str(py), "-m", "pip", "install", "-q", *missing], check=True)
    return {"amical": amical_py if _has(amical_py, "amical") else py, "other": py}


def default_files() -> list[Path]:
    for root in (HERE / "_work" / "real" / "ami3", HERE.parent / "demo-output"):
        files = sorted(root.rglob("*_caloi.fits"))
        if files:
            return files
    return []


def main(argv: list[str]) -> int:
    files = []
    for arg in argv:
        p = Path(arg)
        files += sorted(p.rglob("*_caloi.fits")) if p.is_dir() else [p]
    files = files or default_files()
    if not files:
        print("no *_caloi.fits files: run benchmarks/real_vs_amical.py or `ami3 demo` first")
        return 2
    pys = ensure_venvs()
    script = HERE / "_work" / "oifits_loaders_worker.py"
    script.parent.mkdir(parents=True, exist_ok=True)
    script.write_text(WORKER)
    rows = []
    for py, names in ((pys["amical"], "amical.load,amical.loadc"),
                      (pys["other"], "fouriever uvfit.data,oifits.open")):
        proc = subprocess.run([str(py), str(script), names, *map(str, files)],
                              capture_output=True, text=True)
        line = [x for x in proc.stdout.splitlines() if x.startswith("LOADERS_JSON ")]
        if not line:
            rows += [[str(f), names, f"worker failed: {proc.stderr[-200:]}", "-", "-"]
                     for f in files]
            continue
        rows += json.loads(line[0].split(" ", 1)[1])
    rows.sort(key=lambda r: (r[0], r[1]))
    table = [("file", "loader", "status", "n V2", "n CP")]
    table += [(Path(r[0]).name, r[1], r[2], str(r[3]), str(r[4])) for r in rows]
    widths = [max(len(r[i]) for r in table) for i in range(5)]
    for r in table:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())
    return 0 if all(r[2] == "ok" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
