"""Splodge positions and matched filters for NRM Fourier extraction.

Fourier convention (the same as ``ami3.core.mtf`` and numpy): the transform of an image
I(x, y) (x = column, y = row, pixels relative to the cut's centre) at spatial frequency
f = (fx, fy) cycles/pixel is sum I exp(-2 pi i (fx x + fy y)). Baseline (m, n) sits at
f = diag(s) (x_n - x_m) / lambda with detector-frame hole centres x
(``ami3.instrument.detector_hole_centres``) and pixel scales s (rad/pixel).

A source at detector offset d (pixels) contributes exp(-2 pi i f . d); with the CD matrix
(sky offset = CD d) that is exp(-2 pi i (CD^-T f) . s_sky), so the sky baseline is
(u, v) = lambda CD^-T f metres (u east, v north): :func:`sky_uv`.

Methods (all normalised by the same filter applied to a model point source):

- ``dft``: the exact splodge-centre frequencies by a matrix DFT (no bandwidth smearing:
  for a grey source the transform at one frequency f is OTF(f) V(f) exactly);
- ``fft``: AMICAL-like matched filter over the splodge's Fourier pixels weighted by the
  band-averaged splodge MTF (``ami3.core.mtf.splodge_mtf``);
- ``gauss``: Gaussian weights around the splodge centre;
- ``square``: uniform weights in a square around the splodge centre;
- ``fringe``: not a Fourier method: a noise-weighted fit of the exact fringe basis in the
  image plane (``ami3.core.fringes``), normalised by construction.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ami3.core.mtf import (
    MAS,
    hexagon_autocorrelation,
    hexagon_transform,
    nrm_mtf,
    splodge_mtf,
)
from ami3.instrument import Mask, baseline_pairs, detector_hole_centres, get_filter
from ami3.instrument.orientation import exposure_cd

log = logging.getLogger(__name__)

METHODS = ("dft", "fft", "gauss", "square", "fringe")
GRID_METHODS = ("fft", "gauss", "square")


@dataclass(frozen=True)
class SplodgeGeometry:
    """Where the 21 splodges sit on an image's Fourier plane.

    shape : (ny, nx); pixel_scale : (x, y) mas/pixel; wavelength : effective (pivot), m
    rotation_deg, scale : mask rotation (counter-clockwise) and magnification applied to
        the detector-frame holes; flat_to_flat : hole size, m
    holes : (7, 2) m detector-frame hole centres; baselines : (21, 2) m, x_n - x_m
    freq : (21, 2) cycles/pixel (fx, fy) of each splodge centre
    """

    shape: tuple[int, int]
    pixel_scale: tuple[float, float]
    filter_name: str
    wavelength: float
    rotation_deg: float
    scale: float
    flat_to_flat: float
    holes: np.ndarray
    baselines: np.ndarray
    freq: np.ndarray

    @property
    def hole_radius_px(self) -> float:
        """Fourier-pixel extent of one hole's size (flat-to-flat / lambda), mean of axes."""
        s = np.mean(self.pixel_scale) * MAS
        return float(self.flat_to_flat / self.wavelength * s * np.mean(self.shape))


def detector_frequencies(holes_m: np.ndarray, pixel_scale: tuple[float, float],
                         wavelength: float) -> np.ndarray:
    """Splodge frequencies (21, 2) cycles/pixel of detector-frame holes (7, 2) m."""
    pairs = np.array(baseline_pairs(len(holes_m)))
    b = holes_m[pairs[:, 1]] - holes_m[pairs[:, 0]]
    s = np.asarray(pixel_scale, dtype=float) * MAS
    return b * s[None, :] / wavelength


