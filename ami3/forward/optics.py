"""The image of a point source through the NRM, differentiable (torch).

Independent of :mod:`ami3.simulate` (which draws an anti-aliased hexagon tile and
transforms it numerically): here every hole's field is the *analytic* transform of a
hexagon, evaluated by a matrix Fourier transform at the sub-pixel samples of the detector
pixels, and pixel integration is exact for the band-limited intensity.

Conventions (the same physics as the simulator, ami-facts)
----------------------------------------------------------
- Detector frame: x = column, y = row, 0-based; pixel centres are integers; angles
  theta = (x - x_c) * scale_x, (y - y_c) * scale_y (radians per pixel).
- Hole k at detector-frame centre x_k (metres, the point-reflected V2-V3 table of
  :func:`ami3.instrument.detector_hole_centres`, rotated with the mask), amplitude a_k,
  flat-to-flat width w_k, piston p_k and tip/tilt t_k (nm; the tilt is the wavefront at
  the hole's flat edge). Its field at pupil frequency u = theta / lambda (cycles/m) is
  ``a_k exp(2 pi i p_k / lambda) exp(-2 pi i x_k . u) H_k(u - t_k / (r_k lambda))`` with
  ``H_k`` the hexagon's transform and r_k = w_k / 2. A piston phi_n on hole n gives the
  visibility at +(x_n - x_m) / lambda the phase phi_m - phi_n.
- The intensity is normalised by ``sum_k a_k^2 area_k``: an image is the fraction of the
  photons entering the holes that lands in each pixel (times the flux).
- Pixel integration: the intensity is sampled at ``oversample`` (odd) sub-pixel centres
  per axis; its spectrum is multiplied by the pixel's transfer function (and any blur,
  :mod:`ami3.forward.detector`) and the sample at each pixel centre is the pixel's value.
  Exact, because the intensity is band-limited (below 0.55 cycles/pixel for every AMI
  filter) below the sample grid's Nyquist frequency (os / 2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ami3.instrument import (
    HOLE_CENTRES_M,
    HOLE_FLAT_TO_FLAT_M,
    PIXEL_SCALE_MAS,
    RAD_PER_MAS,
    detector_hole_centres,
    get_filter,
)

__all__ = ["MAS_TO_RAD", "Grid", "hexagon_ft", "optical_intensity",
           "band_nodes", "nominal_holes"]

MAS_TO_RAD = RAD_PER_MAS
#: Hole flat-to-flat width as designed, metres.
FLAT_TO_FLAT_M = HOLE_FLAT_TO_FLAT_M


@dataclass(frozen=True)
class Grid:
    """A square box of detector pixels and its sub-pixel sample grid.

    x0, y0 : int, the box's first column and row on the detector
    n : int, box size in pixels (n x n)
    oversample : int, samples per pixel axis
    """

    x0: int
    y0: int
    n: int
    oversample: int

    def sample_axes(self, dtype: torch.dtype, device: torch.device | str | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Sample positions (n * os,) in detector pixels along x and along y."""
        os_ = self.oversample
        sub = (torch.arange(os_, dtype=dtype, device=device) + 0.5) / os_ - 0.5
        pix = torch.arange(self.n, dtype=dtype, device=device)
        offs = (pix[:, None] + sub[None, :]).reshape(-1)
        return offs + self.x0, offs + self.y0


def nominal_holes(rotation_deg: float = 0.0) -> np.ndarray:
    """Designed hole centres (7, 2) m in the detector frame (point-reflected V2-V3 table)."""
    return detector_hole_centres(HOLE_CENTRES_M, rotation_deg=rotation_deg)


