"""An extraction's response to off-centre point sources: the maps its products carry.

Every ami3 extraction is linear in the image once its window (or fit basis) is placed at
the centre c it found: baseline b's coefficient is z_b = sum_x K_b(x) I(x) and the flux
term z_0 = sum_x K_0(x) I(x), for real kernels K (the windowed transform at the splodge,
the windowed matched filter of a grid method, or a row of the fringe fit's projection).
A unit point source at offset d from c gives z(d) = sum_x K(x) PSF(x - c - d): a
cross-correlation of each kernel with the model point source, evaluated for every integer
offset |d| <= ``RESPONSE_REACH`` at once by FFT on a grid padded by ``PAD`` pixels (no
wrap: the reach is below the padding). The maps

    rho_b(d) = z_b(d) / z_b(0) exp(+2 pi i k_b . d),   gain(d) = z_0(d) / z_0(0)

hold what the extraction does to a companion beyond its position's phase (window or
envelope weighting, band smearing, leakage between splodges): smooth in d, so a model
interpolates them (``ami3.modelling.response.ProductResponse``). With them go the
centring window's flux and first moment, which place c on a scene (its windowed
photocentre). They are exact for the model point source (no aberrations); written as the
AMI3_RESPONSE table (``ami3.datamodels.observables.response_table``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import scipy.fft

from ami3.core.splodges import SplodgeGeometry, model_point_source

#: Pixels of padding around the cut for the point source the maps are made from (and the
#: fringe basis, whose Fourier shift wraps there).
PAD = 24
#: Largest offset (pixels, each axis) of a source from the centre in the maps: 1.5 arcsec
#: in F480M, beyond ``ami3 fit``'s default search radius (1.2 lambda / hole: 1.45 arcsec);
#: a model sees nothing outside the maps. Below PAD.
RESPONSE_REACH = PAD - 1
#: Band samples of the padded point source behind the Fourier methods' maps: rho and gain
#: are ratios, and 11 samples move them by < 1e-4 from 41 (F480M, whole reach).
RESPONSE_WAVELENGTHS = 11
#: Kernels transformed at a time (keeps the temporaries near 2 MB).
_FFT_BLOCK = 8


@dataclass(frozen=True)
class ResponseMaps:
    """An extraction's response to a unit point source at detector offsets d from its
    centre, on the grid ``offsets`` (n,) pixels of both axes (rows: dy, columns: dx).

    rho : (21, n, n) complex, baseline coefficient over its value at d = 0 with the phase
    of the source's position, exp(-2 pi i k_b . d), taken out; gain : (n, n), flux
    coefficient over its value at 0; centring_gain (n, n) and moment (2, n, n) pixels:
    the centring window's flux and first moment about the centre of the same source,
    over the on-axis windowed flux; smooth_px : radius (pixels) beyond which the maps vary
    within a pixel, so that interpolating them is unreliable (None: nowhere).
    """

    offsets: np.ndarray
    rho: np.ndarray
    gain: np.ndarray
    centring_gain: np.ndarray
    moment: np.ndarray
    smooth_px: float | None = None


def padded_shape(shape: tuple[int, int]) -> tuple[int, int]:
    """Shape of the padded grid around a cut of ``shape``: n + 2 PAD, made odd (+ 1 for
    even n) so that a Fourier shift of a real image stays real."""
    return tuple(n + 2 * PAD + 1 - n % 2 for n in shape)


def grid_shift(n_big: int, n: int, c: float) -> float:
    """Shift (pixels) on the odd padded grid that puts its centred image at ``c`` pixels
    from the centre of a cut of ``n`` (half a pixel off for even ``n``)."""
    return c - (n_big - n - 2 * PAD) / 2


def padded_point_source(geom: SplodgeGeometry, *, n_wavelengths: int = RESPONSE_WAVELENGTHS
                        ) -> np.ndarray:
    """The pixel-integrated model point source (Ny, Nx) on the padded grid of ``geom``'s
    cut, centred on it (``ami3.core.splodges.model_point_source``; cached there)."""
    return model_point_source(replace(geom, shape=padded_shape(geom.shape)),
                              n_wavelengths=n_wavelengths)


def response_maps(psf: np.ndarray, kernels: np.ndarray, window: np.ndarray,
                  centre: tuple[float, float], freq: np.ndarray, *,
                  reach: int = RESPONSE_REACH) -> ResponseMaps:
    """Response maps of a linear extraction placed at ``centre`` (cx, cy) pixels from the
    cut's centre.

    psf : (Ny, Nx) unit point source centred on the padded grid (:func:`padded_shape`);
    kernels : (1 + 2 nbl, ny, nx) real: the flux kernel, then the real parts and the
    imaginary parts of the nbl baseline kernels; window : (ny, nx) the centring window,
    centred at ``centre``; freq : (nbl, 2) cycles/pixel, the splodge centres k_b.
    Costs 2 (2 nbl + 4) float64 FFTs of the padded grid (~28 ms on one core for 69 x 69
    cuts); float64, so the stored float32 maps round the same way on any machine.
    """
    ny, nx = window.shape
    nby, nbx = psf.shape
    nbl = (len(kernels) - 1) // 2
    cx, cy = centre
    # the point source moved to the centre: a band-limited shift of the periodic grid
    ky, kx = np.fft.fftfreq(nby)[:, None], np.fft.rfftfreq(nbx)[None, :]
    psf_ft = scipy.fft.rfft2(psf, workers=1) * np.exp(
        -2j * np.pi * (ky * grid_shift(nby, ny, cy) + kx * grid_shift(nbx, nx, cx)))
    x = np.arange(nx) - (nx - 1) / 2.0 - cx
    y = np.arange(ny) - (ny - 1) / 2.0 - cy
    kernels = np.concatenate([kernels, [window, window * x[None, :], window * y[:, None]]])
    d = np.arange(-reach, reach + 1)
    r = np.empty((len(kernels), d.size, d.size))  # r[k, i, j]: source at (d[j], d[i])
    pad = np.zeros((_FFT_BLOCK, nby, nbx))
    for k0 in range(0, len(kernels), _FFT_BLOCK):  # a few at a time: small temporaries
        block = kernels[k0:k0 + _FFT_BLOCK]
        # sum_x k(x) PSF(x - d) over the cut, which sits at [PAD, PAD + n) of the padded
        # grid: a cross-correlation, by FFT
        pad[:len(block), PAD:PAD + ny, PAD:PAD + nx] = block
        spec = np.conj(scipy.fft.rfft2(pad[:len(block)], workers=1))
        spec *= psf_ft
        corr = scipy.fft.irfft2(spec, s=(nby, nbx), workers=1)
        r[k0:k0 + len(block)] = corr[:, (-d) % nby][:, :, (-d) % nbx]
    z = r[1:1 + nbl] + 1j * r[1 + nbl:1 + 2 * nbl]
    ramp = (np.exp(2j * np.pi * freq[:, 1, None, None] * d[None, :, None])
            * np.exp(2j * np.pi * freq[:, 0, None, None] * d[None, None, :]))
    o = reach
    w = r[1 + 2 * nbl:]
    rho, gain, cgain = z / z[:, o, o][:, None, None] * ramp, r[0] / r[0, o, o], w[0] / w[0, o, o]
    rho[:, o, o], gain[o, o], cgain[o, o] = 1.0, 1.0, 1.0  # not 1 + 1e-22 i: round-off
    return ResponseMaps(d.astype(float), rho, gain, cgain, w[1:] / w[0, o, o])
