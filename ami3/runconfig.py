"""Run configurations: ``[inputs]``, ``[pipeline]`` and ``[steps.<alias>]`` of a TOML file.

```toml
[inputs]
science = ["data/jw*_calints.fits"]      # globs, relative to this file
calibrators = ["cal/jw*_calints.fits"]
# association = "x_asn.json"             # jwst association (relative to this file)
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

A jwst association (``*.json``) may also stand in for the whole TOML (``ami3 run
x_asn.json``): its "science" members are the science exposures, its "psf" members the
calibrators (member names relative to the association's folder), every setting is the
default and relative paths given on the command line resolve against the current folder
(products go there unless ``--output-dir`` says otherwise).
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
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ami3.stpipe.config import (
    absolute_paths,
    load_toml,
    merge,
    parse_assignment,
    raise_problems,
    unknown_key,
    validate_params,
)
from ami3.stpipe.params import Param

TOP_LEVEL = ("inputs", "pipeline", "steps", "execution")
#: ``[inputs] roles``: "header" (IS_PSF decides, the default) or "listed" (the lists do).
ROLE_MODES = ("header", "listed")

#: The ``[inputs]`` section (besides ``[[inputs.groups]]``); a list may be given as one string.
INPUTS_SPEC = (
    Param("science", list, [], "science calints files or globs (or a folder of "
          "*_calints.fits), relative to this file", item=str),
    Param("calibrators", list, [], "point-source calibrator calints files or globs", item=str),
    Param("association", str, "", 'a jwst association JSON (its science and psf members) '
          'besides the lists above ("" for none)'),
    Param("calibrator_targets", list, [], "targets (TARGPROP or TARGNAME) that are "
          "calibrators besides those with IS_PSF = T", item=str),
    Param("roles", str, "header", 'who decides a file\'s role: "header" (IS_PSF = T makes a '
          'listed science file a calibrator) or "listed" (the lists decide; a disagreeing '
          'IS_PSF is a warning)', choices=ROLE_MODES),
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
    Param("allow_uncalibrated", bool, False, "exit 0 even when some science products are "
          "UNCALIBRATED (no usable calibrator); else ami3 run exits 4"),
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
    #: ``[inputs] roles``: who decides a listed file's role (see ROLE_MODES)
    roles: str = "header"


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


#: ``exptype`` of a jwst association member -> its role here (other members are ignored)
ASN_ROLES = {"science": "science", "psf": "calibrator"}


def is_association(path: str | Path) -> bool:
    """True for a jwst association file (``*.json``, e.g. ``jw01093-o012_..._asn.json``)."""
    return str(path).lower().endswith(".json")


def read_association(path: Path) -> tuple[list[Path], list[Path], list[str]]:
    """(science, calibrators, problems) of a jwst association.

    Every product's members count: ``exptype`` "science" members are science exposures,
    "psf" members calibrators (others, e.g. "background", are ignored); ``expname`` is
    relative to the association file's folder. Each problem names the file.
    """
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        return [], [], [f"{path}: no such association file"]
    except OSError as exc:
        return [], [], [f"{path}: cannot read the association ({exc.strerror or exc})"]
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError
        return [], [], [f"{path}: not a jwst association: not valid JSON ({exc})"]
    products = data.get("products") if isinstance(data, dict) else None
    if not isinstance(products, list) or not products:
        return [], [], [f"{path}: not a jwst association: no \"products\" list"]
    found: dict[str, list[Path]] = {"science": [], "calibrator": []}
    problems = []
    for i, product in enumerate(products):
        members = product.get("members") if isinstance(product, dict) else None
        if not isinstance(members, list):
            problems.append(f"{path}: not a jwst association: products[{i}] has no "
                            "\"members\" list")
            continue
        for j, m in enumerate(members):
            name = m.get("expname") if isinstance(m, dict) else None
            kind = m.get("exptype") if isinstance(m, dict) else None
            if not isinstance(name, str) or not name or not isinstance(kind, str):
                problems.append(f"{path}: products[{i}].members[{j}] needs string "
                                "\"expname\" and \"exptype\"")
                continue
            role = ASN_ROLES.get(kind.strip().lower())
            if role is None:
                continue
            member = Path(name) if Path(name).is_absolute() else path.parent / name
            if not member.is_file():
                problems.append(f"{path}: member {name!r} ({kind}) not found: {member}")
            else:
                found[role].append(member)
    science = list(dict.fromkeys(found["science"]))
    calibrators = [c for c in dict.fromkeys(found["calibrator"]) if c not in science]
    return science, calibrators, problems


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


#: (section, key) of the values that are paths (or lists of them); "steps.*" is every
#: step.
PATH_KEYS = (("inputs", "science"), ("inputs", "calibrators"), ("inputs", "association"),
             ("pipeline", "output_dir"), ("steps.*", "output_dir"),
             ("steps.calibrate", "calibrators"), ("steps.extract", "instrument_model"))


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
    direct = bool(path) and is_association(path)
    if direct:  # ``ami3 run x_asn.json``: the association and every default
        data: dict[str, Any] = {"inputs": {"association": str(Path(path).resolve())}}
        base = Path.cwd()
    else:
        base = Path(path).resolve().parent if path else Path.cwd()
        data = resolve_paths(load_toml(path), base) if path else {}
    for text in sets:  # the command line's paths: relative to the current folder
        data = merge(data, resolve_paths(parse_assignment(text), Path.cwd()))
    problems = check_sections(data)
    data = {k: v if isinstance(v, dict) else {} for k, v in data.items()}  # as checked
    inputs = as_lists(data.get("inputs", {}), INPUTS_SPEC)
    roles = inputs.get("roles", "header")
    science, calibrators = [], []
    if check_files:
        science = _expand(inputs.get("science", []), base, "inputs.science", problems)
        calibrators = _expand(inputs.get("calibrators", []), base, "inputs.calibrators", problems)
        if isinstance(inputs.get("association"), str) and inputs["association"]:
            s_, c, asn_problems = read_association(base / inputs["association"])
            science, calibrators = science + s_, calibrators + c
            problems += asn_problems if direct else [f"inputs.association: {p}"
                                                     for p in asn_problems]
    if output_dir:  # the command line's, relative to the current folder
        data = merge(data, {"pipeline": {"output_dir": str(Path(output_dir).resolve())}})
    if problems_out is not None:
        problems_out += problems
    else:
        raise_problems(problems, str(path) if path and not direct else None)
    return RunConfig(science=science, calibrators=calibrators,
                     pipeline={**data.get("pipeline", {}), "steps": data.get("steps", {})},
                     execution=data.get("execution", {}),
                     calibrator_targets=_listed(inputs.get("calibrator_targets")),
                     source=Path(path) if path else None,
                     groups=_listed(inputs.get("groups")),
                     roles=roles if roles in ROLE_MODES else "header")


def _listed(value: Any) -> list[Any]:
    """A list setting as given, [] when it is not a list (check_sections has said so)."""
    return list(value) if isinstance(value, list) else []
