"""OIFITS v2 (Duvert et al. 2017) reader, writer and table builders for ami3 products.

The in-memory product is :class:`OIFits`: one astropy ``Table`` per FITS binary table,
with the extension keywords in ``Table.meta`` (EXTNAME, OI_REVN, INSNAME, ARRNAME,
DATE-OBS, CORRNAME, ...) and astropy units on the columns.

Conventions
-----------
- Wavelength-dependent columns (VISAMP, VIS2DATA, T3PHI, Q4AMP, FLAG, ...) are always
  2-D, ``(nrows, nwave)``, even when ``nwave == 1``; FLAG is ``bool``; STA_INDEX is
  ``(nrows, 2)`` in OI_VIS/OI_VIS2, ``(nrows, 3)`` in OI_T3, ``(nrows, 4)`` in OI_Q4 and
  1-based, pointing at OI_ARRAY's STA_INDEX.
- Multi-integration products hold one row per observable per integration, integration-
  major (all baselines of integration 1, then integration 2, ...), each row with its own
  TIME, MJD and INT_TIME. Per-integration metrics go into ``OIFits.extra`` tables.
- TIME is seconds since 0h UTC of the table's DATE-OBS (derived from MJD), MJD the
  authority; table DATE-OBS is the date ``YYYY-MM-DD``.
- ``OI_Q4`` is ami3's (and STScI's) **non-standard** closure-amplitude table, modelled on
  OI_T3: for STA_INDEX ``(s1, s2, s3, s4)``,
  ``Q4AMP = |V(s1,s2)| |V(s3,s4)| / (|V(s1,s3)| |V(s2,s4)|)`` (dimensionless),
  optional ``Q4PHI = phi(s1,s2) + phi(s3,s4) - phi(s1,s3) - phi(s2,s4)`` (deg), and
  ``(U1, V1), (U2, V2), (U3, V3)`` the baselines s1->s2, s2->s3, s3->s4 (m), from which
  every baseline of the quad follows. Standard OIFITS readers skip it.
- ``OI_CORR`` stores the upper-triangle, off-diagonal correlations (1-based IINDX <
  JINDX); data tables point into it with ``CORRINDX_<COLUMN>`` (1-based index of the
  row's first channel) and their CORRNAME keyword.
"""

from __future__ import annotations

import logging
import os
import re
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import date
from functools import lru_cache
from pathlib import Path

import astropy.units as u
import numpy as np
from astropy.io import fits
from astropy.table import Column, Table

import ami3
from ami3.datamodels.io import atomic_write_tables, file_date, settled_card_config
from ami3.datamodels.oifits_validate import (
    DATA_TABLES,
    OI_REVN_V2,
    STA_INDEX_WIDTH,
    V2_ONLY_TABLES,
    WAVE_COLUMNS,
    validate_oifits,
)
from ami3.errors import InputDataError, ProcessingError

log = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_ARRNAME", "OIFits", "ObsContext", "Q4_COMMENT", "covariance_from_corr",
    "make_array_table", "make_corr_table", "make_extra_table", "make_q4_table",
    "make_t3_table", "make_target_table", "make_vis2_table", "make_vis_table",
    "make_wavelength_table", "primary_header", "read_oifits", "summary_lines",
    "validate_oifits", "write_oifits",
]

#: OI_ARRAY name of the NIRISS non-redundant mask.
DEFAULT_ARRNAME = "JWST_NIRISS_NRM"
#: Header comment of the non-standard closure-amplitude table.
Q4_COMMENT = [
    "OI_Q4 is a NON-STANDARD extension of OIFITS2 (closure amplitudes,",
    "as STScI jwst writes them): Q4AMP = |V12||V34| / (|V13||V24|) for",
    "STA_INDEX (1,2,3,4); (U1,V1), (U2,V2), (U3,V3): baselines 1-2, 2-3, 3-4.",
]
_MJD_UNIX_EPOCH_ORDINAL = date(1858, 11, 17).toordinal()
_STRUCTURAL = re.compile(
    r"^(XTENSION|BITPIX|NAXIS\d*|PCOUNT|GCOUNT|TFIELDS|THEAP|CHECKSUM|DATASUM|EXTEND|SIMPLE"
    r"|T(TYPE|FORM|UNIT|DIM|NULL|SCAL|ZERO|DISP)\d+)$"
)
#: Non-standard unit strings seen in real OIFITS files, upper-cased, and what they mean.
_UNIT_ALIASES = {
    "METERS": "m", "METER": "m", "METRES": "m", "DEGREES": "deg", "DEGREE": "deg",
    "SECONDS": "s", "SECOND": "s", "SEC": "s", "DAY": "d", "DAYS": "d", "MJD": "d",
    "M/S": "m/s", "DEG/YR": "deg/yr", "DEG/YEAR": "deg/yr", "YEARS": "yr", "YEAR": "yr",
    "ARCSEC": "arcsec", "RADIANS": "rad", "E": "electron",
}
#: How the writer spells common units (OIFITS style rather than astropy's 'deg yr-1').
_UNIT_SPELLING = {"m / s": "m/s", "deg / yr": "deg/yr"}
_KEY_COMMENTS = {
    "OI_REVN": "Revision number of the table definition",
    "DATE-OBS": "UTC start date of observations",
    "ARRNAME": "Array name, for cross-referencing",
    "INSNAME": "Detector name, for cross-referencing",
    "CORRNAME": "Correlation table name, for cross-referencing",
    "NDATA": "Size of the correlation matrix",
    "FRAME": "Coordinate frame of STAXYZ",
}


