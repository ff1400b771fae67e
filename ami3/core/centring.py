"""PSF centres of NRM integrations and where to cut square cut-outs around them (the
cutting itself: ``ami3.datamodels.cutouts``).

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
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch

from ami3.core.cubes import Progress, add_frames, chunks, is_array, nanmedian_frame, scan
from ami3.core.names import CENTRING_METHODS
from ami3.errors import ProcessingError
from ami3.instrument import HOLE_FLAT_TO_FLAT_M, PIXEL_SCALE_MAS, RAD_PER_MAS, get_filter

log = logging.getLogger(__name__)

MAS_TO_RAD = RAD_PER_MAS
#: Projected flat-to-flat width of one mask hole (m); sets the window scale.
HOLE_WIDTH_M = HOLE_FLAT_TO_FLAT_M
#: Largest pupil lag (m) used by the phase-slope fit: well inside the central splodge and
#: short of the nearest baseline splodges (1.32 m baselines, inner edge at 0.50 m).
MAX_LAG_M = 0.35
METHODS = CENTRING_METHODS


@dataclass
class Centres:
    """Measured PSF centres, array pixel coordinates.

    x, y : (nints,) float arrays, pixels (column, row; pixel centres at integers)
    method : centring method used
    n_filled : number of non-finite pixels replaced before centring (all integrations)
    converged : (nints,) bool, last iteration moved the centre by < 1e-4 pixel
    failed : (nints,) bool, no measurable centre (empty frame: the median centre), or None
    """

    x: np.ndarray
    y: np.ndarray
    method: str
    n_filled: int
    converged: np.ndarray
    failed: np.ndarray | None = None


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


@dataclass
class FillPlan:
    """How :func:`fill_nonfinite` fills a cube, known before any block of it is filled.

    dtype : of the filled data (float32 for float32 input, else float64)
    count : (ny, nx) int, integrations in which each pixel is not finite; None when every
        value is finite (nothing to fill, the data pass as they are)
    value : (ny * nx,) float64, the median frame where defined, else 0 (median fill); None
        when only pixels bad in every integration exist (they become 0)
    scale : (nints,) float64, each integration's flux over the median frame's
    total : (ny, nx) float64, ``add_frames`` of the filled cube as float32 when ``value`` is
        None (the filled values are then known without the median), else None
    """

    dtype: np.dtype
    count: np.ndarray | None
    value: np.ndarray | None = None
    scale: np.ndarray | None = None
    total: np.ndarray | None = None

    @cached_property
    def dead(self) -> np.ndarray:
        """Flattened-frame indices of the pixels bad in some integration (when ``value`` is
        None, in every one)."""
        return np.flatnonzero(self.count) if self.count is not None else np.zeros(0, int)

    def apply(self, block: np.ndarray, rows: slice, pixels: slice = slice(None), *,
              inplace: bool = False) -> np.ndarray:
        """Filled copy (``dtype``) of ``block``, the integrations ``rows`` of the cube:
        whole frames (m, ny, nx), or pixels ``pixels`` of the flattened frames (m, w).
        ``inplace``: ``block`` may be overwritten (filled in place when it is a writable
        C-contiguous array of ``dtype``)."""
        reuse = (inplace and isinstance(block, np.ndarray) and block.dtype == self.dtype
                 and block.flags.writeable and block.flags.c_contiguous)
        data = block if reuse else np.array(block, dtype=self.dtype)
        if self.count is None:
            return data
        flat = data.reshape(len(data), -1)
        if self.value is None:  # the bad pixels are the same in every integration
            p0, p1, _ = pixels.indices(self.count.size)
            dead = self.dead[(self.dead >= p0) & (self.dead < p1)] - p0
            flat[:, dead] = 0.0
            return data
        ii, jj = np.nonzero(~np.isfinite(flat))
        flat[ii, jj] = self.value[pixels][jj] * self.scale[rows][ii]
        return data


def plan_fill(images, chunk: int = 256) -> FillPlan:
    """The :class:`FillPlan` of a cube (array or file-backed), block by block.

    A pixel bad in some integrations takes the per-pixel median over integrations scaled
    to that integration's flux; a pixel bad in every integration becomes 0.
    """
    dtype = np.dtype(np.float32 if np.dtype(images.dtype) == np.float32 else np.float64)
    found = scan(images)
    count, n = found.count, images.shape[0]
    if count is None or not ((count > 0) & (count < n)).any():
        return FillPlan(dtype, count, total=found.total)

    def nan_bad(b: np.ndarray) -> np.ndarray:
        out = np.array(b, dtype=dtype)
        out[~np.isfinite(b)] = np.nan
        return out

    median = nanmedian_frame(images, nan_bad)
    good = np.isfinite(median)
    flux = np.empty(n)
    for sl in chunks(n, chunk):
        block = np.asarray(images[sl])
        data = np.array(block, dtype=dtype)
        data[~np.isfinite(block)] = 0.0  # every pixel of a ~good column is bad
        flux[sl] = data.sum(axis=(1, 2), dtype=np.float64)
    ref = float(np.sum(median[good]))
    scale = flux / ref if ref > 0 else np.ones(n)
    return FillPlan(dtype, count, np.where(good, median, 0.0).ravel(), scale)


def fill_nonfinite(images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Replace NaN/inf pixels for centring: the median frame's value, scaled, else zero.

    images : (nints, ny, nx) float array. Returns (filled array, (nints, ny, nx) bool mask
    of the filled pixels, or None when every pixel is finite: then the array is the input
    itself, else a copy, float32 for float32 input, else float64). A pixel bad in one
    integration takes the per-pixel median over integrations scaled to that integration's
    flux; a pixel bad in every integration becomes 0 (see :class:`FillPlan`).
    """
    finite = np.isfinite(images)
    if finite.all():
        return images, None
    return plan_fill(images, len(images)).apply(images, slice(None)), ~finite


