"""``ami3 info FILE``: summarise a calints, image product or OIFITS file."""

from __future__ import annotations

import argparse
from pathlib import Path

from ami3.errors import InputDataError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="summarise a calints or OIFITS file",
                       description="Summarise a calints/image product (layout, target, filter, "
                       "pupil, NINTS, roll, pixel scale, simulation truth) or an OIFITS file "
                       "(tables and row counts).")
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


def run(args: argparse.Namespace) -> int:
    status = 0
    for name in args.files:
        path = Path(name)
        if not path.is_file():
            raise InputDataError(f"{path}: no such file")
        lines = _oifits_lines(path) if _is_oifits(path) else _exposure_lines(path)
        print("\n".join(lines))
    return status
