"""Robust statistics on image cubes shared by several steps."""

from __future__ import annotations

import numpy as np


def nanmiddle0(cube: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two middle order statistics over axis 0 ignoring NaN, (ny, nx) each, in the
    cube's float dtype: the ``(m - 1) // 2``-th and ``m // 2``-th smallest of the ``m``
    non-NaN values of each column (equal when ``m`` is odd); NaN where a column is all NaN.

    cube : (n, ny, nx) float array. NaN-free columns go through one ``np.partition``
    (each column gathered into a contiguous row, partitioned at the upper middle; the
    lower middle of an even count is the largest value below it) and only the columns
    holding NaN are sorted, instead of numpy's per-column Python loop.
    """
    n = cube.shape[0]
    flat = cube.reshape(n, -1)
    lower = np.full(flat.shape[1], np.nan, dtype=flat.dtype)
    upper = lower.copy()
    n_nan = np.isnan(flat).sum(axis=0)
    clean = np.flatnonzero(n_nan == 0)
    if len(clean) and n:
        lo, hi = (n - 1) // 2, n // 2
        part = np.partition(flat.T[clean], hi, axis=1)  # (columns, n), contiguous rows
        upper[clean] = part[:, hi]
        lower[clean] = upper[clean] if lo == hi else part[:, :hi].max(axis=1)
    dirty = np.flatnonzero((n_nan > 0) & (n_nan < n))  # all-NaN columns stay NaN
    if len(dirty):
        cols = np.sort(flat[:, dirty], axis=0)  # NaN sort last
        m, j = n - n_nan[dirty], np.arange(len(dirty))
        lower[dirty], upper[dirty] = cols[(m - 1) // 2, j], cols[m // 2, j]
    return lower.reshape(cube.shape[1:]), upper.reshape(cube.shape[1:])


def nanmedian0(cube: np.ndarray) -> np.ndarray:
    """Median over axis 0 ignoring NaN, float64 (ny, nx); NaN where a column is all NaN.

    cube : (n, ny, nx) float array. Equal to ``np.nanmedian(cube, axis=0)`` computed in
    float64: the mean, in float64, of the two middle values of :func:`nanmiddle0`.
    """
    lower, upper = nanmiddle0(cube)
    return 0.5 * (lower.astype(np.float64) + upper.astype(np.float64))


def nanmedian_sq0(cube: np.ndarray) -> np.ndarray:
    """Median over axis 0 of the squares of the finite positive values, float64 (ny, nx);
    NaN where a column has none (e.g. the variance from an ERR cube).

    cube : (n, ny, nx) float32 array. Equal to ``nanmedian0`` of the cube in float64
    squared, with NaN where not finite or not positive, but ordered in the cube's own
    dtype: squaring a float32 in float64 is exact and increasing on positive values, so
    the middle squares are the squares of the middle values.
    """
    keep = np.isfinite(cube) & (cube > 0)
    lower, upper = nanmiddle0(np.where(keep, cube, np.nan).astype(cube.dtype, copy=False))
    return 0.5 * (lower.astype(np.float64) ** 2 + upper.astype(np.float64) ** 2)
