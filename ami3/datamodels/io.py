"""Atomic product writing and reproducible file dates (no science here)."""

from __future__ import annotations

import os
import tempfile
import threading
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from astropy.io import fits

from ami3.errors import ProcessingError, os_error

#: Integrations encoded and written at a time by :func:`atomic_write_stream`.
STREAM_CHUNK = 64

_CONF_LOCK = threading.Lock()
_conf_users = 0
_conf_saved = None


@contextmanager
def settled_card_config() -> Iterator[None]:
    """Within the block astropy's FITS cards read a snapshot of ``astropy.io.fits.conf``.

    ``astropy.io.fits.card`` looks its configuration up (``strip_header_whitespace``,
    ``enable_record_valued_keyword_cards``: a validated ConfigItem read, ~10 us) several
    times for every card it parses or formats, which is most of the time of writing a
    product's headers. The values are those in effect on entry, so the bytes do not
    change. Nests and is safe across threads (the first in installs it, the last out
    restores the module's own ``conf``).
    """
    global _conf_users, _conf_saved
    from types import SimpleNamespace

    from astropy.io.fits import card

    with _CONF_LOCK:
        if _conf_users == 0:
            _conf_saved = card.conf
            card.conf = SimpleNamespace(**{name: getattr(_conf_saved, name)
                                           for name in _conf_saved})
        _conf_users += 1
    try:
        yield
    finally:
        with _CONF_LOCK:
            _conf_users -= 1
            if _conf_users == 0:
                card.conf, _conf_saved = _conf_saved, None


