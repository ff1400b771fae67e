"""Noiseless NRM optics: matrix Fourier transform of the pupil straight onto the detector.

Conventions
-----------
- Detector frame: x = column, y = row, both 0-based; angles theta = (x - x_src) * scale_x
  and (y - y_src) * scale_y with the per-axis pixel scale (radians per pixel).
- Field of a pupil P with wavefront W (metres):
  ``E(theta) = sum_k int P_k(s) exp(2 pi i W_k(s) / lambda)
  exp(-2 pi i (x_k + s) . theta / lambda) d^2 s`` with hole centres x_k in the detector
  frame (:func:`ami3.instrument.detector_hole_centres`). With this sign a piston phi_n on
  hole n gives the visibility at spatial frequency +(x_n - x_m)/lambda the phase
  ``phi_m - phi_n``.
- Intensity per steradian ``I = |E|^2 / (lambda^2 * area)`` (area: the holes', or the
  CLEARP pupil's transmitting area) integrates to 1 over the whole plane, so every image
  below is a *fraction of the photons* entering the holes (or the full pupil).
- The image is computed on an oversampled grid (``oversample`` samples per pixel axis,
  with pixel centres on samples) padded by ``margin`` pixels; the intensity is band-limited
  well below that grid's Nyquist frequency, so pixel integration (multiplication of its
  spectrum by the pixel-box transfer sinc(f) sinc(f)), sub-pixel shifts (phase ramps) and
  extended-source convolutions are done exactly in the Fourier domain, then the result is
  sampled at the pixel centres (spectrum folding, which keeps the detector's aliasing).
- Intra-pixel sensitivity: the pixel's response across its area is the separable profile
  ``r(u) r(v)``, ``r(u) = (1 - a (2u)^2) / (1 - a/3)`` for u, v in [-1/2, 1/2] pixel from
  its centre (1 - a at the edges relative to the centre; mean 1, so a uniform source gives
  the same counts). The pixel transfer sinc(f) becomes the exact transform of r times the
  box (:func:`pixel_transfer`); ``a = 0`` is the plain box.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ami3.instrument import PIXEL_SCALE_MAS, RAD_PER_MAS, Mask
from ami3.simulate.pupil import FullPupil, Pupil, make_pupil

__all__ = [
    "MAS_TO_RAD", "OversampledImage", "field", "oversampled_psf", "pixelate", "psf",
    "pixel_spectrum", "pixel_transfer", "default_centre", "shift_ramp",
]

MAS_TO_RAD = RAD_PER_MAS


def default_centre(shape: tuple[int, int]) -> tuple[float, float]:
    """Nominal star position (x, y) pixels: (nx // 2, ny // 2), i.e. (40, 40) for SUB80."""
    return float(shape[1] // 2), float(shape[0] // 2)


def field(pupil: Pupil | FullPupil, wavelength: float, theta_x: np.ndarray,
          theta_y: np.ndarray) -> np.ndarray:
    """Complex field E (ny, nx), m^2, at angles ``theta_y`` (ny,) x ``theta_x`` (nx,) rad.

    A :class:`FullPupil` (CLEARP) is transformed cell by cell (:func:`full_field`).

    Separable matrix Fourier transform of one hole tile (real, as the hexagon is
    centrally symmetric), placed at every hole centre by a phase factor; the tile's pixel
    box is divided out (sinc), which removes the pixelisation of the drawn hexagon to
    first order. A per-hole tip/tilt shifts that hole's transform (one transform per
    hole); without tilts one transform serves all holes.
    """
    if isinstance(pupil, FullPupil):
        return full_field(pupil, wavelength, theta_x, theta_y)
    s = pupil.tile_coords
    dp = pupil.pitch
    u = np.asarray(theta_x, float) / wavelength
    v = np.asarray(theta_y, float) / wavelength
    r = pupil.flat_to_flat / 2.0
    k = 2j * np.pi
    phase = np.exp(k * pupil.pistons_nm * 1e-9 / wavelength)
    ex = np.exp(-k * np.outer(pupil.centres[:, 0], u))  # (nholes, nx)
    ey = np.exp(-k * np.outer(pupil.centres[:, 1], v))  # (nholes, ny)
    tile = pupil.tile * dp * dp
    if not np.any(pupil.tilts_nm):
        g = _tile_transform(tile, s, u, v, dp)
        return g * ((ey.T * phase) @ ex)
    # E = sum_k diag(ey_k) Ay_k T Ax_k^T diag(ex_k) phase_k: one (ny, n nh) @ (n nh, nx) product
    tx, ty = (pupil.tilts_nm * 1e-9 / (r * wavelength)).T
    left, right = [], []
    for h in range(pupil.n_holes):
        vh, uh = v - ty[h], u - tx[h]
        ay = np.exp(-k * np.outer(vh, s)) * (ey[h] / np.sinc(vh * dp))[:, None]
        left.append(ay @ tile)
        ax = np.exp(-k * np.outer(s, uh)) * (ex[h] * phase[h] / np.sinc(uh * dp))[None, :]
        right.append(ax)
    return np.concatenate(left, axis=1) @ np.concatenate(right, axis=0)


def full_field(pupil: FullPupil, wavelength: float, theta_x: np.ndarray,
               theta_y: np.ndarray) -> np.ndarray:
    """Complex field E (ny, nx), m^2, of the gridded full pupil: ``Ay (T e^{i phi}) Ax^T``.

    Complex separable matrix Fourier transform of the cell transmissions times the
    wavefront phase (the pupil is not centrally symmetric: struts); each cell's box is
    divided out (sinc), as for the NRM tile.
    """
    s = pupil.coords
    dp = pupil.pitch
    u = np.asarray(theta_x, float) / wavelength
    v = np.asarray(theta_y, float) / wavelength
    k = 2j * np.pi
    amp = pupil.transmission * dp * dp
    if np.any(pupil.pistons_nm) or np.any(pupil.tilts_nm):
        amp = amp * np.exp(k * pupil.wavefront_nm() * 1e-9 / wavelength)
    ay = np.exp(-k * np.outer(v, s)) / np.sinc(v * dp)[:, None]
    ax = np.exp(-k * np.outer(s, u)) / np.sinc(u * dp)[None, :]
    return (ay @ amp) @ ax


def _tile_transform(tile: np.ndarray, s: np.ndarray, u: np.ndarray, v: np.ndarray,
                    dp: float) -> np.ndarray:
    """Real transform (ny, nx) of a centrally symmetric tile: Cy T Cx^T - Sy T Sx^T."""
    ax, ay = 2.0 * np.pi * np.outer(u, s), 2.0 * np.pi * np.outer(v, s)
    cy, sy = np.cos(ay), np.sin(ay)
    g = (cy @ tile) @ np.cos(ax).T - (sy @ tile) @ np.sin(ax).T
    return g / np.outer(np.sinc(v * dp), np.sinc(u * dp))


@dataclass(frozen=True)
class OversampledImage:
    """An image on the padded oversampled grid.

    Attributes
    ----------
    data : (ny * os + 2 m os, nx * os + 2 m os) float
        Photon fraction per sample (intensity times the sample's solid angle).
    shape : (int, int)
        Detector shape (ny, nx) the grid belongs to.
    oversample, margin : int
        Samples per pixel axis; padding in pixels on every side.
    """

    data: np.ndarray
    shape: tuple[int, int]
    oversample: int
    margin: int

    @staticmethod
    def axis(n: int, oversample: int, margin: int) -> np.ndarray:
        """Sample positions (n_samples,) in detector pixels (pixel centres are integers)."""
        return (np.arange((n + 2 * margin) * oversample) - margin * oversample) / oversample


def oversampled_psf(
    pupil: Pupil | FullPupil, wavelengths: np.ndarray, weights: np.ndarray,
    position: tuple[float, float], *, pixel_scale: tuple[float, float] = PIXEL_SCALE_MAS,
    oversample: int = 4, shape: tuple[int, int] = (80, 80), margin: int = 8,
) -> OversampledImage:
    """Polychromatic PSF of a point source at ``position`` (x, y) pixels, oversampled.

    Parameters
    ----------
    wavelengths, weights : (nwl,) float
        Wavelengths (m) and photon weights (summing to the source's photon fraction).
    pixel_scale : (float, float)
        mas per pixel along x and y.
    """
    sx, sy = (p * MAS_TO_RAD for p in pixel_scale)
    tx = (OversampledImage.axis(shape[1], oversample, margin) - position[0]) * sx
    ty = (OversampledImage.axis(shape[0], oversample, margin) - position[1]) * sy
    norm_area = pupil.area
    out = np.zeros((len(ty), len(tx)))
    for wl, w in zip(np.asarray(wavelengths, float), np.asarray(weights, float), strict=True):
        e = field(pupil, wl, tx, ty)
        out += (w / (wl * wl * norm_area)) * (e.real**2 + e.imag**2)
    out *= sx * sy / oversample**2
    return OversampledImage(out, tuple(shape), oversample, margin)


def pixel_transfer(f: np.ndarray, edge_loss: float = 0.0) -> np.ndarray:
    """Transfer function of one pixel axis at ``f`` cycles per pixel: the transform of
    ``r(u) = (1 - a (2u)^2) / (1 - a/3)`` on [-1/2, 1/2] with ``a = edge_loss``."""
    f = np.asarray(f, float)
    if edge_loss == 0:
        return np.sinc(f)
    w = 2.0 * np.pi * f
    small = np.abs(w) < 0.1
    ws = np.where(small, 1.0, w)
    half = 0.5 * ws
    # int_{-1/2}^{1/2} u^2 cos(w u) du, and its Taylor series near w = 0
    second = 2.0 * (0.25 * np.sin(half) / ws + np.cos(half) / ws**2 - 2.0 * np.sin(half) / ws**3)
    second = np.where(small, 1.0 / 12.0 - w**2 / 160.0 + w**4 / 10752.0, second)
    return (np.sinc(f) - 4.0 * edge_loss * second) / (1.0 - edge_loss / 3.0)


def pixel_spectrum(image: OversampledImage, intrapixel_edge: float = 0.0) -> np.ndarray:
    """FFT of the oversampled image times the pixel transfer (:func:`pixel_transfer`, with
    intra-pixel edge loss ``intrapixel_edge``; 0 = uniform pixel); Nyquist bins zeroed."""
    spec = np.fft.fft2(image.data)
    ny, nx = spec.shape
    fy = np.fft.fftfreq(ny)
    fx = np.fft.fftfreq(nx)
    spec *= np.outer(pixel_transfer(fy * image.oversample, intrapixel_edge),
                     pixel_transfer(fx * image.oversample, intrapixel_edge))
    if ny % 2 == 0:
        spec[ny // 2, :] = 0.0
    if nx % 2 == 0:
        spec[:, nx // 2] = 0.0
    return spec


def shift_ramp(spectrum_shape: tuple[int, int], oversample: int, dx: float,
               dy: float) -> np.ndarray:
    """Phase ramp (ny_s, nx_s) that moves an oversampled image by (dx, dy) pixels."""
    fy = np.fft.fftfreq(spectrum_shape[0]) * oversample
    fx = np.fft.fftfreq(spectrum_shape[1]) * oversample
    return np.outer(np.exp(-2j * np.pi * fy * dy), np.exp(-2j * np.pi * fx * dx))


def pixelate(spectrum: np.ndarray, image: OversampledImage, shifts: np.ndarray | None = None,
             *, chunk: int = 16) -> np.ndarray:
    """Pixel-integrated images (nshift, ny, nx) from ``pixel_spectrum`` output.

    ``shifts`` (nshift, 2) pixels (dx, dy) moves the image by a band-limited (exact)
    sub-pixel shift; ``None`` means one unshifted image. Shifts must stay below
    ``image.margin`` pixels.
    """
    shifts = np.zeros((1, 2)) if shifts is None else np.asarray(shifts, float).reshape(-1, 2)
    os_, m = image.oversample, image.margin
    ny, nx = spectrum.shape
    my, mx = ny // os_, nx // os_
    fy = np.fft.fftfreq(ny) * os_
    fx = np.fft.fftfreq(nx) * os_
    out = np.empty((len(shifts), image.shape[0], image.shape[1]))
    for start in range(0, len(shifts), chunk):
        sh = shifts[start:start + chunk]
        ramp_y = np.exp(-2j * np.pi * np.outer(sh[:, 1], fy))  # (c, ny)
        ramp_x = np.exp(-2j * np.pi * np.outer(sh[:, 0], fx))  # (c, nx)
        spec = spectrum[None] * ramp_y[:, :, None] * ramp_x[:, None, :]
        folded = spec.reshape(len(sh), os_, my, os_, mx).sum(axis=(1, 3))
        img = np.fft.ifft2(folded).real
        out[start:start + len(sh)] = img[:, m:m + image.shape[0], m:m + image.shape[1]]
    return out


def psf(
    wavelengths: np.ndarray, weights: np.ndarray, offset: tuple[float, float] = (0.0, 0.0),
    pixel_scale: tuple[float, float] = PIXEL_SCALE_MAS, oversample: int = 4,
    shape: tuple[int, int] = (80, 80), mask: Mask | None = None,
    pistons: np.ndarray | None = None, *, tilts: np.ndarray | None = None,
    rotation_deg: float = 0.0, pupil_samples: int = 64,
) -> np.ndarray:
    """Noiseless pixel-integrated PSF (ny, nx): fraction of the photons in each pixel.

    Parameters
    ----------
    wavelengths, weights : (nwl,) float
        Metres and photon weights (e.g. ``get_filter("F480M").transmission(11)``).
    offset : (dx, dy) float, pixels
        Source position relative to :func:`default_centre` of ``shape``.
    pixel_scale : (float, float), mas/pixel
    oversample : int
        Samples per pixel axis of the intermediate grid (>= 2; 4 is plenty).
    mask : Mask, optional
        NRM geometry (V2-V3 frame); default the NIRISS mask with 0.82 m holes.
    pistons, tilts : (nholes,), (nholes, 2) float, nm, optional
        Per-hole piston and tip/tilt (see :mod:`ami3.simulate.pupil`).

    Notes
    -----
    No reference rows are blanked here; :func:`ami3.simulate.simulate_exposure` does it.
    """
    pupil = make_pupil(mask, rotation_deg=rotation_deg, pistons_nm=pistons, tilts_nm=tilts,
                       samples=pupil_samples)
    cx, cy = default_centre(shape)
    img = oversampled_psf(pupil, wavelengths, weights, (cx + offset[0], cy + offset[1]),
                          pixel_scale=pixel_scale, oversample=oversample, shape=shape)
    return pixelate(pixel_spectrum(img), img)[0]
