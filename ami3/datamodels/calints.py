"""Reading NIRISS AMI ``*_calints.fits`` (and ami3's own image products) into an Exposure.

Two layouts are accepted (ami-facts):

- ``extensions``: the jwst standard, an empty PRIMARY plus SCI, ERR, DQ (and more);
- ``single-hdu``: the cube (nints, 80, 80) in the PRIMARY HDU with the primary and SCI
  headers merged and no ERR/DQ (the commissioning files of program 1093).
"""

from __future__ import annotations

import logging
import os
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from astropy.io import fits

from ami3.datamodels.io import atomic_write_hdulist, atomic_write_stream
from ami3.datamodels.streaming import IntegrationCube, RawCube, is_lazy
from ami3.errors import InputDataError
from ami3.instrument import DQ, NIRISS_V3I_YANG_DEG, NIRISS_VPARITY, PIXEL_SCALE_MAS, aperture_pa
from ami3.instrument.orientation import pixel_scale_from_cd

if TYPE_CHECKING:  # astropy.table and astropy.time load where a table or a date is read
    from astropy.table import Table

log = logging.getLogger(__name__)

AMI_EXP_TYPES = ("NIS_AMI",)
#: Pupil-wheel elements ami3 reduces: the mask (AMI) and the full pupil (kernel phase).
PUPILS = ("NRM", "CLEARP")


@dataclass
class ExposureMeta:
    """What ami3 needs from the headers of one exposure."""

    filename: str
    layout: str
    instrument: str
    exp_type: str
    pupil: str
    filter: str
    subarray: str
    target: str
    is_psf: bool
    date_obs: str
    mjd: float
    nints: int
    ngroups: int
    tframe: float
    roll_ref: float
    v3i_yang: float
    vparity: int
    pixel_scale: tuple[float, float]
    pixel_scale_source: str
    cd: np.ndarray | None
    ra: float
    dec: float
    program: str = ""
    observation: str = ""
    header: fits.Header = field(default_factory=fits.Header, repr=False)
    sci_header: fits.Header = field(default_factory=fits.Header, repr=False)

    @property
    def pa_aper(self) -> float:
        """Aperture position angle ROLL_REF + V3I_YANG, degrees."""
        return aperture_pa(self.roll_ref, self.v3i_yang)


