"""The inputs of a batch run: what their headers say, their checksums, and their roles.

Headers are read here, and of the data one cheap statistic, the peak counts
(:func:`ami3.datamodels.calints.peak_counts`, NaN when the data cannot be read); the data
proper are read by the exposure task, so a file whose data are truncated passes the
inventory and fails, with its reason, when processed.

Roles (``[inputs] roles``): with ``"header"`` (the default) a listed science file whose
IS_PSF is true is a calibrator; with ``"listed"`` the lists decide and a disagreeing
IS_PSF is only a warning. A file of ``[inputs] calibrator_targets`` is a calibrator
either way. Every decision is kept with its reason (``InputRecord.role_why``).

A file never calibrates itself: :func:`copy_of` says when a calibrator is the science
file or a copy of it (same real path, same FILENAME card, same exposure identity and
start time, or identical pixel data), and :func:`exclude_copies` drops such calibrators.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from astropy.io import fits

from ami3.datamodels.calints import exposure_mjd, exposure_pointing, mode_problem, peak_counts
from ami3.stpipe.outputs import file_key

log = logging.getLogger(__name__)

#: Header cards that, with a start time, identify one JWST exposure.
EXPOSURE_KEYS = ("PROGRAM", "OBSERVTN", "VISIT", "VISITGRP", "SEQ_ID", "ACT_ID", "EXPOSURE",
                 "DETECTOR", "FILTER", "PUPIL")


@dataclass(frozen=True)
class InputRecord:
    """One input file as the batch sees it.

    role : "science" or "calibrator"; mjd : exposure mid (or start) time, MJD (NaN if
    absent); error : why the file cannot be used (None when usable); xoffset, yoffset :
    pointing offsets XOFFSET/YOFFSET, arcsec (NaN if absent); patt_num : dither position
    PATT_NUM (0 if absent); ngroups : NGROUPS (0 if absent); peak : peak counts, DN per
    integration (NaN if unknown)
    """

    path: Path
    role: str
    filter: str = ""
    pupil: str = ""
    target: str = ""
    is_psf: bool = False
    program: str = ""
    observation: str = ""
    mjd: float = float("nan")
    checksum: str = ""
    error: str | None = None
    #: the role the configuration's lists give, and why ``role`` is what it is
    listed_role: str = ""
    role_why: str = ""
    #: identity of the exposure, to recognise copies (empty where unknown)
    real_path: str = ""
    filename_card: str = ""
    exposure_id: str = ""
    data_checksum: str = ""
    xoffset: float = float("nan")
    yoffset: float = float("nan")
    patt_num: int = 0
    ngroups: int = 0
    peak: float = float("nan")

    @property
    def name(self) -> str:
        """The input's file name (without folders)."""
        return self.path.name

    @property
    def has_pointing(self) -> bool:
        """Whether the header gave both XOFFSET and YOFFSET."""
        return math.isfinite(self.xoffset) and math.isfinite(self.yoffset)


def _int_card(header: fits.Header, key: str) -> int:
    try:
        return int(header.get(key, 0))
    except (TypeError, ValueError):
        return 0


def _merged_header(path: Path) -> tuple[fits.Header, tuple[int, int]]:
    """(primary header extended by the SCI header, (start, end) byte offsets of the
    pixel data: the SCI extension's, else the primary's)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with fits.open(path, memmap=False, lazy_load_hdus=True) as hdul:
            header = hdul[0].header.copy()
            index = 0
            if len(hdul) > 1 and "SCI" in hdul:  # reads every HDU's header
                header.extend(hdul["SCI"].header, unique=True, update=False)
                index = hdul.index_of("SCI")
            info = hdul.fileinfo(index)
    truncated = [w for w in caught if "truncated" in str(w.message)]
    if truncated:  # astropy warns when the last HDU's data would end past the file's end
        raise OSError(str(truncated[0].message).splitlines()[0])
    start = int(info["datLoc"]) if info else 0
    return header, (start, start + int(info["datSpan"]) if info else 0)


def checksums(path: Path, span: tuple[int, int]) -> tuple[str, str]:
    """(SHA-256 of the file, SHA-256 of its bytes in ``span``: the pixel data) in one
    read; the second is "" for an empty span."""
    whole, data = hashlib.sha256(), hashlib.sha256()
    start, end = span
    pos = 0
    with open(path, "rb") as fh:
        while block := fh.read(1 << 20):
            whole.update(block)
            lo, hi = max(start - pos, 0), min(end - pos, len(block))
            if lo < hi:
                data.update(block[lo:hi])
            pos += len(block)
    return whole.hexdigest(), data.hexdigest() if end > start else ""


def _exposure_id(header: fits.Header) -> str:
    """The exposure's identity and start time ("" without an EXPOSURE card or a start)."""
    start = header.get("EXPSTART")
    if start is None and header.get("DATE-OBS") and header.get("TIME-OBS"):
        start = f"{header['DATE-OBS']}T{header['TIME-OBS']}"
    if start is None or header.get("EXPOSURE") is None:
        return ""
    return "|".join(str(header.get(k, "")).strip() for k in EXPOSURE_KEYS) + f"|{start}"


