"""Diagnostic plots of the extract step (explicit Figure objects, no pyplot state)."""

from __future__ import annotations

import numpy as np


def plot_power_spectrum(power: np.ndarray, geom):
    """Figure: log mean power spectrum (fftshifted, (ny, nx)) with the splodge centres.

    ``geom`` is a ``SplodgeGeometry``; circles mark +-f of each baseline, labelled by hole
    pair (1-based).
    """
    from matplotlib.figure import Figure

    from ami3.instrument import baseline_pairs

    ny, nx = power.shape
    fig = Figure(figsize=(6.4, 5.6))
    ax = fig.subplots()
    ext = (-(nx // 2) - 0.5, nx - nx // 2 - 0.5, -(ny // 2) - 0.5, ny - ny // 2 - 0.5)
    im = ax.imshow(np.log10(np.maximum(power / power.max(), 1e-12)), origin="lower",
                   extent=ext, cmap="viridis", vmin=-8, vmax=0)
    fig.colorbar(im, ax=ax, label="log10 power / peak")
    fx, fy = geom.freq[:, 0] * nx, geom.freq[:, 1] * ny
    for sgn in (1, -1):
        ax.plot(sgn * fx, sgn * fy, "o", mfc="none", mec="r", ms=10, mew=1.0)
    for (m, n), x, y in zip(baseline_pairs(7), fx, fy, strict=True):
        ax.annotate(f"{m + 1}{n + 1}", (x, y), color="w", fontsize=6, ha="center", va="center")
    ax.set_xlabel("u (Fourier pixel)")
    ax.set_ylabel("v (Fourier pixel)")
    ax.set_title(f"mean power spectrum, {geom.filter_name}, rot {geom.rotation_deg:.2f} deg, "
                 f"scale {geom.scale:.4f}", fontsize=9)
    return fig


def plot_v2(mean):
    """Figure: V2 against baseline length (MeanObservables)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.2))
    ax = fig.subplots()
    b = np.hypot(mean.u, mean.v)
    ax.errorbar(b, mean.v2, yerr=mean.v2_err, fmt="o", ms=4, capsize=2)
    ax.set_xlabel("baseline length (m)")
    ax.set_ylabel("V2 (point-source normalised, uncalibrated)")
    ax.set_title(f"{mean.info.target} {mean.info.filter}: {mean.n_frames} integrations",
                 fontsize=9)
    return fig


def plot_closure_phases(mean):
    """Figure: closure phase of each of the 35 triangles with its error (MeanObservables)."""
    from matplotlib.figure import Figure

    from ami3.instrument import closure_triangles

    fig = Figure(figsize=(8.0, 4.2))
    ax = fig.subplots()
    idx = np.arange(len(mean.cp))
    ax.errorbar(idx, mean.cp, yerr=mean.cp_err, fmt="o", ms=4, capsize=2)
    ax.axhline(0.0, color="k", lw=0.5)
    labels = ["".join(str(h + 1) for h in t) for t in closure_triangles(7)]
    ax.set_xticks(idx)
    ax.set_xticklabels(labels, rotation=90, fontsize=6)
    ax.set_ylabel("closure phase (deg)")
    ax.set_title(f"{mean.info.target} {mean.info.filter}: rms {np.sqrt(np.mean(mean.cp**2)):.3f}"
                 f" deg, median error {np.median(mean.cp_err):.3f} deg", fontsize=9)
    fig.tight_layout()
    return fig