@dataclass
class Exposure:
    """Images of one exposure and their metadata.

    sci : (nints, ny, nx) float32 array, DN/s (NaN where unusable)
    err : (nints, ny, nx) float32 array or None, DN/s
    dq : (nints, ny, nx) uint32 array of JWST DQ bits

    (each may instead be a file-backed cube read a block of integrations at a time,
    ``ami3.datamodels.streaming``: see :func:`open_calints`)
    origin : (x0, y0) position of pixel [0, 0] in the original SUB80 frame
    tables : extra binary tables (e.g. per-integration centres) by EXTNAME (a dict, or a
        :class:`FileTables` read on first use; add tables with ``tables | {name: table}``)
    """

    sci: np.ndarray
    err: np.ndarray | None
    dq: np.ndarray
    meta: ExposureMeta
    origin: tuple[int, int] = (0, 0)
    tables: Mapping[str, Table] = field(default_factory=dict)

    @property
    def nints(self) -> int:
        """Number of integrations (the first axis of ``sci``)."""
        return int(self.sci.shape[0])

    @property
    def header(self) -> fits.Header:
        """The primary header (where the framework stamps provenance)."""
        return self.meta.header

    @property
    def filename(self) -> str:
        """The original input file name (products are named after it)."""
        return self.meta.filename

    def replace(self, **changes) -> "Exposure":
        """A copy with some fields replaced (arrays are not copied)."""
        return replace(self, **changes)

    @property
    def is_lazy(self) -> bool:
        """True when some image is a file-backed cube (not in memory)."""
        return any(is_lazy(a) for a in (self.sci, self.err, self.dq))

    def _hdus(self) -> tuple[fits.HDUList, dict[int, object]]:
        """The HDU list; file-backed cubes get zero-stride stand-ins, listed by HDU index.

        The primary header loses any EXTNAME (a single-HDU input names its PRIMARY
        "SCI"), so the SCI extension is the file's only HDU of that name.
        """
        primary = fits.PrimaryHDU(header=self.meta.header.copy())
        for key in ("EXTNAME", "EXTVER"):
            primary.header.remove(key, ignore_missing=True, remove_all=True)
        sci_header = self.meta.sci_header.copy()
        sci_header["ORIGINX"] = (self.origin[0], "x of pixel 0 in the SUB80 frame")
        sci_header["ORIGINY"] = (self.origin[1], "y of pixel 0 in the SUB80 frame")
        hdus, cubes = [primary], {}
        images = [("SCI", self.sci, np.float32, sci_header), ("ERR", self.err, np.float32, None),
                  ("DQ", self.dq, np.uint32, None)]
        for name, arr, dtype, header in images:
            if arr is None:
                continue
            if is_lazy(arr):
                if arr.dtype != dtype:
                    raise TypeError(f"{name} cube is {arr.dtype}, expected {np.dtype(dtype)}")
                cubes[len(hdus)] = arr
                arr = np.broadcast_to(np.zeros((), dtype), arr.shape)
            # asarray: no copy of arrays that already have the right type
            hdus.append(fits.ImageHDU(np.asarray(arr, dtype), header, name=name))
        for name, table in self.tables.items():
            hdus.append(fits.BinTableHDU(table, name=name))
        return fits.HDUList(hdus), cubes

    def to_hdulist(self) -> fits.HDUList:
        """Standard layout: PRIMARY (headers) + SCI + ERR + DQ + extra tables (in memory)."""
        if self.is_lazy:
            return self.load().to_hdulist()
        return self._hdus()[0]

    def load(self) -> "Exposure":
        """The same exposure with every image in memory."""
        return self.replace(**{k: np.asarray(v) for k, v in
                               (("sci", self.sci), ("err", self.err), ("dq", self.dq))
                               if is_lazy(v)})

    def write(self, path: str | os.PathLike, *, overwrite: bool = False) -> Path:
        """Write atomically in the standard layout (file-backed cubes block by block)."""
        hdul, cubes = self._hdus()
        if cubes:
            return atomic_write_stream(hdul, cubes, path, overwrite=overwrite)
        return atomic_write_hdulist(hdul, path, overwrite=overwrite)

    def close(self) -> None:
        """Remove the temporary files of file-backed cubes (if any)."""
        for arr in (self.sci, self.err, self.dq):
            if is_lazy(arr) and hasattr(arr, "close"):
                arr.close()


def _open(path: Path, *, read_data: bool = True) -> fits.HDUList:
    """The HDU list of ``path``, every header read (and every HDU's data with
    ``read_data``); InputDataError for a missing, unreadable or truncated file."""
    if not path.is_file():
        raise InputDataError(f"{path}: no such file")
    hdul = None
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            hdul = fits.open(path, memmap=False)
            hdul.verify("silentfix")
            if read_data:
                for hdu in hdul:
                    _ = hdu.data  # force reading now so truncation shows here
            else:
                len(hdul)  # read every header (not the data)
        truncated = [w for w in caught if "truncated" in str(w.message)]
        if truncated:
            raise OSError(str(truncated[0].message))
    except (OSError, ValueError, TypeError, IndexError) as exc:
        if hdul is not None:
            hdul.close()
        if "cannot reshape" in str(exc) or "truncated" in str(exc):
            raise InputDataError(f"{path}: truncated FITS file (the data end early)") from None
        raise InputDataError(f"{path}: not a readable FITS file ({exc})") from None
    return hdul


def _sci_extension(hdul: fits.HDUList) -> fits.ImageHDU | None:
    """The first extension named SCI (not the PRIMARY, which a single-HDU file names SCI)."""
    return next((h for h in hdul[1:] if h.name == "SCI" and isinstance(h, fits.ImageHDU)),
                None)