def mirror_frame(frame: np.ndarray, filled: np.ndarray, x: float, y: float,
                 radius: float) -> np.ndarray | None:
    """``frame`` (ny, nx) as float64 with its ``filled`` pixels within ``radius`` of (x, y)
    re-filled by point reflection through (x, y) (cubic spline); None when there are none."""
    from scipy.ndimage import map_coordinates

    yy, xx = np.nonzero(filled)
    near = np.hypot(xx - x, yy - y) < radius
    yy, xx = yy[near], xx[near]
    if not len(yy):
        return None
    out = np.array(frame, dtype=np.float64)
    coords = np.stack([2 * y - yy, 2 * x - xx])
    out[yy, xx] = map_coordinates(out, coords, order=3, mode="nearest")
    return out


def mirror_fill(images: np.ndarray, filled: np.ndarray, x: np.ndarray, y: np.ndarray,
                radius: float) -> np.ndarray:
    """Re-fill pixels by their point reflection through each integration's centre.

    images : (nints, ny, nx) float array, already finite (``fill_nonfinite``)
    filled : (nints, ny, nx) bool, the pixels that were filled
    x, y : (nints,) centres, pixels; only filled pixels within ``radius`` are redone.
    An unaberrated PSF is centrosymmetric, so the reflected value (cubic-spline
    interpolated) is a far better guess than the median frame or zero.
    """
    out = np.array(images, dtype=np.float64)
    for i in np.unique(np.nonzero(filled)[0]):
        frame = mirror_frame(out[i], filled[i], x[i], y[i], radius)
        if frame is not None:
            out[i] = frame
    return out


class FilledCube:
    """The float32 images centring measures: a cube filled by a :class:`FillPlan`, and
    optionally mirror-filled (``mirror`` = (x, y, radius), (nints,) centres), read by
    blocks of ``chunk`` integrations. Mirror-filled frames are kept (up to ``keep`` of
    them) or recomputed when needed."""

    def __init__(self, images, fill: FillPlan, chunk: int,
                 mirror: tuple[np.ndarray, np.ndarray, float] | None = None,
                 keep: int = 256) -> None:
        self.images, self.fill, self.shape = images, fill, tuple(images.shape)
        self.chunk = chunk
        self.mirror, self.frames, self.affected = mirror, {}, np.zeros(0, int)
        if mirror is not None and fill.count is not None:
            found = []
            for sl in chunks(self.shape[0], chunk):
                block = np.asarray(images[sl])
                bad = ~np.isfinite(block)
                for k in np.flatnonzero(bad.any(axis=(1, 2))):
                    frame = self._mirrored(block[k:k + 1], bad[k], sl.start + k)
                    if frame is not None:
                        found.append(sl.start + k)
                        if len(self.frames) < keep:
                            self.frames[sl.start + k] = frame
            self.affected = np.array(found, dtype=int)

    def _mirrored(self, raw: np.ndarray, bad: np.ndarray, i: int) -> np.ndarray | None:
        x, y, radius = self.mirror
        frame = mirror_frame(self.fill.apply(raw, slice(i, i + 1))[0], bad, x[i], y[i], radius)
        return None if frame is None else frame.astype(np.float32)

    def _frame(self, i: int) -> np.ndarray:
        if i in self.frames:
            return self.frames[i]
        raw = np.asarray(self.images[i:i + 1])
        return self._mirrored(raw, ~np.isfinite(raw[0]), i)

    def block(self, sl: slice) -> np.ndarray:
        """Integrations ``sl``, (m, ny, nx) float32."""
        raw = np.asarray(self.images[sl])
        if self.fill.count is None:
            data = raw
        else:  # a file-backed cube's reads are new arrays: fill them in place
            data = self.fill.apply(raw, sl, inplace=not is_array(self.images))
        data = np.ascontiguousarray(data, dtype=np.float32)
        for i in self.affected[(self.affected >= sl.start) & (self.affected < sl.stop)]:
            data[i - sl.start] = self._frame(int(i))
        return data

    def mean(self) -> torch.Tensor:
        """Mean frame (1, ny, nx) float32: ``add_frames`` of the blocks over NINTS (the
        fill plan's total when no frame is mirror-filled, else one pass over the blocks)."""
        total = self.fill.total if not len(self.affected) else None
        if total is None:
            total = np.zeros(self.shape[1:])
            for sl in chunks(self.shape[0], self.chunk):
                add_frames(total, self.block(sl))
        return torch.from_numpy((total / self.shape[0]).astype(np.float32)[None])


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
              sigma: float, method: str, h: float = 0.05) -> tuple[torch.Tensor, torch.Tensor]:
    """Jacobian (2, 2) of the raw offset with respect to the true offset, by moving the
    window by +-h pixels on a single image ``img`` (1, ny, nx), and the raw offset (2,) at
    (cx, cy): the five windows in one batched product."""
    ddx = torch.tensor([0.0, h, -h, 0.0, 0.0], dtype=torch.float64)
    ddy = torch.tensor([0.0, 0.0, 0.0, h, -h], dtype=torch.float64)
    raw = _raw_estimate(img.expand(5, -1, -1), cx + ddx, cy + ddy, freqs, sigma, method)
    resp = torch.stack([-(raw[1] - raw[2]) / (2 * h), -(raw[3] - raw[4]) / (2 * h)], dim=1)
    return resp, raw[0]


