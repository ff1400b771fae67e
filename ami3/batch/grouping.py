"""Science groups: each science exposure with the calibrators it is calibrated by.

Automatic rule (from the headers, :func:`match_calibrators`): the calibrators of a science
exposure have the same FILTER, PUPIL and PROGRAM and the same *pointing*: XOFFSET and
YOFFSET within ``POINTING_TOL_ARCSEC`` (0.05") of the science exposure's. Every such
calibrator exposure is used (all stars, all visits), weighted as usual by
:mod:`ami3.core.calibration`. They are listed best first: the nearest offset (to
``OFFSET_STEP_ARCSEC``; on program 1093 the calibrator-to-calibrator closure phases grow
from ~1.4x the photon floor at the same offset to 2-3x at 0.02-0.04" and ~5x across
pointings, ``benchmarks/real_null.py``), then the same dither position (PATT_NUM, a
preference only: it numbers positions within one pattern, so 1 also means "not
dithered"), then similar peak counts (within a factor ``COUNTS_FACTOR``), then the
nearest NGROUPS, then the nearest in time.

- No calibrator at the science pointing: those at the nearest pointing are used, a
  WARNING names the science file and the pointings there are, and the group (so the
  product header, ``CALPOINT = 'MISMATCHED'``, and the run summary) says so.
- No XOFFSET/YOFFSET in the science header, or in none of its calibrators': the old rule,
  the calibrator *visit* (target and observation) nearest in time with all its
  exposures, and the group says the pointing was not checked.

Explicit overrides come from ``[[inputs.groups]]`` tables of the run configuration::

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
from ami3.datamodels.calints import POINTING_TOL_ARCSEC
from ami3.errors import ConfigError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ScienceGroup:
    """One science exposure and its calibrators (``error`` when none could be chosen).

    how : "auto" or "override"; reason : why it has no calibrator (when it has none);
    excluded : (file name, why) of the calibrators dropped as copies of the science;
    choice : why these calibrators (one line); pointing : "matched", "mismatched",
    "unknown" (not checked) or "" (no calibrator, or an override)
    """

    science: InputRecord
    calibrators: tuple[InputRecord, ...]
    how: str = "auto"
    error: str | None = None
    reason: str = ""
    excluded: tuple[tuple[str, str], ...] = ()
    choice: str = ""
    pointing: str = ""


@dataclass(frozen=True)
class GroupOverride:
    """One ``[[inputs.groups]]`` table: file-name globs of the science exposures and of the
    calibrators they must be calibrated with."""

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


#: Peak counts within this factor of the science exposure's count as similar.
COUNTS_FACTOR = 1.5
#: Offsets from the science pointing are compared in steps of this (arcsec) when ranking.
OFFSET_STEP_ARCSEC = 0.005


@dataclass(frozen=True)
class CalibratorChoice:
    """What :func:`match_calibrators` chose: the calibrators (best first), why, and the
    pointing status ("matched", "mismatched", "unknown" or "" when there is none)."""

    calibrators: tuple[InputRecord, ...]
    reason: str
    pointing: str = ""


def _offset(a: InputRecord, b: InputRecord) -> float:
    """Distance between two exposures' pointings, arcsec (inf where one is unknown)."""
    return _distance(0.0, math.hypot(a.xoffset - b.xoffset, a.yoffset - b.yoffset))


def _where(r: InputRecord) -> str:
    return f'({round(r.xoffset, 3) + 0.0:+.3f}", {round(r.yoffset, 3) + 0.0:+.3f}")'


def _preference(science: InputRecord, cal: InputRecord) -> tuple:
    """Sort key, best first: nearest offset, same dither position, similar peak counts,
    nearest NGROUPS, nearest in time, then the file name (deterministic ties)."""
    ratio = cal.peak / science.peak
    similar = math.isfinite(ratio) and ratio > 0 and abs(math.log(ratio)) <= math.log(
        COUNTS_FACTOR)
    ngroups = abs(cal.ngroups - science.ngroups) if cal.ngroups and science.ngroups else math.inf
    return (round(_offset(science, cal) / OFFSET_STEP_ARCSEC), cal.patt_num != science.patt_num,
            not similar, ngroups,
            _distance(cal.mjd, science.mjd), cal.name)


def _nearest_visit(science: InputRecord, same: list[InputRecord]) -> tuple[InputRecord, ...]:
    """The exposures of the calibrator visit nearest in time (ties: target, observation)."""
    visits: dict[tuple[str, str], list[InputRecord]] = {}
    for c in same:
        visits.setdefault((c.target, c.observation), []).append(c)
    best = min(visits, key=lambda k: (min(_distance(c.mjd, science.mjd) for c in visits[k]), k))
    return tuple(sorted(visits[best], key=lambda c: c.name))


