"""Figures of a fit: chi2 map, corner plot, contrast limits (explicit figure handles)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ami3.datamodels.io import atomic_output
from ami3.modelling.aliases import AMBIGUOUS_DCHI2
from ami3.modelling.limits import LimitsResult
from ami3.modelling.mcmc import McmcResult


def save_figure(fig: Figure, path: str | os.PathLike) -> Path:
    """Write a figure atomically (temporary file in the same folder, then rename)."""
    path = Path(path)
    FigureCanvasAgg(fig)
    with atomic_output(path, overwrite=True, suffix=".tmp.png") as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    return path


def chi2_map_figure(result) -> Figure:
    """Delta chi2 map (east to the left): best = star, alternatives (o lattice equivalents,
    x other minima) labelled with their delta chi2, red where they compete."""
    s = result.search
    fig = Figure(figsize=(6.4, 5.4))
    ax = fig.add_subplot(1, 1, 1)
    g = s.grid
    step = g.step
    extent = (g.dra[0] - step / 2, g.dra[-1] + step / 2, g.ddec[0] - step / 2,
              g.ddec[-1] + step / 2)
    dchi = s.chi2_map - np.nanmin(s.chi2_map)
    im = ax.imshow(dchi, origin="lower", extent=extent, cmap="viridis_r",
                   vmax=np.nanpercentile(dchi, 99))
    fig.colorbar(im, ax=ax, label=r"$\chi^2 - \chi^2_{min}$")
    m0 = result.minima[0]
    ax.plot(m0.dra, m0.ddec, "w*", ms=12)
    alts = list(getattr(result, "alternatives", []))
    ambiguous = bool(getattr(result, "ambiguous", False))
    for a in alts:
        close = a.dchi2_scaled < AMBIGUOUS_DCHI2
        ax.plot(a.dra, a.ddec, "o" if a.lattice else "x", mfc="none",
                mec="r" if close else "w", ms=9 if close else 6)
        ax.annotate(f"{a.dchi2:+.1f}", (a.dra, a.ddec), color="r" if close else "w",
                    fontsize=7, xytext=(4, 4), textcoords="offset points")
    ax.plot(0, 0, "r+", ms=10)
    ax.set_xlim(extent[1], extent[0])  # east left
    ax.set_xlabel("dRA (mas, east left)")
    ax.set_ylabel("dDec (mas)")
    b = result.best
    if ambiguous:
        n = 1 + sum(a.dchi2_scaled < AMBIGUOUS_DCHI2 for a in alts)
        ax.set_title(f"AMBIGUOUS: {n} positions the data cannot tell apart (red; labels: "
                     f"delta chi2)\nlowest chi2: sep {b.sep_mas:.1f} mas, PA {b.pa_deg:.1f} "
                     f"deg, dmag {b.dmag[0]:.2f}", fontsize=8, color="r")
    else:
        ax.set_title(f"sep {b.sep_mas:.2f} mas, PA {b.pa_deg:.1f} deg, dmag {b.dmag[0]:.2f}, "
                     f"{b.nsigma:.1f} sigma (alternatives: o lattice, x minima; delta chi2)",
                     fontsize=8)
    return fig


def corner_figure(mc: McmcResult) -> Figure:
    """Corner plot of the derived parameters (sep, PA, dmag per file[, diameter])."""
    x, names = mc.derived, mc.derived_names
    n = len(names)
    fig = Figure(figsize=(2.2 * n, 2.2 * n))
    for i in range(n):
        for j in range(i + 1):
            ax = fig.add_subplot(n, n, i * n + j + 1)
            if i == j:
                ax.hist(x[:, i], bins=40, histtype="step", color="k")
                for q in (mc.lo[i], mc.median[i], mc.hi[i]):
                    ax.axvline(q, ls="--", color="C0", lw=0.8)
                ax.set_title(f"{names[i]} = {mc.median[i]:.4g}", fontsize=7)
                ax.set_yticks([])
            else:
                ax.hist2d(x[:, j], x[:, i], bins=40, cmap="Greys")
            if i == n - 1:
                ax.set_xlabel(names[j], fontsize=7)
            if j == 0 and i > 0:
                ax.set_ylabel(names[i], fontsize=7)
            ax.tick_params(labelsize=6)
    fig.tight_layout()
    return fig


def limits_figure(lim: LimitsResult) -> Figure:
    """Radial 3-sigma contrast curves (dmag vs separation) for both methods."""
    fig = Figure(figsize=(6.4, 4.4))
    ax = fig.add_subplot(1, 1, 1)
    for k, name in enumerate(lim.names):
        ax.plot(lim.sep_mas, lim.dmag(lim.absil_curve[k]), "-", color=f"C{k}",
                label=f"{name}: Absil")
        ax.plot(lim.sep_mas, lim.dmag(lim.injection_curve[k]), "--", color=f"C{k}",
                label=f"{name}: injection-recovery")
    ax.invert_yaxis()
    ax.set_xlabel("separation (mas)")
    ax.set_ylabel("3-sigma contrast limit (dmag)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return fig
