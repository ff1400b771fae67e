"""Atomic product writing and reproducible file dates (no science here)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from astropy.io import fits

from ami3.errors import ProcessingError

def atomic_write_hdulist(
    hdul: fits.HDUList, path: str | os.PathLike, *, overwrite: bool = False,
    protect: tuple[str | os.PathLike, ...] = (),
) -> Path:
    """Write ``hdul`` to ``path`` through a temporary file in the same folder and a rename.

    Never replaces an existing file unless ``overwrite``; never replaces any path in
    ``protect`` (the step's inputs), whatever ``overwrite`` says.
    """
    path = Path(path)
    for p in protect:
        if Path(p).exists() and path.exists() and os.path.samefile(p, path):
            raise ProcessingError(f"{path}: refusing to overwrite an input file")
    if path.exists() and not overwrite:
        raise ProcessingError(f"{path}: exists; refusing to overwrite (use overwrite/--force)")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        hdul.writeto(tmp, overwrite=True, checksum=True)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def file_date() -> str:
    """UTC time for a DATE keyword: now, or SOURCE_DATE_EPOCH when set (reproducible files)."""
    from datetime import datetime, timezone

    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    when = datetime.fromtimestamp(int(epoch), timezone.utc) if epoch else datetime.now(timezone.utc)
    return when.strftime("%Y-%m-%dT%H:%M:%S")
