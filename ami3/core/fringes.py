"""Image-plane fringe fitting: a noise-weighted linear fit of the exact fringe basis.

A point source behind the mask, at unit visibility on every baseline, gives the image

    I(x) = N [E(x) + sum_b (Re V_b C_b(x) + Im V_b S_b(x))],

band-averaged and integrated over each pixel, where E = 7 H^2 is the hole envelope
(H the exact hexagon transform, ``ami3.core.mtf.hexagon_transform``) and C_b = 2 H^2
cos(2 pi k_b . x), S_b = -2 H^2 sin(2 pi k_b . x) the fringes of baseline b at its
polychromatic frequency k_b = (x_n - x_m) s / lambda. A scene's image is a linear
combination of these 43 images, plus two envelope-gradient images that absorb each
integration's sub-pixel pointing jitter; their coefficients come from one weighted
least-squares projection per exposure, ``theta = P x``, so an integration costs a
(45, npix) matrix product. V_b = (theta_Cb + i theta_Sb) / theta_E has the same sign
convention as the Fourier extraction (``ami3.core.splodges``): a point source at the
basis centre gives V = 1 exactly, whatever its flux.

The basis is evaluated once per (geometry, filter) at the cut's centre on a grid padded
by ``PAD`` pixels, and moved to each exposure's sub-pixel centre by a Fourier shift: the
pixel-integrated images are band-limited (the MTF support, inside the Nyquist frequency
for the Nyquist-sampled filters), so the shift is exact up to the light beyond the padded
grid. Weights are 1 / (a N psf + b), the photon + read noise of each pixel, with a and b
fitted to the residuals of an unweighted fit of the first integrations: the fit is then
the minimum-variance unbiased linear estimator, reaching the Cramér-Rao bound of the
pixel-level Poisson + Gaussian likelihood (where the Fourier methods lose the read noise
of the pixels their window keeps and the photons of those it rejects).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ami3.core.mtf import MAS, hexagon_transform
from ami3.core.splodges import MODEL_WAVELENGTHS, SplodgeGeometry
from ami3.instrument import baseline_pairs, get_filter

#: Pixels of padding around the cut for the centred basis (its Fourier shift wraps there).
PAD = 24
#: Gauss-Legendre nodes per pixel axis for the pixel-box integral (as the model PSF).
_NODES = 4
#: Pixel rows of the basis evaluated at a time (memory: ~4 MB of node grids).
_BLOCK = 16
#: Parameter layout of the fit: envelope, 21 cosine, 21 sine, 2 envelope gradients.
N_BASELINES = 21
COS = slice(1, 1 + N_BASELINES)
SIN = slice(1 + N_BASELINES, 1 + 2 * N_BASELINES)
TILT = slice(1 + 2 * N_BASELINES, 3 + 2 * N_BASELINES)
N_PARAMS = 3 + 2 * N_BASELINES


def _key(geom: SplodgeGeometry) -> tuple:
    return (tuple(geom.shape), tuple(geom.pixel_scale), geom.filter_name,
            float(geom.flat_to_flat), float(geom.rotation_deg),
            tuple(map(tuple, np.round(geom.holes, 12))))


def centred_basis(geom: SplodgeGeometry, *, n_wavelengths: int = MODEL_WAVELENGTHS
                  ) -> np.ndarray:
    """Fringe basis (43, Ny, Nx) centred on a padded grid's centre (N = n + 2 PAD, + 1
    for even n).

    Rows: E, C_1..C_21, S_1..S_21 (see the module docstring), in units of the fraction of
    a unit point source's light per pixel (E + sum C_b is the model PSF,
    ``ami3.core.splodges.model_point_source``). Cached; read-only.
    """
    return _centred_basis(*_key(geom), int(n_wavelengths))


@lru_cache(maxsize=8)
def _centred_basis(shape, pixel_scale, filter_name, flat_to_flat, rotation_deg, holes,
                   n_wavelengths) -> np.ndarray:
    ny, nx = (n + 2 * PAD + 1 - n % 2 for n in shape)  # odd, so the shift stays real
    t, wq = np.polynomial.legendre.leggauss(_NODES)
    t, wq = t / 2.0, wq / 2.0
    q = len(t)
    top = (ny + 1) // 2  # pixel rows down to the centre one; the rest follow by symmetry
    x = ((np.arange(nx) - (nx - 1) / 2.0)[:, None] + t).ravel()
    sx, sy = (p * MAS for p in pixel_scale)
    h = np.asarray(holes)
    pairs = np.array(baseline_pairs(len(h)))
    d = h[pairs[:, 1]] - h[pairs[:, 0]]  # (21, 2) m, as splodges.detector_frequencies
    wl, wt = get_filter(filter_name).transmission(n_wavelengths)
    scale = sx * sy / (len(h) * np.sqrt(3.0) / 2.0 * flat_to_flat**2)
    upper = np.empty((1 + 2 * len(d), top, nx))
    for r0 in range(0, top, _BLOCK):  # blocks of pixel rows keep the node grids small
        rows = np.arange(r0, min(r0 + _BLOCK, top))
        y = ((rows - (ny - 1) / 2.0)[:, None] + t).ravel()
        env = np.zeros((len(y), len(x)))
        fringe = np.zeros((len(d), len(y), len(x)), dtype=np.complex64)
        tmp = np.empty(fringe.shape[1:], dtype=np.complex64)
        for lk, wk in zip(wl, wt, strict=True):
            ux, uy = x * sx / lk, y * sy / lk
            h2 = hexagon_transform(ux[None, :], uy[:, None], flat_to_flat, rotation_deg) ** 2
            h2 *= wk / (lk * lk)
            env += h2
            h2 = h2.astype(np.float32)
            ex = np.exp(2j * np.pi * np.outer(d[:, 0], ux)).astype(np.complex64)
            ey = np.exp(2j * np.pi * np.outer(d[:, 1], uy)).astype(np.complex64)
            for b in range(len(d)):  # in place: H^2 e^{2 pi i d_b . u}, separable in x, y
                np.multiply(h2, ey[b][:, None], out=tmp)
                tmp *= ex[b][None, :]
                fringe[b] += tmp

        def pixels(a: np.ndarray, n: int = len(rows)) -> np.ndarray:
            return np.einsum("...iajb,a,b->...ij", a.reshape(a.shape[:-2] + (n, q, nx, q)),
                             wq, wq)

        upper[0, rows] = len(h) * pixels(env) * scale
        upper[1:1 + len(d), rows] = 2.0 * pixels(np.ascontiguousarray(fringe.real)) * scale
        upper[1 + len(d):, rows] = -2.0 * pixels(np.ascontiguousarray(fringe.imag)) * scale
    # E and C are even, S is odd (H(-u) = H(u)): the lower rows are the upper ones reversed
    sign = np.r_[np.ones(1 + len(d)), -np.ones(len(d))][:, None, None]
    lower = sign * upper[:, : ny - top][:, ::-1, ::-1]
    out = np.ascontiguousarray(np.concatenate([upper, lower], axis=1))
    out.setflags(write=False)
    return out


def shifted_basis(geom: SplodgeGeometry, centre: tuple[float, float], *,
                  n_wavelengths: int = MODEL_WAVELENGTHS) -> np.ndarray:
    """Fit basis (45, ny, nx) for a PSF centred at ``centre`` (cx, cy), pixels from the
    cut's centre: the 43 images of :func:`centred_basis` moved there by a Fourier shift
    and cut to the image, then the two envelope gradients dE(x - c)/dcx, dE(x - c)/dcy
    (per pixel of shift): a source at c + delta has tilt coefficients delta theta_E."""
    return _shifted_basis(_key(geom), int(n_wavelengths),
                          round(float(centre[0]), 6), round(float(centre[1]), 6))


def _shift_matrices(n_big: int, n_out: int, shift: float) -> tuple[np.ndarray, np.ndarray]:
    """Band-limited (periodic, odd ``n_big``) sub-pixel shift of a 1-D signal by ``shift``
    samples, kept on the ``n_out`` samples from index PAD: (n_out, n_big) matrices for the
    shifted signal and for its derivative with respect to the shift."""
    k = np.fft.fftfreq(n_big)
    f = np.exp(-2j * np.pi * np.outer(k, np.arange(n_big)))  # forward DFT
    inv = np.exp(2j * np.pi * np.outer(np.arange(PAD, PAD + n_out), k)) / n_big
    ramp = np.exp(-2j * np.pi * k * shift)
    return ((inv * ramp) @ f).real, ((inv * (-2j * np.pi * k * ramp)) @ f).real


@lru_cache(maxsize=8)
def _shifted_basis(key, n_wavelengths, cx, cy) -> np.ndarray:
    big = _centred_basis(*key, n_wavelengths)
    (ny, nx), (nby, nbx) = key[0], big.shape[1:]
    # the padded grid is odd: its centre sits half a pixel off an even cut's centre
    ay, dy = _shift_matrices(nby, ny, cy - (nby - ny - 2 * PAD) / 2)
    ax, dx = _shift_matrices(nbx, nx, cx - (nbx - nx - 2 * PAD) / 2)
    moved = ay @ big @ ax.T
    grad = np.stack([ay @ big[0] @ dx.T, dy @ big[0] @ ax.T])  # d/dc of E(x - c)
    out = np.concatenate([moved, grad])
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class NoiseModel:
    """Pixel variance a * mean image + b (image units^2): a ~ 1 / conversion (photons),
    b ~ read-noise variance."""

    a: float
    b: float

    def variance(self, model_image: np.ndarray) -> np.ndarray:
        """Variance (ny, nx) of each pixel given the noiseless image (ny, nx), floored."""
        v = self.a * np.clip(model_image, 0.0, None) + self.b
        return np.maximum(v, 1e-12 * max(float(np.max(v)), 1e-300))


def projection(basis: np.ndarray, variance: np.ndarray | None = None) -> np.ndarray:
    """Weighted least-squares operator P (npar, npix): theta = P x for images x (npix,).

    basis : (npar, ny, nx); variance : (ny, nx) or None (unweighted).
    """
    j = basis.reshape(len(basis), -1)
    w = np.ones(j.shape[1]) if variance is None else 1.0 / variance.ravel()
    jw = j * w
    return np.linalg.solve(jw @ j.T, jw)


def fit_noise(images: np.ndarray, basis: np.ndarray) -> tuple[NoiseModel, np.ndarray]:
    """Noise model from the residuals of an unweighted fit of ``images`` (n, ny, nx).

    Returns the NoiseModel and the mean fitted image (ny, nx). The residual variance of
    each pixel over the images (scaled for the fitted parameters) is regressed on the
    mean fitted image: var = a model + b, a, b >= 0.
    """
    n = images.shape[0]
    j = basis.reshape(len(basis), -1)
    x = images.reshape(n, -1)
    theta = x @ projection(basis).T
    fit = theta @ j
    resid = x - fit
    dof = max(1.0 - len(basis) / j.shape[1], 0.5)
    var = (resid**2).mean(axis=0) / dof
    model = fit.mean(axis=0)
    design = np.stack([np.clip(model, 0.0, None), np.ones_like(model)], axis=1)
    coef, *_ = np.linalg.lstsq(design, var, rcond=None)
    a, b = float(coef[0]), float(coef[1])
    if a < 0:
        a, b = 0.0, float(var.mean())
    if b < 0:
        a, b = float(np.dot(design[:, 0], var) / np.dot(design[:, 0], design[:, 0])), 0.0
    return NoiseModel(a, b), model.reshape(images.shape[1:])


#: Integrations whose fit residuals give an exposure's noise model.
NOISE_SAMPLE = 64
#: Pixel noise below this fraction of the peak counts as no noise (a noiseless simulation,
#: where the residuals are the basis's own ~1e-6 error): such images are fitted unweighted.
NOISELESS = 1e-5


@dataclass(frozen=True)
class FringeOperator:
    """One exposure's fit: theta (B, 45) = images (B, npix) @ operator.T.

    centre : (cx, cy) pixels from the cut's centre where the basis sits; operator :
    (45, npix); cov : (45, 45) covariance of theta for one integration under the noise
    model (image units^2; zeros for noiseless images); noise : the NoiseModel (None for
    noiseless images); read_ratio : the weights' b / (a F) (F the source's flux), i.e.
    pixel variance proportional to (PSF fraction in the pixel + read_ratio); None when
    the weights are uniform.
    """

    centre: tuple[float, float]
    operator: np.ndarray
    cov: np.ndarray
    noise: NoiseModel | None
    read_ratio: float | None


def fringe_operator(geom: SplodgeGeometry, centre: tuple[float, float],
                    sample: np.ndarray, *, weighted: bool = True) -> FringeOperator:
    """The exposure's fit operator, noise-weighted from a ``sample`` (n, ny, nx) of its
    (NaN-free) integrations, or unweighted (its noise model still gives ``cov``)."""
    basis = shifted_basis(geom, centre)
    noise, model = fit_noise(sample, basis)
    peak = float(np.max(model))
    if peak <= 0 or noise.variance(np.full(1, peak))[0] < (NOISELESS * peak) ** 2:
        p = projection(basis)
        return FringeOperator(tuple(centre), p, np.zeros((len(p), len(p))), None, None)
    var = noise.variance(model)
    p = projection(basis, var if weighted else None)
    ratio = None
    if weighted:
        flux = model.sum() / (basis[0] + basis[COS].sum(axis=0)).sum()
        ratio = noise.b / (noise.a * flux) if noise.a > 0 else float("inf")
    return FringeOperator(tuple(centre), p, (p * var.ravel()) @ p.T, noise, ratio)
