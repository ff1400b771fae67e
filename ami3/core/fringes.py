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

That plain fit attenuates companions: a companion's fringes carry the hole envelope
centred on the companion, which the star-centred basis does not hold, so their
projection leaks into the envelope and neighbouring baselines (noiseless binaries at
150-300 mas missed the analytic binary model by 4-50x a 1e-3 tolerance). With
``reach`` > 0 the flux and visibility rows are instead the minimum-variance linear
estimator that is unbiased for the basis *and* exact, like an ideal Fourier sample of the
sky (flux 1, V_b = exp(-2 pi i k_b . d)), for point sources at every integer offset d
within ``reach`` pixels
(:func:`faithful_projection`); between those offsets the band-limited images interpolate
it. Six pixels (~390 mas in F480M) cost 9 % in closure-phase noise under 19 e- of read
noise (0.92 of the DFT's instead of 0.84) and nothing in the photon limit. Beyond the
reach nothing pins the response, which then varies within a pixel, so the AMI3_RESPONSE
maps, exact at integer offsets and interpolated between them, model a companion there
only roughly (closure phases of noiseless dmag-4 binaries 8-15x the check-2 tolerance
off at 450-1200 mas for reach 6, where the plain fit's maps stay within it); already
at 380 mas, where a map cell has corners beyond the reach, 2-3x. The products record
where the maps hold (card SMOOTHR: the reach less 1 pixel) and ``ami3 fit`` warns when
its search goes beyond. Hence off by default.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.linalg

from ami3.core.mtf import MAS
from ami3.core.response import PAD, grid_shift, padded_shape
from ami3.core.splodges import (
    MODEL_WAVELENGTHS,
    SplodgeGeometry,
    band_envelope,
    band_interpolation,
    chebyshev_weights,
    grid_reach,
    node_phasors,
    phase_nodes,
    pixel_nodes,
    pixel_sum,
    psf_norm,
)
from ami3.instrument import baseline_pairs, get_filter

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
    # Fringe b, sum_k wt_k / l_k^2 H_k^2 e^{2 pi i d_b . u_k} over the band samples k, is
    # sum_j H_j^2 G_bj with the envelope at a few band nodes j (splodges.band_interpolation:
    # H_k^2 = sum_j w_jk H_j^2) and G_bj(y, x) = sum_k c_jk ey_bk(y) ex_bk(x) a matrix
    # product (c_jk = w_jk wt_k / l_k^2), ex_bk itself interpolated in 1/lambda from its
    # value at r_b nodes (splodges.phase_nodes: within 1e-12)
    ny, nx = padded_shape(shape)  # odd, so the shift stays real
    top = (ny + 1) // 2  # pixel rows down to the centre one; the rest follow by symmetry
    x, wq = pixel_nodes(nx)
    y_all, _ = pixel_nodes(ny)
    q = len(wq)
    h = np.asarray(holes)
    pairs = np.array(baseline_pairs(len(h)))
    d = h[pairs[:, 1]] - h[pairs[:, 0]]  # (21, 2) m, as splodges.detector_frequencies
    wl, wt = get_filter(filter_name).transmission(n_wavelengths)
    lam, weights = band_interpolation(wl, grid_reach(x, y_all[: top * q], pixel_scale),
                                      flat_to_flat)
    c = weights * (wt / wl**2)  # (K, n)
    sx, sy = (p * MAS for p in pixel_scale)
    ey = node_phasors(d[:, 1, None] * sy / wl, ny)  # (21, n, ny q)
    factors = []  # per baseline: (n, K r) weights, (r, nx q) phasors in x at r nodes
    for dx in d[:, 0]:
        rho = np.pi * abs(dx) * sx * np.abs(x).max() * (1 / wl.min() - 1 / wl.max())
        k_nodes, w_x = chebyshev_weights(1.0 / wl, phase_nodes(rho, 1e-12))
        left = (c[:, :, None] * w_x.T[None]).transpose(1, 0, 2).reshape(len(wl), -1)
        factors.append((left.astype(complex), node_phasors(dx * sx * k_nodes, nx)))
    scale = psf_norm(pixel_scale, len(h), flat_to_flat)
    upper = np.empty((1 + 2 * len(d), top, nx))
    for r0 in range(0, top, _BLOCK):  # blocks of pixel rows keep the node grids small
        rows = np.arange(r0, min(r0 + _BLOCK, top))
        ys = slice(rows[0] * q, (rows[-1] + 1) * q)
        h2 = band_envelope(x, y_all[ys], pixel_scale, flat_to_flat, rotation_deg, lam)
        upper[0, rows] = len(h) * scale * pixel_sum(np.tensordot(c.sum(axis=1), h2, 1), wq)
        h2 = np.ascontiguousarray(h2.transpose(1, 0, 2))  # (rows q, K, nx q)
        for b, (left, ex) in enumerate(factors):
            g = (ey[b, :, ys].T @ left).reshape(-1, len(ex)) @ ex
            g = g.reshape(h2.shape)  # G_bj (rows q, K, nx q)
            upper[1 + b, rows] = 2.0 * scale * pixel_sum(
                np.einsum("yjx,yjx->yx", g.real, h2), wq)
            upper[1 + len(d) + b, rows] = -2.0 * scale * pixel_sum(
                np.einsum("yjx,yjx->yx", g.imag, h2), wq)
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
    (per pixel of shift), which take up each integration's jitter."""
    return _shifted_basis(_key(geom), int(n_wavelengths),
                          round(float(centre[0]), 6), round(float(centre[1]), 6))[:N_PARAMS]


def psf_gradient(geom: SplodgeGeometry, centre: tuple[float, float], *,
                 n_wavelengths: int = MODEL_WAVELENGTHS) -> np.ndarray:
    """Gradients (2, ny, nx) dI(x - c)/dcx, dI(x - c)/dcy of the point-source image
    I = E + sum C_b at ``centre``: the image change of a point source moved by a pixel."""
    return _shifted_basis(_key(geom), int(n_wavelengths),
                          round(float(centre[0]), 6), round(float(centre[1]), 6))[N_PARAMS:]


def _shift_matrices(n_big: int, n_out: int, shift: float) -> tuple[np.ndarray, np.ndarray]:
    """Band-limited (periodic, odd ``n_big``) sub-pixel shift of a 1-D signal by ``shift``
    samples, kept on the ``n_out`` samples from index PAD: (n_out, n_big) matrices for the
    shifted signal and for its derivative with respect to the shift."""
    k = np.fft.fftfreq(n_big)
    f = np.exp(-2j * np.pi * np.outer(k, np.arange(n_big)))  # forward DFT
    inv = np.exp(2j * np.pi * np.outer(np.arange(PAD, PAD + n_out), k)) / n_big
    ramp = np.exp(-2j * np.pi * k * shift)
    return ((inv * ramp) @ f).real, ((inv * (-2j * np.pi * k * ramp)) @ f).real


def _point_source(basis: np.ndarray) -> np.ndarray:
    """The unit point-source image (..., ny, nx) of a basis (43+, ...): E + sum C_b."""
    return basis[0] + basis[COS].sum(axis=0)


def centred_point_source(geom: SplodgeGeometry, *, n_wavelengths: int = MODEL_WAVELENGTHS
                         ) -> np.ndarray:
    """The unit point-source image E + sum C_b (Ny, Nx) of :func:`centred_basis`."""
    return _point_source(centred_basis(geom, n_wavelengths=n_wavelengths))


@lru_cache(maxsize=8)
def _shifted_basis(key, n_wavelengths, cx, cy) -> np.ndarray:
    big = _centred_basis(*key, n_wavelengths)
    (ny, nx), (nby, nbx) = key[0], big.shape[1:]
    ay, dy = _shift_matrices(nby, ny, grid_shift(nby, ny, cy))
    ax, dx = _shift_matrices(nbx, nx, grid_shift(nbx, nx, cx))
    moved = ay @ big @ ax.T
    psf = _point_source(big)
    grad = [ay @ m @ dx.T for m in (big[0], psf)] + [dy @ m @ ax.T for m in (big[0], psf)]
    # the basis (envelope gradients: d/dc of E(x - c)), then the point source's gradients
    out = np.concatenate([moved, np.stack([grad[0], grad[2], grad[1], grad[3]])])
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


def fit_noise(images: np.ndarray, basis: np.ndarray, p: np.ndarray | None = None
              ) -> tuple[NoiseModel, np.ndarray]:
    """Noise model from the residuals of an unweighted fit of ``images`` (n, ny, nx)
    (``p``: the unweighted ``projection(basis)``, when already at hand).

    Returns the NoiseModel and the mean fitted image (ny, nx). The residual variance of
    each pixel over the images (about its mean residual for n >= 2, so that a fixed model
    mismatch is not taken for noise) is regressed on its exact expectation under
    var = a model + b, a, b >= 0: with H = J^T P the fit's hat matrix, a residual's
    variance is sum_j (I - H)_ij^2 var_j = var_i (1 - 2 H_ii) + j_i^T (P diag(var) P^T) j_i
    (the bright pixels' high leverage would otherwise bias ``a`` low by 10-25 %).
    """
    n = images.shape[0]
    j = basis.reshape(len(basis), -1)
    x = images.reshape(n, -1)
    p = projection(basis) if p is None else p
    fit = (x @ p.T) @ j
    resid = x - fit
    var = resid.var(axis=0, ddof=1) if n >= 2 else resid[0] ** 2
    model = fit.mean(axis=0)
    lev = np.einsum("ki,ki->i", j, p)

    def expected(v: np.ndarray) -> np.ndarray:  # E[resid^2] (npix,) for pixel variance v
        return v * (1.0 - 2.0 * lev) + np.sum(((p * v) @ p.T @ j) * j, axis=0)

    design = np.stack([expected(np.clip(model, 0.0, None)), expected(np.ones_like(model))],
                      axis=1)
    coef, *_ = np.linalg.lstsq(design, var, rcond=None)
    a, b = float(coef[0]), float(coef[1])
    if a < 0:
        a, b = 0.0, float(np.dot(design[:, 1], var) / np.dot(design[:, 1], design[:, 1]))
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
    #: (2, 2): a point source moved by delta (pixels) gets tilt coefficients
    #: theta_E (tilt_gain @ delta); the envelope gradients see only part of the move
    tilt_gain: np.ndarray


#: Pixels inside a fit's reach where its response maps stop being reliable: a bilinear
#: cell needs its four integer corners inside the reach (the maps of a reach-6 fit miss by
#: 0.2-0.8x the check-2 tolerance at <= 360 mas, 1.9-3.4x at 380 mas, 8-15x beyond).
SMOOTH_MARGIN = 1.0


def smooth_reach(reach: float) -> float | None:
    """Radius (pixels) within which the maps of a fit with ``reach`` can be interpolated
    (None: everywhere, the plain fit)."""
    return max(reach - SMOOTH_MARGIN, 0.0) if reach > 0 else None


def reach_offsets(reach: float) -> np.ndarray:
    """Integer pixel offsets (m, 2) (dx, dy) with 0 < |d| <= ``reach``, row by row."""
    r = int(np.floor(reach))
    g = np.arange(-r, r + 1)
    d = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)  # (dx, dy)
    keep = (np.sum(d * d, axis=1) <= reach * reach + 1e-9) & np.any(d != 0, axis=1)
    return d[keep].astype(float)


def moved_point_sources(geom: SplodgeGeometry, centre: tuple[float, float],
                        offsets: np.ndarray, *, n_wavelengths: int = MODEL_WAVELENGTHS
                        ) -> np.ndarray:
    """Unit point-source images (m, ny, nx) at ``centre`` + each integer ``offsets`` (m, 2)
    pixels (|d| <= PAD): the padded basis's point source moved to ``centre`` by a
    band-limited shift (as :func:`shifted_basis`), then cut where each source sits."""
    big = centred_point_source(geom, n_wavelengths=n_wavelengths)
    (ny, nx), (nby, nbx) = geom.shape, big.shape
    # rows/columns from PAD on, once round the periodic grid: the cut of a source moved a
    # further integer d starts d earlier (f_{c+d}(g) = f_c(g - d))
    ay = _shift_matrices(nby, nby, grid_shift(nby, ny, centre[1]))[0]
    ax = _shift_matrices(nbx, nbx, grid_shift(nbx, nx, centre[0]))[0]
    moved = ay @ big @ ax.T
    o = offsets.astype(int)
    return np.stack([moved[np.ix_((np.arange(ny) - dy) % nby, (np.arange(nx) - dx) % nbx)]
                     for dx, dy in o])


def faithful_projection(basis: np.ndarray, moved: np.ndarray, offsets: np.ndarray,
                        freq: np.ndarray, variance: np.ndarray | None = None) -> np.ndarray:
    """Rows E, C_b, S_b (43, npix) of the minimum-variance linear estimator that is
    unbiased for the basis (as the least-squares fit) and also exact for point sources
    moved by ``offsets`` (m, 2) pixels (images ``moved`` (m, ny, nx)): flux 1 and
    V_b = exp(-2 pi i k_b . d), ``freq`` (21, 2) = k_b cycles/pixel, what an ideal Fourier
    sample of the sky gives. Without these constraints a companion's fringes, whose
    envelope sits at the companion, leak into the fit's envelope-centred terms.

    With pixel weights w = 1 / variance (or 1) and S = [basis, moved] the constraint
    images (npix, ncons), the estimator is T (S^T w S)^-1 S^T w, T the targets (ncons
    columns), solved through the Gram matrix (condition number cond(S)^2) by Cholesky,
    refined twice, or by QR where that leaves constraint residuals above 1e-10 (first at
    reach 12, uniform weights: 1e-8 in F430M, with rows 0.1-3 % above their minimum
    variance). Measured residuals: ~5e-15 at reach 6, up to 4e-11 at 11-12.
    """
    s = np.concatenate([basis, moved]).reshape(len(basis) + len(moved), -1)
    sw = np.ones(s.shape[1]) if variance is None else 1.0 / np.sqrt(variance.ravel())
    phase = 2 * np.pi * offsets @ freq.T  # (m, 21)
    targets = np.zeros((1 + 2 * N_BASELINES, s.shape[0]))
    targets[:, :1 + 2 * N_BASELINES] = np.eye(1 + 2 * N_BASELINES)
    targets[0, len(basis):] = 1.0
    targets[COS, len(basis):] = np.cos(phase).T
    targets[SIN, len(basis):] = -np.sin(phase).T
    a = s * sw  # (ncons, npix), rows normalised (targets with them)
    norm = np.linalg.norm(a, axis=1)
    a /= norm[:, None]
    targets /= norm[None, :]
    try:  # Cholesky of the Gram matrix, refined twice: as exact as QR, 4x cheaper
        gram = scipy.linalg.cho_factor(a @ a.T)
    except np.linalg.LinAlgError:
        gram = None
    if gram is not None:
        p = scipy.linalg.cho_solve(gram, targets.T).T @ a
        for _ in range(2):
            p += scipy.linalg.cho_solve(gram, (targets - p @ a.T).T).T @ a
        # constraint residual in the targets' own units (flux 1, |V| 1)
        if np.abs((targets - p @ a.T) * norm).max() <= 1e-10:
            return p * sw
    q, r = scipy.linalg.qr(a.T, mode="economic")  # a^T = Q R: (a a^T)^-1 a = R^-1 Q^T
    return scipy.linalg.solve_triangular(r, targets.T, trans="T").T @ q.T * sw


def fringe_operator(geom: SplodgeGeometry, centre: tuple[float, float],
                    sample: np.ndarray, *, weighted: bool = True,
                    reach: float = 0.0, basis: np.ndarray | None = None,
                    gradient: np.ndarray | None = None) -> FringeOperator:
    """The exposure's fit operator, noise-weighted from a ``sample`` (n, ny, nx) of its
    (NaN-free) integrations, or unweighted (its noise model still gives ``cov``): always
    for a single image, whose residuals cannot tell noise from a scene's departure from a
    point source. With ``reach`` > 0 (pixels) the flux and visibility rows are also exact
    for point sources up to ``reach`` from the centre (:func:`faithful_projection`); the
    tilt rows stay the fit's. ``basis`` (45, ny, nx) and ``gradient`` (2, ny, nx), both or
    neither: another basis at ``centre`` (an instrument model's, ``ami3.forward.basis``)
    in place of :func:`shifted_basis` and :func:`psf_gradient` (only with ``reach`` 0)."""
    if (basis is None) != (gradient is None):
        raise ValueError("give both basis and gradient, or neither")
    if basis is not None and reach > 0:
        raise ValueError("reach > 0 needs the built-in basis")
    basis = shifted_basis(geom, centre) if basis is None else basis
    move = (psf_gradient(geom, centre) if gradient is None else gradient).reshape(2, -1).T
    uniform = projection(basis)
    noise, model = fit_noise(sample, basis, uniform)
    peak = float(np.max(model))
    if peak <= 0 or noise.variance(np.full(1, peak))[0] < (NOISELESS * peak) ** 2:
        noise = None  # noiseless: fitted unweighted, no V2 bias
    var = None if noise is None else noise.variance(model)
    # one image: noise and model mismatch mix in its residuals
    weighted = weighted and var is not None and sample.shape[0] >= 2
    p = projection(basis, var) if weighted else uniform
    if reach > 0:
        offsets = reach_offsets(reach)
        p[:1 + 2 * N_BASELINES] = faithful_projection(
            basis, moved_point_sources(geom, centre, offsets), offsets, geom.freq,
            var if weighted else None)
    cov = np.zeros((len(p), len(p))) if var is None else (p * var.ravel()) @ p.T
    ratio = None
    if weighted:
        flux = model.sum() / _point_source(basis).sum()
        ratio = noise.b / (noise.a * flux) if noise.a > 0 else float("inf")
    return FringeOperator(tuple(centre), p, cov, noise, ratio, p[TILT] @ move)