def _newton(img: torch.Tensor, start: tuple[float, float], freqs: torch.Tensor, sigma: float,
            method: str, n_iter: int) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Converge the window centre on one image (1, ny, nx): centre (1,), (1,), response, step."""
    cx = torch.tensor([start[0]], dtype=torch.float64)
    cy = torch.tensor([start[1]], dtype=torch.float64)
    step = np.inf
    for _ in range(n_iter):
        resp, raw = _response(img, cx, cy, freqs, sigma, method)
        d = torch.linalg.solve(resp, raw)
        cx, cy, step = cx + d[0], cy + d[1], float(torch.hypot(d[0], d[1]))
    return cx, cy, resp, step


def _warn_filled(count: np.ndarray | None, cx: float, cy: float, radius: float) -> int:
    """Log the filled pixels (``count``: (ny, nx) filled integrations per pixel, or None);
    return how many lie within ``radius`` of the centre."""
    if count is None:
        return 0
    yy, xx = np.nonzero(count)
    near = np.hypot(xx - cx, yy - cy) < radius
    n_near = int(count[yy[near], xx[near]].sum())
    log.log(logging.WARNING if n_near else logging.DEBUG,
            "%d non-finite pixel values (%d within %.0f pixels of the star) filled for "
            "centring; run badpix first for the best centres", int(count.sum()), n_near, radius)
    return n_near


def find_centres(images, *, filter_name: str,
                 pixel_scale_mas: tuple[float, float] = PIXEL_SCALE_MAS,
                 method: str = "fourier", window_sigma: float | None = None,
                 n_iter: int = 4, start: tuple[float, float] | None = None,
                 refine_px: float = 0.1, threads: int | None = 1,
                 chunk: int = 256, progress: Progress | None = None) -> Centres:
    """PSF centre of every integration, pixels, to ~1e-3 pixel on a point source.

    The window is first converged (Newton, ``n_iter`` steps) on the mean frame; every
    integration is then measured through that one window (a matrix product per block of
    ``chunk`` integrations) and its raw offset mapped back with the window's response;
    integrations found farther than ``refine_px`` from the mean centre are re-measured
    with their own windows (up to ``n_iter`` passes). Filled pixels near the star are
    re-filled by point reflection through the first centres (``mirror_fill``) and
    everything measured again. Memory is flat in NINTS for a file-backed cube: the
    median frame (for partly bad pixels only) is computed band by band, the mean frame
    by blocks of integrations, and a file-backed cube gives the same numbers as the
    array.

    Parameters
    ----------
    images : (nints, ny, nx) float array or tensor, or a file-backed cube
        (``ami3.core.cubes``), any flux unit; NaN/inf pixels are filled
        (``fill_nonfinite``, then ``mirror_fill``), with a warning when near the star
    filter_name : NIRISS filter (sets the window and the frequencies of the fit)
    pixel_scale_mas : (x, y) mas/pixel
    method : ``"fourier"`` (phase slope, default) or ``"centroid"``
    window_sigma : Gaussian window sigma, pixels; default ``window_sigma_px``
    n_iter : Newton iterations on the mean frame
    start : starting (x, y); default ``coarse_centre``
    refine_px : offset from the mean centre beyond which an integration is re-measured
    threads : torch and BLAS CPU threads while measuring (None: as set); one is cheapest
        on small or shared machines
    chunk : integrations measured together (the results depend on it only in the last
        bits of float32 matrix products)
    progress : called with (integrations done, total) after each chunk; a second pass
        (mirror fill) counts on from the first, its total then doubled
    """
    from ami3.threads import cpu_threads

    with cpu_threads(threads):
        return _find_centres(images, filter_name, pixel_scale_mas, method, window_sigma,
                             n_iter, start, refine_px, max(int(chunk), 1), progress)


def _find_centres(images, filter_name: str, pixel_scale_mas: tuple[float, float], method: str,
                  window_sigma: float | None, n_iter: int, start: tuple[float, float] | None,
                  refine_px: float, chunk: int, progress: Progress | None = None) -> Centres:
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    arr = images.detach().cpu().numpy() if isinstance(images, torch.Tensor) else images
    if np.ndim(arr) != 3:
        raise ValueError(f"images must be (nints, ny, nx), got shape {np.shape(arr)}")
    fill = plan_fill(arr, chunk)
    sigma = window_sigma or window_sigma_px(filter_name, pixel_scale_mas)
    freqs = torch.from_numpy(slope_frequencies(filter_name, pixel_scale_mas))
    fit = dict(freqs=freqs, sigma=sigma, method=method, n_iter=n_iter, refine_px=refine_px,
               chunk=chunk)
    n = arr.shape[0]
    x, y, converged = _measure(FilledCube(arr, fill, chunk), start, **fit,
                               progress=progress and (lambda k: progress(k, n)))
    failed = ~(np.isfinite(x) & np.isfinite(y))
    if failed.all():
        raise ValueError("no PSF found (every centre is undefined: empty or flat frames?)")
    x_med, y_med = float(np.median(x[~failed])), float(np.median(y[~failed]))
    if _warn_filled(fill.count, x_med, y_med, 2 * sigma):
        mirror = (np.nan_to_num(x, nan=x_med), np.nan_to_num(y, nan=y_med), 2 * sigma)
        x, y, converged = _measure(FilledCube(arr, fill, chunk, mirror), (x_med, y_med), **fit,
                                   progress=progress and (lambda k: progress(n + k, 2 * n)))
    failed = ~(np.isfinite(x) & np.isfinite(y))
    if failed.all():
        raise ValueError("no PSF found (every centre is undefined: empty or flat frames?)")
    if failed.any():
        log.warning("%d integration(s) have no measurable centre (empty frames?); using the "
                    "median centre for them", int(failed.sum()))
        x[failed], y[failed] = np.median(x[~failed]), np.median(y[~failed])
        converged = converged & ~failed
    n_filled = 0 if fill.count is None else int(fill.count.sum())
    return Centres(x=x, y=y, method=method, n_filled=n_filled, converged=converged,
                   failed=failed)


def _measure(data: FilledCube, start: tuple[float, float] | None, *, freqs: torch.Tensor,
             sigma: float, method: str, n_iter: int, refine_px: float, chunk: int,
             progress: Callable[[int], None] | None = None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centres (x, y) and convergence flags (nints,) of the filled images; ``progress``
    gets the integrations measured so far after each chunk."""
    mean = data.mean()
    x_start, y_start = start if start is not None else coarse_centre(mean.numpy())
    cx, cy, resp, step = _newton(mean, (x_start, y_start), freqs, sigma, method, n_iter)
    inv = torch.linalg.inv(resp).T
    out = []
    for sl in chunks(data.shape[0], chunk):
        out.append(_measure_block(torch.from_numpy(data.block(sl)), cx, cy, inv, step < 1e-3,
                                  freqs, sigma, method, n_iter, refine_px))
        if progress:
            progress(sl.stop)
    return tuple(np.concatenate([o[k] for o in out]) for k in range(3))


def _measure_block(img: torch.Tensor, cx: torch.Tensor, cy: torch.Tensor, inv: torch.Tensor,
                   settled: bool, freqs: torch.Tensor, sigma: float, method: str, n_iter: int,
                   refine_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centres of a block of images (m, ny, nx) through the mean frame's window (cx, cy)."""
    d = _raw_estimate(img, cx, cy, freqs, sigma, method) @ inv
    x, y = cx + d[:, 0], cy + d[:, 1]
    converged = torch.full(x.shape, settled)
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