def _pointings(records: list[InputRecord], tol: float) -> list[InputRecord]:
    """One representative (the first by name) per distinct pointing among ``records``."""
    reps: list[InputRecord] = []
    for r in sorted(records, key=lambda r: r.name):
        if all(_offset(r, p) > tol for p in reps):
            reps.append(r)
    return reps


def _describe(science: InputRecord, cals: tuple[InputRecord, ...]) -> str:
    """Which stars and visits, and how their counts and NGROUPS compare with the science."""
    visits: dict[str, list[str]] = {}
    for c in cals:
        obs = visits.setdefault(c.target or "?", [])
        if c.observation not in obs:
            obs.append(c.observation)
    stars = "; ".join(f"{t} obs {', '.join(sorted(o))}" for t, o in sorted(visits.items()))
    text = f"{len(cals)} exposure(s) of {len(visits)} star(s) ({stars})"
    ratios = [c.peak / science.peak for c in cals if math.isfinite(c.peak / science.peak)]
    if ratios:
        span = f"{min(ratios):.2f}" + (f"-{max(ratios):.2f}" if len(ratios) > 1 else "")
        text += f"; peak counts {span}x the science's"
    groups = sorted({c.ngroups for c in cals if c.ngroups})
    if groups and science.ngroups:
        text += f"; NGROUPS {', '.join(map(str, groups))} (science {science.ngroups})"
    return text


def match_calibrators(science: InputRecord, candidates: list[InputRecord], *,
                      tol: float = POINTING_TOL_ARCSEC) -> CalibratorChoice:
    """The calibrators of ``science`` among ``candidates`` by the rule of this module.

    Only candidates with the same FILTER, PUPIL and PROGRAM (and not the science file
    itself) are considered; every one at the science pointing is used, best first.
    """
    same = [c for c in candidates if c.path != science.path and (c.filter, c.pupil, c.program)
            == (science.filter, science.pupil, science.program)]
    if not same:
        return CalibratorChoice((), f"no calibrator with FILTER={science.filter} "
                                f"PUPIL={science.pupil}"
                                + (f" in program {science.program}" if science.program else ""))
    known = [c for c in same if c.has_pointing]
    if not science.has_pointing or not known:
        cals = _nearest_visit(science, same)
        whose = (f"{science.name}'s header" if not science.has_pointing
                 else "the calibrators' headers")
        return CalibratorChoice(cals, f"no XOFFSET/YOFFSET in {whose}: pointing NOT checked; "
                                f"the calibrator visit nearest in time, "
                                f"{_describe(science, cals)}", "unknown")
    left_out = len(same) - len(known)
    note = f"; {left_out} without XOFFSET/YOFFSET left out" if left_out else ""
    at = [c for c in known if _offset(science, c) <= tol]
    if at:
        cals = tuple(sorted(at, key=lambda c: _preference(science, c)))
        return CalibratorChoice(cals, f'same pointing {_where(science)} within {tol:g}": '
                                f"{_describe(science, cals)}{note}", "matched")
    reps = _pointings(known, tol)
    near = min(reps, key=lambda p: (_offset(science, p), p.name))
    cals = tuple(sorted((c for c in known if _offset(near, c) <= tol),
                        key=lambda c: _preference(science, c)))
    return CalibratorChoice(cals, f"NO calibrator at the science pointing {_where(science)}; "
                            f"pointings available: {', '.join(_where(p) for p in reps)}; used "
                            f'the nearest, {_where(near)} ({_offset(science, near):.3f}" away): '
                            f"{_describe(science, cals)}{note}", "mismatched")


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
            choice = CalibratorChoice(cals, "[[inputs.groups]] override")
            how = "override"
        else:  # copies of the science are no candidates, whatever the chooser
            candidates, excluded = exclude_copies(sci, usable_cals)
            choice, how = match_calibrators(sci, candidates), "auto"
            cals = choice.calibrators
        reason = "" if cals else _no_calibrator_reason(sci, how, excluded)
        if not cals:  # an uncalibrated product, said loudly, is not a failure
            log.warning("%s: %s; its product will be UNCALIBRATED", sci.path, reason)
        elif choice.pointing in ("mismatched", "unknown"):
            log.warning("%s: %s", sci.path, choice.reason)
        groups.append(ScienceGroup(sci, cals, how, None, reason, tuple(excluded),
                                   choice.reason, choice.pointing))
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
