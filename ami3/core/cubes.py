"""Whole-exposure statistics of image cubes in bounded memory (blocks of integrations or of
pixels), exact: the same numbers as the in-memory computation.

A cube is an ``(nints, ny, nx)`` numpy array or any object with ``shape`` and slicing by
integrations (``cube[i0:i1]`` -> array), such as the file-backed cubes of
``ami3.datamodels.streaming``; an optional ``columns(p0, p1)`` method returns pixels
``p0:p1`` of the flattened frames of every integration, ``(nints, p1 - p0)``. A read of a
file-backed cube is a new array, which the caller may overwrite.

Per-pixel order statistics over integrations (medians) are computed by bands of pixels
whose edges fall on multiples of :data:`BAND_ALIGN` in the flattened frame; sums over
integrations (the mean frame) by blocks of integrations in a fixed order
(:func:`add_frames`), in one pass, so an array and a file-backed cube give the same bits.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from ami3.core.robust import nanmedian0

#: Band edges (pixels of the flattened frame) are multiples of this.
BAND_ALIGN = 64
#: Working memory aimed at per band, bytes (a band holds a few arrays of nints x width).
BAND_BYTES = 8 << 20
#: Frames summed in float32 before the float64 running total (:func:`add_frames`).
SUM_BLOCK = 16

#: A progress callback of the streaming functions: (integrations done, total).
Progress = Callable[[int, int], None]


def is_array(cube) -> bool:
    """True when ``cube`` is an in-memory numpy array (not a streamed cube)."""
    return isinstance(cube, np.ndarray)


def chunks(n: int, size: int) -> Iterator[slice]:
    """Slices of ``size`` integrations (the last shorter) covering ``0:n``."""
    size = max(int(size), 1)
    for lo in range(0, n, size):
        yield slice(lo, min(n, lo + size))


def bands(shape: tuple[int, int, int], bytes_per_value: int = 24) -> Iterator[tuple[int, int]]:
    """Pixel ranges (p0, p1) of the flattened frame, aligned to BAND_ALIGN, each holding
    about BAND_BYTES of ``nints`` x width x ``bytes_per_value``."""
    n, npix = shape[0], shape[1] * shape[2]
    width = BAND_BYTES // max(1, n * bytes_per_value) // BAND_ALIGN * BAND_ALIGN
    width = max(BAND_ALIGN, width)
    for p0 in range(0, npix, width):
        yield p0, min(npix, p0 + width)


def columns(cube, p0: int, p1: int) -> np.ndarray:
    """Pixels p0:p1 of every integration's flattened frame, (nints, p1 - p0)."""
    if hasattr(cube, "columns"):
        return cube.columns(p0, p1)
    return np.asarray(cube).reshape(cube.shape[0], -1)[:, p0:p1]


def band_map(cube, fn: Callable[[np.ndarray, int, int], np.ndarray],
             bytes_per_value: int = 24) -> np.ndarray:
    """``fn(columns(cube, p0, p1), p0, p1)`` -> (p1 - p0,) over all bands, as (ny, nx).

    A file-backed cube offering ``band_major(bands)`` (a band-major temporary copy) is
    read through it when there are several bands, so the cube is read once, not per band.
    """
    todo = list(bands(cube.shape, bytes_per_value))
    source = cube.band_major(todo) if len(todo) > 1 and hasattr(cube, "band_major") else cube
    try:
        parts = [np.asarray(fn(columns(source, p0, p1), p0, p1)) for p0, p1 in todo]
    finally:
        if source is not cube:
            source.close()
    return np.concatenate(parts).reshape(cube.shape[1:])


def nanmedian_frame(cube, transform: Callable[[np.ndarray], np.ndarray] | None = None
                    ) -> np.ndarray:
    """``nanmedian0(transform(cube))`` (ny, nx) float64, in memory or band by band.

    ``transform`` must act element by element (e.g. NaN where not finite, squaring).
    """
    if is_array(cube):
        return nanmedian0(cube if transform is None else transform(cube))
    return band_map(cube, lambda b, p0, p1: nanmedian0(b if transform is None else
                                                       transform(b)))


def add_frames(total: np.ndarray, block: np.ndarray) -> np.ndarray:
    """Add the frames of ``block`` (m, ny, nx) float32 to ``total`` (ny, nx) float64, in
    place, and return it.

    Frames are summed in float32 ``SUM_BLOCK`` at a time (numpy's sequential reduction
    over the first axis of a C-contiguous array) and those sums added in float64: a few
    float32 roundings per value, and the same bits for the same blocks whatever the
    array's memory layout or alignment.
    """
    block = np.ascontiguousarray(block)
    for k in range(0, len(block), SUM_BLOCK):
        total += np.add.reduce(block[k:k + SUM_BLOCK], axis=0)
    return total


@dataclass
class CubeScan:
    """What one pass over a cube learns.

    count : (ny, nx) int64, integrations in which each pixel is not finite; None when
        every value is finite
    total : (ny, nx) float64, :func:`add_frames` of the cube as float32 (blocks of
        ``SUM_BLOCK`` integrations) at the pixels finite in every integration, 0 at the
        others: the sum of the cube with non-finite values set to 0 when every bad pixel
        is bad in every integration
    """

    count: np.ndarray | None
    total: np.ndarray


def scan(cube) -> CubeScan:
    """The :class:`CubeScan` of a cube (array or file-backed), read ``SUM_BLOCK``
    integrations at a time (small blocks stay in cache)."""
    count, total = None, np.zeros(cube.shape[1:])
    for sl in chunks(cube.shape[0], SUM_BLOCK):
        block = np.asarray(cube[sl])
        bad = ~np.isfinite(block)
        if bad.any():
            found = np.add.reduce(bad.view(np.uint8), axis=0, dtype=np.int64)
            count = found if count is None else count + found
        add_frames(total, block.astype(np.float32, copy=False))
    if count is not None:
        total[count > 0] = 0.0  # the sums there hold NaN/inf
    return CubeScan(count, total)