@contextmanager
def atomic_output(path: str | os.PathLike, *, overwrite: bool = False,
                  suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``.

    On any exception the temporary file is removed and ``path`` is untouched, so a killed
    or failed write never leaves a truncated product. Refuses to replace an existing file
    unless ``overwrite``. The file gets the usual umask mode (mkstemp would give 0600).
    An OSError (folder missing or read-only, disk full) becomes a one-line
    ProcessingError naming ``path``.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise ProcessingError(f"{path}: exists; refusing to overwrite (use overwrite/--force)")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
        os.close(fd)
    except OSError as exc:
        raise os_error(exc, path, "write") from None
    try:
        yield Path(tmp)
        umask = os.umask(0o022)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except OSError as exc:
        raise os_error(exc, path, "write") from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically, replacing an earlier file; returns the path."""
    with atomic_output(path, overwrite=True) as tmp:
        tmp.write_text(text)
    return Path(path)


def atomic_write_hdulist(
    hdul: fits.HDUList, path: str | os.PathLike, *, overwrite: bool = False,
    protect: tuple[str | os.PathLike, ...] = (),
) -> Path:
    """Write ``hdul`` to ``path`` atomically (see :func:`atomic_output`).

    Never replaces any path in ``protect`` (the step's inputs), whatever ``overwrite``
    says. The primary header's DATE and the CHECKSUM/DATASUM comments carry
    :func:`file_date`, so with SOURCE_DATE_EPOCH set repeated writes are byte-identical.
    """
    path = Path(path)
    with settled_card_config():
        when = _stamp(hdul, path, protect)
        for hdu in hdul:
            hdu.add_checksum(when=when)
        with atomic_output(path, overwrite=overwrite) as tmp:
            hdul.writeto(tmp, overwrite=True, checksum=False)
    return path


def atomic_write_stream(
    hdul: fits.HDUList, cubes: dict[int, object], path: str | os.PathLike, *,
    overwrite: bool = False, protect: tuple[str | os.PathLike, ...] = (),
) -> Path:
    """As :func:`atomic_write_hdulist`, with some image HDUs' data streamed from cubes.

    ``cubes`` maps an HDU index of ``hdul`` to a file-backed cube (``shape``, ``dtype``,
    ``cube[i0:i1]``; see ``ami3.datamodels.streaming``) holding its data; that HDU's own
    data must be a stand-in of the same shape and dtype (e.g. ``np.broadcast_to``) that
    only fixes its header. The cube is encoded and written :data:`STREAM_CHUNK`
    integrations at a time (a ``SpillCube`` is copied as bytes), so memory stays flat. The
    file is byte-identical to :func:`atomic_write_hdulist` of the materialised list.
    """
    from ami3.datamodels.streaming import FitsCodec, SpillCube, fits_sum

    with settled_card_config():
        path = Path(path)
        when = _stamp(hdul, path, protect)
        for i, hdu in enumerate(hdul):
            if i not in cubes:
                hdu.add_checksum(when=when)
        hdul.update_extend()
        with atomic_output(path, overwrite=overwrite) as tmp, open(tmp, "wb") as fh:
            for i, hdu in enumerate(hdul):
                if i not in cubes:
                    fh.write(_hdu_bytes(hdu))
                    continue
                cube, start = cubes[i], fh.tell()
                codec = FitsCodec(cube.dtype)
                hdu.header["DATASUM"] = ("0", when)
                hdu.header.set("CHECKSUM", "0" * 16, when, before="DATASUM")
                size = len(hdu.header.tostring())
                fh.write(b"\0" * size)  # the header, written once the data sum is known
                if isinstance(cube, SpillCube):
                    cube.copy_to(fh)
                    datasum = cube.datasum
                else:
                    datasum = 0
                    for lo in range(0, cube.shape[0], STREAM_CHUNK):
                        raw = codec.encode(cube[lo:lo + STREAM_CHUNK])
                        datasum = fits_sum(raw, datasum)
                        fh.write(memoryview(raw).cast("B"))
                nbytes = fh.tell() - start - size
                fh.write(b"\0" * (-nbytes % 2880))
                hdu.header["DATASUM"] = (str(datasum), when)
                hdu.header["CHECKSUM"] = hdu._calculate_checksum(datasum)
                header = hdu.header.tostring().encode("ascii")
                if len(header) != size:  # pragma: no cover - fixed card count
                    raise ProcessingError(f"{path}: header of HDU {i} changed size")
                end = fh.tell()
                fh.seek(start)
                fh.write(header)
                fh.seek(end)
    return path


def atomic_write_tables(
    primary: fits.Header, tables: Iterable[tuple[fits.Header, np.ndarray]],
    path: str | os.PathLike, *, overwrite: bool = False,
    protect: tuple[str | os.PathLike, ...] = (),
) -> Path:
    """As :func:`atomic_write_hdulist` for a data-less primary HDU and binary tables given
    as (complete header, FITS rows: a structured array of big-endian fields), with the
    same bytes: DATE, EXTEND, CHECKSUM and DATASUM as astropy sets them, the rows written
    as they are, each HDU padded to 2880 bytes. ``tables`` may be a generator: each table
    is written as it comes, so only one is held at a time.
    """
    with settled_card_config():
        return _write_tables(primary, iter(tables), Path(path), overwrite, protect)


def _write_tables(primary: fits.Header, tables: Iterator[tuple[fits.Header, np.ndarray]],
                  path: Path, overwrite: bool, protect: tuple[str | os.PathLike, ...]) -> Path:
    hdul = fits.HDUList([fits.PrimaryHDU(header=primary)])
    when = _stamp(hdul, path, protect)
    first = next(tables, None)
    if first is not None:  # HDUList.update_extend of the whole file (a primary without data)
        head = hdul[0].header
        if "EXTEND" not in head:
            head.set("EXTEND", True, after="NAXIS")
        elif not head["EXTEND"]:
            head["EXTEND"] = True
    hdul[0].add_checksum(when=when)
    with atomic_output(path, overwrite=overwrite) as tmp, open(tmp, "wb") as fh:
        fh.write(hdul[0].header.tostring().encode("ascii"))
        block = first
        while block is not None:
            header, rows = block
            data = rows.view(np.uint8).reshape(-1) if rows.size else np.zeros(0, np.uint8)
            datasum = _bytes_sum(data)
            header["DATASUM"] = (str(datasum), when)
            header.set("CHECKSUM", "0" * 16, when, before="DATASUM")
            header["CHECKSUM"] = _checksum(header, datasum)
            fh.write(header.tostring().encode("ascii"))
            fh.write(memoryview(data))
            fh.write(b"\0" * (-data.size % 2880))
            del block, header, rows, data
            block = next(tables, None)
    return path


def _bytes_sum(data: np.ndarray) -> int:
    """FITS DATASUM of the bytes ``data`` (uint8), zero-padded to whole 32-bit words."""
    from ami3.datamodels.streaming import fits_sum

    whole = data.size - data.size % 4
    total = fits_sum(data[:whole])
    if whole < data.size:
        tail = np.zeros(4, np.uint8)
        tail[:data.size - whole] = data[whole:]
        total = fits_sum(tail, total)
    return total


#: Holds astropy's checksum encoding (``_compute_checksum``, ``_char_encode``).
_CHECKSUMMER = fits.PrimaryHDU()


def _checksum(header: fits.Header, datasum: int) -> str:
    """The CHECKSUM value of an HDU of ``header`` (its CHECKSUM card all zeros) and data sum."""
    raw = np.frombuffer(header.tostring().encode("ascii"), np.uint8)
    return _CHECKSUMMER._char_encode(~_CHECKSUMMER._compute_checksum(raw, datasum))


def _hdu_bytes(hdu) -> bytes:
    """The bytes astropy writes for one (checksummed) HDU of a multi-HDU file."""
    import io

    if isinstance(hdu, fits.PrimaryHDU):
        if hdu.data is not None:
            raise ProcessingError("a streamed product's PRIMARY holds no data")
        return hdu.header.tostring().encode("ascii")
    buf = io.BytesIO()
    lead = fits.PrimaryHDU()
    fits.HDUList([lead, hdu]).writeto(buf, checksum=False)
    return buf.getvalue()[len(lead.header.tostring()):]


def _stamp(hdul: fits.HDUList, path: Path, protect: tuple[str | os.PathLike, ...]) -> str:
    """Refuse to overwrite an input, set the primary DATE; the CHECKSUM comment to use."""
    _refuse_inputs(path, protect)
    stamp = file_date()
    hdul[0].header["DATE"] = (stamp, "UTC date this file was written")
    return f"HDU checksum updated {stamp}"


def _refuse_inputs(path: Path, protect: tuple[str | os.PathLike, ...]) -> None:
    for p in protect:
        if Path(p).exists() and path.exists() and os.path.samefile(p, path):
            raise ProcessingError(f"{path}: refusing to overwrite an input file")


def file_date() -> str:
    """UTC time for a DATE keyword: now, or SOURCE_DATE_EPOCH when set (reproducible files)."""
    from datetime import datetime, timezone

    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    when = datetime.fromtimestamp(int(epoch), timezone.utc) if epoch else datetime.now(timezone.utc)
    return when.strftime("%Y-%m-%dT%H:%M:%S")
