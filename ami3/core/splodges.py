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
from ami3.core.names import SPLODGE_METHODS
from ami3.instrument import (
    HOLE_FLAT_TO_FLAT_M,
    Mask,
    baseline_pairs,
    detector_hole_centres,
    get_filter,
)
from ami3.instrument.orientation import exposure_cd

log = logging.getLogger(__name__)

METHODS = SPLODGE_METHODS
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
                     flat_to_flat: float = HOLE_FLAT_TO_FLAT_M) -> SplodgeGeometry:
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
                      n: int = 16, flat_to_flat: float = HOLE_FLAT_TO_FLAT_M) -> np.ndarray:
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
#: Node rows of the model PSF evaluated at a time, and band samples of |phasors|^2 summed
#: at a time (memory: 8 x 64 x nx q doubles).
_PSF_ROWS = 64
_PSF_BAND = 8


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
    pixel centres) and averaged over the filter's ``n_wavelengths`` band samples (the
    envelope interpolated between a few band nodes, :func:`band_interpolation`; only the
    upper half evaluated, I(-x) = I(x)). Used to normalise each method's response to a
    point source (cached; a copy is returned).
    """
    return _model_psf(tuple(geom.shape), tuple(geom.pixel_scale), geom.filter_name,
                      float(geom.flat_to_flat), float(geom.rotation_deg),
                      tuple(map(tuple, np.round(geom.holes, 12))), int(n_wavelengths),
                      bool(pixel_mtf)).copy()


def chebyshev_weights(k: np.ndarray, n_nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Chebyshev nodes (K,) over [min k, max k] and the Lagrange weights (K, n) that
    interpolate a function known there to the points ``k`` (n,): f(k_i) ~ sum_j w[j, i]
    f(node_j). Where K >= n, the points themselves (weights = identity)."""
    k = np.asarray(k, dtype=float)
    if n_nodes >= len(k):
        return k.copy(), np.eye(len(k))
    lo, hi = k.min(), k.max()
    nodes = 0.5 * (lo + hi) + 0.5 * (hi - lo) * np.cos(
        (2 * np.arange(n_nodes) + 1) * np.pi / (2 * n_nodes))
    # w[j, i] = prod_{m != j} (k_i - node_m) / (node_j - node_m)
    same = np.eye(n_nodes, dtype=bool)[:, :, None]
    ratio = (k - nodes[:, None])[None] / np.where(same, 1.0, nodes[:, None, None]
                                                   - nodes[None, :, None])
    return nodes, np.prod(np.where(same, 1.0, ratio), axis=1)


def phase_nodes(rho: float, tol: float = 1e-13) -> int:
    """Chebyshev nodes that interpolate exp(i rho t), |t| <= 1, within ``tol``: the
    least K with the interpolation bound 2 (rho / 2)^K / K! <= tol."""
    n, bound = 1, rho
    while bound > tol:
        n += 1
        bound *= rho / (2 * n)
    return n