def _cube_hdu(hdul: fits.HDUList, path: Path) -> tuple[str, fits.Header, fits.Header, np.ndarray]:
    sci = _sci_extension(hdul)
    if sci is not None and sci.data is not None:
        return "extensions", hdul[0].header, sci.header, sci.data
    if hdul[0].data is not None:
        return "single-hdu", hdul[0].header, hdul[0].header, hdul[0].data
    raise InputDataError(f"{path}: no SCI image found (neither a SCI extension nor a primary cube)")


def exposure_mjd(header: fits.Header) -> float:
    """MJD of an exposure: EXPMID, else EXPSTART, else DATE-OBS + TIME-OBS, else NaN (also
    when the cards hold no valid time: :func:`time_problem` says why)."""
    mjd, _ = _mjd_and_problem(header)
    return mjd


def time_problem(header: fits.Header) -> str | None:
    """Why the header gives no valid observation time (None when it does): the products'
    MJD and TIME columns need one."""
    return _mjd_and_problem(header)[1]


def _mjd_and_problem(header: fits.Header) -> tuple[float, str | None]:
    for key in ("EXPMID", "EXPSTART"):
        if key in header:
            try:
                value = float(header[key])
            except (TypeError, ValueError):
                return float("nan"), f"{key} = {header[key]!r} is not an MJD"
            if np.isfinite(value):
                return value, None
            return float("nan"), f"{key} = {header[key]!r} is not an MJD"
    date, time = header.get("DATE-OBS"), header.get("TIME-OBS", "00:00:00")
    if not date:
        return float("nan"), "no observation time (none of EXPMID, EXPSTART, DATE-OBS)"
    text = f"{date}T{time}" if "T" not in str(date) else str(date)
    from astropy.time import Time

    try:
        return float(Time(text, scale="utc").mjd), None
    except ValueError:
        return float("nan"), (f"DATE-OBS = {date!r}, TIME-OBS = {time!r} is not a valid "
                              "UTC date and time")


#: Exposures whose XOFFSET/YOFFSET differ by at most this (arcsec) share a pointing: the
#: sub-pixel dither steps of program 1093 are ~0.02", its two pointings ~1.3" apart.
POINTING_TOL_ARCSEC = 0.05


def exposure_pointing(header: Mapping) -> tuple[float, float]:
    """(XOFFSET, YOFFSET) of an exposure, arcsec; NaN where a keyword is absent or no number."""
    out = []
    for key in ("XOFFSET", "YOFFSET"):
        try:
            out.append(float(header.get(key, np.nan)))
        except (TypeError, ValueError):
            out.append(float("nan"))
    return out[0], out[1]


