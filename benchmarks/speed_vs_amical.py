"""``ami3 run`` (default configuration, and with every intermediate saved) against AMICAL.

Usage: ``PYTHONPATH=. python benchmarks/speed_vs_amical.py [--nints 1000] [--files 4]
[--repeats 3] [--jobs-files 8] [--skip-jobs] [--json PATH] [--baseline CHECKOUT]``.

The workload of ``benchmarks/vs_amical.py``: ``--files`` simulated F480M point-source cubes
of ``--nints`` integrations (made in ``benchmarks/_work`` when missing), the first half
science, the rest calibrators. Each measurement is one whole process, imports included:

- AMICAL: ``select_clean_data`` + ``extract_bs`` on every file, in its own virtual
  environment ``benchmarks/.venv-amical`` (``vs_amical.ensure_amical``);
- ``ami3 run`` with the shipped default configuration (saves the final products:
  ``_oi``, ``_caloi``) into a fresh folder;
- ``ami3 run`` with every intermediate saved as well (``_badpix``, ``_crop``, ``_rawoi``:
  each step's ``save_results = true``).

With ``--baseline`` (another checkout, e.g. ``/work/main``) both ami3 configurations are
also run from there, so old and new are measured side by side. All alternate (the order
reverses every repeat); the median of ``--repeats`` is
printed, with a per-step table in ms per integration (from each step's ``-v`` log lines:
processing, and writing its product), the bytes written and the peak resident memory.
Then ``--jobs-files`` files: ``ami3 run --jobs 2`` against AMICAL in two processes of half
the files each, side by side.

The load average is printed with every measurement: on a shared machine the timings are
indicative only; the ratios of one run, measured alternately, are the figure to compare.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

from vs_amical import AMICAL_WORKER, WORK, ensure_amical, speed_cubes  # noqa: E402

#: What the all-intermediates configuration adds to the default.
ALL_INTERMEDIATES = ("\n[steps.badpix]\nsave_results = true\n[steps.crop]\nsave_results = true\n"
                     "[steps.extract]\nsave_results = true\n")
STEP_LINE = re.compile(r"ami3\.step\.(\w+): \w+ (done in|wrote its product in) ([0-9.]+) s")
AMI3_STEPS = ("badpix", "crop", "extract", "clip", "calibrate")


def load() -> str:
    """The 1-minute load average and the number of CPUs."""
    return f"load {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs"


def measure(cmd: list[str], env: dict) -> tuple[float, float, str]:
    """(wall s, peak RSS MB, stdout + stderr) of ``cmd``; the RSS by GNU time when present
    (the largest of the process and its workers), else NaN."""
    gnu_time = Path("/usr/bin/time")
    with tempfile.NamedTemporaryFile("r", suffix=".txt") as note:
        wrap = [str(gnu_time), "-f", "%M", "-o", note.name] if gnu_time.exists() else []
        t0 = time.perf_counter()
        proc = subprocess.run(wrap + cmd, capture_output=True, text=True, env=env)
        wall = time.perf_counter() - t0
        if proc.returncode not in (0, 4):
            raise RuntimeError(f"{cmd[:4]} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
        rss = float(Path(note.name).read_text().split()[-1]) / 1024.0 if wrap else float("nan")
    return wall, rss, proc.stdout + proc.stderr


def run_config(folder: Path, science: list[Path], calibrators: list[Path], extra: str) -> Path:
    from ami3.cli.demo import write_run_config

    shutil.rmtree(folder, ignore_errors=True)
    path = write_run_config(folder / "run.toml", science, calibrators, folder / "out")
    path.write_text(path.read_text() + extra)
    return path


def ami3_cmd(config: Path, jobs: int = 1) -> list[str]:
    return [sys.executable, "-m", "ami3", "run", str(config), "-v", "--no-progress", "--force",
            "--jobs", str(jobs)]


def tree_env(root: Path) -> dict:
    """The environment that runs ami3 from the checkout ``root``."""
    return {**os.environ, "PYTHONPATH": f"{root}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}


def ami3_run(config: Path, jobs: int, env: dict) -> dict:
    out = config.parent / "out"
    shutil.rmtree(out, ignore_errors=True)
    before = load()
    wall, rss, text = measure(ami3_cmd(config, jobs), env)
    steps: dict[str, float] = {}
    for alias, what, sec in STEP_LINE.findall(text):
        key = alias if what == "done in" else f"{alias} (write)"
        steps[key] = steps.get(key, 0.0) + float(sec)
    written = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return {"wall_s": wall, "rss_mb": rss, "steps_s": steps, "bytes": written,
            "products": sorted(p.name for p in out.glob("*.fits")), "load": before}


def amical_run(python: Path, groups: list[list[Path]]) -> dict:
    """AMICAL on each group of files, one process per group, all at once."""
    script = WORK / "amical_speed_worker.py"
    script.write_text(AMICAL_WORKER)
    before = load()
    t0 = time.perf_counter()
    procs = [subprocess.Popen([str(python), str(script), *map(str, g)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for g in groups]
    results = []
    for p in procs:
        out, err = p.communicate()
        line = [x for x in out.splitlines() if x.startswith("AMICAL_JSON ")]
        if p.returncode or not line:
            raise RuntimeError(f"AMICAL worker failed:\n{err[-3000:]}")
        results.append(json.loads(line[0].split(" ", 1)[1]))
    wall = time.perf_counter() - t0
    files = [f for r in results for f in r["files"]]
    return {"wall_s": wall, "load": before,
            "steps_s": {"AMICAL clean": sum(f["clean_s"] for f in files),
                        "AMICAL extract": sum(f["extract_s"] for f in files)},
            "import_s": statistics.median(r["import_s"] for r in results)}


def median_of(runs: list[dict]) -> dict:
    """Per-key medians over repeats (wall, RSS and each step)."""
    keys = sorted({k for r in runs for k in r["steps_s"]})
    out = {"wall_s": statistics.median(r["wall_s"] for r in runs),
           "walls": [round(r["wall_s"], 2) for r in runs],
           "loads": [r["load"] for r in runs],
           "steps_s": {k: statistics.median(r["steps_s"].get(k, 0.0) for r in runs)
                       for k in keys}}
    for key in ("rss_mb", "bytes", "import_s"):
        if key in runs[0]:
            out[key] = statistics.median(r[key] for r in runs)
    return out


def print_table(results: dict[str, dict], nints_total: int) -> None:
    names = list(results)
    order = [row for s in AMI3_STEPS for row in (s, f"{s} (write)")]
    order += ["AMICAL clean", "AMICAL extract"]
    found = {k for r in results.values() for k in r["steps_s"]}
    rows = [row for row in order if row in found] + sorted(found - set(order))
    print(f"\nms per integration ({nints_total} integrations), median of the repeats")
    print(f"{'step':24s}" + "".join(f"{n:>18s}" for n in names))
    for row in rows:
        cells = []
        for n in names:
            sec = results[n]["steps_s"].get(row)
            cells.append(f"{1e3 * sec / nints_total:18.3f}" if sec is not None else " " * 18)
        print(f"{row:24s}" + "".join(cells))
    print(f"{'steps, sum':24s}" + "".join(
        f"{1e3 * sum(results[n]['steps_s'].values()) / nints_total:18.3f}" for n in names))
    print(f"{'whole process':24s}" + "".join(
        f"{1e3 * results[n]['wall_s'] / nints_total:18.3f}" for n in names))
    print(f"{'whole process, s':24s}" + "".join(f"{results[n]['wall_s']:18.2f}" for n in names))
    for key, label, scale in (("rss_mb", "peak RSS, MB", 1.0), ("bytes", "written, MB", 1e-6)):
        print(f"{label:24s}" + "".join(
            f"{results[n][key] * scale:18.0f}" if key in results[n] else " " * 18
            for n in names))
    print("walls per repeat: " + "; ".join(f"{n} {results[n]['walls']}" for n in names))
    print("load before each: " + "; ".join(f"{n} {results[n]['loads']}" for n in names))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nints", type=int, default=1000)
    ap.add_argument("--files", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--jobs-files", type=int, default=8)
    ap.add_argument("--skip-jobs", action="store_true")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--baseline", type=Path, help="also run both configurations from this "
                    "checkout (e.g. the main branch), alternating with the others")
    return ap.parse_args(argv)


def compare(python: Path, cubes: list[Path], repeats: int, jobs: int, tmp: Path,
            env: dict, baseline: Path | None = None) -> dict[str, dict]:
    half = len(cubes) // 2
    extras = {"ami3 default": "", "ami3 all saved": ALL_INTERMEDIATES}
    roots = {"": env} if baseline is None else {"": env, " (base)": tree_env(baseline)}
    configs, envs = {}, {}
    for tag, tree in roots.items():  # the baseline checkout runs the same configurations
        for name, extra in extras.items():
            configs[name + tag] = run_config(tmp / f"{name[5:]}{tag}".replace(" ", "-"),
                                             cubes[:half], cubes[half:], extra)
            envs[name + tag] = tree
    groups = [cubes[i::jobs] for i in range(jobs)]
    runs: dict[str, list[dict]] = {"AMICAL": [], **{k: [] for k in configs}}
    for rep in range(repeats):
        order = list(runs) if rep % 2 == 0 else list(runs)[::-1]
        for name in order:
            res = (amical_run(python, groups) if name == "AMICAL"
                   else ami3_run(configs[name], jobs, envs[name]))
            runs[name].append(res)
            print(f"  repeat {rep + 1} {name:15s} {res['wall_s']:7.2f} s  ({res['load']})",
                  flush=True)
    return {name: median_of(r) for name, r in runs.items()}


def main() -> None:
    args = parse_args()
    python = ensure_amical()
    n_all = max(args.files, 0 if args.skip_jobs else args.jobs_files)
    cubes = speed_cubes(args.nints, n_all)
    env = tree_env(ROOT)
    report = {}
    with tempfile.TemporaryDirectory(prefix="ami3-speed-") as tmp:
        print(f"{args.files} files x {args.nints} integrations, one process ({load()})")
        serial = compare(python, cubes[:args.files], args.repeats, 1, Path(tmp), env,
                         args.baseline)
        print_table(serial, args.files * args.nints)
        report["serial"] = serial
        if not args.skip_jobs:
            print(f"\n{args.jobs_files} files, ami3 run --jobs 2 against AMICAL in 2 "
                  f"processes ({load()})")
            jobs = compare(python, cubes[:args.jobs_files], args.repeats, 2, Path(tmp), env,
                           args.baseline)
            print_table(jobs, args.jobs_files * args.nints)
            report["jobs2"] = jobs
    for key, res in report.items():
        base = res["AMICAL"]["wall_s"]
        print(f"{key}: " + ", ".join(f"AMICAL / {name} = {base / r['wall_s']:.2f}x"
                                     for name, r in res.items() if name != "AMICAL"))
    print(f"finished ({load()}); timings on a shared machine are indicative")
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
