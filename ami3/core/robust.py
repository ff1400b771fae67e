"""Robust statistics on image cubes shared by several steps."""

from __future__ import annotations

import numpy as np


def nanmedian0(cube: np.ndarray) -> np.ndarray:
    """Median over axis 0 ignoring NaN, float64 (ny, nx); NaN where a column is all NaN.

    cube : (n, ny, nx) float array. Equal to ``np.nanmedian(cube, axis=0)`` computed in
    float64, but NaN-free columns go through one ``np.partition`` (each column gathered
    into a contiguous row, partitioned at the upper middle; the lower middle of an even
    count is the largest value below it) and only the columns holding NaN are sorted,
    instead of numpy's per-column Python loop.
    """
    n = cube.shape[0]
    flat = cube.reshape(n, -1)
    out = np.full(flat.shape[1], np.nan)
    n_nan = np.isnan(flat).sum(axis=0)
    clean = np.flatnonzero(n_nan == 0)
    if len(clean) and n:
        lo, hi = (n - 1) // 2, n // 2
        part = np.partition(flat.T[clean], hi, axis=1)  # (columns, n), contiguous rows
        upper = part[:, hi].astype(np.float64)
        lower = upper if lo == hi else part[:, :hi].max(axis=1).astype(np.float64)
        out[clean] = 0.5 * (lower + upper)
    dirty = np.flatnonzero((n_nan > 0) & (n_nan < n))  # all-NaN columns stay NaN
    if len(dirty):
        cols = np.sort(flat[:, dirty], axis=0)  # NaN sort last
        m, j = n - n_nan[dirty], np.arange(len(dirty))
        lo, hi = (m - 1) // 2, m // 2
        out[dirty] = 0.5 * (cols[lo, j].astype(np.float64) + cols[hi, j].astype(np.float64))
    return out.reshape(cube.shape[1:])
