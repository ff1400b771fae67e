"""Diagnostic plot of the clip step: the frame metrics per integration, rejections marked."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ami3.core.clipping import CRITERIA, FrameSelection
from ami3.datamodels.io import atomic_output

_COLOURS = dict(zip(CRITERIA, ("grey", "brown", "red", "orange", "magenta", "blue", "green",
                               "olive", "black")))


def plot_clip(sel: FrameSelection, path: str | os.PathLike, *, title: str = "") -> Path:
    """Write a PNG against integration number: flux, fringe power, centring offset and
    bad-pixel fraction (median dotted), then every test's z-score with its threshold
    (dashed). Kept frames are dots; rejected ones are crosses coloured by their first
    failed criterion. Returns the path written (atomically)."""
    from matplotlib.figure import Figure

    m, o = sel.metrics, sel.options
    ints = np.arange(m.nints)
    panels = (
        ("flux (DN/s)", np.asarray(m.flux, float), None),
        ("fringe power", np.asarray(m.fringe_power, float), None),
        ("offset (pixel)", sel.offset, None),
        ("bad-pixel fraction", np.asarray(m.bad_fraction, float), o.max_bad_fraction),
    )
    fig = Figure(figsize=(9, 11), layout="constrained")
    axes = fig.subplots(len(panels) + 1, 1, sharex=True)
    first = np.array([next((c for c, r in zip(CRITERIA, row) if r), "") for row in sel.rejected])
    for ax, (label, values, limit) in zip(axes, panels):
        _marked(ax, ints, values, sel.keep, first)
        if sel.keep.any():
            ax.axhline(float(np.median(values[sel.keep])), ls=":", lw=0.8, color="0.5")
        if limit is not None:
            ax.axhline(limit, ls="--", lw=0.8, color="0.5")
        ax.set_ylabel(label)
    ax = axes[-1]
    for z, thr, label, marker in ((np.abs(sel.flux_z), o.flux_sigma, "|flux z|", "o"),
                                  (-sel.power_z, o.power_sigma, "-power z", "s"),
                                  (sel.offset_z, o.offset_sigma, "offset z", "^"),
                                  (sel.max_obs_z, o.clip_sigma, "max |observable z|", "D")):
        line = ax.plot(ints, np.clip(z, 0, None), marker, ms=3, mfc="none", label=label)[0]
        ax.axhline(thr, ls="--", lw=0.8, color=line.get_color())
    ax.set_yscale("symlog", linthresh=10)
    ax.set_ylabel("z (Gaussian sigmas)")
    ax.legend(fontsize=7, loc="upper right", ncol=2)
    axes[0].legend(fontsize=7, loc="best")
    axes[-1].set_xlabel("integration")
    fig.suptitle(title or f"clip: kept {sel.n_kept} of {m.nints}")
    with atomic_output(path, overwrite=True, suffix=".tmp.png") as tmp:
        fig.savefig(tmp, dpi=100)
    return Path(path)


def _marked(ax, ints: np.ndarray, values: np.ndarray, keep: np.ndarray,
            first: np.ndarray) -> None:
    """Kept frames as grey dots, rejected ones as crosses coloured by criterion."""
    ax.plot(ints[keep], values[keep], ".", color="0.3", ms=4, label="kept")
    for crit in CRITERIA:
        hit = first == crit
        if hit.any():
            ax.plot(ints[hit], values[hit], "x", color=_COLOURS[crit], ms=7, mew=1.5,
                    label=f"rejected: {crit} ({int(hit.sum())})")