def band_interpolation(wl: np.ndarray, reach: float, flat_to_flat: float
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Wavelengths (K,) m at which to evaluate the hole envelope H^2(x s / lambda), and
    the weights (K, n) interpolating it to the n band samples ``wl`` (m):
    H^2 at wl[k] = sum_j weights[j, k] H^2 at node j.

    At fixed x the envelope is an entire function of the wavenumber 1/lambda, smooth across
    a band: Chebyshev nodes in 1/lambda over the samples' range, K = ceil(6.5 + 1.5 rho)
    with rho = 2 pi r_vertex ``reach`` (1/lambda_min - 1/lambda_max) the band's phase span
    of H^2 at the grid's largest angle ``reach`` (rad) (117 px: F480M rho = 1.0, K = 8;
    F277W rho = 7.3, K = 18). Measured against every sample evaluated directly, grids of
    31 to 129 px, all filters: the band-averaged model PSF and fringe basis within 2e-11 of
    their peaks. Where K >= n, the samples themselves.
    """
    k = 1.0 / np.asarray(wl, dtype=float)
    rho = 2.0 * np.pi * flat_to_flat / np.sqrt(3.0) * reach * (k.max() - k.min())
    nodes, weights = chebyshev_weights(k, int(np.ceil(6.5 + 1.5 * rho)))
    return 1.0 / nodes, weights


def band_envelope(x: np.ndarray, y: np.ndarray, pixel_scale: tuple[float, float],
                  flat_to_flat: float, rotation_deg: float, wavelengths: np.ndarray
                  ) -> np.ndarray:
    """Hole envelopes H^2 (K, ny, nx) m^4 at ``wavelengths`` (K,) m on the image-plane grid
    ``x`` (nx,), ``y`` (ny,) pixels from the PSF centre (``ami3.core.mtf.
    hexagon_transform``, hexagons rotated by ``rotation_deg``)."""
    sx, sy = (p * MAS for p in pixel_scale)
    return np.stack([hexagon_transform(x[None, :] * sx / lk, y[:, None] * sy / lk,
                                       flat_to_flat, rotation_deg) ** 2 for lk in wavelengths])


def grid_reach(x: np.ndarray, y: np.ndarray, pixel_scale: tuple[float, float]) -> float:
    """Largest angle (rad) from the centre of the grid ``x`` (nx,), ``y`` (ny,) pixels."""
    sx, sy = (p * MAS for p in pixel_scale)
    return float(np.hypot(np.abs(x).max() * sx, np.abs(y).max() * sy))


def node_phasors(freq: np.ndarray, n: int, pixel_mtf: bool = True) -> np.ndarray:
    """exp(2 pi i ``freq`` x) (..., n q) at the :func:`pixel_nodes` x of ``n`` pixels, for
    frequencies ``freq`` (...) cycles/pixel: products of the phasors of blocks of m ~
    sqrt(n) pixels, of the pixels in a block and of the nodes in a pixel (trigonometry on
    ~2 sqrt(n) + q points per frequency instead of n q)."""
    f = 2j * np.pi * np.asarray(freq, dtype=float)[..., None]
    m = int(np.ceil(np.sqrt(n)))
    blocks = np.exp(f * (m * np.arange(-(-n // m)) - (n - 1) / 2.0))  # (..., n / m)
    pixels = (blocks[..., :, None] * np.exp(f * np.arange(m))[..., None, :]).reshape(
        f.shape[:-1] + (-1,))[..., :n]
    offsets = np.exp(f * pixel_nodes(1, pixel_mtf)[0])  # (..., q)
    out = np.empty(pixels.shape + offsets.shape[-1:], dtype=complex)
    for i in range(offsets.shape[-1]):  # node i of every pixel
        np.multiply(pixels, offsets[..., i, None], out=out[..., i])
    return out.reshape(f.shape[:-1] + (-1,))


@lru_cache(maxsize=16)
def _model_psf(shape, pixel_scale, filter_name, flat_to_flat, rotation_deg, holes,
               n_wavelengths, pixel_mtf) -> np.ndarray:
    # I(-x) = I(x) (real pupil): the pixel rows down to the centre one, the rest mirrored.
    # The holes' |phasor sum|^2 at band sample k, 7 + 2 sum_b cos(2 pi d_b . u_k), is one
    # matrix product of cos / sin factors in y and x; with the envelope at a few band nodes
    # j, sum_k w_k / l_k^2 H_k^2 |P_k|^2 = sum_j H_j^2 sum_k c_jk |P_k|^2.
    ny, nx = shape
    top = (ny + 1) // 2
    x, wq = pixel_nodes(nx, pixel_mtf)
    y = pixel_nodes(ny, pixel_mtf)[0][: top * len(wq)]
    h = np.asarray(holes)
    pairs = np.array(baseline_pairs(len(h)))
    d = h[pairs[:, 1]] - h[pairs[:, 0]]  # (21, 2) m
    wl, wt = get_filter(filter_name).transmission(n_wavelengths)
    lam, weights = band_interpolation(wl, grid_reach(x, y, pixel_scale), flat_to_flat)
    c = weights * (wt / wl**2)  # (K, n)
    ex = node_phasors(d[:, 0] * pixel_scale[0] * MAS / wl[:, None], nx, pixel_mtf)
    ey = node_phasors(d[:, 1] * pixel_scale[1] * MAS / wl[:, None], ny, pixel_mtf)
    fx = np.concatenate([np.full((len(wl), 1, len(x)), float(len(h))), 2 * ex.real,
                         2 * ex.imag], axis=1)  # (n, 43, nx q)
    del ex
    nodes = np.empty((len(y), len(x)))
    for r0 in range(0, len(y), _PSF_ROWS):
        yb = y[r0:r0 + _PSF_ROWS]
        rows = slice(r0, r0 + len(yb))
        fy = np.concatenate([np.ones((len(wl), 1, len(yb))), ey.real[:, :, rows],
                             -ey.imag[:, :, rows]], axis=1)
        acc = np.zeros((len(c), len(yb) * len(x)))
        for k in range(0, len(wl), _PSF_BAND):  # |P_k|^2 (band, rows, nx q), a few at a time
            band = slice(k, k + _PSF_BAND)
            p2 = np.matmul(fy[band].transpose(0, 2, 1), fx[band])
            acc += c[:, band] @ p2.reshape(p2.shape[0], -1)
        h2 = band_envelope(x, yb, pixel_scale, flat_to_flat, rotation_deg, lam)
        nodes[rows] = np.einsum("jn,jn->n", h2.reshape(len(c), -1), acc).reshape(len(yb), -1)
    upper = pixel_sum(nodes, wq)
    img = np.concatenate([upper, upper[: ny - top][::-1, ::-1]])
    img *= psf_norm(pixel_scale, len(h), flat_to_flat)
    img.setflags(write=False)
    return img
