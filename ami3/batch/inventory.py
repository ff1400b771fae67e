"""The inputs of a batch run: what their headers say, their checksums, and their roles.

Headers only are read here (the data are read by the exposure task), so a file whose
data are truncated passes the inventory and fails, with its reason, when processed.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from astropy.io import fits

from ami3.batch.provenance import input_entry
from ami3.datamodels.calints import exposure_mjd, mode_problem
from ami3.stpipe.outputs import file_key

log = logging.getLogger(__name__)

#: Header values an AMI exposure must have (what ``read_calints`` also requires).
@dataclass(frozen=True)
class InputRecord:
    """One input file as the batch sees it.

    role : "science" or "calibrator"; mjd : exposure mid (or start) time, MJD (NaN if
    absent); error : why the file cannot be used (None when usable)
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

    @property
    def name(self) -> str:
        return self.path.name


def _merged_header(path: Path) -> fits.Header:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with fits.open(path, memmap=False, lazy_load_hdus=True) as hdul:
            header = hdul[0].header.copy()
            if len(hdul) > 1 and "SCI" in hdul:  # reads every HDU's header
                header.extend(hdul["SCI"].header, unique=True, update=False)
    truncated = [w for w in caught if "truncated" in str(w.message)]
    if truncated:  # astropy warns when the last HDU's data would end past the file's end
        raise OSError(str(truncated[0].message).splitlines()[0])
    return header


def read_record(path: Path, listed_role: str,
                calibrator_targets: Iterable[str] = ()) -> InputRecord:
    """Read one file's header into an :class:`InputRecord` (``error`` set when unusable).

    listed_role : the role the configuration gives ("science" or "calibrator"); a
        science file becomes a calibrator when IS_PSF is true or its target is listed.
    """
    targets = {t.strip().upper() for t in calibrator_targets}
    try:
        header = _merged_header(path)
        _, checksum = input_entry(path)
    except (OSError, ValueError, TypeError, IndexError) as exc:
        return InputRecord(path, listed_role, error=f"{path}: not a readable FITS file ({exc})")
    target = str(header.get("TARGPROP", header.get("TARGNAME", ""))).strip()
    is_psf = bool(header.get("IS_PSF", False))
    role = listed_role
    if role == "science" and (is_psf or target.upper() in targets):
        role = "calibrator"
    return InputRecord(
        path=path, role=role, filter=str(header.get("FILTER", "")).strip(),
        pupil=str(header.get("PUPIL", "")).strip(), target=target, is_psf=is_psf,
        program=str(header.get("PROGRAM", "")).strip(),
        observation=str(header.get("OBSERVTN", "")).strip(), mjd=exposure_mjd(header),
        checksum=checksum, error=mode_problem(path, header))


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
                calibrator_targets: Iterable[str] = ()) -> list[InputRecord]:
    """Records of every input (a file listed twice, by any path, is taken once: see
    :func:`distinct_inputs`; a listed calibrator wins).

    Order: the files sorted by name, so plans and reports do not depend on glob order.
    """
    roles, notes = distinct_inputs(science, calibrators)
    for note in notes:
        log.warning("%s", note)
    targets = list(calibrator_targets)
    order = sorted(roles, key=lambda p: (p.name, str(p)))
    records = [read_record(p, roles[p], targets) for p in order]
    for r in records:
        if r.error:
            log.warning("%s", r.error)
    return records
