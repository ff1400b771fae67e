"""Diagnostic plot of the badpix step: one integration before and after correction."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ami3.datamodels.io import atomic_output


def plot_badpix(before: np.ndarray, after: np.ndarray, flagged: np.ndarray, new: np.ndarray,
                path: str | os.PathLike, *, title: str = "") -> Path:
    """Write a PNG: the window before and after (asinh stretch), corrected pixels marked.

    before, after : (ny, nx) float, DN/s; flagged, new : (ny, nx) bool (input bad pixels,
    newly found outliers). Returns the path written (atomically).
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4.6))
    axes = fig.subplots(1, 2)
    finite = after[np.isfinite(after)]
    scale = max(float(np.percentile(np.abs(finite), 99.5)) if finite.size else 1.0, 1e-30)
    for ax, img, name in ((axes[0], before, "before"), (axes[1], after, "after")):
        shown = np.arcsinh(np.nan_to_num(img, nan=0.0) / (0.01 * scale))
        ax.imshow(shown, origin="lower", cmap="magma", interpolation="nearest")
        ax.set_title(f"{name} (asinh)")
        ax.set_xlabel("x (pixel)")
    axes[0].set_ylabel("y (pixel)")
    for mask, colour, label in ((flagged, "cyan", f"flagged ({int(flagged.sum())})"),
                                (new, "lime", f"new ({int(new.sum())})")):
        yy, xx = np.nonzero(mask)
        for ax in axes:
            ax.plot(xx, yy, "s", mfc="none", mec=colour, ms=5, mew=0.8, label=label)
    axes[1].legend(loc="upper right", fontsize=8)
    fig.suptitle(title)
    with atomic_output(path, overwrite=True, suffix=".tmp.png") as tmp:
        fig.savefig(tmp, dpi=110)
    return Path(path)
