"""``ami3 info FILE``: summarise a calints, image product or OIFITS file.

Besides layout and tables it shows what made the file: the calibration status (CALSTAT,
its reason, the calibrators given and used), the steps run (``S_<STEP>``) and versions.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ami3.errors import InputDataError


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``ami3 info FILE ...`` with ``sub``."""
    p = sub.add_parser("info", help="summarise a calints or OIFITS file",
                       description="Summarise a calints/image product (layout, target, filter, "
                       "pupil, NINTS, roll, pixel scale, simulation truth) or an OIFITS file "
                       "(tables and row counts), with its calibration status (CALSTAT, "
                       "calibrators used), the ami3 steps run and the software versions.")
    p.add_argument("files", nargs="+", help="FITS or OIFITS files")


def _is_oifits(path: Path) -> bool:
    from astropy.io import fits

    try:
        with fits.open(path) as hdul:
            return any(h.name == "OI_TARGET" for h in hdul)
    except (OSError, ValueError):
        return False


def _exposure_lines(path: Path) -> list[str]:
    from ami3.datamodels.calints import read_calints

    e = read_calints(path)
    m = e.meta
    lines = [f"{path}:", f"  layout        {m.layout}",
             f"  target        {m.target} ({'calibrator' if m.is_psf else 'science'})",
             f"  filter/pupil  {m.filter} / {m.pupil}   subarray {m.subarray or '?'}",
             f"  nints         {m.nints}   ngroups {m.ngroups}   shape {e.sci.shape[1:]}",
             f"  date          {m.date_obs}  MJD {m.mjd:.5f}",
             f"  roll          ROLL_REF {m.roll_ref:.3f} + V3I_YANG {m.v3i_yang:.4f} = "
             f"PA_APER {m.pa_aper:.3f} deg (VPARITY {m.vparity})",
             f"  pixel scale   {m.pixel_scale[0]:.4f} x {m.pixel_scale[1]:.4f} mas/px "
             f"({m.pixel_scale_source})",
             f"  bad pixels    {int((e.dq & 1).astype(bool).sum())} DO_NOT_USE flags"]
    for name, table in e.tables.items():
        lines.append(f"  table {name}: {len(table)} rows, columns {', '.join(table.colnames)}")
        if name == "TRUTH":
            lines += [f"    {' '.join(str(row[c]) for c in table.colnames)}" for row in table[:20]]
    return lines


def _oifits_lines(path: Path) -> list[str]:
    from ami3.datamodels.oifits import read_oifits, summary_lines

    return [f"{path}:"] + ["  " + line for line in summary_lines(read_oifits(path))]


#: Version cards: (label, keyword) of ami3 and of the stage-1/2 software before it.
VERSION_CARDS = (("ami3", "AMI3VER"), ("jwst", "CAL_VER"), ("CRDS", "CRDS_VER"),
                 ("CRDS context", "CRDS_CTX"))


def provenance_lines(header) -> list[str]:
    """Calibration status, calibrators used, steps run and versions from a primary header."""
    from ami3.stpipe.provenance import status_key

    lines = []
    if "CALSTAT" in header:
        text = str(header["CALSTAT"])
        if header.get("CALREASN"):
            text += f" ({header['CALREASN']})"
        lines.append(f"  calibration   {text}")
        n_given, n_used = int(header.get("NCALIB", 0)), int(header.get("NCALUSED", 0))
        if n_given:
            lines.append(f"  calibrators   {n_used} of {n_given} used (NCALUSED/NCALIB)")
        for n in range(1, n_given + 1):
            name, used = _cal_card(header, "CALFILE", n), _cal_card(header, "CALUSED", n)
            if name is not None:
                lines.append(f"    {n}: {name} ({_cal_card(header, 'CALNAME', n) or '?'})"
                             f"{'' if used is not False else '  NOT USED'}")
    steps = [(_step_name(header, k), v) for k, v in header.items()
             if k.startswith("S_") and k == status_key(k[2:])]
    if steps:
        lines.append("  steps         " + ", ".join(f"{a} {v}" for a, v in steps))
    versions = [f"{label} {header[key]}" for label, key in VERSION_CARDS if key in header]
    if versions:
        lines.append("  versions      " + ", ".join(versions))
    return lines


def _kpfits_lines(path: Path) -> list[str]:
    """Summary of a KPFITS kernel-phase product, or [] when ``path`` is none."""
    import numpy as np

    from ami3.datamodels.kpfits import is_kpfits, read_kpfits

    if not is_kpfits(path):
        return []
    p = read_kpfits(path)
    chi2 = float(p.kp @ np.linalg.solve(p.cov, p.kp)) / max(len(p.kp), 1)
    return [f"{path}:", f"  KPFITS kernel phases: {len(p.kp)} over {len(p.uv)} uv points, "
            f"{len(p.xy)} sub-apertures, {p.filter} at {p.wavelength * 1e6:.3f} um",
            f"  {'calibrated' if p.calibrated else 'uncalibrated'}; median sigma "
            f"{np.median(p.sigma):.3e} rad; kp^T C^-1 kp / n = {chi2:.3f}; "
            f"frames {p.header.get('KPNFRAME', '?')}; PA_APER {p.pa_aper:.3f} deg"]


def _step_name(header, key: str) -> str:
    """The step's alias: from the card's comment ("ami3 step calibrate"), else the key."""
    comment = str(header.comments[key])
    return comment[len("ami3 step "):] if comment.startswith("ami3 step ") else key[2:].lower()


def _cal_card(header, stem: str, n: int):
    from ami3.datamodels.calibrators import calibrator_key

    return header.get(calibrator_key(stem, n))


def _primary_header(path: Path):
    from astropy.io import fits

    with fits.open(path) as hdul:
        return hdul[0].header.copy()


def run(args: argparse.Namespace) -> int:
    """Print a summary of each calints or OIFITS file, with its provenance; returns 0
    (InputDataError for a missing file)."""
    status = 0
    for name in args.files:
        path = Path(name)
        if not path.is_file():
            raise InputDataError(f"{path}: no such file")
        if _is_oifits(path):
            lines = _oifits_lines(path)
        else:
            lines = _kpfits_lines(path) or _exposure_lines(path)
        print("\n".join(lines + provenance_lines(_primary_header(path))))
    return status