def splodge_geometry(shape: tuple[int, int], pixel_scale: tuple[float, float], filter_name: str,
                     *, rotation_deg: float = 0.0, scale: float = 1.0,
                     flat_to_flat: float = 0.82) -> SplodgeGeometry:
    """Splodge geometry for an image of ``shape`` with ``pixel_scale`` (x, y) mas/pixel."""
    filt = get_filter(filter_name)
    holes = detector_hole_centres(Mask().hole_centres, rotation_deg=rotation_deg, scale=scale)
    pairs = np.array(baseline_pairs(len(holes)))
    return SplodgeGeometry(
        shape=tuple(int(n) for n in shape), pixel_scale=tuple(float(s) for s in pixel_scale),
        filter_name=filt.name, wavelength=filt.pivot, rotation_deg=float(rotation_deg),
        scale=float(scale), flat_to_flat=float(flat_to_flat), holes=holes,
        baselines=holes[pairs[:, 1]] - holes[pairs[:, 0]],
        freq=detector_frequencies(holes, pixel_scale, filt.pivot))


def sky_matrix(pixel_scale: tuple[float, float], *, cd: np.ndarray | None = None,
               pa_aper: float = 0.0) -> np.ndarray:
    """Matrix (2, 2) mapping detector-frame metres (the baseline vectors) to sky metres.

    (u, v) = CD^-T diag(s) b with CD in rad/pixel (from ``cd`` deg/pixel when given, else
    from ``pa_aper`` and ``pixel_scale`` by ``ami3.instrument.cd_matrix``).
    """
    cd_rad = np.deg2rad(exposure_cd(cd, pa_aper, pixel_scale))
    s = np.asarray(pixel_scale, dtype=float) * MAS
    return np.linalg.inv(cd_rad).T @ np.diag(s)


def sky_uv(freq: np.ndarray, wavelength: float, pixel_scale: tuple[float, float], *,
           cd: np.ndarray | None = None, pa_aper: float = 0.0) -> np.ndarray:
    """Sky baselines (n, 2) m (u east, v north) of detector frequencies (n, 2) cycles/pixel."""
    s = np.asarray(pixel_scale, dtype=float) * MAS
    b_det = np.asarray(freq, dtype=float) * wavelength / s[None, :]
    return b_det @ sky_matrix(pixel_scale, cd=cd, pa_aper=pa_aper).T