def decide_role(listed_role: str, is_psf: bool, calibrator_target: bool,
                roles: str = "header") -> tuple[str, str]:
    """(role, why) of a listed file; see the module docstring."""
    psf = f"IS_PSF = {'T' if is_psf else 'F'}"
    if listed_role == "calibrator":
        return "calibrator", f"listed as a calibrator ({psf})"
    if calibrator_target:
        return "calibrator", "listed as science, but its target is in calibrator_targets"
    if not is_psf:
        return "science", f"listed as science ({psf})"
    if roles == "listed":
        return "science", f'listed as science; {psf} overruled (roles = "listed")'
    return "calibrator", f'listed as science, but {psf} (roles = "header")'


def read_record(path: Path, listed_role: str, calibrator_targets: Iterable[str] = (),
                roles: str = "header") -> InputRecord:
    """Read one file's header into an :class:`InputRecord` (``error`` set when unusable).

    listed_role : the role the configuration gives ("science" or "calibrator"); the
        final role follows :func:`decide_role` (``roles`` is ``[inputs] roles``).
    """
    targets = {t.strip().upper() for t in calibrator_targets}
    real = os.path.realpath(path)
    try:
        header, span = _merged_header(path)
        checksum, data_checksum = checksums(path, span)
    except (OSError, ValueError, TypeError, IndexError) as exc:
        return InputRecord(path, listed_role, error=f"{path}: not a readable FITS file ({exc})",
                           listed_role=listed_role, role_why="unreadable", real_path=real)
    target = str(header.get("TARGPROP", header.get("TARGNAME", ""))).strip()
    is_psf = bool(header.get("IS_PSF", False))
    role, why = decide_role(listed_role, is_psf, target.upper() in targets, roles)
    if roles == "listed" and is_psf != (role == "calibrator"):
        log.warning("%s: %s", path, why)
    error = mode_problem(path, header)
    xoff, yoff = exposure_pointing(header)
    return InputRecord(
        path=path, role=role, filter=str(header.get("FILTER", "")).strip(),
        pupil=str(header.get("PUPIL", "")).strip(), target=target, is_psf=is_psf,
        program=str(header.get("PROGRAM", "")).strip(),
        observation=str(header.get("OBSERVTN", "")).strip(), mjd=exposure_mjd(header),
        checksum=checksum, error=error, listed_role=listed_role,
        role_why=why, real_path=real, filename_card=str(header.get("FILENAME", "")).strip(),
        exposure_id=_exposure_id(header), data_checksum=data_checksum, xoffset=xoff,
        yoffset=yoff, patt_num=_int_card(header, "PATT_NUM"),
        ngroups=_int_card(header, "NGROUPS"), peak=float("nan") if error else peak_counts(path))


def distinct_inputs(science: Iterable[Path], calibrators: Iterable[Path]
                    ) -> tuple[dict[Path, str], list[str]]:
    """({path: listed role} with each file once, warnings about the files listed twice).

    Two paths are one file when they name the same file (a symlink, a hard link, the same
    file through another folder); the first path listed is kept, and a file listed as a
    calibrator is a calibrator.
    """
    roles: dict[Path, str] = {}
    first: dict[tuple, Path] = {}
    notes = []
    for role, paths in (("science", science), ("calibrator", calibrators)):
        for p in map(Path, paths):
            key = file_key(p)
            if key not in first:
                first[key] = p
                roles[p] = role
                continue
            kept = first[key]
            if p != kept:
                notes.append(f"{p}: the same file as {kept}; processed once")
            if role == "calibrator":
                roles[kept] = role
    return roles, notes


def scan_inputs(science: Iterable[Path], calibrators: Iterable[Path],
                calibrator_targets: Iterable[str] = (), roles: str = "header"
                ) -> list[InputRecord]:
    """Records of every input (a file listed twice, by any path, is taken once: see
    :func:`distinct_inputs`; a listed calibrator wins).

    Order: the files sorted by name, so plans and reports do not depend on glob order.
    """
    listed, notes = distinct_inputs(science, calibrators)
    for note in notes:
        log.warning("%s", note)
    targets = list(calibrator_targets)
    order = sorted(listed, key=lambda p: (p.name, str(p)))
    records = [read_record(p, listed[p], targets, roles) for p in order]
    for r in records:
        if r.error:
            log.warning("%s", r.error)
    return records


def copy_of(science: InputRecord, other: InputRecord) -> str | None:
    """Why ``other`` is ``science`` itself or a copy of it (None when it is not)."""
    if other.path == science.path:
        return "it is the science file itself"
    if science.real_path and other.real_path == science.real_path:
        return "the same file (same real path)"
    if science.filename_card and other.filename_card == science.filename_card:
        return f"a copy of it (same FILENAME card {science.filename_card!r})"
    if science.exposure_id and other.exposure_id == science.exposure_id:
        return "the same exposure (same identity cards and start time)"
    if science.data_checksum and other.data_checksum == science.data_checksum:
        return "a copy of it (identical pixel data)"
    return None


def exclude_copies(science: InputRecord, calibrators: Iterable[InputRecord]
                   ) -> tuple[list[InputRecord], list[tuple[str, str]]]:
    """(calibrators that are not ``science`` nor a copy of it, [(name, why) dropped]);
    each dropped one is logged as a warning."""
    kept, dropped = [], []
    for c in calibrators:
        why = copy_of(science, c)
        if why is None:
            kept.append(c)
        else:
            dropped.append((c.name, why))
            log.warning("%s: calibrator %s not used: %s", science.path, c.path, why)
    return kept, dropped
