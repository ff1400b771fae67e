"""What a calibrated product's header says about its calibrators, and whether a calibrator
fits its target: the same filter, pupil and extraction (the ``AMI3*`` cards), the same
size; pointing offsets and their status; the ``CAL*`` cards of each calibrator."""

from __future__ import annotations

import re
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ami3.errors import InputDataError

if TYPE_CHECKING:
    from astropy.io import fits

    from ami3.core.calibration import CalibrationResult
    from ami3.datamodels.observables import MeanObservables

_CAL_CARD = re.compile(r"^(CALNAME|CALFILE|CALUSED|CALSUM|CALZ|CALDPT|CALNA|CALFI|CALUS|CALSU|"
                       r"CALDP)\d+$")
#: Header card with the reason a product is UNCALIBRATED.
REASON_KEY = "CALREASN"


def product_name(obs: MeanObservables) -> str:
    """The file name of a product (its target name when it has none, "?" without)."""
    return Path(obs.filename).name if obs.filename else (obs.info.target or "?")


def _mode(obs: MeanObservables) -> tuple[str, str]:
    """(FILTER, PUPIL) of an exposure; PUPIL from the header, else INSMODE's prefix."""
    filt = str(obs.info.filter or obs.header.get("FILTER", "")).strip().upper()
    pupil = str(obs.header.get("PUPIL", "")).strip().upper()
    if not pupil:
        pupil = str(obs.header.get("INSMODE", "")).split("_")[0].strip().upper()
    return filt, pupil


#: Extraction header cards (ami3 extract) a calibrator must share with its target, with
#: the value a product from before the card was written had (None: unknown, not compared).
EXTRACTION_KEYS = {"AMI3MTHD": None, "AMI3WTYP": None, "AMI3WSIZ": None, "AMI3WORD": None,
                   "AMI3FRCH": 0.0, "AMI3SPLS": "1"}


def check_compatible(target: MeanObservables, cal: MeanObservables) -> None:
    """InputDataError naming both files when a calibrator's filter, pupil, extraction
    (method and window, where both headers say) or size differ."""
    (tf, tp), (cf, cp) = _mode(target), _mode(cal)
    if tf != cf or (tp and cp and tp != cp):
        raise InputDataError(f"calibrator {product_name(cal)} ({cf}/{cp or '?'}) does not match "
                             f"target {product_name(target)} ({tf}/{tp or '?'}): filter and pupil "
                             "must be the same")
    for key in EXTRACTION_KEYS:  # the same extraction, or the transfer does not cancel
        tv, cv = (o.header.get(key, EXTRACTION_KEYS[key]) for o in (target, cal))
        if tv is not None and cv is not None and tv != cv:
            raise InputDataError(f"calibrator {product_name(cal)} was extracted with {key} = "
                                 f"{cv!r}, target {product_name(target)} with {tv!r}: they "
                                 "must match")
    if np.shape(cal.v2) != np.shape(target.v2) or np.shape(cal.cp) != np.shape(target.cp):
        raise InputDataError(f"calibrator {product_name(cal)} has {np.size(cal.v2)} baselines and "
                             f"{np.size(cal.cp)} triangles, target {product_name(target)} "
                             f"{np.size(target.v2)} and {np.size(target.cp)}")


def calibrator_key(stem: str, n: int) -> str:
    """``CALNAME1`` .. ``CALNAME9``, then ``CALNA010`` (8-character FITS keywords)."""
    return f"{stem}{n}" if len(stem) + len(str(n)) <= 8 else f"{stem[:5]}{n:03d}"


def _fitting_comment(value: str, comment: str) -> str | None:
    """``comment``, shortened so that the card stays on one 80-character line."""
    return comment[: max(0, 44 - len(value))] or None


def pointing_offsets(target: MeanObservables, cals: list[MeanObservables]) -> np.ndarray:
    """Distance of each calibrator's pointing (XOFFSET/YOFFSET) from the target's, arcsec;
    NaN where a header lacks them."""
    from ami3.datamodels.calints import exposure_pointing

    tx, ty = exposure_pointing(target.header)
    return np.array([np.hypot(cx - tx, cy - ty)
                     for cx, cy in (exposure_pointing(c.header) for c in cals)], dtype=float)


