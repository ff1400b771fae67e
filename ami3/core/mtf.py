"""The NRM modulation transfer function on the detector's Fourier grid.

The optical transfer function is the autocorrelation of the pupil evaluated at the
pupil-plane lag ``lambda * f``. We draw the detector-frame pupil (point-reflected holes,
``ami3.instrument.detector_hole_centres``) on a fine metric grid, autocorrelate it by FFT
once, and interpolate at the lags of each detector Fourier pixel, averaging over the band
(good to ~1e-3: enough for supports and weights). ``hexagon_transform`` and
``hexagon_autocorrelation`` are the exact single-hole field transform and overlap, for
models that must be right to ~1e-6 (the extraction's point-source transfer).

Fourier-grid convention (numpy ``fft2`` order): for an image of shape (ny, nx) with pixel
scales (sx, sy) rad/pixel, Fourier pixel (ky, kx) is the spatial frequency
(kx / (nx sx), ky / (ny sy)) cycles/rad, and baseline (m, n) of the mask sits at
(x_n - x_m, y_n - y_m) / lambda in the detector frame.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.ndimage import map_coordinates
from skimage.draw import polygon

from ami3.instrument import (
    HOLE_FLAT_TO_FLAT_M,
    RAD_PER_MAS,
    Mask,
    detector_hole_centres,
    get_filter,
)

MAS = RAD_PER_MAS
#: Pupil-plane grid used for autocorrelations: samples and spacing (metres).
_PUPIL_N = 512
_PUPIL_DX = 16.0 / _PUPIL_N


def hexagon_vertices(centre: tuple[float, float], flat_to_flat: float) -> np.ndarray:
    """Vertices (6, 2) metres of a hexagon with flat sides top and bottom."""
    r = flat_to_flat / np.sqrt(3.0)  # centre-to-vertex
    ang = np.deg2rad(np.arange(6) * 60.0)
    return np.stack([centre[0] + r * np.cos(ang), centre[1] + r * np.sin(ang)], axis=1)


def hexagon_transform(ux: np.ndarray, uy: np.ndarray, flat_to_flat: float,
                      rotation_deg: float = 0.0) -> np.ndarray:
    """Exact Fourier transform (m^2) of a centred hexagonal hole (flat sides top and bottom).

    int_hex exp(-2 pi i (ux sx + uy sy)) d^2 s at pupil frequencies ``ux``, ``uy``
    (cycles/m, broadcast together); real because the hexagon is centrally symmetric. By
    the divergence theorem, with opposite edges paired: (4 / q^2) sum_j (q x e_j)
    sinc(q . e_j) sin(q . m_j) over three edges (half-edge vectors e_j, mid-points m_j),
    q = 2 pi u; the q -> 0 limit uses the second moment of the hexagon. On a grid given
    as a row ``ux`` (1, nx) and a column ``uy`` (ny, 1) that are both symmetric about 0
    (as pixel grids centred on the star are), only half of it is evaluated: the
    transform is even, H(-u) = H(u).
    """
    v = hexagon_vertices((0.0, 0.0), flat_to_flat)
    if rotation_deg:
        c, s = np.cos(np.deg2rad(rotation_deg)), np.sin(np.deg2rad(rotation_deg))
        v = v @ np.array([[c, s], [-s, c]])
    qx = 2.0 * np.pi * np.asarray(ux, dtype=float)
    qy = 2.0 * np.pi * np.asarray(uy, dtype=float)
    if (qx.ndim == 2 and qy.ndim == 2 and qx.shape[0] == 1 and qy.shape[1] == 1
            and qy.shape[0] > 1 and np.array_equal(qy[::-1], -qy)
            and np.array_equal(qx[:, ::-1], -qx)):
        n, half = qy.shape[0], (qy.shape[0] + 1) // 2
        top = _hexagon_sum(qx, qy[:half], v, flat_to_flat)
        return np.concatenate([top, top[: n - half][::-1, ::-1]])
    return _hexagon_sum(qx, qy, v, flat_to_flat)


#: Rows of a frequency grid whose hexagon transform is evaluated at a time (in cache).
_HEX_ROWS = 64


def _hexagon_sum(qx: np.ndarray, qy: np.ndarray, v: np.ndarray, flat_to_flat: float
                 ) -> np.ndarray:
    """The edge sum of :func:`hexagon_transform` at angular frequencies ``qx``, ``qy``.

    On a grid (a row ``qx`` (1, nx) and a column ``qy`` (ny, 1)) every factor is a rank-2
    product f1(qy) g1(qx) + f2(qy) g2(qx) of 1-D functions (sines by angle addition),
    formed by a matrix product, ``_HEX_ROWS`` rows at a time; otherwise by broadcasting.
    """
    grid = qx.ndim == 2 and qy.ndim == 2 and qx.shape[0] == 1 and qy.shape[1] == 1
    if grid and qy.shape[0] > _HEX_ROWS:
        return np.concatenate([_hexagon_sum(qx, qy[i:i + _HEX_ROWS], v, flat_to_flat)
                               for i in range(0, qy.shape[0], _HEX_ROWS)])

    def rank2(fy, gx):  # fy[0] gx[0] + fy[1] gx[1]
        if grid:
            return np.stack([f.ravel() for f in fy], axis=1) @ np.stack([g.ravel() for g in gx])
        return np.asarray(fy[0] * gx[0] + fy[1] * gx[1])

    r = flat_to_flat / np.sqrt(3.0)
    one_x, one_y = np.ones_like(qx), np.ones_like(qy)
    total = 0.0
    for j in range(3):
        e, m = 0.5 * (v[j + 1] - v[j]), 0.5 * (v[j + 1] + v[j])
        ax, ay, bx, by = qx * e[0], qy * e[1], qx * m[0], qy * m[1]
        qe = rank2((ay, one_y), (one_x, ax))
        term = rank2((np.cos(ay), np.sin(ay)), (np.sin(ax), np.cos(ax)))  # sin(q . e)
        with np.errstate(divide="ignore", invalid="ignore"):
            term /= qe
        small = np.abs(qe) < 1e-8
        if small.any():
            term = np.where(small, 1.0 - qe * qe / 6.0, term)
        term *= rank2((np.cos(by), np.sin(by)), (np.sin(bx), np.cos(bx)))  # sin(q . m)
        term *= rank2((one_y, -e[0] * qy), (e[1] * qx, one_x))  # q x e
        total = total + term
    total *= 4.0
    q2 = rank2((qy * qy, one_y), (one_x, qx * qx))
    with np.errstate(divide="ignore", invalid="ignore"):
        total /= q2
    small = q2 * r * r < 1e-6
    if small.any():
        area = np.sqrt(3.0) / 2.0 * flat_to_flat**2
        total = np.where(small, area * (1.0 - q2 * 5.0 * r * r / 48.0), total)
    return total


def hexagon_autocorrelation(lx: np.ndarray, ly: np.ndarray, flat_to_flat: float,
                            rotation_deg: float = 0.0) -> np.ndarray:
    """Exact overlap of a hexagonal hole with its copy shifted by (lx, ly) m, over its area.

    The hexagon is three strips |n_k . p| <= h (h = flat_to_flat / 2, normals at 90, 30
    and -30 deg); its intersection with the shifted copy is, up to a translation, the
    three strips of half-widths h - |n_k . l| / 2. With s = n_30 . p, t = n_-30 . p (so
    n_90 . p = s - t, Jacobian sqrt(3) / 2) that area is the rectangle |s| <= b, |t| <= c
    minus its two corners |s - t| > a. Piecewise quadratic, exact to rounding.
    """
    lx = np.asarray(lx, dtype=float)
    ly = np.asarray(ly, dtype=float)
    h = flat_to_flat / 2.0
    a, b, c = (h - 0.5 * np.abs(np.cos(t) * lx + np.sin(t) * ly)
               for t in np.deg2rad(np.array([90.0, 30.0, -30.0]) + rotation_deg))
    inside = (a > 0) & (b > 0) & (c > 0)
    a, b, c = (np.maximum(x, 0.0) for x in (a, b, c))

    def ramp(x):  # int_{-inf}^{x} clip(z, 0, 2c) dz
        return np.where(x <= 0, 0.0, np.where(x <= 2 * c, 0.5 * x * x, 2 * c * (x - c)))

    corner = ramp(b - a + c) - ramp(-b - a + c)  # area of s - t > a inside the rectangle
    st_area = 4.0 * b * c - 2.0 * corner
    return np.where(inside, st_area / (0.75 * flat_to_flat**2), 0.0)


def draw_pupil(hole_centres: np.ndarray, flat_to_flat: float,
               n: int = _PUPIL_N, dx: float = _PUPIL_DX) -> np.ndarray:
    """Binary pupil (n, n) on a grid of spacing ``dx`` metres, centred on pixel n // 2."""
    pupil = np.zeros((n, n))
    for c in hole_centres:
        v = hexagon_vertices(c, flat_to_flat) / dx + n // 2
        rr, cc = polygon(v[:, 1], v[:, 0], shape=pupil.shape)
        pupil[rr, cc] = 1.0
    return pupil