@lru_cache(maxsize=16)
def noise_frequencies(shape: tuple[int, int], pixel_scale: tuple[float, float], filter_name: str,
                      n: int = 16, flat_to_flat: float = 0.82) -> np.ndarray:
    """``n`` grid frequencies (n, 2) cycles/pixel well outside the MTF support.

    Chosen in one half-plane, at least 2 Fourier pixels from the support and 2 from the
    grid edge (Nyquist), spread evenly; white-noise power there equals the noise bias at
    the splodges.
    """
    from scipy.ndimage import binary_dilation

    ny, nx = shape
    support = nrm_mtf(shape, pixel_scale, filter_name, flat_to_flat=flat_to_flat) > 1e-3
    support = np.fft.fftshift(support)
    grown = binary_dilation(support, iterations=3)
    ky = np.arange(ny) - ny // 2
    kx = np.arange(nx) - nx // 2
    kyy, kxx = np.meshgrid(ky, kx, indexing="ij")
    ok = ~grown & (np.abs(kxx) < nx // 2 - 1) & (np.abs(kyy) < ny // 2 - 1) & (kyy > 0)
    cand = np.stack([kxx[ok] / nx, kyy[ok] / ny], axis=1)
    if len(cand) < n:
        raise ValueError(f"only {len(cand)} noise frequencies outside the MTF support of a "
                         f"{shape} image; use a larger cut")
    pick = np.linspace(0, len(cand) - 1, n).round().astype(int)
    return cand[pick]


def grid_weights(geom: SplodgeGeometry, method: str) -> tuple[np.ndarray, np.ndarray]:
    """Fourier-pixel indices (21, P) into the flattened fft2 grid and weights (21, P).

    Rows are padded with weight 0. ``fft`` weights are the band-averaged splodge MTF
    (pixels above 2 % of its peak), ``gauss`` exp(-r^2 / (2 sigma^2)) with sigma a quarter
    of the hole's Fourier extent (r < 2 sigma), ``square`` 1 within half that extent.
    """
    ny, nx = geom.shape
    kx = np.fft.fftfreq(nx) * nx
    ky = np.fft.fftfreq(ny) * ny
    kyy, kxx = np.meshgrid(ky, kx, indexing="ij")
    rows_i, rows_w = [], []
    wl, wt = get_filter(geom.filter_name).transmission(11)
    h = geom.hole_radius_px
    for b, (fx, fy) in enumerate(geom.freq):
        dx, dy = kxx - fx * nx, kyy - fy * ny
        if method == "fft":
            w = splodge_mtf(geom.shape, geom.pixel_scale, tuple(geom.baselines[b]), wl, wt,
                            flat_to_flat=geom.flat_to_flat)
            w = np.where(w > 0.02 * w.max(), w, 0.0)
        elif method == "gauss":
            sig = h / 4.0
            r2 = dx**2 + dy**2
            w = np.where(r2 < (2 * sig) ** 2, np.exp(-r2 / (2 * sig**2)), 0.0)
        elif method == "square":
            w = ((np.abs(dx) <= h / 2) & (np.abs(dy) <= h / 2)).astype(float)
        else:
            raise ValueError(f"unknown grid method {method!r}; use one of {GRID_METHODS}")
        idx = np.flatnonzero(w)
        rows_i.append(idx)
        rows_w.append(w.ravel()[idx] / w.ravel()[idx].sum())
    p = max(len(i) for i in rows_i)
    index = np.zeros((len(rows_i), p), dtype=np.int64)
    weight = np.zeros((len(rows_i), p))
    for b, (i, w) in enumerate(zip(rows_i, rows_w, strict=True)):
        index[b, : len(i)] = i
        weight[b, : len(w)] = w
    return index, weight


def point_source_otf(geom: SplodgeGeometry, m: int, *, n_wavelengths: int = 11) -> np.ndarray:
    """Band-averaged OTF (m, m), fft2 order, of the NRM at the image's pixel scale.

    The sum of the exact single-hole autocorrelations (``ami3.core.mtf.
    hexagon_autocorrelation``) at zero lag (7 of them) and at +-each baseline, over 7;
    each term is evaluated only in the box where it is non-zero. Frequencies beyond the
    grid's Nyquist are not folded (use :func:`model_point_source` for images).
    """
    reach = geom.flat_to_flat * 2 / np.sqrt(3.0)  # vertex-to-vertex
    wl, wt = get_filter(geom.filter_name).transmission(n_wavelengths)
    centres = np.concatenate([[[0.0, 0.0]], geom.baselines, -geom.baselines])
    mult = np.r_[len(geom.holes), np.ones(2 * len(geom.baselines))]
    otf = np.zeros((m, m))
    for lk, wk in zip(wl, wt, strict=True):
        lx = np.fft.fftfreq(m) / (geom.pixel_scale[0] * MAS) * lk
        ly = np.fft.fftfreq(m) / (geom.pixel_scale[1] * MAS) * lk
        for (bx, by), k in zip(centres, mult, strict=True):
            ix = np.flatnonzero(np.abs(lx - bx) < reach)
            iy = np.flatnonzero(np.abs(ly - by) < reach)
            otf[np.ix_(iy, ix)] += wk * k * hexagon_autocorrelation(
                (lx[ix] - bx)[None, :], (ly[iy] - by)[:, None], geom.flat_to_flat,
                geom.rotation_deg)
    return otf / otf[0, 0]


#: Band samples of the model point source: the filter's midpoint rule converges as 1/n^2;
#: 41 leaves ~3e-5 in |V| and the closure amplitudes (11 would leave ~4e-4).
MODEL_WAVELENGTHS = 41
#: Gauss-Legendre nodes per pixel axis for the pixel-box integral: 4 nodes give the
#: point-source transfer within 1e-7 (F480M) and 8e-7 (F380M) of 6 nodes, at 0.4 s of
#: CPU per plan instead of 0.95 s (3 nodes: 3e-5 and 1.2e-4).
PIXEL_NODES = 4


def pixel_nodes(n: int, pixel_mtf: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Quadrature of the pixel box along one axis of ``n`` pixels centred on the grid:
    node positions (n q,) pixels from the centre, pixel by pixel, and weights (q,) summing
    to 1 (Gauss-Legendre, ``PIXEL_NODES``; one node at the pixel centre without
    ``pixel_mtf``)."""
    t, wq = (np.polynomial.legendre.leggauss(PIXEL_NODES) if pixel_mtf
             else (np.zeros(1), np.full(1, 2.0)))
    t, wq = t / 2.0, wq / 2.0
    return ((np.arange(n) - (n - 1) / 2.0)[:, None] + t).ravel(), wq


def pixel_sum(a: np.ndarray, wq: np.ndarray) -> np.ndarray:
    """Pixel integrals (..., ny, nx) of node values (..., ny q, nx q), weights wq (q,)."""
    q = len(wq)
    shape = a.shape[:-2] + (a.shape[-2] // q, q, a.shape[-1] // q, q)
    return np.einsum("...iajb,a,b->...ij", a.reshape(shape), wq, wq)


def psf_norm(pixel_scale: tuple[float, float], n_holes: int, flat_to_flat: float) -> float:
    """Factor turning lambda^-2-weighted |field|^2 sums into the fraction of a unit point
    source's light per pixel: pixel solid angle / (N_holes A_hole)."""
    sx, sy = (p * MAS for p in pixel_scale)
    return sx * sy / (n_holes * np.sqrt(3.0) / 2.0 * flat_to_flat**2)


def model_point_source(geom: SplodgeGeometry, *, n_wavelengths: int = MODEL_WAVELENGTHS,
                       pixel_mtf: bool = True) -> np.ndarray:
    """Noiseless model PSF (ny, nx), fraction of the light per pixel, no aberrations.

    Centred on the cut's centre ((nx - 1) / 2, (ny - 1) / 2) and evaluated in the image
    plane from first principles, so nothing wraps round and aliasing (F277W) is kept:
    the field of each wavelength is the exact hexagon transform
    (``ami3.core.mtf.hexagon_transform``, hexagons rotated with the mask) times the sum
    of the holes' phasors; the intensity |E|^2 / (lambda^2 N_holes A_hole) is integrated
    over each pixel box by Gauss-Legendre quadrature (``pixel_mtf``; else sampled at the
    pixel centres) and averaged over the filter's ``n_wavelengths`` band samples. Used to
    normalise each method's response to a point source (cached; a copy is returned).
    """
    return _model_psf(tuple(geom.shape), tuple(geom.pixel_scale), geom.filter_name,
                      float(geom.flat_to_flat), float(geom.rotation_deg),
                      tuple(map(tuple, np.round(geom.holes, 12))), int(n_wavelengths),
                      bool(pixel_mtf)).copy()


@lru_cache(maxsize=16)
def _model_psf(shape, pixel_scale, filter_name, flat_to_flat, rotation_deg, holes,
               n_wavelengths, pixel_mtf) -> np.ndarray:
    ny, nx = shape
    x, wq = pixel_nodes(nx, pixel_mtf)
    y, _ = pixel_nodes(ny, pixel_mtf)
    sx, sy = (p * MAS for p in pixel_scale)
    h = np.asarray(holes)
    wl, wt = get_filter(filter_name).transmission(n_wavelengths)
    img = np.zeros((ny, nx))
    for lk, wk in zip(wl, wt, strict=True):
        ux, uy = x * sx / lk, y * sy / lk
        phasors = np.exp(-2j * np.pi * np.outer(uy, h[:, 1])) @ np.exp(
            -2j * np.pi * np.outer(h[:, 0], ux))
        field2 = hexagon_transform(ux[None, :], uy[:, None], flat_to_flat, rotation_deg) ** 2
        inten = field2 * (phasors.real**2 + phasors.imag**2)
        img += wk / (lk * lk) * pixel_sum(inten, wq)
    img *= psf_norm(pixel_scale, len(h), flat_to_flat)
    img.setflags(write=False)
    return img

