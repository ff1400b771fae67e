"""PSF centres of NRM integrations and square cut-outs around them.

The default method (``fourier``) is an iterated, windowed Fourier phase-slope fit. An
unaberrated NRM point-source PSF is centrosymmetric about its centre ``c``, so the Fourier
transform of the image taken about ``c`` is real; taken about a trial centre ``c0`` it
carries the phase ``-2 pi f . (c - c0)``. We window each integration with a separable
Gaussian centred on ``c0`` (which removes the frame edges, reference rows and far
pixels), evaluate its transform by a small matrix DFT at a handful of frequencies inside
the *central* MTF splodge only (pupil lags below ``MAX_LAG_M``, short of the inner edge of
the nearest baseline splodges at ``1.32 m - 0.82 m``), fit the phase slope by weighted
least squares (weights ``|F|^2``). An off-centre window biases that slope towards the
window centre by a factor close to the PSF's windowed second moment over ``sigma^2``; we
measure this 2x2 response numerically (moving the window by +-0.05 pixel) and Newton-
iterate the window onto the *mean frame*, where the windowed image becomes
centrosymmetric and the bias vanishes. Every integration is then measured through that
one window in a single matrix product and its raw offset mapped back through the
response (integrations far from the mean centre are iterated with their own windows).
On the simulator this recovers noiseless centres to < 2e-3 pixel (1e-4 typical) and costs
~0.04 ms of CPU per 80x80 integration.

``centroid`` is the same iteration with the first moment of the windowed image (the
zero-frequency limit of the phase slope): a little cheaper, but biased by up to ~5e-3
pixel when the window reaches the frame edge (star a few pixels off the nominal centre).

Coordinates: pixel (x, y) = (column, row) of the array, pixel centres at integers.

Cut convention: a cut of side ``s`` is placed so that the integer pixel nearest the centre
lands on index ``s // 2`` of the cut (for odd and even ``s`` alike). This is numpy's
``fftshift`` origin: ``ifftshift`` of the cut puts that pixel at index 0, so the residual
offset (dx, dy) of the PSF centre from it (in [-0.5, 0.5] for per-integration cuts; a
shared cut leaves each integration its jitter on top) is exactly the tip/tilt
phase slope ``-2 pi f . (dx, dy)`` the extraction removes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch

from ami3.core.robust import nanmedian0
from ami3.errors import ProcessingError
from ami3.instrument import PIXEL_SCALE_MAS, get_filter

log = logging.getLogger(__name__)

MAS_TO_RAD = np.pi / 180 / 3.6e6
#: Projected flat-to-flat width of one mask hole (m); sets the window scale.
HOLE_WIDTH_M = 0.82
#: Largest pupil lag (m) used by the phase-slope fit: well inside the central splodge and
#: short of the nearest baseline splodges (1.32 m baselines, inner edge at 0.50 m).
MAX_LAG_M = 0.35
METHODS = ("fourier", "centroid")


@dataclass
class Centres:
    """Measured PSF centres, array pixel coordinates.

    x, y : (nints,) float arrays, pixels (column, row; pixel centres at integers)
    method : centring method used
    n_filled : number of non-finite pixels replaced before centring (all integrations)
    converged : (nints,) bool, last iteration moved the centre by < 1e-4 pixel
    """

    x: np.ndarray
    y: np.ndarray
    method: str
    n_filled: int
    converged: np.ndarray


@dataclass
class CutPlan:
    """Where each integration is cut and what sub-pixel offset remains.

    x0, y0 : (nints,) int arrays, array index of the cut's pixel [0, 0]
    dx, dy : (nints,) float arrays, pixels, PSF centre minus the cut's centre pixel
             (index ``size // 2`` on each axis)
    size : side of the square cut, pixels
    """

    x0: np.ndarray
    y0: np.ndarray
    dx: np.ndarray
    dy: np.ndarray
    size: int

    @property
    def centre_index(self) -> int:
        """Index of the cut's centre pixel on each axis (``size // 2``)."""
        return self.size // 2


def fill_nonfinite(images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Replace NaN/inf pixels for centring: the median frame's value, scaled, else zero.

    images : (nints, ny, nx) float array. Returns (filled array, (nints, ny, nx) bool mask
    of the filled pixels, or None when every pixel is finite: then the array is the input
    itself, else a copy, float32 for float32 input, else float64). A pixel bad in one
    integration takes the per-pixel median over integrations scaled to that integration's
    flux; a pixel bad in every integration becomes 0.
    """
    finite = np.isfinite(images)
    if finite.all():
        return images, None
    bad = ~finite
    del finite
    dtype = np.float32 if np.asarray(images).dtype == np.float32 else np.float64
    data = np.array(images, dtype=dtype)
    if not (bad.any(axis=0) & ~bad.all(axis=0)).any():
        data[bad] = 0.0  # only pixels bad in every integration (e.g. reference rows)
        return data, bad
    data[bad] = np.nan
    median = nanmedian0(data)
    good = np.isfinite(median)
    data[bad] = 0.0  # every pixel of a ~good column is bad: sums are over good pixels
    flux = data.sum(axis=(1, 2), dtype=np.float64)
    ref = float(np.sum(median[good]))
    scale = flux / ref if ref > 0 else np.ones(len(data))
    ii, yy, xx = np.nonzero(bad)
    data[ii, yy, xx] = np.where(good, median, 0.0)[yy, xx] * scale[ii]
    return data, bad


def mirror_fill(images: np.ndarray, filled: np.ndarray, x: np.ndarray, y: np.ndarray,
                radius: float) -> np.ndarray:
    """Re-fill pixels by their point reflection through each integration's centre.

    images : (nints, ny, nx) float array, already finite (``fill_nonfinite``)
    filled : (nints, ny, nx) bool, the pixels that were filled
    x, y : (nints,) centres, pixels; only filled pixels within ``radius`` are redone.
    An unaberrated PSF is centrosymmetric, so the reflected value (cubic-spline
    interpolated) is a far better guess than the median frame or zero.
    """
    from scipy.ndimage import map_coordinates

    out = np.array(images, dtype=np.float64)
    for i in np.unique(np.nonzero(filled)[0]):
        yy, xx = np.nonzero(filled[i])
        near = np.hypot(xx - x[i], yy - y[i]) < radius
        yy, xx = yy[near], xx[near]
        if len(yy):
            coords = np.stack([2 * y[i] - yy, 2 * x[i] - xx])
            out[i, yy, xx] = map_coordinates(out[i], coords, order=3, mode="nearest")
    return out


def coarse_centre(images: np.ndarray, smooth_px: float = 3.0) -> tuple[float, float]:
    """(x, y) of the brightest pixel of the Gaussian-smoothed mean frame, pixels.

    images : (nints, ny, nx) finite float array. The smoothing (sigma ``smooth_px``)
    picks the PSF envelope rather than a single fringe.
    """
    from scipy.ndimage import gaussian_filter

    mean = gaussian_filter(np.asarray(images, dtype=np.float64).mean(axis=0), smooth_px)
    iy, ix = np.unravel_index(int(np.argmax(mean)), mean.shape)
    return float(ix), float(iy)


def window_sigma_px(filter_name: str, pixel_scale_mas: tuple[float, float]) -> float:
    """Default Gaussian window sigma (pixels): 0.8 lambda / hole width at the pivot."""
    lam = get_filter(filter_name).pivot
    return 0.8 * lam / HOLE_WIDTH_M / (min(pixel_scale_mas) * MAS_TO_RAD)


def slope_frequencies(filter_name: str, pixel_scale_mas: tuple[float, float],
                      max_lag_m: float = MAX_LAG_M, n_per_axis: int = 2) -> np.ndarray:
    """Frequencies (nf, 2) cycles/pixel (fx, fy), half plane, for the phase-slope fit.

    A grid of ``n_per_axis`` steps either side of zero per axis, kept where the pupil lag
    at the longest wavelength of the band, ``lambda_max * |f| / pixel_scale``, is below
    ``max_lag_m`` and strictly in the upper half plane (Hermitian symmetry).
    """
    lam = get_filter(filter_name).wl_max
    fmax = np.array([max_lag_m / lam * s * MAS_TO_RAD for s in pixel_scale_mas])
    steps = np.arange(-n_per_axis, n_per_axis + 1) / n_per_axis
    fx, fy = np.meshgrid(steps * fmax[0], steps * fmax[1])
    f = np.stack([fx.ravel(), fy.ravel()], axis=1)
    inside = (f[:, 0] / fmax[0]) ** 2 + (f[:, 1] / fmax[1]) ** 2 <= 1 + 1e-9
    upper = (f[:, 1] > 0) | ((f[:, 1] == 0) & (f[:, 0] > 0))
    return f[inside & upper]


def _window_kernels(n: int, centre: torch.Tensor, freqs: torch.Tensor, sigma: float,
                    dtype: torch.dtype) -> torch.Tensor:
    """1-D kernels (b, n, 2 nf + 2) about each centre (b,): [w cos, w sin, w, w x]."""
    x = torch.arange(n, dtype=torch.float64)[None, :] - centre[:, None].to(torch.float64)
    w = torch.exp(-0.5 * (x / sigma) ** 2)
    arg = 2 * torch.pi * freqs[None, None, :] * x[:, :, None]
    k = torch.cat([w[..., None] * torch.cos(arg), w[..., None] * torch.sin(arg),
                   w[..., None], (w * x)[..., None]], dim=2)
    return k.to(dtype)


def _raw_estimate(img: torch.Tensor, cx: torch.Tensor, cy: torch.Tensor, freqs: torch.Tensor,
                  sigma: float, method: str) -> torch.Tensor:
    """Raw offsets (nints, 2) of the PSF centre from the window centres (cx, cy) (b,).

    ``b`` is 1 (one window for all integrations: a single GEMM) or nints. The raw offset is
    shrunk by the window (see ``_response``); it is zero when the window is centred on a
    centrosymmetric PSF.
    """
    nf = freqs.shape[0]
    kx = _window_kernels(img.shape[2], cx, freqs[:, 0], sigma, img.dtype)
    ky = _window_kernels(img.shape[1], cy, freqs[:, 1], sigma, img.dtype)
    rows = torch.matmul(img, kx[0] if kx.shape[0] == 1 else kx)  # (nints, ny, 2 nf + 2)
    # All row-kernel x column-kernel sums at once; the pairs needed sit on block diagonals
    p = torch.matmul(rows.transpose(1, 2), ky[0] if ky.shape[0] == 1 else ky).to(torch.float64)
    k = torch.arange(nf)
    total = p[:, -2, -2]
    if method == "centroid":
        return torch.stack([p[:, -1, -2], p[:, -2, -1]], dim=1) / total[:, None]
    # F_k = sum_y sum_x img w(x) w(y) exp(-2 pi i (fx_k x + fy_k y)), about the window centre
    re = p[:, k, k] - p[:, nf + k, nf + k]
    im = -(p[:, nf + k, k] + p[:, k, nf + k])
    phase, weight = torch.atan2(im, re), re ** 2 + im ** 2
    # Weighted least squares of phase_k = -2 pi (fx_k dx + fy_k dy), 2x2 normal equations
    a = -2 * torch.pi * freqs.to(torch.float64)
    axx, axy, ayy = weight @ (a[:, 0] ** 2), weight @ (a[:, 0] * a[:, 1]), weight @ (a[:, 1] ** 2)
    bx, by = (weight * phase) @ a[:, 0], (weight * phase) @ a[:, 1]
    det = axx * ayy - axy ** 2
    return torch.stack([(ayy * bx - axy * by) / det, (axx * by - axy * bx) / det], dim=1)


def _response(img: torch.Tensor, cx: torch.Tensor, cy: torch.Tensor, freqs: torch.Tensor,
              sigma: float, method: str, h: float = 0.05) -> torch.Tensor:
    """Jacobian (2, 2) of the raw offset with respect to the true offset, by moving the
    window by +-h pixels on a single image ``img`` (1, ny, nx)."""
    cols = []
    for ddx, ddy in ((h, 0.0), (0.0, h)):
        plus = _raw_estimate(img, cx + ddx, cy + ddy, freqs, sigma, method)
        minus = _raw_estimate(img, cx - ddx, cy - ddy, freqs, sigma, method)
        cols.append(-(plus - minus)[0] / (2 * h))
    return torch.stack(cols, dim=1)


def _newton(img: torch.Tensor, start: tuple[float, float], freqs: torch.Tensor, sigma: float,
            method: str, n_iter: int) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Converge the window centre on one image (1, ny, nx): centre (1,), (1,), response, step."""
    cx = torch.tensor([start[0]], dtype=torch.float64)
    cy = torch.tensor([start[1]], dtype=torch.float64)
    step = np.inf
    for _ in range(n_iter):
        resp = _response(img, cx, cy, freqs, sigma, method)
        d = torch.linalg.solve(resp, _raw_estimate(img, cx, cy, freqs, sigma, method)[0])
        cx, cy, step = cx + d[0], cy + d[1], float(torch.hypot(d[0], d[1]))
    return cx, cy, resp, step


def _warn_filled(filled: np.ndarray | None, cx: float, cy: float, radius: float) -> int:
    """Log the filled pixels; return how many lie within ``radius`` of the centre."""
    if filled is None:
        return 0
    count = filled.sum(axis=0)
    yy, xx = np.nonzero(count)
    near = np.hypot(xx - cx, yy - cy) < radius
    n_near = int(count[yy[near], xx[near]].sum())
    log.log(logging.WARNING if n_near else logging.DEBUG,
            "%d non-finite pixel values (%d within %.0f pixels of the star) filled for "
            "centring; run badpix first for the best centres", int(count.sum()), n_near, radius)
    return n_near


def find_centres(images: np.ndarray | torch.Tensor, *, filter_name: str,
                 pixel_scale_mas: tuple[float, float] = PIXEL_SCALE_MAS,
                 method: str = "fourier", window_sigma: float | None = None,
                 n_iter: int = 4, start: tuple[float, float] | None = None,
                 refine_px: float = 0.1, threads: int | None = 1) -> Centres:
    """PSF centre of every integration, pixels, to ~1e-3 pixel on a point source.

    The window is first converged (Newton, ``n_iter`` steps) on the mean frame; every
    integration is then measured through that one window (a single matrix product) and
    its raw offset mapped back with the window's response; integrations found farther
    than ``refine_px`` from the mean centre are re-measured with their own windows
    (up to ``n_iter`` passes). Filled pixels near the star are re-filled by point
    reflection through the first centres (``mirror_fill``) and everything measured again.

    Parameters
    ----------
    images : (nints, ny, nx) float array or tensor, any flux unit; NaN/inf pixels are
        filled (``fill_nonfinite``, then ``mirror_fill``), with a warning when near the star
    filter_name : NIRISS filter (sets the window and the frequencies of the fit)
    pixel_scale_mas : (x, y) mas/pixel
    method : ``"fourier"`` (phase slope, default) or ``"centroid"``
    window_sigma : Gaussian window sigma, pixels; default ``window_sigma_px``
    n_iter : Newton iterations on the mean frame
    start : starting (x, y); default ``coarse_centre``
    refine_px : offset from the mean centre beyond which an integration is re-measured
    threads : torch CPU threads while measuring (None: torch's setting); one is cheapest
        on small or shared machines
    """
    from ami3.core.observables import torch_threads

    with torch_threads(threads):
        return _find_centres(images, filter_name, pixel_scale_mas, method, window_sigma,
                             n_iter, start, refine_px)


def _find_centres(images, filter_name: str, pixel_scale_mas: tuple[float, float], method: str,
                  window_sigma: float | None, n_iter: int, start: tuple[float, float] | None,
                  refine_px: float) -> Centres:
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    arr = images.detach().cpu().numpy() if isinstance(images, torch.Tensor) else images
    if np.ndim(arr) != 3:
        raise ValueError(f"images must be (nints, ny, nx), got shape {np.shape(arr)}")
    data, filled = fill_nonfinite(arr)
    sigma = window_sigma or window_sigma_px(filter_name, pixel_scale_mas)
    freqs = torch.from_numpy(slope_frequencies(filter_name, pixel_scale_mas))
    x, y, converged = _measure(data, start, freqs, sigma, method, n_iter, refine_px)
    x_med, y_med = float(np.nanmedian(x)), float(np.nanmedian(y))
    if _warn_filled(filled, x_med, y_med, 2 * sigma):
        data = mirror_fill(data, filled, np.nan_to_num(x, nan=x_med),
                           np.nan_to_num(y, nan=y_med), 2 * sigma)
        x, y, converged = _measure(data, (x_med, y_med), freqs, sigma, method, n_iter,
                                   refine_px)
    failed = ~(np.isfinite(x) & np.isfinite(y))
    if failed.all():
        raise ValueError("no PSF found (every centre is undefined: empty or flat frames?)")
    if failed.any():
        log.warning("%d integration(s) have no measurable centre (empty frames?); using the "
                    "median centre for them", int(failed.sum()))
        x[failed], y[failed] = np.median(x[~failed]), np.median(y[~failed])
        converged = converged & ~failed
    n_filled = 0 if filled is None else int(filled.sum())
    return Centres(x=x, y=y, method=method, n_filled=n_filled, converged=converged)


def _measure(data: np.ndarray, start: tuple[float, float] | None, freqs: torch.Tensor,
             sigma: float, method: str, n_iter: int,
             refine_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centres (x, y) and convergence flags (nints,) of finite images (nints, ny, nx)."""
    img = torch.from_numpy(np.ascontiguousarray(data, dtype=np.float32))
    mean = img.mean(dim=0, keepdim=True)
    x_start, y_start = start if start is not None else coarse_centre(mean.numpy())
    cx, cy, resp, step = _newton(mean, (x_start, y_start), freqs, sigma, method, n_iter)
    inv = torch.linalg.inv(resp).T
    d = _raw_estimate(img, cx, cy, freqs, sigma, method) @ inv
    x, y = cx + d[:, 0], cy + d[:, 1]
    converged = torch.full(x.shape, step < 1e-3)
    idx = torch.nonzero(torch.hypot(d[:, 0], d[:, 1]) > refine_px)[:, 0]
    for _ in range(n_iter if len(idx) else 0):
        d = _raw_estimate(img[idx], x[idx], y[idx], freqs, sigma, method) @ inv
        x[idx], y[idx] = x[idx] + d[:, 0], y[idx] + d[:, 1]
        moved = torch.hypot(d[:, 0], d[:, 1])
        converged[idx] = moved < 1e-3
        idx = idx[moved > 1e-4]
        if not len(idx):
            break
    return x.numpy(), y.numpy(), converged.numpy()


def plan_cuts(x: np.ndarray, y: np.ndarray, size: int, shape: tuple[int, int], *,
              per_integration: bool = False) -> CutPlan:
    """Integer cut positions and residual offsets for centres (x, y) (nints,), pixels.

    One cut for all integrations around the median centre unless ``per_integration``.
    Raises ProcessingError (naming the integration, centre and size) when a cut would
    leave the (ny, nx) image.
    """
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if per_integration:
        ix, iy = np.rint(x).astype(int), np.rint(y).astype(int)
    else:
        ix = np.full(x.shape, int(np.rint(np.median(x))))
        iy = np.full(y.shape, int(np.rint(np.median(y))))
    half = size // 2
    x0, y0 = ix - half, iy - half
    ny, nx = shape
    bad = (x0 < 0) | (y0 < 0) | (x0 + size > nx) | (y0 + size > ny)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ProcessingError(
            f"integration {i}: PSF centre ({x[i]:.2f}, {y[i]:.2f}) is too close to the edge "
            f"of the {nx}x{ny} image for a {size}-pixel cut (needs {half} pixels below and "
            f"{size - half - 1} above the centre pixel on each axis)")
    return CutPlan(x0=x0, y0=y0, dx=x - ix, dy=y - iy, size=int(size))


def cut(cube: np.ndarray, plan: CutPlan) -> np.ndarray:
    """Cut-outs (nints, size, size) of a (nints, ny, nx) cube following ``plan``."""
    s = plan.size
    if np.all(plan.x0 == plan.x0[0]) and np.all(plan.y0 == plan.y0[0]):
        x0, y0 = int(plan.x0[0]), int(plan.y0[0])
        return np.ascontiguousarray(cube[:, y0:y0 + s, x0:x0 + s])
    out = np.empty((cube.shape[0], s, s), dtype=cube.dtype)
    for i, (x0, y0) in enumerate(zip(plan.x0, plan.y0, strict=True)):
        out[i] = cube[i, y0:y0 + s, x0:x0 + s]
    return out
