"""Detector effects on a point source's image, differentiable (torch).

The order follows the physics: the optical intensity is blurred by pointing jitter
(Gaussian) and integrated over each pixel with its intra-pixel response (both as transfer
functions on the spectrum of the sub-pixel samples), scaled by the pixel's flat field
(quantum efficiency); the collected charge migrates to the neighbours as it accumulates
up the ramp (brighter-fatter), and the readout couples neighbours capacitively (IPC,
3 x 3).

Charge migration up the ramp: the integration's charge arrives in ``ngroups`` equal
steps; at each step a pixel holding Q e- (half the step included) deflects the fraction
``s_a Q / (4 Q_ref)`` of its new charge to each of its two neighbours along axis a (x or
y), so that at ``s_x = s_y = s`` it loses ``s Q / Q_ref`` in all, a quarter to each
neighbour (``s`` is then the simulator's ``migration_strength``). The integration's
value is the slope of the ramp between its first and last group reads, times NGROUPS
(the pipeline's DN/s x NGROUPS x TFRAME). The charge a pixel loses grows with its own
count and, at a given final count, falls slowly with the number of groups.

Images are (batch, ny, nx) tensors; every function keeps the shape (no cropping) and
treats the box edge as open (no charge comes from outside, what leaves is lost).
"""

from __future__ import annotations

import numpy as np
import torch

from ami3.instrument.detector import CHARGE_MIGRATION_LIMIT_E

__all__ = ["CM_REFERENCE_E", "gaussian_transfer", "pixel_transfer", "charge_migration",
           "ipc", "ipc_kernel"]

#: Charge scale of the migration law, electrons.
CM_REFERENCE_E = CHARGE_MIGRATION_LIMIT_E


def gaussian_transfer(fx: torch.Tensor, fy: torch.Tensor, sigma_px: torch.Tensor) -> torch.Tensor:
    """Transfer (ny, nx) of an isotropic Gaussian blur of rms ``sigma_px`` pixels per axis;
    ``fx``, ``fy`` in cycles/pixel."""
    f2 = fy[:, None] ** 2 + fx[None, :] ** 2
    return torch.exp(-2.0 * np.pi**2 * sigma_px**2 * f2)


def pixel_transfer(f: torch.Tensor, edge: torch.Tensor) -> torch.Tensor:
    """Transfer (n,) along one axis, at ``f`` (n,) cycles/pixel, of a pixel whose response
    across it is ``(1 - edge (2u)^2) / (1 - edge / 3)``, u in [-1/2, 1/2] (mean 1; edge 0:
    the uniform box, sinc f). Its second moment, int u^2 cos(2 pi f u) du, has the closed
    form below and, near f = 0, its Taylor series."""
    w = 2.0 * np.pi * f
    small = w.abs() < 0.1
    ws = torch.where(small, torch.ones_like(w), w)
    h = 0.5 * ws
    second = 2.0 * (0.25 * torch.sin(h) / ws + torch.cos(h) / ws**2 - 2.0 * torch.sin(h) / ws**3)
    second = torch.where(small, 1.0 / 12.0 - w**2 / 160.0 + w**4 / 10752.0, second)
    return (torch.sinc(f) - 4.0 * edge * second) / (1.0 - edge / 3.0)


def _moved(x: torch.Tensor, frac_x: torch.Tensor, frac_y: torch.Tensor) -> torch.Tensor:
    """Change (b, ny, nx) of charge ``x`` when each pixel sends ``frac_x x / 2`` to each x
    neighbour and ``frac_y x / 2`` to each y neighbour (open edges); bilinear."""
    pad = torch.nn.functional.pad
    sx, sy = 0.5 * frac_x * x, 0.5 * frac_y * x
    out = pad(sx[..., :, :-1], (1, 0)) + pad(sx[..., :, 1:], (0, 1)) - 2.0 * (sx + sy)
    return out + pad(sy[..., :-1, :], (0, 0, 1, 0)) + pad(sy[..., 1:, :], (0, 0, 0, 1))


def charge_migration(charge_e: torch.Tensor, strength: torch.Tensor, ngroups: int,
                     reference_e: float = CM_REFERENCE_E, *,
                     tangent: torch.Tensor | None = None
                     ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Charge per integration (b, ny, nx) e- after migration up the ramp (module docstring).

    charge_e : (b, ny, nx) the integration's charge without migration; strength : (2,)
    (s_x, s_y), dimensionless; ngroups : groups per integration (>= 1; one group: the
    single read). With ``tangent`` (b, ny, nx) also returns the migration's Jacobian at
    ``charge_e`` applied to it (the linearisation about a count level).
    """
    n = max(int(ngroups), 1)
    step = charge_e / n
    q = torch.zeros_like(charge_e)
    dstep = None if tangent is None else tangent / n
    dq = None if tangent is None else torch.zeros_like(tangent)
    first = dfirst = None
    for _ in range(n):
        level = (q + 0.5 * step) / reference_e
        if dq is not None:  # before q moves on: d(level) needs this step's q
            dlevel = (dq + 0.5 * dstep) / reference_e
            dq = dq + dstep + _moved(dstep, 0.5 * strength[0] * level,
                                     0.5 * strength[1] * level) + _moved(
                step, 0.5 * strength[0] * dlevel, 0.5 * strength[1] * dlevel)
        q = q + step + _moved(step, 0.5 * strength[0] * level, 0.5 * strength[1] * level)
        if first is None:
            first, dfirst = q, dq
    if n > 1:
        q = (q - first) * (n / (n - 1.0))
        dq = None if dq is None else (dq - dfirst) * (n / (n - 1.0))
    return q if tangent is None else (q, dq)


def ipc_kernel(coupling: torch.Tensor) -> torch.Tensor:
    """3 x 3 IPC kernel from ``coupling`` (3,) = (x edge, y edge, diagonal); sums to 1."""
    ex, ey, d = coupling[0], coupling[1], coupling[2]
    centre = 1.0 - 2.0 * ex - 2.0 * ey - 4.0 * d
    return torch.stack([torch.stack([d, ey, d]), torch.stack([ex, centre, ex]),
                        torch.stack([d, ey, d])])


def ipc(image: torch.Tensor, coupling: torch.Tensor) -> torch.Tensor:
    """Image (b, ny, nx) convolved with the symmetric 3 x 3 IPC kernel (zero outside)."""
    k = ipc_kernel(coupling)[None, None]
    return torch.nn.functional.conv2d(image[:, None], k, padding=1)[:, 0]