def peak_counts(path: Path, *, max_ints: int = 32) -> float:
    """Peak counts of an exposure, DN per integration: the brightest pixel of the median of
    up to ``max_ints`` evenly spaced integrations of SCI (DN/s) times EFFINTTM. NaN when
    the data cannot be read (the exposure's own processing then says why).

    A cheap statistic (memory-mapped, ~10-30 ms for a SUB80 cube): pixels that DQ marks
    DO_NOT_USE are left out; the median drops cosmic rays.
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with fits.open(path, memmap=True) as hdul:
                _, primary, sci_h, sci = _cube_hdu(hdul, path)
                cube = sci if sci.ndim == 3 else sci[None]
                n = len(cube)
                pick = np.unique(np.linspace(0, n - 1, min(max_ints, n)).astype(int))
                frames = np.array(cube[pick], dtype=np.float64)
                if "DQ" in hdul and hdul["DQ"].data is not None:
                    dq = np.asarray(hdul["DQ"].data)
                    dq = dq[pick] if dq.ndim == 3 else np.broadcast_to(dq, frames.shape)
                    frames[(dq & int(DQ.DO_NOT_USE)) != 0] = np.nan
                tint = float(sci_h.get("EFFINTTM", primary.get("EFFINTTM", np.nan)))
                peak = float(np.nanmax(np.nanmedian(frames, axis=0)))
    except (OSError, ValueError, TypeError, IndexError, KeyError, InputDataError):
        return float("nan")
    return peak * tint if np.isfinite(peak) and peak > 0 else float("nan")


def mode_problem(path: Path, header: fits.Header) -> str | None:
    """One line saying why a (merged primary + SCI) header is no usable NIRISS AMI exposure
    (not NIRISS, not AMI, PUPIL neither NRM nor CLEARP, no valid observation time), or None."""
    instrument = str(header.get("INSTRUME", "")).strip()
    if instrument != "NIRISS":
        return f"{path}: INSTRUME is {instrument or 'absent'!r}, not NIRISS"
    exp_type = str(header.get("EXP_TYPE", "")).strip()
    if exp_type not in AMI_EXP_TYPES:
        return (f"{path}: EXP_TYPE is {exp_type or 'absent'!r}, not an AMI exposure "
                f"({', '.join(AMI_EXP_TYPES)})")
    pupil = str(header.get("PUPIL", "")).strip()
    if pupil not in PUPILS:
        return (f"{path}: PUPIL is {pupil or 'absent'!r}; ami3 needs NRM (aperture masking) "
                "or CLEARP (kernel phase)")
    when = time_problem(header)
    return f"{path}: {when}" if when else None


def _cd_matrix(h: fits.Header) -> np.ndarray | None:
    if all(k in h for k in ("CD1_1", "CD1_2", "CD2_1", "CD2_2")):
        return np.array([[h["CD1_1"], h["CD1_2"]], [h["CD2_1"], h["CD2_2"]]], dtype=float)
    if all(k in h for k in ("PC1_1", "PC1_2", "PC2_1", "PC2_2", "CDELT1", "CDELT2")):
        pc = np.array([[h["PC1_1"], h["PC1_2"]], [h["PC2_1"], h["PC2_2"]]], dtype=float)
        return pc * np.array([h["CDELT1"], h["CDELT2"]])[None, :]
    return None


def _orientation(sci_h: fits.Header, primary: fits.Header, path: Path) -> tuple[float, int]:
    def get(key: str):
        return sci_h.get(key, primary.get(key))

    v3i_yang, vparity = get("V3I_YANG"), get("VPARITY")
    if v3i_yang is None or vparity is None:
        log.warning("%s: V3I_YANG/VPARITY absent; using V3I_YANG = %.4f deg, VPARITY = %d",
                    path.name, NIRISS_V3I_YANG_DEG, NIRISS_VPARITY)
    return (float(NIRISS_V3I_YANG_DEG if v3i_yang is None else v3i_yang),
            int(NIRISS_VPARITY if vparity is None else vparity))


class _Merged:
    """Keyword look-ups in the SCI header, else the primary: the value ``primary``
    extended by ``sci`` (``unique=True, update=True``) holds for a keyword, without
    building that header."""

    def __init__(self, primary: fits.Header, sci: fits.Header) -> None:
        self.headers = (sci,) if sci is primary else (sci, primary)

    def __contains__(self, key: str) -> bool:
        return any(key in h for h in self.headers)

    def __getitem__(self, key: str):
        for h in self.headers:
            if key in h:
                return h[key]
        raise KeyError(key)

    def get(self, key: str, default=None):
        return self[key] if key in self else default


def _meta(path: Path, layout: str, primary: fits.Header, sci_h: fits.Header,
          nints: int) -> ExposureMeta:
    """The ExposureMeta of headers read from a file (kept, not copied: the caller's HDU
    list is closed and dropped; the single-HDU layout's one header is copied for SCI)."""
    merged = _Merged(primary, sci_h)
    get = merged.get
    problem = mode_problem(path, merged)
    if problem:
        raise InputDataError(problem)
    instrument = str(get("INSTRUME", "")).strip()
    exp_type = str(get("EXP_TYPE", "")).strip()
    pupil = str(get("PUPIL", "")).strip()
    cd = _cd_matrix(merged)
    if cd is not None:
        scale, source = pixel_scale_from_cd(cd), "CD matrix"
    else:
        scale, source = PIXEL_SCALE_MAS, "default (no CD matrix)"
    v3i_yang, vparity = _orientation(sci_h, primary, path)
    roll = get("ROLL_REF")
    if roll is None:
        log.warning("%s: ROLL_REF absent; sky position angles will be wrong (using 0)", path.name)
    return ExposureMeta(
        filename=path.name, layout=layout, instrument=instrument, exp_type=exp_type,
        pupil=pupil, filter=str(get("FILTER", "")).strip(),
        subarray=str(get("SUBARRAY", "")).strip(),
        target=str(get("TARGPROP", get("TARGNAME", ""))).strip(),
        is_psf=bool(get("IS_PSF", False)), date_obs=str(get("DATE-OBS", "")),
        mjd=exposure_mjd(merged), nints=nints,
        ngroups=int(get("NGROUPS", 1)), tframe=float(get("TFRAME", 0.07544)),
        roll_ref=float(roll or 0.0), v3i_yang=v3i_yang, vparity=vparity,
        pixel_scale=scale, pixel_scale_source=source, cd=cd,
        ra=float(get("TARG_RA", np.nan)), dec=float(get("TARG_DEC", np.nan)),
        program=str(get("PROGRAM", "")).strip(), observation=str(get("OBSERVTN", "")).strip(),
        header=primary, sci_header=sci_h.copy() if sci_h is primary else sci_h,
    )


def _native(data: np.ndarray, dtype: type) -> np.ndarray:
    """``data`` as a writable native-byte-order array of ``dtype``, copying only if needed.

    FITS arrays are big-endian; an HDU read with ``memmap=False`` owns its buffer and the
    HDU list is closed right after, so the buffer is byte-swapped in place (no second
    full-size copy) when only the byte order differs.
    """
    target = np.dtype(dtype)
    arr = np.asarray(data)
    if arr.dtype == target and arr.flags.writeable:
        return arr
    if (arr.dtype.newbyteorder("=") == target and arr.flags.writeable
            and arr.flags.c_contiguous):
        return arr.byteswap(inplace=True).view(target)
    return np.array(arr, dtype=target)


class FileTables(Mapping):
    """The binary tables of a FITS file by EXTNAME, each read (``Table.read``) on first
    use, as :func:`read_calints` reads them: a chain that never looks at a table (the
    simulator's TRUTH) does not pay for it. ``tables | {name: table}`` adds or replaces
    tables and leaves the unread ones unread."""

    def __init__(self, path: Path, items: Mapping[str, Table | int]) -> None:
        self.path = Path(path)
        self._items = dict(items)  # EXTNAME -> Table, or the HDU index still to read

    def __getitem__(self, name: str) -> Table:
        item = self._items[name]
        if isinstance(item, int):
            with fits.open(self.path, memmap=False) as hdul:
                with warnings.catch_warnings():  # as open_calints opened the file
                    warnings.simplefilter("ignore")
                    hdu = hdul[item]
                    hdu.verify("silentfix")
                from astropy.table import Table

                item = self._items[name] = Table.read(hdu)
        return item

    def __iter__(self):
        return iter(self._items)

    def __len__(self) -> int:
        return len(self._items)

    def __or__(self, other: Mapping[str, Table]) -> "FileTables":
        return FileTables(self.path, {**self._items, **other})

    def __repr__(self) -> str:
        return f"FileTables({self.path.name}: {', '.join(self._items)})"


def _tables_and_origin(hdul: fits.HDUList, sci_h: fits.Header, lazy: Path | None = None
                       ) -> tuple[Mapping[str, Table], tuple[int, int]]:
    """The extra binary tables by EXTNAME (read now, or on first use from the file
    ``lazy``: :class:`FileTables`), and the cube's origin in the SUB80 frame."""
    from astropy.table import Table

    found = {h.name: k for k, h in enumerate(hdul) if k and isinstance(h, fits.BinTableHDU)}
    tables = (FileTables(lazy, found) if lazy is not None
              else {name: Table.read(hdul[k]) for name, k in found.items()})
    return tables, (int(sci_h.get("ORIGINX", 0)), int(sci_h.get("ORIGINY", 0)))


def _log_read(path: Path, layout: str, meta: ExposureMeta, has_err: bool,
              how: str = "") -> None:
    log.info("%s: %s layout, %s %s, %d integrations%s%s", path.name, layout, meta.target,
             meta.filter, meta.nints, "" if has_err else ", no ERR extension", how)


def check_signal(path: Path, blocks) -> None:
    """InputDataError when SCI has no integration, or none with a finite non-zero pixel;
    one warning naming the integrations without signal (all zero or NaN) otherwise.

    ``blocks``: (first integration, (m, ny, nx) block of SCI) pairs covering the cube."""
    empty, n, finite = [], 0, False
    for start, block in blocks:
        block = np.asarray(block)
        ok = np.isfinite(block)
        finite = finite or bool(ok.any())
        signal = (ok & (block != 0)).any(axis=(1, 2))
        empty += [start + k for k in np.flatnonzero(~signal)]
        n += len(block)
    if n == 0:
        raise InputDataError(f"{path}: no integrations (NINTS = 0: SCI is empty)")
    if not finite:
        raise InputDataError(f"{path}: SCI is entirely NaN/inf")
    if len(empty) == n:
        raise InputDataError(f"{path}: SCI is zero in every integration (no signal)")
    if empty:
        shown = ", ".join(map(str, empty[:10])) + (", ..." if len(empty) > 10 else "")
        log.warning("%s: %d of %d integrations have no signal (all zero or NaN: %s); they "
                    "will be rejected", path.name, len(empty), n, shown)


def integration_mjd(exposure: Exposure, int_time: float) -> np.ndarray:
    """Mid-times (nints,) MJD UTC of an exposure's integrations: its INT_TIMES table's,
    else spaced by ``int_time`` s from the exposure start."""
    t = exposure.tables.get("INT_TIMES")
    for col in ("int_mid_MJD_UTC", "INT_MID_MJD_UTC"):
        if t is not None and col in t.colnames and len(t) == exposure.nints:
            return np.asarray(t[col], dtype=float)
    return exposure.meta.mjd + (np.arange(exposure.nints) + 0.5) * int_time / 86400.0


def read_calints(path: str | os.PathLike) -> Exposure:
    """Read a NIRISS AMI calints file (either layout) or an ami3 image product.

    Raises InputDataError (one line naming the file) for anything that is not a usable
    NIRISS AMI cube: unreadable or truncated FITS, wrong instrument/mode, a cube that is
    not 3-D, all-NaN data.
    """
    path = Path(path)
    with _open(path) as hdul:
        layout, primary, sci_h, sci = _cube_hdu(hdul, path)
        if sci.ndim != 3:
            raise InputDataError(f"{path}: SCI has {sci.ndim} dimensions; expected a 3-D "
                                 "(nints, ny, nx) cube")
        sci = _native(sci, np.float32)
        nonfinite = ~np.isfinite(sci)
        check_signal(path, [(0, sci)])
        meta = _meta(path, layout, primary, sci_h, sci.shape[0])
        err = _native(hdul["ERR"].data, np.float32) if layout == "extensions" and \
            "ERR" in hdul else None
        if layout == "extensions" and "DQ" in hdul:
            dq = _native(hdul["DQ"].data, np.uint32)
            if dq.shape != sci.shape:
                dq = np.broadcast_to(dq, sci.shape).copy()
        else:
            dq = np.zeros(sci.shape, dtype=np.uint32)
        dq[nonfinite] |= np.uint32(DQ.DO_NOT_USE)
        del nonfinite
        tables, origin = _tables_and_origin(hdul, sci_h)
    for arr, name in ((err, "ERR"), (dq, "DQ")):
        if arr is not None and arr.shape != sci.shape:
            raise InputDataError(f"{path}: {name} shape {arr.shape} differs from SCI {sci.shape}")
    _log_read(path, layout, meta, err is not None)
    return Exposure(sci=sci, err=err, dq=dq, meta=meta, origin=origin, tables=tables)


class NonFiniteDQ(IntegrationCube):
    """DQ cube read block by block: the file's DQ (or zeros) with DO_NOT_USE set where SCI
    is not finite, as :func:`read_calints` makes it."""

    dtype = np.dtype(np.uint32)

    def __init__(self, sci: RawCube, dq: RawCube | None) -> None:
        self.sci, self.dq, self.shape = sci, dq, sci.shape

    def _read(self, i0: int, i1: int) -> np.ndarray:
        return self.block(slice(i0, i1), self.sci[i0:i1])

    def block(self, first, sci: np.ndarray) -> np.ndarray:
        """DQ of integrations ``first`` given their SCI ``sci`` (already read)."""
        dq = self.dq[first] if self.dq is not None else np.zeros(sci.shape, np.uint32)
        return self._flag(dq, sci)

    def section(self, i0: int, i1: int, rows: slice, cols: slice) -> np.ndarray:
        """``dq[i0:i1, rows, cols]``, DO_NOT_USE set where SCI is not finite (reads only that)."""
        sci = self.sci.section(i0, i1, rows, cols)
        dq = (self.dq.section(i0, i1, rows, cols) if self.dq is not None
              else np.zeros(sci.shape, np.uint32))
        return self._flag(dq, sci)

    @staticmethod
    def _flag(dq: np.ndarray, sci: np.ndarray) -> np.ndarray:
        dq[~np.isfinite(sci)] |= np.uint32(DQ.DO_NOT_USE)
        return dq


#: (BITPIX, BZERO) of the images read block by block, and their numpy types.
_LAZY_TYPES = {(-32, 0): np.float32, (32, 2147483648): np.uint32}


def _lazy_image(hdu: fits.ImageHDU | fits.PrimaryHDU, path: Path, size: int,
                want: type) -> RawCube | None:
    """A RawCube of ``hdu``'s data when stored as ``want`` without scaling, else None."""
    h = hdu.header
    kind = _LAZY_TYPES.get((int(h.get("BITPIX", 0)), int(h.get("BZERO", 0))))
    if kind is not want or float(h.get("BSCALE", 1)) != 1 or int(h.get("NAXIS", 0)) != 3:
        return None
    shape = tuple(int(h[f"NAXIS{k}"]) for k in (3, 2, 1))
    offset = hdu.fileinfo()["datLoc"]
    if offset + int(np.prod(shape)) * np.dtype(want).itemsize > size:
        raise InputDataError(f"{path}: truncated FITS file (the data end early)")
    return RawCube(path, offset, shape, want)


def open_calints(path: str | os.PathLike, *, chunk: int = 16) -> Exposure:
    """:func:`read_calints` with SCI, ERR and DQ left in the file, read a block at a time.

    Same checks, metadata, tables and values as :func:`read_calints` (whose result
    ``open_calints(path).load()`` equals; the tables are read on first use,
    :class:`FileTables`), but memory does not grow with NINTS. Files whose
    images are stored otherwise than float32 SCI/ERR and uint32 DQ of SCI's shape are read
    whole (``read_calints``). ``chunk``: integrations per block of the all-NaN check.
    """
    path = Path(path)
    with _open(path, read_data=False) as hdul:
        size = os.path.getsize(path)
        sci_hdu = _sci_extension(hdul) or hdul[0]
        sci = _lazy_image(sci_hdu, path, size, np.float32)
        layout = "extensions" if sci_hdu is not hdul[0] else "single-hdu"
        err = dq = None
        if sci is not None and layout == "extensions":
            err = _lazy_image(hdul["ERR"], path, size, np.float32) if "ERR" in hdul else None
            dq = _lazy_image(hdul["DQ"], path, size, np.uint32) if "DQ" in hdul else None
        whole = (sci is None or ("ERR" in hdul and layout == "extensions" and err is None)
                 or ("DQ" in hdul and layout == "extensions" and dq is None)
                 or any(c is not None and c.shape != sci.shape for c in (err, dq)))
        if whole:
            return read_calints(path)
        check_signal(path, ((i, sci[i:i + chunk]) for i in range(0, sci.nints, chunk)))
        primary, sci_h = hdul[0].header, sci_hdu.header
        meta = _meta(path, layout, primary, sci_h, sci.nints)
        tables, origin = _tables_and_origin(hdul, sci_h, lazy=path)
    _log_read(path, layout, meta, err is not None, " (read block by block)")
    return Exposure(sci=sci, err=err, dq=NonFiniteDQ(sci, dq), meta=meta, origin=origin,
                    tables=tables)