def pointing_status(offsets: np.ndarray, used: list[int]) -> str:
    """MATCHED (every used calibrator within POINTING_TOL_ARCSEC of the target), MISMATCHED
    (one or more beyond it) or UNKNOWN (a pointing missing from a header)."""
    from ami3.datamodels.calints import POINTING_TOL_ARCSEC

    d = offsets[used]
    if np.any(d > POINTING_TOL_ARCSEC):
        return "MISMATCHED"
    return "MATCHED" if np.all(np.isfinite(d)) else "UNKNOWN"


def record_calibration(header: fits.Header, target: MeanObservables,
                       cals: list[MeanObservables], result: CalibrationResult | None,
                       *, scatter: str, clip: bool, checksums: list[str | None]) -> None:
    """Write AMI3CAL, CALSTAT, NCALIB, NCALUSED, CALPOINT (:func:`pointing_status` of the
    used calibrators) and, per calibrator n, CALNAMEn (target), CALFILEn (file), CALUSEDn
    (kept), CALDPTn (pointing offset from the target, arcsec, where both headers say),
    CALSUMn (SHA-256 prefix, when read from a file) and CALZn (leave-one-out z-score,
    when clipping tested it); CALREASN says why when it is not calibrated."""
    reason = str(header.get(REASON_KEY, "")).strip() or "no calibrator given"
    for key in [k for k in header if _CAL_CARD.match(k) or k in (REASON_KEY, "CALPOINT")]:
        header.remove(key, remove_all=True)
    ok = result is not None
    header["AMI3CAL"] = (ok, "calibrated by point-source calibrators")
    header["CALSTAT"] = ("CALIBRATED" if ok else "UNCALIBRATED", "calibration status")
    header["CALTPSF"] = (bool(target.info.is_psf), "target is itself a PSF star (IS_PSF)")
    header["NCALIB"] = (len(cals), "calibrator exposures given")
    header["NCALUSED"] = (len(result.decision.kept) if ok else 0, "calibrators used")
    if not ok:
        header[REASON_KEY] = (reason, _fitting_comment(reason, "why not calibrated"))
        return
    offsets = pointing_offsets(target, cals)
    header["CALPOINT"] = (pointing_status(offsets, list(result.decision.kept)),
                          "used calibrators at target XOFFSET/YOFFSET")
    header["CALSCAT"] = (scatter, "calibrator-to-calibrator scatter term")
    header["CALCLIP"] = (clip, "discrepant calibrators clipped")
    if len(result.decision.kept) > 1 and "cp" in result.combined:
        tau = np.sqrt(np.nanmedian(result.combined["cp"].tau2))
        header["CALCPSYS"] = (round(float(np.rad2deg(tau)), 6),
                              "[deg] CP excess scatter of calibrators")
    key = calibrator_key
    for n, cal in enumerate(cals, start=1):
        header[key("CALNAME", n)] = (cal.info.target or "UNKNOWN", f"calibrator {n} target")
        header[key("CALFILE", n)] = (product_name(cal), _fitting_comment(product_name(cal),
                                                                 f"calibrator {n} file"))
        header[key("CALUSED", n)] = (n - 1 in result.decision.kept, f"calibrator {n} used")
        if np.isfinite(offsets[n - 1]):
            header[key("CALDPT", n)] = (round(float(offsets[n - 1]), 4),
                                        f"[arcsec] calibrator {n} pointing offset")
        if checksums[n - 1]:
            header[key("CALSUM", n)] = (checksums[n - 1], f"calibrator {n} file SHA-256[:16]")
        z = result.decision.z[n - 1] if result.decision.z.size else np.nan
        if np.isfinite(z):
            header[key("CALZ", n)] = (round(float(z), 3), f"calibrator {n} leave-one-out z")