@dataclass
class OIFits:
    """An OIFITS file in memory: one astropy Table per binary table.

    Attributes
    ----------
    primary : astropy.io.fits.Header
        Primary-header keywords (CONTENT, OBJECT, INSMODE, ...).
    target : Table
        OI_TARGET (keywords in ``.meta``).
    array : Table or None
        The (first) OI_ARRAY; keywords ARRNAME, FRAME, ARRAYX/Y/Z in ``.meta``. Further
        OI_ARRAY tables of a file are in ``extra`` (see :meth:`arrays`).
    wavelength : dict of str to Table
        OI_WAVELENGTH tables keyed by INSNAME.
    vis, vis2, t3, flux, corr, q4 : list of Table
        OI_VIS, OI_VIS2, OI_T3, OI_FLUX, OI_CORR and the non-standard OI_Q4, file order.
    extra : dict of str to Table
        Every other binary table by EXTNAME (``"NAME#2"`` for a repeated name), e.g.
        OI_INSPOL or ami3's per-integration ``AMI3_FRAMES``.
    version : int
        OIFITS version found: 1 or 2.
    filename : str or None
        Where it was read from.
    """

    primary: fits.Header
    target: Table
    array: Table | None
    wavelength: dict[str, Table]
    vis: list[Table] = field(default_factory=list)
    vis2: list[Table] = field(default_factory=list)
    t3: list[Table] = field(default_factory=list)
    flux: list[Table] = field(default_factory=list)
    corr: list[Table] = field(default_factory=list)
    q4: list[Table] = field(default_factory=list)
    extra: dict[str, Table] = field(default_factory=dict)
    version: int = 2
    filename: str | None = None

    def arrays(self) -> dict[str, Table]:
        """Every OI_ARRAY table (``array`` and any in ``extra``) keyed by ARRNAME."""
        tables = [self.array] if self.array is not None else []
        tables += [t for t in self.extra.values() if t.meta.get("EXTNAME") == "OI_ARRAY"]
        return {t.meta.get("ARRNAME"): t for t in tables}

    def data_tables(self) -> list[Table]:
        """OI_VIS, OI_VIS2, OI_T3, OI_FLUX and OI_Q4 tables, in that order."""
        return [*self.vis, *self.vis2, *self.t3, *self.flux, *self.q4]


# ---------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------

def read_oifits(path: str | os.PathLike) -> OIFits:
    """Read an OIFITS v1 or v2 file, leniently where real files deviate from the standard.

    Deviations that do not hide data (non-standard unit strings, OI_REVN=1 tables in an
    OIFITS2 file as GRAVITY writes them, OI_FLUX's old ``FLUX`` column name, a missing
    CONTENT keyword next to OI_REVN=2 tables) are accepted with a logged warning.

    Raises
    ------
    InputDataError
        File missing, not FITS, truncated or corrupt, a v1 file holding OIFITS2-only
        tables, or a mandatory table (OI_TARGET, OI_WAVELENGTH, a data table; OI_ARRAY
        in v2) missing. The one-line message names the file and the problem.
    """
    path = Path(path)
    with settled_card_config(), _open_fits(path) as hdul:
        hdus = [h for h in hdul[1:] if isinstance(h, fits.BinTableHDU)]
        names = [h.name.strip().upper() for h in hdus]
        version = _detect_version(path, hdul[0].header, hdus, names)
        _require_tables(path, names, version)
        try:
            tables = [_hdu_to_table(h, n) for h, n in zip(hdus, names, strict=True)]
        except (ValueError, TypeError, OSError) as exc:
            raise InputDataError(f"{path}: unreadable table data ({exc})") from exc
        primary = hdul[0].header.copy()
    for key in ("CHECKSUM", "DATASUM"):
        primary.remove(key, ignore_missing=True)
    oi = _assemble(path, primary, names, tables, version)
    _warn_revisions(path, oi, names, tables)
    log.debug("%s: OIFITS v%d, tables %s", path, version, ", ".join(names))
    return oi


def _open_fits(path: Path) -> fits.HDUList:
    """Open and fully load a FITS file; truncation or corruption is an InputDataError."""
    if not path.is_file():
        raise InputDataError(f"{path}: no such file")
    with path.open("rb") as fh:
        head = fh.read(9)
    if head != b"SIMPLE  =" and not head.startswith(b"\x1f\x8b"):  # FITS or gzipped FITS
        raise InputDataError(f"{path}: not a FITS file (no SIMPLE keyword at the start)")
    size = path.stat().st_size
    hdul = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            hdul = fits.open(path, memmap=False, checksum=True)
            hdul.readall()
            for hdu in hdul:
                _ = hdu.data
        except (OSError, ValueError, TypeError, IndexError, KeyError, EOFError) as exc:
            if hdul is not None:
                hdul.close()
            blocks = ("" if size % 2880 == 0
                      else f"; {size} bytes is not a whole number of 2880-byte FITS blocks")
            raise InputDataError(f"{path}: truncated or corrupt FITS file ({exc}{blocks})") from exc
    for w in caught:
        text = str(w.message).strip()
        if "truncated" in text.lower():
            hdul.close()
            raise InputDataError(f"{path}: truncated FITS file ({text})")
        if "checksum" in text.lower():
            log.warning("%s: %s", path, text)
        else:
            log.debug("%s: astropy: %s", path, text)
    return hdul


def _detect_version(path: Path, primary: fits.Header, hdus, names: list[str]) -> int:
    content = str(primary.get("CONTENT", "")).strip().upper()
    if content.startswith("OIFITS2"):
        return 2
    revs = {n: h.header.get("OI_REVN") for h, n in zip(hdus, names, strict=True)}
    core_v2 = [n for n, r in revs.items() if r == 2 and n not in V2_ONLY_TABLES]
    if core_v2:
        log.warning("%s: OI_REVN=2 tables (%s) but no CONTENT='OIFITS2'; read as OIFITS2",
                    path, ", ".join(sorted(set(core_v2))))
        return 2
    v2_only = sorted({n for n in names if n in V2_ONLY_TABLES})
    if v2_only:
        raise InputDataError(
            f"{path}: OIFITS v1 file (no CONTENT='OIFITS2', no OI_REVN=2 table) holds "
            f"OIFITS2-only tables {', '.join(v2_only)}"
        )
    return 1


def _require_tables(path: Path, names: list[str], version: int) -> None:
    mandatory = ["OI_TARGET", "OI_WAVELENGTH"] + (["OI_ARRAY"] if version == 2 else [])
    missing = [n for n in mandatory if n not in names]
    if not any(n in DATA_TABLES for n in names):
        missing.append("a data table (OI_VIS, OI_VIS2, OI_T3 or OI_FLUX)")
    if missing:
        raise InputDataError(f"{path}: not a valid OIFITS v{version} file: missing "
                             f"mandatory {', '.join(missing)}")


