"""Science groups: each science exposure with the calibrators it is calibrated by.

Automatic rule (from the headers): the calibrators of a science exposure have the same
FILTER and PUPIL and the same PROGRAM; of those, the calibrator *visit* (target and
observation) nearest in time is taken, with all its exposures. Explicit overrides come
from ``[[inputs.groups]]`` tables of the run configuration::

    [[inputs.groups]]
    science = "jw01093012001_*_calints.fits"      # file-name glob(s) of science inputs
    calibrators = ["jw01093015001_*_calints.fits"]  # file-name glob(s) of calibrators

An override replaces the automatic choice for the science files it names (the files it
names must be among the inputs; a named calibrator is used as a calibrator). An override
whose calibrators name one of its own science files is a ConfigError.

A file never calibrates itself: before any choice, automatic or override, the calibrators
that are the science file or a copy of it are dropped with a warning
(:func:`ami3.batch.inventory.exclude_copies`); a science exposure left without a
calibrator is written UNCALIBRATED, with the reason (``ScienceGroup.reason``).
"""

from __future__ import annotations

import fnmatch
import logging
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from ami3.batch.inventory import InputRecord, exclude_copies
from ami3.errors import ConfigError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ScienceGroup:
    """One science exposure and its calibrators (``error`` when none could be chosen).

    how : "auto" or "override"; reason : why it has no calibrator (when it has none);
    excluded : (file name, why) of the calibrators dropped as copies of the science
    """

    science: InputRecord
    calibrators: tuple[InputRecord, ...]
    how: str = "auto"
    error: str | None = None
    reason: str = ""
    excluded: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True)
class GroupOverride:
    science: tuple[str, ...]
    calibrators: tuple[str, ...]


def parse_overrides(tables: Iterable[Mapping[str, Any]]) -> list[GroupOverride]:
    """``[[inputs.groups]]`` tables -> overrides; ConfigError listing every problem."""
    out, problems = [], []
    for i, table in enumerate(tables):
        where = f"inputs.groups[{i}]"
        if not isinstance(table, Mapping):
            problems.append(f"{where}: expected a table with science and calibrators")
            continue
        unknown = sorted(set(table) - {"science", "calibrators"})
        if unknown:
            problems.append(f"{where}: unknown key(s) {unknown}; valid: science, calibrators")
        globs = {}
        for key in ("science", "calibrators"):
            value = table.get(key)
            value = [value] if isinstance(value, str) else value
            if not value or not all(isinstance(v, str) for v in value):
                problems.append(f"{where}.{key}: expected a file-name glob or a list of them")
                value = []
            globs[key] = tuple(value)
        out.append(GroupOverride(globs["science"], globs["calibrators"]))
    if problems:
        raise ConfigError("; ".join(problems))
    return out


def _matching(records: list[InputRecord], globs: tuple[str, ...]) -> list[InputRecord]:
    return [r for r in records if any(fnmatch.fnmatchcase(r.name, g) for g in globs)]


def apply_overrides(records: list[InputRecord], overrides: list[GroupOverride]
                    ) -> tuple[list[InputRecord], dict[str, tuple[InputRecord, ...]]]:
    """Roles after the overrides, and {science file name: its calibrators}."""
    chosen: dict[str, tuple[str, ...]] = {}
    problems = []
    for i, ov in enumerate(overrides):
        sci, cal = _matching(records, ov.science), _matching(records, ov.calibrators)
        if not sci:
            problems.append(f"inputs.groups[{i}].science: {list(ov.science)} matches no input")
        if not cal:
            problems.append(f"inputs.groups[{i}].calibrators: {list(ov.calibrators)} "
                            "matches no input")
        both = sorted({r.name for r in sci} & {c.name for c in cal})
        if both:
            problems.append(f"inputs.groups[{i}]: {', '.join(both)} would calibrate itself "
                            "(matched by both science and calibrators)")
        for r in sci:
            chosen[r.name] = tuple(sorted(c.name for c in cal))
    if problems:
        raise ConfigError("; ".join(problems))
    cal_names = {n for names in chosen.values() for n in names}
    roles = {n: "science" for n in chosen}
    roles.update({n: "calibrator" for n in cal_names if n not in chosen})
    updated = [_with_role(r, roles[r.name], f"[[inputs.groups]] names it as {roles[r.name]}")
               if r.name in roles else r for r in records]
    by_name = {r.name: r for r in updated}
    return updated, {s: tuple(by_name[c] for c in cals) for s, cals in chosen.items()}


def _with_role(record: InputRecord, role: str, why: str) -> InputRecord:
    from dataclasses import replace

    if record.role == role:
        return record
    return replace(record, role=role, role_why=f"{record.role_why}; {why}".lstrip("; "))


def _distance(a: float, b: float) -> float:
    d = abs(a - b)
    return math.inf if math.isnan(d) else d


def nearest_calibrators(science: InputRecord, calibrators: list[InputRecord]
                        ) -> tuple[InputRecord, ...]:
    """The exposures of the calibrator visit nearest in time with the same filter/pupil/program.

    Ties are broken by target name then file name, so the choice is deterministic.
    """
    same = [c for c in calibrators if (c.filter, c.pupil, c.program)
            == (science.filter, science.pupil, science.program)]
    if not same:
        return ()
    visits: dict[tuple[str, str], list[InputRecord]] = {}
    for c in same:
        visits.setdefault((c.target, c.observation), []).append(c)
    best = min(visits, key=lambda k: (min(_distance(c.mjd, science.mjd) for c in visits[k]), k))
    return tuple(sorted(visits[best], key=lambda c: c.name))


def make_groups(records: list[InputRecord], overrides: list[GroupOverride] = ()
                ) -> tuple[list[InputRecord], list[ScienceGroup]]:
    """(records with final roles, one group per usable science exposure, sorted by name)."""
    records, forced = apply_overrides(records, list(overrides))
    usable_cals = [r for r in records if r.role == "calibrator" and r.error is None]
    groups = []
    for sci in (r for r in records if r.role == "science" and r.error is None):
        if sci.name in forced:
            cals, excluded = exclude_copies(sci, forced[sci.name])
            cals = tuple(c for c in cals if c.error is None)
            how = "override"
        else:  # copies of the science are no candidates, whatever the chooser
            candidates, excluded = exclude_copies(sci, usable_cals)
            cals, how = nearest_calibrators(sci, candidates), "auto"
        reason = "" if cals else _no_calibrator_reason(sci, how, excluded)
        if not cals:  # an uncalibrated product, said loudly, is not a failure
            log.warning("%s: %s; its product will be UNCALIBRATED", sci.path, reason)
        groups.append(ScienceGroup(sci, cals, how, None, reason, tuple(excluded)))
    return records, groups


def _no_calibrator_reason(sci: InputRecord, how: str, excluded: list[tuple[str, str]]) -> str:
    """Why ``sci`` has no calibrator, in one line."""
    if how == "override":
        why = "no usable calibrator among those [[inputs.groups]] names"
    else:
        why = (f"no usable calibrator with FILTER={sci.filter} PUPIL={sci.pupil}"
               + (f" in program {sci.program}" if sci.program else ""))
    if excluded:
        why += f" (copies of itself not used: {', '.join(n for n, _ in excluded)})"
    return why
