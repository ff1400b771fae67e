"""Detector effects on a point source's image, differentiable (torch).

The order follows the physics: the optical intensity is blurred by pointing jitter
(Gaussian, in the Fourier domain of the sub-pixel samples), integrated over each pixel
with an intra-pixel response, scaled by the pixel's flat field (quantum efficiency); the
collected charge then migrates to the neighbours in proportion to the charge contrast
(brighter-fatter), and the readout couples neighbours capacitively (IPC, 3 x 3).

Images are (batch, ny, nx) tensors; every function keeps the shape (no cropping), and
treats the box edge as open (no charge comes from outside).
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["gaussian_transfer", "bin_pixels", "charge_migration", "ipc", "ipc_kernel"]

#: Charge scale of the migration law, electrons.
CM_REFERENCE_E = 1.0e4


def gaussian_transfer(fx: torch.Tensor, fy: torch.Tensor, sigma_px: torch.Tensor) -> torch.Tensor:
    """Transfer (ny, nx) of an isotropic Gaussian blur of rms ``sigma_px`` pixels per axis;
    ``fx``, ``fy`` in cycles/pixel."""
    f2 = fy[:, None] ** 2 + fx[None, :] ** 2
    return torch.exp(-2.0 * np.pi**2 * sigma_px**2 * f2)


def bin_pixels(samples: torch.Tensor, oversample: int, wx: torch.Tensor, wy: torch.Tensor
               ) -> torch.Tensor:
    """Pixel values (b, n, n) from sub-pixel samples (b, n os, n os): the mean over each
    pixel's samples weighted by the separable intra-pixel response ``wy[p] wx[q]``
    (os,) each, mean 1 (uniform response: ones)."""
    b, ny, nx = samples.shape
    s = samples.reshape(b, ny // oversample, oversample, nx // oversample, oversample)
    return torch.einsum("bjpkq,p,q->bjk", s, wy, wx) / oversample**2


def charge_migration(charge_e: torch.Tensor, strength: torch.Tensor,
                     reference_e: float = CM_REFERENCE_E) -> torch.Tensor:
    """Charge (b, ny, nx) e- after count-dependent migration to the four neighbours.

    Between neighbours i, j along axis a the charge ``strength[a] (Q_i^2 - Q_j^2) /
    (2 Q_ref)`` moves from i to j: the charge a brighter pixel collects is pushed to its
    fainter neighbours, by a fraction that grows with its own count (zero for a flat
    image, conserving charge). ``strength`` (2,) is (x, y), dimensionless.
    """
    q2 = charge_e * charge_e / (2.0 * reference_e)
    out = charge_e.clone()
    fx = strength[0] * (q2[..., :, :-1] - q2[..., :, 1:])  # flow from column k to k + 1
    fy = strength[1] * (q2[..., :-1, :] - q2[..., 1:, :])
    out = out - torch.nn.functional.pad(fx, (0, 1)) + torch.nn.functional.pad(fx, (1, 0))
    out = out - torch.nn.functional.pad(fy, (0, 0, 0, 1)) + torch.nn.functional.pad(fy, (0, 0, 1, 0))
    return out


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
