"""Image-plane windows applied before the Fourier transform, centred per integration.

Profiles (the same definitions the modelling reads back from the AMI3W* header cards):

- ``supergauss``: exp(-(r / R)^order), R the 1/e radius;
- ``hanning``: cos^2(pi r / (2 R)) for r < R, 0 beyond;
- ``none``: 1 everywhere.

Pixel coordinates are relative to the cut's centre ((nx - 1) / 2, (ny - 1) / 2), x along
columns and y along rows; a window centred at (cx, cy) in those coordinates follows the
PSF to sub-pixel precision, so a centrosymmetric PSF stays centrosymmetric after
windowing (no centring floor in the closure phases).
"""

from __future__ import annotations

import torch

WINDOW_KINDS = ("supergauss", "hanning", "none")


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