def _hdu_to_table(hdu: fits.BinTableHDU, extname: str) -> Table:
    """One binary table as an astropy Table: native dtypes, str, bool FLAG, 2-D spectra."""
    nrows = int(hdu.header.get("NAXIS2", 0))
    tab = Table(meta=_header_meta(hdu.header))
    tab.meta["EXTNAME"] = extname
    wave_cols = WAVE_COLUMNS.get(extname, ())
    for col in hdu.columns:
        arr = np.array(hdu.data[col.name]) if hdu.data is not None else np.zeros(0)
        if arr.dtype.kind == "S":
            arr = np.char.rstrip(np.char.decode(arr, "ascii", errors="replace"))
        elif arr.dtype.kind == "U":
            arr = np.char.rstrip(arr)
        elif arr.dtype.byteorder not in ("=", "|"):
            arr = arr.astype(arr.dtype.newbyteorder("="))
        name = col.name.strip().upper()
        if name == "FLAG" and arr.dtype.kind != "b":
            arr = _to_bool(arr)
        if name in wave_cols or (name == "STA_INDEX" and STA_INDEX_WIDTH.get(extname, 1) > 1):
            arr = arr.reshape(nrows, -1)
        tab[name] = Column(arr, unit=_parse_unit(col.unit))
    if extname == "OI_FLUX" and "FLUX" in tab.colnames and "FLUXDATA" not in tab.colnames:
        log.warning("OI_FLUX (INSNAME=%s): non-standard column FLUX read as FLUXDATA",
                    tab.meta.get("INSNAME"))
        tab.rename_column("FLUX", "FLUXDATA")
    return tab


def _to_bool(arr: np.ndarray) -> np.ndarray:
    if arr.dtype.kind in "US":
        return np.char.upper(arr.astype(str)) == "T"
    return arr != 0


def _header_meta(header: fits.Header) -> dict:
    meta: dict = {}
    for card in header.cards:
        key = card.keyword
        if not key or _STRUCTURAL.match(key):
            continue
        if key in ("COMMENT", "HISTORY"):
            meta.setdefault(key, []).append(str(card.value))
        else:
            meta[key] = card.value
    return meta


@lru_cache(maxsize=256)
def _parse_unit(text: str | None) -> u.UnitBase | None:
    """An astropy unit for a TUNIT string, tolerating the spellings found in real files."""
    if text is None or not str(text).strip():
        return None
    text = str(text).strip()
    for candidate, fmt in ((text, "fits"), (text, "generic"),
                           (_UNIT_ALIASES.get(text.upper()), "generic")):
        if candidate is None:
            continue
        try:
            return u.Unit(candidate, format=fmt)
        except ValueError:
            continue
    log.debug("unrecognised unit %r kept as is", text)
    return u.Unit(text, parse_strict="silent")


def _assemble(path: Path, primary, names, tables, version) -> OIFits:
    slots: dict[str, list[Table]] = {n: [] for n in DATA_TABLES + ("OI_CORR",)}
    target = array = None
    wavelength: dict[str, Table] = {}
    extra: dict[str, Table] = {}
    for name, tab in zip(names, tables, strict=True):
        if name == "OI_TARGET" and target is None:
            target = tab
        elif name == "OI_ARRAY" and array is None:
            array = tab
        elif name == "OI_WAVELENGTH" and tab.meta.get("INSNAME") not in wavelength:
            wavelength[tab.meta.get("INSNAME")] = tab
        elif name in slots:
            slots[name].append(tab)
        else:
            key, k = name, 1
            while key in extra:
                k += 1
                key = f"{name}#{k}"
            extra[key] = tab
    return OIFits(
        primary=primary, target=target, array=array, wavelength=wavelength,
        vis=slots["OI_VIS"], vis2=slots["OI_VIS2"], t3=slots["OI_T3"], flux=slots["OI_FLUX"],
        corr=slots["OI_CORR"], q4=slots["OI_Q4"], extra=extra, version=version,
        filename=str(path),
    )


def _warn_revisions(path: Path, oi: OIFits, names, tables) -> None:
    """Log (once per file) tables whose OI_REVN is not what the file's version asks."""
    odd = []
    for name, tab in zip(names, tables, strict=True):
        if name not in OI_REVN_V2:
            continue
        expected = OI_REVN_V2[name] if oi.version == 2 else 1
        revn = tab.meta.get("OI_REVN")
        if revn != expected:
            odd.append(f"{name}[{tab.meta.get('INSNAME') or tab.meta.get('ARRNAME') or ''}]"
                       f"={revn}")
    if odd:
        log.warning("%s: OIFITS%d file with unexpected OI_REVN (%s); read anyway",
                    path, oi.version, ", ".join(odd))


# ---------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------

