"""TOML configurations for ``ami3 simulate CONFIG.toml``: several exposures of one visit.

Format::

    # Optional table of values shared by every exposure: any SimParams field.
    [defaults]
    filter = "F480M"
    nints = 20
    photons = 1e7
    visit_seed = 7          # shared static wavefront and flat error
    piston_rms_nm = 20.0
    charge_migration = true # detector physics (also ipc, intrapixel), off unless set
    flat_error = 0.005      # flat-field error map, fixed on the detector:
    flat_seed = 3           # one map for every exposure, whatever its seeds

    [[exposure]]            # one table per output file
    out = "target_calints.fits"   # required; relative paths are relative to this file
    scene = "binary"
    sep_mas = 150.0
    pa_deg = 30.0
    dmag = 4.0
    offset_px = [0.2, -0.1]

    [[exposure]]
    out = "calibrator_calints.fits"
    scene = "point"
    is_psf = true
    target_name = "HD 37093"
    pointing_arcsec = [-0.915, 0.924]   # XOFFSET/YOFFSET: the star on other pixels

Keys are the :class:`ami3.simulate.SimParams` field names (tuples as TOML arrays, e.g.
``companions = [[300.0, 120.0, 5.0]]``). An exposure's value overrides ``[defaults]``.
An exposure without ``seed`` gets ``seed = <defaults seed, or 0> + its 0-based index``
(so exposures have independent noise); without ``visit_seed`` every exposure uses the
defaults' ``visit_seed``, or else the defaults' ``seed`` (0), so by default all exposures
of a file belong to one visit. Unknown keys, a missing ``out`` or bad values are reported
together as one ConfigError (exit status 2).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

from ami3 import _toml as tomllib
from ami3.errors import ConfigError
from ami3.simulate.params import SimParams

__all__ = ["ExposureSpec", "load_config", "run_config"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ExposureSpec:
    """One exposure of a configuration file: its parameters and output path."""

    params: SimParams
    out: Path


def load_config(path: str | os.PathLike) -> list[ExposureSpec]:
    """Parse and validate a simulation TOML file (format in the module docstring)."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such configuration file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    problems: list[str] = []
    extra = sorted(set(doc) - {"defaults", "exposure"})
    if extra:
        problems.append(f"unknown top-level key(s) {', '.join(extra)} "
                        "(use [defaults] and [[exposure]])")
    defaults = doc.get("defaults", {})
    exposures = doc.get("exposure", [])
    if not isinstance(defaults, dict) or not isinstance(exposures, list) or not exposures:
        problems.append("needs at least one [[exposure]] table (and [defaults] must be a table)")
        raise ConfigError(f"{path}: " + "; ".join(problems))
    specs = []
    for i, exp in enumerate(exposures):
        try:
            specs.append(_one_exposure(path, defaults, exp, i))
        except ConfigError as exc:
            problems.append(str(exc))
    if problems:
        raise ConfigError(f"{path}: " + "; ".join(problems))
    return specs


def _one_exposure(path: Path, defaults: dict[str, Any], exp: dict[str, Any],
                  i: int) -> ExposureSpec:
    where = f"exposure {i + 1}"
    if "out" not in exp:
        raise ConfigError(f"{where}: missing 'out' (output file)")
    if "out" in defaults:
        raise ConfigError("[defaults] must not set 'out'")
    values = {**defaults, **{k: v for k, v in exp.items() if k != "out"}}
    base_seed = int(defaults.get("seed", 0))
    values.setdefault("seed", base_seed + i)
    values.setdefault("visit_seed", base_seed)
    params = SimParams.from_mapping(values, source=where)
    out = Path(exp["out"])
    return ExposureSpec(params, out if out.is_absolute() else path.parent / out)


def run_config(paths: Iterable[str | os.PathLike], *, overwrite: bool = True) -> list[Path]:
    """Simulate and write every exposure of every configuration file; return the paths.

    All files are validated before anything is simulated.
    """
    from ami3.simulate.exposure import simulate_exposure

    specs = [s for p in paths for s in load_config(p)]
    outs = [s.out.resolve() for s in specs]
    dup = sorted({str(o) for o in outs if outs.count(o) > 1})
    if dup:
        raise ConfigError(f"several exposures write the same file: {', '.join(dup)}")
    written = []
    for spec in specs:
        log.info("simulating %s (%s, %s, %d integrations)", spec.out, spec.params.scene,
                 spec.params.filter, spec.params.nints)
        written.append(simulate_exposure(spec.params).write(spec.out, overwrite=overwrite))
    return written
