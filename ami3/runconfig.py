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
"""

from __future__ import annotations

import glob
import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ami3.stpipe.config import (
    load_toml,
    merge,
    parse_assignment,
    raise_problems,
    unknown_key,
    validate_params,
)
from ami3.stpipe.params import Param

TOP_LEVEL = ("inputs", "pipeline", "steps", "execution")

#: The ``[inputs]`` section (besides ``[[inputs.groups]]``); a list may be given as one string.
INPUTS_SPEC = (
    Param("science", list, [], "science calints files or globs (or a folder of "
          "*_calints.fits), relative to this file", item=str),
    Param("calibrators", list, [], "point-source calibrator calints files or globs", item=str),
    Param("association", str, "", 'a jwst association JSON (its science and psf members) '
          'besides the lists above ("" for none)'),
    Param("calibrator_targets", list, [], "targets (TARGPROP or TARGNAME) that are "
          "calibrators besides those with IS_PSF = T", item=str),
)
#: One ``[[inputs.groups]]`` table: an explicit pairing that overrides the automatic one.
GROUP_SPEC = (
    Param("science", list, [], "file-name glob(s) of the science inputs of this group",
          item=str),
    Param("calibrators", list, [], "file-name glob(s) of their calibrators", item=str),
)
GROUPS_PARAM = Param("groups", list, [], "explicit pairings: [[inputs.groups]] tables")
INPUT_KEYS = tuple(p.name for p in INPUTS_SPEC) + (GROUPS_PARAM.name,)

BACKENDS = ("local", "dask")
#: The ``[execution]`` section: how ``ami3 run`` runs its tasks.
EXECUTION_SPEC = (
    Param("backend", str, "local", "engine: local worker processes or a Dask cluster",
          choices=BACKENDS),
    Param("jobs", int, 1, "local worker processes (or LocalCluster workers for dask)",
          bounds=(1, 512)),
    Param("scheduler", str, "", "Dask scheduler address, e.g. tcp://host:8786 (implies dask)"),
    Param("threads_per_worker", int, 1, "torch threads per task (same on every engine)",
          bounds=(1, 256)),
)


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
        return []  # check_sections has said so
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


def merged_config(path: str | Path | None, sets: Iterable[str] = ()) -> dict[str, Any]:
    """The configuration file's tables with the ``--set`` assignments laid over them."""
    data: dict[str, Any] = load_toml(path) if path else {}
    for text in sets:
        data = merge(data, parse_assignment(text))
    return data


def as_lists(values: Any, spec: tuple[Param, ...]) -> Any:
    """``values`` with a single string given for a list parameter made a one-item list."""
    if not isinstance(values, dict):
        return values
    kinds = {p.name: p.kind for p in spec}
    return {k: [v] if kinds.get(k) is list and isinstance(v, str) else v
            for k, v in values.items()}


def check_sections(data: dict[str, Any]) -> list[str]:
    """Every problem of the sections a run configuration's schema covers here.

    Unknown sections, ``[inputs]`` (with ``[[inputs.groups]]``) and ``[execution]``;
    ``[pipeline]`` and ``[steps.*]`` are the pipeline's (``Pipeline`` checks them).
    """
    problems = [unknown_key("configuration", k, TOP_LEVEL, "section") for k in data
                if k not in TOP_LEVEL]
    problems += [f"{k}: expected a table of settings, got {data[k]!r}"
                 for k in ("pipeline", "steps") if not isinstance(data.get(k, {}), dict)]
    inputs = data.get("inputs", {})
    spec = INPUTS_SPEC + (GROUPS_PARAM,)
    problems += validate_params(as_lists(inputs, spec), spec, "inputs")[1]
    groups = inputs.get("groups", []) if isinstance(inputs, dict) else []
    for i, table in enumerate(groups if isinstance(groups, list) else []):
        where = f"inputs.groups[{i}]"
        problems += validate_params(as_lists(table, GROUP_SPEC), GROUP_SPEC, where)[1]
        if isinstance(table, dict):  # both are required
            problems += [f"{where}.{p.name}: missing or empty ({p.help})" for p in GROUP_SPEC
                         if not table.get(p.name)]
    problems += validate_params(data.get("execution", {}), EXECUTION_SPEC, "execution")[1]
    return problems


def load_run_config(path: str | Path | None, sets: list[str] = (),
                    output_dir: str | None = None, *, check_files: bool = True,
                    problems_out: list[str] | None = None) -> RunConfig:
    """Read, merge (file < ``--set`` < ``--output-dir``) and check a run configuration."""
    data = merged_config(path, sets)
    base = Path(path).resolve().parent if path else Path.cwd()
    problems = check_sections(data)
    data = {k: v if isinstance(v, dict) else {} for k, v in data.items()}  # as checked
    inputs = as_lists(data.get("inputs", {}), INPUTS_SPEC)
    science, calibrators = [], []
    if check_files:
        science = _expand(inputs.get("science", []), base, "inputs.science", problems)
        calibrators = _expand(inputs.get("calibrators", []), base, "inputs.calibrators", problems)
        if isinstance(inputs.get("association"), str) and inputs["association"]:
            s, c = _association(base / inputs["association"], problems)
            science, calibrators = science + s, calibrators + c
    out_dir = data.get("pipeline", {}).get("output_dir")
    if isinstance(out_dir, str) and out_dir and not Path(out_dir).is_absolute():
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
                     calibrator_targets=_listed(inputs.get("calibrator_targets")),
                     source=Path(path) if path else None,
                     groups=_listed(inputs.get("groups")))


def _listed(value: Any) -> list[Any]:
    """A list setting as given, [] when it is not a list (check_sections has said so)."""
    return list(value) if isinstance(value, list) else []