def write_oifits(oi: OIFits, path: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Validate ``oi`` and write it atomically as an OIFITS2 file; returns the path.

    The primary header gets DATE (now in UTC, or SOURCE_DATE_EPOCH when set, so that
    repeated writes are byte-identical), CONTENT='OIFITS2', and WAVELMIN, WAVELMAX and
    NUM_CHAN from the OI_WAVELENGTH tables where absent. HDU order: primary, OI_TARGET,
    OI_ARRAY(s), OI_WAVELENGTH(s), OI_CORR, OI_VIS, OI_VIS2, OI_T3, OI_FLUX, OI_Q4, extra.

    Raises
    ------
    ProcessingError
        ``oi`` fails :func:`validate_oifits` (all problems listed), or ``path`` exists
        and ``overwrite`` is False.
    """
    path = Path(path)
    problems = validate_oifits(oi)
    if problems:
        raise ProcessingError(f"{path}: not written, {len(problems)} OIFITS problem(s): "
                              + "; ".join(problems))
    tables = [(oi.target, "OI_TARGET")]
    if oi.array is not None:
        tables.append((oi.array, "OI_ARRAY"))
    tables += [(tab, "OI_WAVELENGTH") for tab in oi.wavelength.values()]
    for extname, group in (("OI_CORR", oi.corr), ("OI_VIS", oi.vis), ("OI_VIS2", oi.vis2),
                           ("OI_T3", oi.t3), ("OI_FLUX", oi.flux), ("OI_Q4", oi.q4)):
        tables += [(tab, extname) for tab in group]
    tables += [(tab, tab.meta.get("EXTNAME", key.split("#")[0])) for key, tab in oi.extra.items()]
    with settled_card_config():
        return atomic_write_tables(_stamped_primary(oi),
                                   (_table_block(tab, extname) for tab, extname in tables),
                                   path, overwrite=overwrite)


def _stamped_primary(oi: OIFits) -> fits.Header:
    header = oi.primary.copy()
    header["DATE"] = (file_date(), "UTC date this file was written")
    header["CONTENT"] = ("OIFITS2", "Standard: Duvert et al. 2017, A&A 597, A8")
    waves = [np.asarray(t["EFF_WAVE"], dtype=float) for t in oi.wavelength.values()]
    if waves:
        allw = np.concatenate(waves)
        header.setdefault("WAVELMIN", (float(allw.min()), "[m] shortest wavelength"))
        header.setdefault("WAVELMAX", (float(allw.max()), "[m] longest wavelength"))
        header.setdefault("NUM_CHAN", (int(allw.size), "Total number of spectral channels"))
    return header


def _add_meta(header: fits.Header, tab: Table) -> None:
    for key, value in tab.meta.items():
        if key == "EXTNAME" or _STRUCTURAL.match(str(key)):
            continue
        if key in ("COMMENT", "HISTORY"):
            add = header.add_comment if key == "COMMENT" else header.add_history
            for line in (value if isinstance(value, (list, tuple)) else [value]):
                add(line)
        else:
            _set_card(header, key, value, _KEY_COMMENTS.get(key, ""))


#: The comments of a binary table's structural cards, as astropy writes them.
_TABLE_CARDS = (("XTENSION", "binary table extension"), ("BITPIX", "array data type"),
                ("NAXIS", "number of array dimensions"), ("NAXIS1", "length of dimension 1"),
                ("NAXIS2", "length of dimension 2"), ("PCOUNT", "number of group parameters"),
                ("GCOUNT", "number of groups"), ("TFIELDS", "number of table fields"))


def _table_block(tab: Table, extname: str) -> tuple[fits.Header, np.ndarray]:
    """(header, FITS rows) of ``tab`` as a binary table: the header and data bytes that
    astropy's ``BinTableHDU.from_columns`` gives for these columns, built in one pass over
    them (astropy's column objects cost ~1 ms each)."""
    fields, cards, arrays = [], [], []
    for n, name in enumerate(tab.colnames, 1):
        col = _fits_column_spec(name, tab[name])
        fields.append((name, col.dtype, col.shape))
        arrays.append(col.array)
        cards += [(f"TTYPE{n}", name), (f"TFORM{n}", col.format)]
        if col.unit:
            cards.append((f"TUNIT{n}", col.unit))
        if col.dim:
            cards.append((f"TDIM{n}", col.dim))
    rows = np.empty(len(tab), np.dtype([(f"f{i}", d, s) for i, (_, d, s) in enumerate(fields)]))
    for i, arr in enumerate(arrays):
        rows[f"f{i}"] = arr
    values = ("BINTABLE", 8, 2, rows.dtype.itemsize, len(rows), 0, 1, len(fields))
    header = fits.Header([(k, v, c) for (k, c), v in zip(_TABLE_CARDS, values, strict=True)]
                         + cards + [("EXTNAME", extname, "extension name")])
    _add_meta(header, tab)
    return header, rows


@dataclass(frozen=True)
class _ColumnSpec:
    """One column in FITS form: TFORM, TUNIT, TDIM, big-endian dtype and per-row shape."""

    format: str
    unit: str | None
    dim: str | None
    dtype: np.dtype
    shape: tuple[int, ...]
    array: np.ndarray


def _fits_column_spec(name: str, col: Column) -> _ColumnSpec:
    """The FITS form of one column: format from the dtype (unsupported integer and float
    widths widened to 64 bits), repeat and TDIM from the per-row shape, TUNIT, and the data
    as FITS stores them (logicals as 'T'/'F', text as ASCII padded with NULs, numbers
    big-endian)."""
    arr = np.asarray(col)
    kind, size = arr.dtype.kind, arr.dtype.itemsize
    shape = arr.shape[1:]
    dim = "(" + ",".join(str(n) for n in reversed(shape)) + ")" if arr.ndim > 2 else None
    if kind in "US":
        width = max(size // 4 if kind == "U" else size, 1)
        if arr.ndim > 1:
            raise ProcessingError(f"column {name}: multi-dimensional strings are not supported")
        text = np.char.encode(arr, "ascii") if kind == "U" else arr
        return _ColumnSpec(f"{width}A", None, None, np.dtype(f"S{width}"), (), text)
    codes = {("b", 1): "L", ("u", 1): "B", ("i", 2): "I", ("i", 4): "J", ("i", 8): "K",
             ("f", 4): "E", ("f", 8): "D", ("c", 8): "C", ("c", 16): "M"}
    if (kind, size) not in codes:
        arr = arr.astype(np.int64 if kind in "iu" else np.float64)
        kind, size = arr.dtype.kind, arr.dtype.itemsize
    repeat = int(np.prod(shape)) if arr.ndim > 1 else 1
    if kind == "b":
        arr, dtype = np.where(arr, np.uint8(ord("T")), np.uint8(ord("F"))), np.dtype("u1")
    else:
        dtype = arr.dtype.newbyteorder(">")
    return _ColumnSpec(f"{repeat}{codes[(kind, size)]}", _unit_string(col.unit), dim, dtype,
                       shape, arr)


def _set_card(header: fits.Header, key: str, value, comment: str) -> None:
    """Set a keyword, dropping the comment when value and comment overflow 80 columns."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        str(fits.Card(key, value, comment))
    header[key] = (value, comment) if not caught else value


def _unit_string(unit) -> str | None:
    if unit is None or unit == u.dimensionless_unscaled:
        return None
    if isinstance(unit, u.UnrecognizedUnit):
        return unit.name
    try:
        text = unit.to_string("fits")
    except ValueError:
        text = unit.to_string()
    return _UNIT_SPELLING.get(unit.to_string(), text)


# ---------------------------------------------------------------------------------------
# Builders
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ObsContext:
    """What the data tables of one product share.

    Attributes
    ----------
    date_obs : str
        UTC start of the observation, ISO ``YYYY-MM-DD[Thh:mm:ss]``; tables get the date.
    insname : str
        OI_WAVELENGTH the tables refer to (e.g. ``"NIRISS_F480M"``).
    mjd : (nints,) float array or float, days
        MJD at the middle of each integration (one value for an averaged product).
    int_time_s : (nints,) float array or float, seconds
        Integration time of each row's integration.
    arrname : str
        OI_ARRAY the tables refer to.
    target_id : int
        OI_TARGET row (1-based).
    """

    date_obs: str
    insname: str
    mjd: np.ndarray | float
    int_time_s: np.ndarray | float
    arrname: str = DEFAULT_ARRNAME
    target_id: int = 1

    @property
    def nints(self) -> int:
        """Number of integrations (rows) ``mjd`` describes (1 for an averaged product)."""
        return int(np.size(self.mjd))

    @property
    def date(self) -> str:
        """The ``YYYY-MM-DD`` of ``date_obs`` (ValueError if it is not ISO)."""
        day = str(self.date_obs)[:10]
        try:
            date.fromisoformat(day)
        except ValueError:
            raise ValueError(f"date_obs {self.date_obs!r} is not an ISO date YYYY-MM-DD") from None
        return day


def primary_header(
    *, object: str, date_obs: str, mjd_obs: float, insmode: str, instrume: str = "NIRISS",
    telescop: str = "JWST", origin: str = "ami3", observer: str = "UNKNOWN",
    referenc: str = "UNKNOWN", prog_id: str = "UNKNOWN", obstech: str = "APERTURE_MASKING",
    ra_deg: float | None = None, dec_deg: float | None = None, equinox: float = 2000.0,
    mjd_end: float | None = None, wavelmin_m: float | None = None,
    wavelmax_m: float | None = None, num_chan: int | None = None,
) -> fits.Header:
    """OIFITS2 primary header with every mandatory and wanted keyword.

    ``object`` is the target name ('MULTI' for several); ``date_obs`` the ISO UTC start;
    ``mjd_obs``/``mjd_end`` (days) the start and end; ``insmode`` e.g. ``"NRM_F480M"``;
    ``ra_deg``/``dec_deg`` the target position (deg, ``equinox``); wavelengths in metres.
    WAVELMIN, WAVELMAX and NUM_CHAN left None are filled by the writer from OI_WAVELENGTH.
    DATE is filled here and stamped again by the writer.
    """
    cards = [
        ("ORIGIN", origin, "Institution responsible for the file"),
        ("DATE", file_date(), "UTC date this file was written"),
        ("DATE-OBS", date_obs, "UTC start of observation"),
        ("CONTENT", "OIFITS2", "Standard: Duvert et al. 2017, A&A 597, A8"),
        ("TELESCOP", telescop, "Telescope"), ("INSTRUME", instrume, "Instrument"),
        ("OBSERVER", observer, "Observer or PI"), ("OBJECT", object, "Target name"),
        ("INSMODE", insmode, "Instrument mode"), ("REFERENC", referenc, "Bibliographic reference"),
        ("PROG_ID", str(prog_id), "Programme ID"),
        ("PROCSOFT", f"ami3 {ami3.__version__}", "Data processing software"),
        ("OBSTECH", obstech, "Observation technique"),
        ("RA", ra_deg, "[deg] target right ascension"),
        ("DEC", dec_deg, "[deg] target declination"),
        ("EQUINOX", equinox, "[yr] equinox of RA, DEC"),
        ("MJD-OBS", float(mjd_obs), "[d] start of observation"),
        ("MJD-END", float(mjd_obs if mjd_end is None else mjd_end), "[d] end of observation"),
        ("WAVELMIN", wavelmin_m, "[m] shortest wavelength"),
        ("WAVELMAX", wavelmax_m, "[m] longest wavelength"),
        ("NUM_CHAN", num_chan, "Total number of spectral channels"),
    ]
    header = fits.Header()
    for key, value, comment in cards:
        if value is not None:
            _set_card(header, key, value, comment)
    return header


def _strings(values, width: int) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(values, dtype=str))
    return arr.astype(f"U{max(width, int(np.char.str_len(arr).max(initial=1)))}")


def make_target_table(
    name: str | Sequence[str], ra_deg, dec_deg, *, category: str | Sequence[str] = "SCI",
    equinox: float = 2000.0, spectyp: str = "UNKNOWN", pmra_deg_yr=0.0, pmdec_deg_yr=0.0,
    parallax_deg=0.0, sysvel_m_s=0.0, veltyp: str = "UNKNOWN", veldef: str = "OPTICAL",
) -> Table:
    """OI_TARGET: one row per target, TARGET_ID 1..ntargets.

    ``name``, ``ra_deg``, ``dec_deg`` (deg, ``equinox``), ``category`` ('SCI' or 'CAL')
    and the optional astrometry (deg/yr, deg, m/s) are scalars or sequences of ntargets.
    Uncertainty columns are 0 (unknown).
    """
    names = _strings(name, 16)
    n = len(names)

    def f8(x):
        return np.broadcast_to(np.asarray(x, dtype=np.float64), (n,)).copy()

    def f4(x):
        return np.broadcast_to(np.asarray(x, dtype=np.float32), (n,)).copy()

    cols = [
        ("TARGET_ID", np.arange(1, n + 1, dtype=np.int16), None), ("TARGET", names, None),
        ("RAEP0", f8(ra_deg), u.deg), ("DECEP0", f8(dec_deg), u.deg),
        ("EQUINOX", f4(equinox), u.yr), ("RA_ERR", f8(0.0), u.deg), ("DEC_ERR", f8(0.0), u.deg),
        ("SYSVEL", f8(sysvel_m_s), u.m / u.s),
        ("VELTYP", _strings(np.broadcast_to(veltyp, (n,)), 8), None),
        ("VELDEF", _strings(np.broadcast_to(veldef, (n,)), 8), None),
        ("PMRA", f8(pmra_deg_yr), u.deg / u.yr), ("PMDEC", f8(pmdec_deg_yr), u.deg / u.yr),
        ("PMRA_ERR", f8(0.0), u.deg / u.yr), ("PMDEC_ERR", f8(0.0), u.deg / u.yr),
        ("PARALLAX", f4(parallax_deg), u.deg), ("PARA_ERR", f4(0.0), u.deg),
        ("SPECTYP", _strings(np.broadcast_to(spectyp, (n,)), 16), None),
        ("CATEGORY", _strings(np.broadcast_to(category, (n,)), 3), None),
    ]
    return _table(cols, {"EXTNAME": "OI_TARGET", "OI_REVN": 2})


def make_array_table(
    station_xy_m: np.ndarray, *, diameter_m: float, fov_arcsec: float,
    arrname: str = DEFAULT_ARRNAME, fovtype: str = "RADIUS",
    sta_names: Sequence[str] | None = None, frame: str = "SKY",
) -> Table:
    """OI_ARRAY of the mask holes: one station per hole, STA_INDEX 1..nholes.

    Parameters
    ----------
    station_xy_m : (nholes, 2) float array, metres
        Hole centres (e.g. ``Mask().hole_centres``); STAXYZ is (x, y, 0).
    diameter_m : float, metres
        Hole size (flat-to-flat of the hexagon).
    fov_arcsec : float, arcsec
        Field of view (``fovtype`` 'RADIUS' or 'FWHM').
    sta_names : sequence of str, optional
        Default: the hole segment names (B4, C2, ...) for 7 holes, else H1..Hn.
        TEL_NAME is ``"HOLE<n>"``.
    frame : str
        FRAME keyword ('SKY': mask-plane coordinates; ARRAYX/Y/Z = 0).
    """
    from ami3.instrument import HOLE_SEGMENTS

    xy = np.asarray(station_xy_m, dtype=np.float64)
    n = xy.shape[0]
    if sta_names is None:
        sta_names = HOLE_SEGMENTS if n == len(HOLE_SEGMENTS) else [f"H{i + 1}" for i in range(n)]
    staxyz = np.column_stack([xy, np.zeros(n)])
    cols = [
        ("TEL_NAME", _strings([f"HOLE{i + 1}" for i in range(n)], 16), None),
        ("STA_NAME", _strings(sta_names, 16), None),
        ("STA_INDEX", np.arange(1, n + 1, dtype=np.int16), None),
        ("DIAMETER", np.full(n, diameter_m, dtype=np.float32), u.m), ("STAXYZ", staxyz, u.m),
        ("FOV", np.full(n, fov_arcsec, dtype=np.float64), u.arcsec),
        ("FOVTYPE", _strings([fovtype] * n, 6), None),
    ]
    meta = {"EXTNAME": "OI_ARRAY", "OI_REVN": 2, "ARRNAME": arrname, "FRAME": frame,
            "ARRAYX": 0.0, "ARRAYY": 0.0, "ARRAYZ": 0.0}
    return _table(cols, meta)


def make_wavelength_table(insname: str, eff_wave_m, eff_band_m) -> Table:
    """OI_WAVELENGTH: ``eff_wave_m``, ``eff_band_m`` (nwave,) metres (stored float32)."""
    wave = np.atleast_1d(np.asarray(eff_wave_m, dtype=np.float32))
    band = np.atleast_1d(np.asarray(eff_band_m, dtype=np.float32))
    if wave.shape != band.shape or wave.ndim != 1:
        raise ValueError(f"eff_wave_m {wave.shape} and eff_band_m {band.shape} must both be "
                         "(nwave,)")
    return _table([("EFF_WAVE", wave, u.m), ("EFF_BAND", band, u.m)],
                  {"EXTNAME": "OI_WAVELENGTH", "OI_REVN": 2, "INSNAME": insname})


def make_vis_table(
    visamp, visamperr, visphi_deg, visphierr_deg, *, uv_m, sta_index, ctx: ObsContext,
    flag=None, corrname: str | None = None, corrindx: Mapping[str, np.ndarray] | None = None,
) -> Table:
    """OI_VIS (AMPTYP, PHITYP 'absolute').

    Data shapes (nobs = len(sta_index)): ``(nobs,)`` or ``(nobs, nwave)`` for one epoch,
    ``(nints, nobs)`` or ``(nints, nobs, nwave)`` when ``ctx.nints > 1``; rows come out
    integration-major, ``(nints * nobs, nwave)``. ``uv_m`` (nobs, 2) metres (u, v) and
    ``sta_index`` (nobs, 2) 1-based are per observable and repeat for each integration.
    Phases in degrees. ``flag`` (same shape as the data, bool) defaults to False;
    ``corrindx`` maps a column name (``"VISAMP"``) to 1-based CORRINDX values per row.
    """
    data = {"VISAMP": (visamp, None), "VISAMPERR": (visamperr, None),
            "VISPHI": (visphi_deg, u.deg), "VISPHIERR": (visphierr_deg, u.deg)}
    uv = np.asarray(uv_m, dtype=np.float64)
    geometry = [("UCOORD", uv[:, 0], u.m), ("VCOORD", uv[:, 1], u.m)]
    tab = _data_table("OI_VIS", data, geometry, sta_index, ctx, flag, corrname, corrindx)
    tab.meta.update({"AMPTYP": "absolute", "PHITYP": "absolute"})
    return tab


def make_vis2_table(
    vis2, vis2err, *, uv_m, sta_index, ctx: ObsContext, flag=None,
    corrname: str | None = None, corrindx: Mapping[str, np.ndarray] | None = None,
) -> Table:
    """OI_VIS2; shapes and row order as in :func:`make_vis_table`."""
    uv = np.asarray(uv_m, dtype=np.float64)
    geometry = [("UCOORD", uv[:, 0], u.m), ("VCOORD", uv[:, 1], u.m)]
    data = {"VIS2DATA": (vis2, None), "VIS2ERR": (vis2err, None)}
    return _data_table("OI_VIS2", data, geometry, sta_index, ctx, flag, corrname, corrindx)


def make_t3_table(
    t3amp, t3amperr, t3phi_deg, t3phierr_deg, *, uv_m, sta_index, ctx: ObsContext,
    flag=None, corrname: str | None = None, corrindx: Mapping[str, np.ndarray] | None = None,
) -> Table:
    """OI_T3; ``uv_m`` (ntri, 2, 2) metres: (u1, v1) = s1->s2, (u2, v2) = s2->s3.

    ``t3amp``/``t3amperr`` may be None (stored as NaN). Shapes as :func:`make_vis_table`.
    """
    uv = np.asarray(uv_m, dtype=np.float64)
    nan = np.full(np.shape(t3phi_deg), np.nan)
    data = {"T3AMP": (nan if t3amp is None else t3amp, None),
            "T3AMPERR": (nan if t3amperr is None else t3amperr, None),
            "T3PHI": (t3phi_deg, u.deg), "T3PHIERR": (t3phierr_deg, u.deg)}
    geometry = _uv_columns(uv, 2)
    return _data_table("OI_T3", data, geometry, sta_index, ctx, flag, corrname, corrindx)


def make_q4_table(
    q4amp, q4amperr, *, uv_m, sta_index, ctx: ObsContext, q4phi_deg=None,
    q4phierr_deg=None, flag=None, corrname: str | None = None,
    corrindx: Mapping[str, np.ndarray] | None = None,
) -> Table:
    """Non-standard OI_Q4 closure-amplitude table (see the module notes).

    ``q4amp``/``q4amperr`` dimensionless; optional ``q4phi_deg``/``q4phierr_deg`` (deg);
    ``uv_m`` (nquad, 3, 2) metres: baselines s1->s2, s2->s3, s3->s4; ``sta_index``
    (nquad, 4) 1-based. Shapes and row order as in :func:`make_vis_table`.
    """
    uv = np.asarray(uv_m, dtype=np.float64)
    data = {"Q4AMP": (q4amp, None), "Q4AMPERR": (q4amperr, None)}
    if q4phi_deg is not None:
        data["Q4PHI"] = (q4phi_deg, u.deg)
        err = np.zeros(np.shape(q4phi_deg)) if q4phierr_deg is None else q4phierr_deg
        data["Q4PHIERR"] = (err, u.deg)
    geometry = _uv_columns(uv, 3)
    tab = _data_table("OI_Q4", data, geometry, sta_index, ctx, flag, corrname, corrindx)
    tab.meta["COMMENT"] = list(Q4_COMMENT)
    return tab


def _data_table(extname, data, geometry, sta_index, ctx, flag, corrname, corrindx) -> Table:
    """Shared body of the data-table builders: rows, time columns, flags, keywords."""
    sta = np.asarray(sta_index, dtype=np.int16)
    nobs, nints = sta.shape[0], ctx.nints
    if sta.shape != (nobs, STA_INDEX_WIDTH[extname]):
        raise ValueError(f"{extname}: sta_index has shape {sta.shape}, expected (nobs, "
                         f"{STA_INDEX_WIDTH[extname]})")
    values = {k: (_rows(v, nints, nobs, k), unit) for k, (v, unit) in data.items()}
    shape = next(iter(values.values()))[0].shape
    if flag is None:
        fl = np.zeros(shape, dtype=bool)
    else:
        fl = _rows(flag, nints, nobs, "flag").astype(bool)
    mjd = np.repeat(np.broadcast_to(np.asarray(ctx.mjd, dtype=np.float64), (nints,)), nobs)
    itime = np.repeat(np.broadcast_to(np.asarray(ctx.int_time_s, dtype=np.float64), (nints,)), nobs)
    mjd0 = date.fromisoformat(ctx.date).toordinal() - _MJD_UNIX_EPOCH_ORDINAL
    cols = [("TARGET_ID", np.full(nints * nobs, ctx.target_id, dtype=np.int16), None),
            ("TIME", (mjd - mjd0) * 86400.0, u.s), ("MJD", mjd, u.d), ("INT_TIME", itime, u.s)]
    for name, (arr, unit) in values.items():
        if arr.shape != shape:
            raise ValueError(f"{extname}: {name} has shape {arr.shape}, expected {shape}")
        cols.append((name, arr, unit))
    cols += [(n, np.tile(g, nints), unit) for n, g, unit in geometry]
    cols += [("STA_INDEX", np.tile(sta, (nints, 1)), None), ("FLAG", fl, None)]
    meta = {"EXTNAME": extname, "OI_REVN": OI_REVN_V2[extname], "DATE-OBS": ctx.date,
            "ARRNAME": ctx.arrname, "INSNAME": ctx.insname}
    if corrname is not None:
        meta["CORRNAME"] = corrname
    for name, idx in (corrindx or {}).items():
        idx = np.asarray(idx, dtype=np.int32).reshape(nints * nobs)
        cols.append((f"CORRINDX_{name}", idx, None))
    return _table(cols, meta)


def _uv_columns(uv: np.ndarray, nbase: int) -> list:
    """(U1COORD, V1COORD, U2COORD, ...) from (nobs, nbase, 2) baselines in metres."""
    return [(f"{c}{k + 1}COORD", uv[:, k, j], u.m)
            for k in range(nbase) for j, c in enumerate("UV")]


def _rows(values, nints: int, nobs: int, what: str) -> np.ndarray:
    """Values as (nints * nobs, nwave) rows, integration-major (see make_vis_table)."""
    a = np.asarray(values)
    if a.ndim == 1 and nints == 1 and a.shape[0] == nobs:
        return a[:, None].copy()
    if a.ndim == 2 and nints == 1 and a.shape[0] == nobs:
        return a.copy()
    if a.ndim == 2 and a.shape == (nints, nobs):
        return a.reshape(nints * nobs, 1)
    if a.ndim == 3 and a.shape[:2] == (nints, nobs):
        return a.reshape(nints * nobs, a.shape[2])
    raise ValueError(f"{what}: shape {a.shape} fits neither (nobs,), (nobs, nwave), "
                     f"(nints, nobs) nor (nints, nobs, nwave) with nints={nints}, nobs={nobs}")


def _table(cols, meta) -> Table:
    tab = Table(meta=meta)
    for name, arr, unit in cols:
        tab[name] = Column(arr, unit=unit)
    return tab


def make_corr_table(corrname: str, matrix: np.ndarray, *, kind: str = "covariance") -> Table:
    """OI_CORR from a covariance or correlation matrix (ndata, ndata).

    Stores the non-zero upper-triangle off-diagonal correlations, IINDX < JINDX, 1-based,
    row-major; NDATA = ndata. ``kind`` is 'covariance' (normalised here by the diagonal)
    or 'correlation'. Data tables refer to it with CORRNAME and CORRINDX_<column>.
    """
    if kind not in {"covariance", "correlation"}:
        raise ValueError(f"kind must be 'covariance' or 'correlation', not {kind!r}")
    m = np.asarray(matrix, dtype=np.float64)
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise ValueError(f"matrix must be square (ndata, ndata), got {m.shape}")
    if kind == "covariance":
        sd = np.sqrt(np.diag(m))
        if np.any(sd <= 0):
            raise ValueError("covariance matrix has non-positive diagonal entries")
        m = m / np.outer(sd, sd)
    i, j = np.triu_indices(m.shape[0], k=1)
    keep = m[i, j] != 0
    cols = [("IINDX", (i[keep] + 1).astype(np.int32), None),
            ("JINDX", (j[keep] + 1).astype(np.int32), None), ("CORR", m[i, j][keep], None)]
    return _table(cols, {"EXTNAME": "OI_CORR", "OI_REVN": OI_REVN_V2["OI_CORR"],
                         "CORRNAME": corrname, "NDATA": int(m.shape[0])})


def covariance_from_corr(corr_table: Table, errors, start_index: int) -> np.ndarray:
    """Covariance block (n, n) of ``n = len(errors)`` consecutive data from an OI_CORR.

    ``errors`` (n,) are the 1-sigma errors of the data whose first element sits at the
    1-based ``start_index`` of the correlation matrix (a CORRINDX value).
    ``cov = C * outer(errors, errors)`` with C the correlation block (unit diagonal).
    """
    err = np.asarray(errors, dtype=np.float64).ravel()
    n = err.size
    lo = int(start_index) - 1
    if lo < 0 or lo + n > int(corr_table.meta["NDATA"]):
        raise ValueError(f"block {start_index}..{start_index + n - 1} outside "
                         f"NDATA={corr_table.meta['NDATA']}")
    c = np.eye(n)
    i = np.asarray(corr_table["IINDX"]) - 1 - lo
    j = np.asarray(corr_table["JINDX"]) - 1 - lo
    inside = (i >= 0) & (i < n) & (j >= 0) & (j < n)
    c[i[inside], j[inside]] = np.asarray(corr_table["CORR"])[inside]
    c[j[inside], i[inside]] = np.asarray(corr_table["CORR"])[inside]
    return c * np.outer(err, err)


def make_extra_table(extname: str, columns: Mapping[str, np.ndarray], *,
                     units: Mapping[str, str | u.UnitBase] | None = None,
                     comment: str | None = None) -> Table:
    """A non-OIFITS table for ``OIFits.extra`` (e.g. per-integration metrics AMI3_FRAMES).

    ``columns`` maps names to (nrows, ...) arrays; ``units`` gives TUNITs by name.
    """
    units = units or {}
    meta: dict = {"EXTNAME": extname}
    if comment:
        meta["COMMENT"] = [comment]
    cols = [(name, np.asarray(arr), u.Unit(units[name]) if name in units else None)
            for name, arr in columns.items()]
    return _table(cols, meta)


# ---------------------------------------------------------------------------------------
# Summary
# ---------------------------------------------------------------------------------------

def summary_lines(oi: OIFits) -> list[str]:
    """Human-readable lines: version, targets, arrays, wavelengths, tables and rows."""
    lines = [f"OIFITS v{oi.version}" + (f": {oi.filename}" if oi.filename else "")]
    for key in ("OBJECT", "INSTRUME", "INSMODE", "DATE-OBS", "PROCSOFT"):
        if key in oi.primary:
            lines.append(f"  {key:<9}{oi.primary[key]}")
    if oi.target is not None and "TARGET" in oi.target.colnames:
        items = [f"{t['TARGET_ID']}={t['TARGET']}"
                 + (f" ({t['CATEGORY']})" if "CATEGORY" in oi.target.colnames else "")
                 for t in oi.target]
        lines.append(f"  OI_TARGET: {len(oi.target)} target(s): " + ", ".join(items))
    for name, tab in oi.arrays().items():
        lines.append(f"  OI_ARRAY {name}: {len(tab)} stations")
    for name, tab in oi.wavelength.items():
        w = np.asarray(tab["EFF_WAVE"], dtype=float) * 1e6
        span = f", {w.min():.4g}-{w.max():.4g} um" if len(tab) else ""
        lines.append(f"  OI_WAVELENGTH {name}: nwave={len(tab)}{span}")
    for tab in oi.corr:
        lines.append(f"  OI_CORR {tab.meta.get('CORRNAME')}: NDATA={tab.meta.get('NDATA')}, "
                     f"{len(tab)} correlations")
    for tab in oi.data_tables():
        nwave = next((tab[c].shape[1] for c in WAVE_COLUMNS[tab.meta["EXTNAME"]]
                      if c in tab.colnames and tab[c].ndim == 2), 0)
        lines.append(f"  {tab.meta['EXTNAME']} [{tab.meta.get('INSNAME')}]: {len(tab)} rows "
                     f"x {nwave} channel(s)")
    for key, tab in oi.extra.items():
        if tab.meta.get("EXTNAME") == "OI_ARRAY":
            continue  # listed above
        lines.append(f"  {key}: {len(tab)} rows ({', '.join(tab.colnames[:6])}"
                     + (", ..." if len(tab.colnames) > 6 else "") + ")")
    return lines
