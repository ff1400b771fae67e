"""Run configurations: ``[inputs]``, ``[pipeline]`` and ``[steps.<alias>]`` of a TOML file.

```toml
[inputs]
science = ["data/jw*_calints.fits"]      # globs, relative to this file
calibrators = ["cal/jw*_calints.fits"]
# association = "asn.json"               # jwst association: products[0].members
# calibrator_targets = ["HD 37093"]      # these targets are calibrators (besides IS_PSF)
# [[inputs.groups]]                      # explicit pairing (overrides the automatic one)
# science = "jw01093012001_*_calints.fits"
# calibrators = ["jw01093015001_*_calints.fits"]

[pipeline]
output_dir = "ami3-output"

[steps.extract]
method = "fft"
```

Relative paths. A path written in the TOML file resolves against the folder of that
file; a path given on the command line (``--output-dir``, or a ``--set`` value such as
``--set steps.crop.output_dir=crops``) against the current working directory. This holds
for every path key: ``inputs.science``, ``inputs.calibrators``, ``inputs.association``,
``pipeline.output_dir``, ``steps.<alias>.output_dir`` and ``steps.calibrate.calibrators``
(``output_file`` is a file name inside the step's output folder; ``[[inputs.groups]]``
holds file-name globs, not paths). A loaded RunConfig holds absolute paths only (an
empty ``output_dir`` still means the current folder), so the folder a run is started
from matters only for the command line's paths.
"""

from __future__ import annotations

import glob
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ami3.stpipe.config import absolute_paths, load_toml, merge, parse_assignment, raise_problems

TOP_LEVEL = ("inputs", "pipeline", "steps", "execution")
INPUT_KEYS = ("science", "calibrators", "association", "calibrator_targets", "groups")


@dataclass
class RunConfig:
    """A resolved run: input files and the pipeline configuration (pipeline + steps)."""

    science: list[Path]
    calibrators: list[Path]
    pipeline: dict[str, Any]
    execution: dict[str, Any] = field(default_factory=dict)
    calibrator_targets: list[str] = field(default_factory=list)
    source: Path | None = None
    #: ``[[inputs.groups]]`` tables: explicit science/calibrator pairings (ami3.batch.grouping)
    groups: list[dict[str, Any]] = field(default_factory=list)


def _expand(patterns: Any, base: Path, where: str, problems: list[str]) -> list[Path]:
    if isinstance(patterns, str):
        patterns = [patterns]
    if not isinstance(patterns, list) or not all(isinstance(p, str) for p in patterns):
        problems.append(f"{where}: expected a list of file names or globs, got {patterns!r}")
        return []
    files: list[Path] = []
    for pattern in patterns:
        full = pattern if Path(pattern).is_absolute() else str(base / pattern)
        matches = sorted(glob.glob(full)) or ([full] if Path(full).is_dir() else [])
        if Path(full).is_dir():
            matches = sorted(glob.glob(str(Path(full) / "*_calints.fits")))
        if not matches:
            problems.append(f"{where}: {pattern!r} matches no file")
        files += [Path(m) for m in matches]
    return list(dict.fromkeys(files))


def _association(path: Path, problems: list[str]) -> tuple[list[Path], list[Path]]:
    try:
        members = json.loads(path.read_text())["products"][0]["members"]
    except FileNotFoundError:
        problems.append(f"inputs.association: {path} does not exist")
        return [], []
    except OSError as exc:
        problems.append(f"inputs.association: {path}: cannot read it: {exc.strerror or exc}")
        return [], []
    except (ValueError, KeyError, IndexError, TypeError) as exc:
        problems.append(f"inputs.association: {path} is not a jwst association ({exc})")
        return [], []
    sci, cal = [], []
    for m in members:
        kind = str(m.get("exptype", "")).lower()
        target = sci if kind == "science" else cal if kind == "psf" else None
        if target is not None:
            target.append(path.parent / m["expname"])
    return sci, cal


#: (section, key) of the values that are paths (or lists of them); "steps.*" is every
#: step.
PATH_KEYS = (("inputs", "science"), ("inputs", "calibrators"), ("inputs", "association"),
             ("pipeline", "output_dir"), ("steps.*", "output_dir"),
             ("steps.calibrate", "calibrators"))


def resolve_paths(data: dict[str, Any], base: Path) -> dict[str, Any]:
    """A copy of configuration ``data`` with every relative path (``PATH_KEYS``) made
    absolute against ``base``: the TOML file's folder, or the current folder for the
    command line's values."""
    data = merge(data)
    for section, key in PATH_KEYS:
        head, _, alias = section.partition(".")
        tables = data.get(head)
        if not isinstance(tables, dict):
            continue
        if alias:
            tables = [t for a, t in tables.items() if alias in ("*", a) and isinstance(t, dict)]
        else:
            tables = [tables]
        for table in tables:
            if key in table:
                table[key] = absolute_paths(table[key], base)
    return data


def load_run_config(path: str | Path | None, sets: list[str] = (),
                    output_dir: str | None = None, *, check_files: bool = True,
                    problems_out: list[str] | None = None) -> RunConfig:
    """Read, merge (file < ``--set`` < ``--output-dir``) and check a run configuration."""
    base = Path(path).resolve().parent if path else Path.cwd()
    data = resolve_paths(load_toml(path), base) if path else {}
    for text in sets:  # the command line's paths: relative to the current folder
        data = merge(data, resolve_paths(parse_assignment(text), Path.cwd()))
    problems = [f"unknown section [{k}]; valid: {', '.join(TOP_LEVEL)}" for k in data
                if k not in TOP_LEVEL]
    inputs = data.get("inputs", {})
    problems += [f"inputs: unknown key {k!r}; valid: {', '.join(INPUT_KEYS)}" for k in inputs
                 if k not in INPUT_KEYS]
    science, calibrators = [], []
    if check_files:
        science = _expand(inputs.get("science", []), base, "inputs.science", problems)
        calibrators = _expand(inputs.get("calibrators", []), base, "inputs.calibrators", problems)
        if inputs.get("association"):
            s, c = _association(base / inputs["association"], problems)
            science, calibrators = science + s, calibrators + c
    if output_dir:  # the command line's, relative to the current folder
        data = merge(data, {"pipeline": {"output_dir": str(Path(output_dir).resolve())}})
    if problems_out is not None:
        problems_out += problems
    else:
        raise_problems(problems, str(path) if path else None)
    return RunConfig(science=science, calibrators=calibrators,
                     pipeline={**data.get("pipeline", {}), "steps": data.get("steps", {})},
                     execution=data.get("execution", {}),
                     calibrator_targets=list(inputs.get("calibrator_targets", [])),
                     source=Path(path) if path else None,
                     groups=list(inputs.get("groups", [])))
