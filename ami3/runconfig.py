"""Run configurations: ``[inputs]``, ``[pipeline]`` and ``[steps.<alias>]`` of a TOML file.

```toml
[inputs]
science = ["data/jw*_calints.fits"]      # globs, relative to this file
calibrators = ["cal/jw*_calints.fits"]
# association = "asn.json"               # jwst association: products[0].members
# calibrator_targets = ["HD 37093"]      # these targets are calibrators (besides IS_PSF)
# roles = "header"                       # IS_PSF = T makes a listed science a calibrator;
#                                        # "listed": the lists decide (IS_PSF: a warning)
# [[inputs.groups]]                      # explicit pairing (overrides the automatic one)
# science = "jw01093012001_*_calints.fits"
# calibrators = ["jw01093015001_*_calints.fits"]

[pipeline]
output_dir = "ami3-output"

[steps.extract]
method = "fft"
```
"""

from __future__ import annotations

import glob
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ami3.stpipe.config import load_toml, merge, parse_assignment, raise_problems

TOP_LEVEL = ("inputs", "pipeline", "steps", "execution")
INPUT_KEYS = ("science", "calibrators", "association", "calibrator_targets", "groups",
              "roles")
#: ``[inputs] roles``: "header" (IS_PSF decides, the default) or "listed" (the lists do).
ROLE_MODES = ("header", "listed")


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
    #: ``[inputs] roles``: who decides a listed file's role (see ROLE_MODES)
    roles: str = "header"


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


def load_run_config(path: str | Path | None, sets: list[str] = (),
                    output_dir: str | None = None, *, check_files: bool = True,
                    problems_out: list[str] | None = None) -> RunConfig:
    """Read, merge (file < ``--set`` < ``--output-dir``) and check a run configuration."""
    data: dict[str, Any] = load_toml(path) if path else {}
    base = Path(path).resolve().parent if path else Path.cwd()
    for text in sets:
        data = merge(data, parse_assignment(text))
    problems = [f"unknown section [{k}]; valid: {', '.join(TOP_LEVEL)}" for k in data
                if k not in TOP_LEVEL]
    inputs = data.get("inputs", {})
    problems += [f"inputs: unknown key {k!r}; valid: {', '.join(INPUT_KEYS)}" for k in inputs
                 if k not in INPUT_KEYS]
    roles = inputs.get("roles", "header")
    if roles not in ROLE_MODES:
        problems.append(f"inputs.roles: {roles!r} is not one of "
                        f"{', '.join(repr(m) for m in ROLE_MODES)}")
    science, calibrators = [], []
    if check_files:
        science = _expand(inputs.get("science", []), base, "inputs.science", problems)
        calibrators = _expand(inputs.get("calibrators", []), base, "inputs.calibrators", problems)
        if inputs.get("association"):
            s, c = _association(base / inputs["association"], problems)
            science, calibrators = science + s, calibrators + c
    out_dir = data.get("pipeline", {}).get("output_dir")
    if out_dir and not Path(out_dir).is_absolute():
        data = merge(data, {"pipeline": {"output_dir": str(base / out_dir)}})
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
                     groups=list(inputs.get("groups", [])),
                     roles=roles if roles in ROLE_MODES else "header")
