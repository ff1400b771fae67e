"""The learned instrument model's diagnostic figure (explicit Figure, no pyplot state)."""

from __future__ import annotations

import numpy as np


def plot_instmodel(data: np.ndarray, before: np.ndarray, after: np.ndarray,
                   sigma: np.ndarray, rows: list[tuple[str, str, str]], *, title: str = "",
                   chi2: tuple[float, float] | None = None):
    """Figure: a training image, its residuals in units of the pixel noise with the ideal
    mask (pupil phases fitted) and with the learned model, and the parameter table.

    data, before, after : (n, n) image and the two model images, data units;
    sigma : (n, n) pixel noise (0 where unused); rows : (family, values, unit);
    chi2 : the training chi2_red (ideal mask, model).
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12.0, 7.5))
    gs = fig.add_gridspec(2, 3, height_ratios=(1.0, 0.8))
    use = sigma > 0
    safe = np.where(use, sigma, 1.0)
    panels = [("data (log10 / peak)", np.log10(np.maximum(data / data.max(), 1e-4)), None),
              ("(data - ideal mask) / sigma", np.where(use, (data - before) / safe, 0.0), 1),
              ("(data - learned model) / sigma", np.where(use, (data - after) / safe, 0.0), 1)]
    lim = float(np.percentile(np.abs(panels[1][1][use]), 99)) if use.any() else 1.0
    for k, (name, img, sym) in enumerate(panels):
        ax = fig.add_subplot(gs[0, k])
        kw = dict(cmap="RdBu_r", vmin=-lim, vmax=lim) if sym else dict(cmap="viridis")
        im = ax.imshow(img, origin="lower", **kw)
        fig.colorbar(im, ax=ax, shrink=0.8)
        if sym and use.any():
            name += f"\nrms {float(np.sqrt(np.mean(img[use] ** 2))):.2f}"
        ax.set_title(name, fontsize=9)
    ax = fig.add_subplot(gs[1, :])
    ax.axis("off")
    table = ax.table(cellText=[list(r) for r in rows], colLabels=["parameter", "value", "unit"],
                     loc="center", cellLoc="left", colWidths=[0.15, 0.72, 0.08])
    table.auto_set_font_size(False)
    table.set_fontsize(7)
    head = title + (f"   training chi2_red: ideal mask {chi2[0]:.3g}, model {chi2[1]:.3g}"
                    if chi2 else "")
    fig.suptitle(head, fontsize=10)
    return fig
