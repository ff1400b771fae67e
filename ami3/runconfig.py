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


def load_run_config(path: str | Path | None, sets: list[str] = (),
                    output_dir: str | None = None, *, check_files: bool = True,
                    problems_out: list[str] | None = None) -> RunConfig:
    """Read, merge (file < ``--set`` < ``--output-dir``) and check a run configuration."""
    direct = bool(path) and is_association(path)
    if direct:  # ``ami3 run x_asn.json``: the association and every default
        data: dict[str, Any] = {"inputs": {"association": str(Path(path).resolve())}}
        base = Path.cwd()
    else:
        data = load_toml(path) if path else {}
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
            s, c, asn_problems = read_association(base / inputs["association"])
            science, calibrators = science + s, calibrators + c
            problems += asn_problems if direct else [f"inputs.association: {p}"
                                                     for p in asn_problems]
    out_dir = data.get("pipeline", {}).get("output_dir")
    if out_dir and not Path(out_dir).is_absolute():
        data = merge(data, {"pipeline": {"output_dir": str(base / out_dir)}})
    if output_dir:  # the command line's, relative to the current folder
        data = merge(data, {"pipeline": {"output_dir": str(Path(output_dir).resolve())}})
    if problems_out is not None:
        problems_out += problems
    else:
        raise_problems(problems, str(path) if path and not direct else None)
    return RunConfig(science=science, calibrators=calibrators,
                     pipeline={**data.get("pipeline", {}), "steps": data.get("steps", {})},
                     execution=data.get("execution", {}),
                     calibrator_targets=list(inputs.get("calibrator_targets", [])),
                     source=Path(path) if path else None,
                     groups=list(inputs.get("groups", [])),
                     roles=roles if roles in ROLE_MODES else "header")
