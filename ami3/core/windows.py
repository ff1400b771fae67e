"""Image-plane windows applied before the Fourier transform, centred per integration.

Profiles (the same definitions the modelling reads back from the AMI3W* header cards):

- ``supergauss``: exp(-(r / R)^order), R the 1/e radius;
- ``hanning``: cos^2(pi r / (2 R)) for r < R, 0 beyond;
- ``none``: 1 everywhere.

Pixel coordinates are relative to the cut's centre ((nx - 1) / 2, (ny - 1) / 2), x along
columns and y along rows; a window centred at (cx, cy) in those coordinates follows the
PSF to sub-pixel precision, so a centrosymmetric PSF stays centrosymmetric after
windowing (no centring floor in the closure phases).

The default (``supergauss``, R = 24 px, order 4, F480M 69 x 69 cuts) was checked against
other windows (R 12-34, orders 1.5-8, ``hanning`` 24-40, noise-weighted profiles) on the
simulator (benchmarks/vs_amical.py conditions: read noise 19 / 12.5 e-, sub-pixel
offsets, 1e6 and 1e8 photons per integration, 100 integrations), judging the calibrated
closure-phase noise *divided by the companion response* (noiseless binaries against the
analytic truth; default 0.99). Narrower or more peaked windows lower a point source's
closure-phase rms at 1e6 photons (read noise enters through fewer pixels) but shrink a
companion's signal about as much, and leave an offset-dependent floor (aliasing of the
windowed PSF: 0.05 deg at R = 12, 0.0004 deg at R = 24); windows with fine structure
(weights that follow the PSF's dark rings) leave 0.03-0.1 deg. No smooth window gained
more than ~2 % (noise over response) at one photon level without a similar loss at the
other (the best compromise found: < 1 % at both), and target and calibrator must share
one window (a 2-4 px difference in R alone leaves 0.003-0.008 deg after calibration).
"""

from __future__ import annotations

import torch

from ami3.core.names import WINDOW_KINDS  # noqa: F401  (re-exported)


def pixel_coordinates(shape: tuple[int, int], *, dtype=torch.float64,
                      device: str | torch.device = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """x (nx,) and y (ny,) pixel coordinates relative to the cut's centre."""
    ny, nx = shape
    x = torch.arange(nx, dtype=dtype, device=device) - (nx - 1) / 2.0
    y = torch.arange(ny, dtype=dtype, device=device) - (ny - 1) / 2.0
    return x, y


def window_profile(r2: torch.Tensor, kind: str, radius: float, order: float = 4.0) -> torch.Tensor:
    """Window value for squared radii ``r2`` (pixels^2); ``radius`` in pixels."""
    if kind == "none":
        return torch.ones_like(r2)
    if radius <= 0:
        raise ValueError(f"window radius must be > 0 pixels, got {radius}")
    q = r2 / (radius * radius)
    if kind == "supergauss":
        return torch.exp(-q.pow(order / 2.0))
    if kind == "hanning":
        rr = torch.sqrt(q).clamp(max=1.0)
        return torch.cos(0.5 * torch.pi * rr).pow(2)
    raise ValueError(f"unknown window kind {kind!r}; use one of {', '.join(WINDOW_KINDS)}")


def centred_windows(shape: tuple[int, int], centres: torch.Tensor, kind: str, radius: float,
                    order: float = 4.0) -> torch.Tensor:
    """Windows (nints, ny, nx) centred at ``centres`` (nints, 2) = (cx, cy) pixels.

    ``centres`` are relative to the cut's centre; dtype and device follow ``centres``.
    """
    x, y = pixel_coordinates(shape, dtype=centres.dtype, device=centres.device)
    dx2 = (x[None, :] - centres[:, :1]) ** 2  # (n, nx)
    dy2 = (y[None, :] - centres[:, 1:2]) ** 2  # (n, ny)
    r2 = dy2[:, :, None] + dx2[:, None, :]
    return window_profile(r2, kind, radius, order)
