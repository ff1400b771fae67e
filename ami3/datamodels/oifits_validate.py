"""OIFITS v2 conformance: the standard's table definitions and ``validate_oifits``.

The definitions follow Duvert et al. 2017 (A&A 597, A8). They are the one place in ami3
for which columns, units, keywords and revision numbers each OIFITS table must carry;
the reader, the writer and the builders in :mod:`ami3.datamodels.oifits` use them.

Notes on revision numbers: the standard gives ``OI_REVN = 2`` to the tables it revised
(OI_TARGET, OI_ARRAY, OI_WAVELENGTH, OI_VIS, OI_VIS2, OI_T3) and ``OI_REVN = 1`` to the
tables it introduced (OI_FLUX, OI_CORR, OI_INSPOL). The non-standard closure-amplitude
table ``OI_Q4`` is modelled on OI_T3 and carries ``OI_REVN = 2`` like it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # pragma: no cover - typing only
    from astropy.table import Table

    from ami3.datamodels.oifits import OIFits

#: OI_REVN that OIFITS2 asks of each table.
OI_REVN_V2 = {
    "OI_TARGET": 2, "OI_ARRAY": 2, "OI_WAVELENGTH": 2, "OI_VIS": 2, "OI_VIS2": 2,
    "OI_T3": 2, "OI_FLUX": 1, "OI_CORR": 1, "OI_INSPOL": 1, "OI_Q4": 2,
}
#: Tables that exist only in OIFITS2 (a v1 file holding one is malformed).
V2_ONLY_TABLES = ("OI_FLUX", "OI_CORR", "OI_INSPOL")
#: Tables holding measurements.
DATA_TABLES = ("OI_VIS", "OI_VIS2", "OI_T3", "OI_FLUX", "OI_Q4")

#: Mandatory primary-header keywords of an OIFITS2 file (DATE is stamped by the writer).
PRIMARY_MANDATORY = (
    "ORIGIN", "DATE", "DATE-OBS", "CONTENT", "TELESCOP", "INSTRUME", "OBSERVER", "OBJECT",
    "INSMODE",
)

#: Mandatory columns of each table (v2). OI_ARRAY's FOV/FOVTYPE are new in v2.
REQUIRED_COLUMNS = {
    "OI_TARGET": (
        "TARGET_ID", "TARGET", "RAEP0", "DECEP0", "EQUINOX", "RA_ERR", "DEC_ERR", "SYSVEL",
        "VELTYP", "VELDEF", "PMRA", "PMDEC", "PMRA_ERR", "PMDEC_ERR", "PARALLAX",
        "PARA_ERR", "SPECTYP",
    ),
    "OI_ARRAY": ("TEL_NAME", "STA_NAME", "STA_INDEX", "DIAMETER", "STAXYZ", "FOV", "FOVTYPE"),
    "OI_WAVELENGTH": ("EFF_WAVE", "EFF_BAND"),
    "OI_VIS": (
        "TARGET_ID", "TIME", "MJD", "INT_TIME", "VISAMP", "VISAMPERR", "VISPHI", "VISPHIERR",
        "UCOORD", "VCOORD", "STA_INDEX", "FLAG",
    ),
    "OI_VIS2": (
        "TARGET_ID", "TIME", "MJD", "INT_TIME", "VIS2DATA", "VIS2ERR", "UCOORD", "VCOORD",
        "STA_INDEX", "FLAG",
    ),
    "OI_T3": (
        "TARGET_ID", "TIME", "MJD", "INT_TIME", "T3AMP", "T3AMPERR", "T3PHI", "T3PHIERR",
        "U1COORD", "V1COORD", "U2COORD", "V2COORD", "STA_INDEX", "FLAG",
    ),
    "OI_FLUX": ("TARGET_ID", "MJD", "INT_TIME", "FLUXDATA", "FLUXERR", "FLAG"),
    "OI_CORR": ("IINDX", "JINDX", "CORR"),
    "OI_Q4": (
        "TARGET_ID", "TIME", "MJD", "INT_TIME", "Q4AMP", "Q4AMPERR", "U1COORD", "V1COORD",
        "U2COORD", "V2COORD", "U3COORD", "V3COORD", "STA_INDEX", "FLAG",
    ),
}

#: Mandatory header keywords of each table besides OI_REVN (v2).
REQUIRED_KEYWORDS = {
    "OI_TARGET": (),
    "OI_ARRAY": ("ARRNAME", "FRAME", "ARRAYX", "ARRAYY", "ARRAYZ"),
    "OI_WAVELENGTH": ("INSNAME",),
    "OI_VIS": ("DATE-OBS", "ARRNAME", "INSNAME"),
    "OI_VIS2": ("DATE-OBS", "ARRNAME", "INSNAME"),
    "OI_T3": ("DATE-OBS", "ARRNAME", "INSNAME"),
    "OI_FLUX": ("DATE-OBS", "INSNAME", "CALSTAT"),
    "OI_CORR": ("CORRNAME", "NDATA"),
    "OI_Q4": ("DATE-OBS", "ARRNAME", "INSNAME"),
}

_TIME_UNITS = {"TIME": "s", "MJD": "d", "INT_TIME": "s"}
#: Units (FITS strings) that standard columns must carry; absent columns are skipped.
STANDARD_UNITS = {
    "OI_TARGET": {
        "RAEP0": "deg", "DECEP0": "deg", "EQUINOX": "yr", "RA_ERR": "deg", "DEC_ERR": "deg",
        "SYSVEL": "m/s", "PMRA": "deg/yr", "PMDEC": "deg/yr", "PMRA_ERR": "deg/yr",
        "PMDEC_ERR": "deg/yr", "PARALLAX": "deg", "PARA_ERR": "deg",
    },
    "OI_ARRAY": {"DIAMETER": "m", "STAXYZ": "m", "FOV": "arcsec"},
    "OI_WAVELENGTH": {"EFF_WAVE": "m", "EFF_BAND": "m"},
    "OI_VIS": {**_TIME_UNITS, "VISPHI": "deg", "VISPHIERR": "deg", "UCOORD": "m", "VCOORD": "m"},
    "OI_VIS2": {**_TIME_UNITS, "UCOORD": "m", "VCOORD": "m"},
    "OI_T3": {
        **_TIME_UNITS, "T3PHI": "deg", "T3PHIERR": "deg", "U1COORD": "m", "V1COORD": "m",
        "U2COORD": "m", "V2COORD": "m",
    },
    "OI_FLUX": dict(_TIME_UNITS),
    "OI_CORR": {},
    "OI_Q4": {
        **_TIME_UNITS, "Q4PHI": "deg", "Q4PHIERR": "deg", "U1COORD": "m", "V1COORD": "m",
        "U2COORD": "m", "V2COORD": "m", "U3COORD": "m", "V3COORD": "m",
    },
}

#: Columns that hold one value per spectral channel, (nrows, nwave), in each table.
WAVE_COLUMNS = {
    "OI_VIS": (
        "VISAMP", "VISAMPERR", "VISPHI", "VISPHIERR", "FLAG", "RVIS", "RVISERR", "IVIS",
        "IVISERR", "VISDATA", "VISERR", "CFLUX", "CFLUXERR",
    ),
    "OI_VIS2": ("VIS2DATA", "VIS2ERR", "FLAG"),
    "OI_T3": ("T3AMP", "T3AMPERR", "T3PHI", "T3PHIERR", "FLAG"),
    "OI_FLUX": ("FLUXDATA", "FLUXERR", "FLUX", "FLAG"),
    "OI_Q4": ("Q4AMP", "Q4AMPERR", "Q4PHI", "Q4PHIERR", "FLAG"),
}
#: Number of STA_INDEX entries per row of each data table (OI_FLUX: one, optional).
STA_INDEX_WIDTH = {"OI_VIS": 2, "OI_VIS2": 2, "OI_T3": 3, "OI_Q4": 4, "OI_FLUX": 1}


def validate_oifits(oi: OIFits) -> list[str]:
    """Problems that keep ``oi`` from being a valid OIFITS2 product (empty when valid).

    Checks the primary keywords, the mandatory tables and their columns, keywords, units
    and OI_REVN, that every data table's INSNAME has an OI_WAVELENGTH, its ARRNAME an
    OI_ARRAY, its TARGET_IDs an OI_TARGET row and its STA_INDEX values a station, that
    wavelength-dependent columns are (nrows, nwave), and that OI_CORR references are in
    range. The primary ``DATE`` keyword is not required (the writer stamps it).
    """
    problems = _check_primary(oi.primary)
    problems += _check_table("OI_TARGET", oi.target, "OI_TARGET")
    if oi.target is not None and "TARGET_ID" in oi.target.colnames:
        ids = np.asarray(oi.target["TARGET_ID"])
        if np.any(ids < 1) or len(set(ids.tolist())) != len(ids):
            problems.append("OI_TARGET: TARGET_ID values must be unique and >= 1")
    arrays = oi.arrays()
    if not arrays:
        problems.append("missing mandatory table OI_ARRAY")
    for name, tab in arrays.items():
        problems += _check_table("OI_ARRAY", tab, f"OI_ARRAY {name}")
    if not oi.wavelength:
        problems.append("missing mandatory table OI_WAVELENGTH")
    for insname, tab in oi.wavelength.items():
        label = f"OI_WAVELENGTH {insname}"
        problems += _check_table("OI_WAVELENGTH", tab, label)
        if tab.meta.get("INSNAME") != insname:
            problems.append(f"{label}: keyword INSNAME={tab.meta.get('INSNAME')!r} "
                            "differs from its key")
    if not (oi.vis or oi.vis2 or oi.t3 or oi.flux):
        problems.append("no data table (OI_VIS, OI_VIS2, OI_T3 or OI_FLUX)")
    corr = {t.meta.get("CORRNAME"): t for t in oi.corr}
    for tab in oi.corr:
        problems += _check_table("OI_CORR", tab, f"OI_CORR {tab.meta.get('CORRNAME')}")
        problems += _check_corr(tab)
    for extname, tables in (("OI_VIS", oi.vis), ("OI_VIS2", oi.vis2), ("OI_T3", oi.t3),
                            ("OI_FLUX", oi.flux), ("OI_Q4", oi.q4)):
        for k, tab in enumerate(tables, start=1):
            label = f"{extname} #{k} (INSNAME={tab.meta.get('INSNAME')})"
            problems += _check_table(extname, tab, label)
            problems += _check_references(extname, tab, label, oi, arrays, corr)
    return problems


def _check_primary(primary) -> list[str]:
    problems = [f"primary header: missing mandatory keyword {key}"
                for key in PRIMARY_MANDATORY if key != "DATE" and key not in primary]
    if "CONTENT" in primary and str(primary["CONTENT"]).strip() != "OIFITS2":
        problems.append(f"primary header: CONTENT={primary['CONTENT']!r}, must be 'OIFITS2'")
    return problems


def _check_table(extname: str, tab: Table | None, label: str) -> list[str]:
    """Presence, mandatory columns and keywords, OI_REVN and units of one table."""
    if tab is None:
        return [f"missing mandatory table {extname}"]
    problems = [f"{label}: missing column {c}" for c in REQUIRED_COLUMNS[extname]
                if c not in tab.colnames]
    problems += [f"{label}: missing keyword {k}" for k in REQUIRED_KEYWORDS[extname]
                 if k not in tab.meta]
    revn = tab.meta.get("OI_REVN")
    if revn != OI_REVN_V2[extname]:
        problems.append(f"{label}: OI_REVN={revn}, OIFITS2 requires {OI_REVN_V2[extname]}")
    for col, unit in STANDARD_UNITS[extname].items():
        if col in tab.colnames and not _unit_is(tab[col].unit, unit):
            problems.append(f"{label}: column {col} has unit {tab[col].unit}, must be {unit}")
    return problems


def _unit_is(unit, expected: str) -> bool:
    import astropy.units as u

    if unit is None:
        return False
    try:
        return u.Unit(unit) == u.Unit(expected)
    except (ValueError, TypeError):
        return False


def _check_corr(tab: Table) -> list[str]:
    ndata = tab.meta.get("NDATA")
    if ndata is None or not {"IINDX", "JINDX", "CORR"} <= set(tab.colnames):
        return []
    i, j, c = (np.asarray(tab[k]) for k in ("IINDX", "JINDX", "CORR"))
    name = tab.meta.get("CORRNAME")
    problems = []
    if np.any(i < 1) or np.any(j > ndata) or np.any(j <= i):
        problems.append(f"OI_CORR {name}: indices must satisfy 1 <= IINDX < JINDX <= NDATA={ndata}")
    if np.any(np.abs(c) > 1):
        problems.append(f"OI_CORR {name}: CORR values outside [-1, 1]")
    return problems


def _check_references(extname, tab, label, oi, arrays, corr) -> list[str]:
    """INSNAME, ARRNAME, TARGET_ID, STA_INDEX, NWAVE and CORRINDX of one data table."""
    problems = []
    wave = oi.wavelength.get(tab.meta.get("INSNAME"))
    if wave is None:
        problems.append(f"{label}: INSNAME {tab.meta.get('INSNAME')!r} has no OI_WAVELENGTH")
    else:
        problems += _check_nwave(extname, tab, label, len(wave))
    if oi.target is not None and "TARGET_ID" in tab.colnames and "TARGET_ID" in oi.target.colnames:
        known = set(np.asarray(oi.target["TARGET_ID"]).tolist())
        missing = set(np.asarray(tab["TARGET_ID"]).tolist()) - known
        if missing:
            problems.append(f"{label}: TARGET_ID {sorted(missing)} not in OI_TARGET")
    problems += _check_sta_index(extname, tab, label, arrays)
    problems += _check_corrindx(tab, label, corr)
    return problems


def _check_nwave(extname, tab, label, nwave) -> list[str]:
    problems = []
    for col in WAVE_COLUMNS[extname]:
        if col in tab.colnames and tab[col].shape != (len(tab), nwave):
            problems.append(f"{label}: column {col} has shape {tab[col].shape}, "
                            f"expected (nrows, NWAVE) = ({len(tab)}, {nwave})")
    return problems


def _check_sta_index(extname, tab, label, arrays) -> list[str]:
    if "STA_INDEX" not in tab.colnames:
        return []
    sta = np.asarray(tab["STA_INDEX"])
    width = STA_INDEX_WIDTH[extname]
    expected = (len(tab),) if width == 1 else (len(tab), width)
    if sta.shape != expected and not (width == 1 and sta.shape == (len(tab), 1)):
        return [f"{label}: STA_INDEX has shape {sta.shape}, expected {expected}"]
    array = arrays.get(tab.meta.get("ARRNAME"))
    if array is None:
        if extname == "OI_FLUX" and "ARRNAME" not in tab.meta:
            return []
        return [f"{label}: ARRNAME {tab.meta.get('ARRNAME')!r} has no OI_ARRAY"]
    if "STA_INDEX" not in array.colnames:
        return []
    unknown = set(sta.ravel().tolist()) - set(np.asarray(array["STA_INDEX"]).tolist())
    if unknown:
        return [f"{label}: STA_INDEX values {sorted(unknown)} not in OI_ARRAY "
                f"{tab.meta.get('ARRNAME')}"]
    return []


def _check_corrindx(tab, label, corr) -> list[str]:
    cols = [c for c in tab.colnames if c.startswith("CORRINDX_")]
    if not cols:
        return []
    ctab = corr.get(tab.meta.get("CORRNAME"))
    if ctab is None:
        return [f"{label}: CORRINDX columns but CORRNAME {tab.meta.get('CORRNAME')!r} "
                "has no OI_CORR"]
    ndata = int(ctab.meta.get("NDATA", 0))
    problems = []
    for col in cols:
        data_col = col[len("CORRINDX_"):]
        two_d = data_col in tab.colnames and tab[data_col].ndim == 2
        width = tab[data_col].shape[1] if two_d else 1
        idx = np.asarray(tab[col])
        if np.any(idx < 1) or np.any(idx + width - 1 > ndata):
            problems.append(f"{label}: {col} outside 1..NDATA={ndata}")
    return problems