def autocorrelation(pupil: np.ndarray) -> np.ndarray:
    """Autocorrelation (n, n) of a pupil, zero lag at pixel n // 2, normalised to 1 there."""
    f = np.fft.fft2(pupil)
    ac = np.fft.fftshift(np.fft.ifft2(np.abs(f) ** 2).real)
    return ac / ac[pupil.shape[0] // 2, pupil.shape[1] // 2]


def fourier_lags(shape: tuple[int, int], pixel_scale_mas: tuple[float, float],
                 wavelength: float) -> tuple[np.ndarray, np.ndarray]:
    """Pupil-plane lags (ny, nx) metres (x, y) of each Fourier pixel in fft2 order."""
    ny, nx = shape
    fx = np.fft.fftfreq(nx) / (pixel_scale_mas[0] * MAS)
    fy = np.fft.fftfreq(ny) / (pixel_scale_mas[1] * MAS)
    return np.meshgrid(wavelength * fx, wavelength * fy)


def _sample(ac: np.ndarray, lx: np.ndarray, ly: np.ndarray) -> np.ndarray:
    n = ac.shape[0]
    coords = np.stack([ly / _PUPIL_DX + n // 2, lx / _PUPIL_DX + n // 2])
    return map_coordinates(ac, coords, order=1, mode="constant", cval=0.0)


@lru_cache(maxsize=32)
def _mtf_cached(shape, pixel_scale_mas, filter_name, n_wavelengths, flat_to_flat,
                rotation_deg, scale) -> np.ndarray:
    holes = detector_hole_centres(Mask().hole_centres, rotation_deg=rotation_deg, scale=scale)
    ac = autocorrelation(draw_pupil(holes, flat_to_flat))
    wl, w = get_filter(filter_name).transmission(n_wavelengths)
    mtf = sum(wk * _sample(ac, *fourier_lags(shape, pixel_scale_mas, lk)) for lk, wk in zip(wl, w))
    mtf = np.asarray(mtf) / mtf[0, 0]
    mtf.setflags(write=False)
    return mtf


def nrm_mtf(shape: tuple[int, int], pixel_scale_mas: tuple[float, float], filter_name: str,
            *, n_wavelengths: int = 3, flat_to_flat: float = HOLE_FLAT_TO_FLAT_M,
            rotation_deg: float = 0.0, scale: float = 1.0) -> np.ndarray:
    """Band-averaged |OTF| (ny, nx) in fft2 order, 1 at zero frequency (read-only, cached).

    ``n_wavelengths = 3`` samples the band edges and centre (Ireland 2013).
    """
    return _mtf_cached(tuple(shape), tuple(float(s) for s in pixel_scale_mas),
                       str(filter_name).upper(), int(n_wavelengths), float(flat_to_flat),
                       float(rotation_deg), float(scale))


def mtf_support(shape: tuple[int, int], pixel_scale_mas: tuple[float, float], filter_name: str,
                *, threshold: float = 1e-3, dilate: int = 0, **kwargs) -> np.ndarray:
    """Boolean support (ny, nx), fft2 order, where the band-averaged MTF exceeds ``threshold``.

    ``dilate`` grows the support by that many Fourier pixels (periodic edges respected).
    ``pupil="CLEARP"`` (keyword): the full pupil's support (:func:`clearp_support`).
    """
    if str(kwargs.pop("pupil", "NRM")).upper() == "CLEARP":
        support = clearp_support(shape, pixel_scale_mas, filter_name)
    else:
        support = nrm_mtf(shape, pixel_scale_mas, filter_name, **kwargs) > threshold
    if dilate:
        from skimage.morphology import dilation, disk

        shifted = np.fft.fftshift(support)
        support = np.fft.ifftshift(dilation(shifted, disk(dilate)))
    return support


def clearp_support(shape: tuple[int, int], pixel_scale_mas: tuple[float, float],
                   filter_name: str) -> np.ndarray:
    """Boolean (ny, nx), fft2 order: frequencies a CLEARP image can hold, the disc of the
    pupil's diameter (twice its outer radius, a superset of the autocorrelation's
    hexagon) over the band's shortest wavelength, in cycles per pixel per axis."""
    from ami3.instrument import get_filter
    from ami3.instrument.clearp import PUPIL_RADIUS_M

    ny, nx = shape
    mas = RAD_PER_MAS
    cut = 2.0 * PUPIL_RADIUS_M / get_filter(filter_name).wl_min
    fx = np.fft.fftfreq(nx) / (pixel_scale_mas[0] * mas)
    fy = np.fft.fftfreq(ny) / (pixel_scale_mas[1] * mas)
    return np.hypot(fx[None, :], fy[:, None]) <= cut


@lru_cache(maxsize=8)
def _hole_ac(flat_to_flat: float) -> np.ndarray:
    return autocorrelation(draw_pupil(np.zeros((1, 2)), flat_to_flat))


def splodge_mtf(shape: tuple[int, int], pixel_scale_mas: tuple[float, float],
                baseline_m: tuple[float, float], wavelengths: np.ndarray, weights: np.ndarray,
                *, flat_to_flat: float = HOLE_FLAT_TO_FLAT_M) -> np.ndarray:
    """Band-averaged MTF (ny, nx), fft2 order, of one baseline's splodge at +baseline only.

    The single-hole autocorrelation centred on ``baseline_m`` (detector frame, metres),
    normalised so the central value of a monochromatic splodge is 1.
    """
    ac = _hole_ac(float(flat_to_flat))
    out = np.zeros(shape)
    for lk, wk in zip(wavelengths, weights):
        lx, ly = fourier_lags(shape, pixel_scale_mas, lk)
        out += wk * _sample(ac, lx - baseline_m[0], ly - baseline_m[1])
    return out
