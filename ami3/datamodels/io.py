"""Atomic product writing and reproducible file dates (no science here)."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from astropy.io import fits

from ami3.errors import ProcessingError


@contextmanager
def atomic_output(path: str | os.PathLike, *, overwrite: bool = False,
                  suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``.

    On any exception the temporary file is removed and ``path`` is untouched, so a killed
    or failed write never leaves a truncated product. Refuses to replace an existing file
    unless ``overwrite``. The file gets the usual umask mode (mkstemp would give 0600).
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise ProcessingError(f"{path}: exists; refusing to overwrite (use overwrite/--force)")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        umask = os.umask(0o022)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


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
    for p in protect:
        if Path(p).exists() and path.exists() and os.path.samefile(p, path):
            raise ProcessingError(f"{path}: refusing to overwrite an input file")
    stamp = file_date()
    hdul[0].header["DATE"] = (stamp, "UTC date this file was written")
    for hdu in hdul:
        hdu.add_checksum(when=f"HDU checksum updated {stamp}")
    with atomic_output(path, overwrite=overwrite) as tmp:
        hdul.writeto(tmp, overwrite=True, checksum=False)
    return path


def file_date() -> str:
    """UTC time for a DATE keyword: now, or SOURCE_DATE_EPOCH when set (reproducible files)."""
    from datetime import datetime, timezone

    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    when = datetime.fromtimestamp(int(epoch), timezone.utc) if epoch else datetime.now(timezone.utc)
    return when.strftime("%Y-%m-%dT%H:%M:%S")