def band_nodes(filter_name: str, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Wavelength nodes (n,) m and top-hat weights (n,) across a filter's half-power band."""
    return get_filter(filter_name).transmission(n)


def _hexagon_edges(width: torch.Tensor, rotation: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Half-edge vectors and edge mid-points (..., 3, 2) of three consecutive edges.

    The hexagon has flat sides top and bottom before the counter-clockwise ``rotation``
    (radians); ``width`` (...,) is its flat-to-flat size, metres.
    """
    ang = torch.arange(4, dtype=width.dtype, device=width.device) * (np.pi / 3.0) + rotation
    r = (width / np.sqrt(3.0))[..., None]
    vx, vy = r * torch.cos(ang), r * torch.sin(ang)  # (..., 4)
    e = torch.stack([vx[..., 1:] - vx[..., :-1], vy[..., 1:] - vy[..., :-1]], -1) * 0.5
    m = torch.stack([vx[..., 1:] + vx[..., :-1], vy[..., 1:] + vy[..., :-1]], -1) * 0.5
    return e, m


def hexagon_ft(ux: torch.Tensor, uy: torch.Tensor, width: torch.Tensor,
               rotation: torch.Tensor | float = 0.0) -> torch.Tensor:
    """Transform (m^2) of a centred hexagon, int exp(-2 pi i u . s) d^2 s, broadcast.

    By the divergence theorem with opposite edges paired (the hexagon is centrally
    symmetric, so the transform is real): (4 / q^2) sum_j (q x e_j) sinc(q . e_j)
    sin(q . m_j) over three edges (half-edge e_j, mid-point m_j), q = 2 pi u; near q = 0
    the second moment gives area * (1 - q^2 5 R^2 / 48), R = width / sqrt(3).

    ux, uy : cycles/m, broadcastable; width : flat-to-flat, m, broadcastable with them
    (an extra trailing axis of three edges is used internally).
    """
    rotation = torch.as_tensor(rotation, dtype=ux.dtype, device=ux.device)
    e, m = _hexagon_edges(torch.as_tensor(width, dtype=ux.dtype, device=ux.device), rotation)
    qx, qy = (2.0 * np.pi * ux)[..., None], (2.0 * np.pi * uy)[..., None]
    ex, ey, mx, my = e[..., 0], e[..., 1], m[..., 0], m[..., 1]
    qe = qx * ex + qy * ey
    term = (qx * ey - qy * ex) * torch.sinc(qe / np.pi) * torch.sin(qx * mx + qy * my)
    total = 4.0 * term.sum(-1)
    q2 = (qx * qx + qy * qy)[..., 0]
    big_r2 = torch.as_tensor(width, dtype=ux.dtype, device=ux.device) ** 2 / 3.0
    small = q2 * big_r2 < 1e-6
    safe = torch.where(small, torch.ones_like(q2), q2)
    area = np.sqrt(3.0) / 2.0 * torch.as_tensor(width, dtype=ux.dtype, device=ux.device) ** 2
    return torch.where(small, area * (1.0 - q2 * 5.0 * big_r2 / 48.0), total / safe)


def _sin_sum(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """sin(a[:, None, :] + b[:, :, None]) from 1-D sines and cosines (angle addition)."""
    return (torch.sin(b)[:, :, None] * torch.cos(a)[:, None, :]
            + torch.cos(b)[:, :, None] * torch.sin(a)[:, None, :])


def hexagon_ft_grid(ux: torch.Tensor, uy: torch.Tensor, width: torch.Tensor,
                    rotation: torch.Tensor | float = 0.0) -> torch.Tensor:
    """:func:`hexagon_ft` on per-hole grids: ``ux`` (h, nx), ``uy`` (h, ny) cycles/m,
    ``width`` (h,) m; returns (h, ny, nx). Every sine of a sum is formed from 1-D sines
    by angle addition, so only O(h (nx + ny)) trigonometric evaluations are made."""
    rotation = torch.as_tensor(rotation, dtype=ux.dtype, device=ux.device)
    e, m = _hexagon_edges(width, rotation)  # (h, 3, 2)
    qx, qy = 2.0 * np.pi * ux, 2.0 * np.pi * uy
    total = 0.0
    for j in range(3):
        ex, ey = e[:, j, 0, None], e[:, j, 1, None]
        mx, my = m[:, j, 0, None], m[:, j, 1, None]
        qe = (qy * ey)[:, :, None] + (qx * ex)[:, None, :]
        small = qe.abs() < 1e-6
        sinc = torch.where(small, 1.0 - qe * qe / 6.0,
                           _sin_sum(qx * ex, qy * ey) / torch.where(small, torch.ones_like(qe), qe))
        cross = (qx * ey)[:, None, :] - (qy * ex)[:, :, None]
        total = total + cross * sinc * _sin_sum(qx * mx, qy * my)
    q2 = (qy * qy)[:, :, None] + (qx * qx)[:, None, :]
    big_r2 = (width**2 / 3.0)[:, None, None]
    small = q2 * big_r2 < 1e-6
    area = np.sqrt(3.0) / 2.0 * width[:, None, None] ** 2
    safe = torch.where(small, torch.ones_like(q2), q2)
    return torch.where(small, area * (1.0 - q2 * 5.0 * big_r2 / 48.0), 4.0 * total / safe)


def _frame(grid: Grid, centre: torch.Tensor, holes: torch.Tensor,
           pixel_scale_mas: torch.Tensor, rotation: torch.Tensor):
    """Sample angles tx (nx,), ty (ny,) rad from the source, rotated hole centres hx, hy
    (nh,) m, and the pixel scale (2,) rad."""
    ax, ay = grid.sample_axes(holes.dtype, holes.device)
    scale = pixel_scale_mas * MAS_TO_RAD
    tx, ty = (ax - centre[0]) * scale[0], (ay - centre[1]) * scale[1]
    c, s = torch.cos(rotation), torch.sin(rotation)
    return (tx, ty, c * holes[:, 0] - s * holes[:, 1], s * holes[:, 0] + c * holes[:, 1],
            scale)


def optical_intensity(
    grid: Grid, centre: torch.Tensor, wavelengths: torch.Tensor, weights: torch.Tensor, *,
    holes: torch.Tensor, widths: torch.Tensor, amplitudes: torch.Tensor,
    pistons_nm: torch.Tensor, tilts_nm: torch.Tensor, pixel_scale_mas: torch.Tensor,
    rotation: torch.Tensor,
) -> torch.Tensor:
    """Polychromatic intensity (n os, n os) at the sub-pixel samples of ``grid``.

    Each value is photon fraction per pixel area (the pixel image is this intensity
    convolved with the pixel response, sampled at the pixel centres).

    centre : (2,) source position (x, y), detector pixels
    wavelengths, weights : (nwl,) m and photon weights (normalised here)
    holes : (nh, 2) m, detector frame before ``rotation`` (radians, counter-clockwise,
        applied to the hole centres and hexagons together)
    widths, amplitudes, pistons_nm : (nh,); tilts_nm : (nh, 2)
    pixel_scale_mas : (2,) mas/pixel along x, y
    """
    dtype, dev = holes.dtype, holes.device
    tx, ty, hx, hy, scale = _frame(grid, centre, holes, pixel_scale_mas, rotation)
    w = weights / weights.sum()
    norm = (amplitudes**2 * (np.sqrt(3.0) / 2.0) * widths**2).sum()
    out = torch.zeros((len(ty), len(tx)), dtype=dtype, device=dev)
    half = widths / 2.0
    for lam, wk in zip(wavelengths, w):
        ux, uy = tx / lam, ty / lam  # (nx,), (ny,)
        # hole envelope, shifted by each hole's tilt: (nh, ny, nx)
        sx = ux[None, :] - (tilts_nm[:, 0] * 1e-9 / (half * lam))[:, None]
        sy = uy[None, :] - (tilts_nm[:, 1] * 1e-9 / (half * lam))[:, None]
        env = hexagon_ft_grid(sx, sy, widths, rotation) * amplitudes[:, None, None]
        phase = 2.0 * np.pi * pistons_nm * 1e-9 / lam
        px = -2.0 * np.pi * hx[:, None] * ux[None, :] + phase[:, None]  # (nh, nx)
        py = -2.0 * np.pi * hy[:, None] * uy[None, :]  # (nh, ny)
        cx, sx_, cy, sy_ = torch.cos(px), torch.sin(px), torch.cos(py), torch.sin(py)
        # sum_k env_k exp(i (py_k + px_k)) as two batched matrix products over holes
        re = (env * (cy[:, :, None] * cx[:, None, :] - sy_[:, :, None] * sx_[:, None, :])).sum(0)
        im = (env * (sy_[:, :, None] * cx[:, None, :] + cy[:, :, None] * sx_[:, None, :])).sum(0)
        out = out + (wk / (lam * lam)) * (re * re + im * im)
    return out * (scale[0] * scale[1] / norm)


def nominal_pixel_scale() -> np.ndarray:
    """The distortion-corrected pixel scale (x, y), mas/pixel."""
    return np.array(PIXEL_SCALE_MAS, dtype=float)


def optical_terms(
    grid: Grid, centre: torch.Tensor, wavelengths: torch.Tensor, weights: torch.Tensor, *,
    holes: torch.Tensor, widths: torch.Tensor, amplitudes: torch.Tensor,
    tilts_nm: torch.Tensor, pixel_scale_mas: torch.Tensor, rotation: torch.Tensor,
    pairs: list[tuple[int, int]], **_: object,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The envelope and the fringe terms of :func:`optical_intensity` without pupil phases.

    Returns E (n os, n os) = sum_k |field_k|^2 and X (npair, n os, n os) complex =
    field_m conj(field_n) per pair (m, n) of ``pairs``, band-summed and normalised like the
    intensity, so that the intensity is E + 2 Re sum X and a pair's visibility V enters
    as 2 Re(V X) (X ~ H_m H_n exp(2 pi i (x_n - x_m) . u), the phase convention of
    :func:`optical_intensity`). Arguments as there (pistons are ignored).
    """
    dtype, dev = holes.dtype, holes.device
    tx, ty, hx, hy, scale = _frame(grid, centre, holes, pixel_scale_mas, rotation)
    w = weights / weights.sum()
    norm = (amplitudes**2 * (np.sqrt(3.0) / 2.0) * widths**2).sum()
    m_idx = torch.tensor([p[0] for p in pairs], device=dev)
    n_idx = torch.tensor([p[1] for p in pairs], device=dev)
    env_sum = torch.zeros((len(ty), len(tx)), dtype=dtype, device=dev)
    cross = torch.zeros((len(pairs), len(ty), len(tx)), dtype=torch.complex128, device=dev)
    half = widths / 2.0
    for lam, wk in zip(wavelengths, w):
        ux, uy = tx / lam, ty / lam
        sx = ux[None, :] - (tilts_nm[:, 0] * 1e-9 / (half * lam))[:, None]
        sy = uy[None, :] - (tilts_nm[:, 1] * 1e-9 / (half * lam))[:, None]
        env = hexagon_ft_grid(sx, sy, widths, rotation) * amplitudes[:, None, None]
        f = wk / (lam * lam)
        env_sum = env_sum + f * (env * env).sum(0)
        dx, dy = hx[n_idx] - hx[m_idx], hy[n_idx] - hy[m_idx]
        ph = torch.exp(2j * np.pi * dy[:, None, None] * uy[None, :, None]) * torch.exp(
            2j * np.pi * dx[:, None, None] * ux[None, None, :])
        cross = cross + f * env[m_idx] * env[n_idx] * ph
    k = scale[0] * scale[1] / norm
    return env_sum * k, cross * k
