"""Kernel-phase extraction: windowed Fourier phases at a kernel model's uv points, each
frame re-centred in the Fourier plane, kernel phases per integration, their covariance.

Conventions: images are cut squares (nints, ny, nx) with the star near the cut's centre
``((nx - 1) / 2, (ny - 1) / 2)``, which is the origin of the transform
``F(f) = sum_k w_k I_k exp(-2 pi i f . x_k)`` (w: the super-Gaussian window about that
centre). A uv point with baseline ``b`` metres sits at ``f = b / wavelength`` times the
pixel scale (radians), in cycles per pixel. The uv points lie on the model's lattice
(multiples of the pitch), so F is a separable transform onto that lattice, then gathered.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ami3.core.clipping import clip_columns, clip_offsets
from ami3.core.kernel import KernelModel
from ami3.instrument import RAD_PER_MAS

__all__ = [
    "ExposureKP", "KPPlan", "KPResult", "calibrate_kernel_phases", "exposure_kernel_phases",
    "saturated_core", "fourier_at_uv", "frame_chi2", "kernel_phases", "kp_covariance", "kp_plan",
    "phase_covariance", "uv_frequencies",
]

MAS_TO_RAD = RAD_PER_MAS


def uv_frequencies(uv_m: np.ndarray, wavelength: float,
                   pixel_scale_mas: tuple[float, float]) -> np.ndarray:
    """Frequencies (n_uv, 2) cycles per pixel (fx, fy) of baselines ``uv_m`` (n_uv, 2) m."""
    scale = np.array(pixel_scale_mas, float) * MAS_TO_RAD
    return np.asarray(uv_m, float) / wavelength * scale[None, :]


@dataclass(frozen=True)
class KPPlan:
    """Everything the extraction of one cut shape needs, computed once.

    Attributes
    ----------
    shape : (ny, nx)
    freqs : (n_uv, 2) float, cycles per pixel
    window : (ny, nx) float
    ex : (nx, 2 n_i) float; ey : (2 n_j, ny) float
        Separable transform factors onto the lattice columns i and rows j, real and
        imaginary parts stacked (all real matrix products).
    gather : (n_uv,) int
        Flat index of each uv point in the (n_j, n_i) lattice grid.
    K : (n_kp, n_uv) float
    wavelength : float, metres
    """

    shape: tuple[int, int]
    freqs: np.ndarray
    window: np.ndarray
    ex: np.ndarray
    ey: np.ndarray
    gather: np.ndarray
    K: np.ndarray
    wavelength: float
    lattice_step: np.ndarray  # (2,) cycles per pixel of one lattice step in x and y


def _window(shape: tuple[int, int], radius: float, order: float) -> np.ndarray:

    from ami3.core.windows import pixel_coordinates, window_profile

    x, y = pixel_coordinates(shape)
    r2 = y[:, None] ** 2 + x[None, :] ** 2
    return window_profile(r2, "supergauss", radius, order).numpy()


def kp_plan(model: KernelModel, shape: tuple[int, int], wavelength: float,
            pixel_scale_mas: tuple[float, float], *, window_radius: float = 20.0,
            window_order: float = 4.0) -> KPPlan:
    """The :class:`KPPlan` of ``model`` for cuts of ``shape`` at ``wavelength`` (m)."""
    ny, nx = shape
    step = uv_frequencies(np.array([[model.pitch, model.pitch]]), wavelength,
                          pixel_scale_mas)[0]
    i = model.uv_index[:, 0]
    j = model.uv_index[:, 1]
    i_vals = np.arange(i.min(), i.max() + 1)
    j_vals = np.arange(j.min(), j.max() + 1)
    x = np.arange(nx) - (nx - 1) / 2.0
    y = np.arange(ny) - (ny - 1) / 2.0
    win = _window(shape, window_radius, window_order)
    ex = np.exp(-2j * np.pi * np.outer(x, i_vals * step[0]))
    ex = np.concatenate([ex.real, ex.imag], axis=1)  # real image @ real matrix, then combined
    ey = np.exp(-2j * np.pi * np.outer(j_vals * step[1], y))
    ey = np.concatenate([ey.real, ey.imag], axis=0)
    gather = (j - j_vals[0]) * len(i_vals) + (i - i_vals[0])
    freqs = model.uv_index * step[None, :]
    return KPPlan((ny, nx), freqs, win, ex, ey, gather, model.K, float(wavelength), step)


def fourier_at_uv(images: np.ndarray, plan: KPPlan,
                  windows: np.ndarray | None = None) -> np.ndarray:
    """Windowed transform (nints, n_uv) complex of ``images`` (nints, ny, nx) at the uv points.

    ``windows`` (nints, ny, nx): one window per frame instead of the plan's.
    """
    window = plan.window if windows is None else windows
    img = np.asarray(images, float) * window
    n_j, n_i = plan.ey.shape[0] // 2, plan.ex.shape[1] // 2
    n, ny, nx = img.shape
    # two large products (all frames at once) rather than one small product per frame
    cols = (img.reshape(n * ny, nx) @ plan.ex).reshape(n, ny, 2 * n_i)
    both = plan.ey @ cols.transpose(1, 0, 2).reshape(ny, n * 2 * n_i)
    blocks = both.reshape(2 * n_j, n, 2 * n_i).transpose(1, 0, 2)  # rows (re, im) x (re, im)
    rr, ri = blocks[:, :n_j, :n_i], blocks[:, :n_j, n_i:]
    ir, ii = blocks[:, n_j:, :n_i], blocks[:, n_j:, n_i:]
    grid = (rr - ii) + 1j * (ri + ir)  # (nints, n_j, n_i)
    return grid.reshape(len(img), -1)[:, plan.gather]


@dataclass(frozen=True)
class KPResult:
    """Kernel phases of a cube.

    Attributes
    ----------
    kp : (nints, n_kp) float, radians
    phases : (nints, n_uv) float, radians, after re-centring
    amplitudes : (nints, n_uv) float, |F| in the images' flux unit
    shifts : (nints, 2) float, pixels
        Star position (dx, dy) relative to the cut's centre found by the re-centring.
    fourier : (nints, n_uv) complex
        The re-centred transform.
    """

    kp: np.ndarray
    phases: np.ndarray
    amplitudes: np.ndarray
    shifts: np.ndarray
    fourier: np.ndarray


def _fit_shift(fourier: np.ndarray, freqs: np.ndarray, fmax: float) -> np.ndarray:
    """Shift (nints, 2) px from a |F|^2-weighted fit of phase = -2 pi f . d (|f| < fmax)."""
    use = np.hypot(*freqs.T) < fmax
    f = freqs[use]
    ph = np.angle(fourier[:, use])
    w = np.abs(fourier[:, use]) ** 2
    a = -2.0 * np.pi * f  # (nu, 2)
    m = w @ np.stack([a[:, 0] ** 2, a[:, 0] * a[:, 1], a[:, 1] ** 2], axis=1)  # (n, 3)
    b = (w * ph) @ a  # (n, 2)
    det = m[:, 0] * m[:, 2] - m[:, 1] ** 2
    det = np.where(det > 0, det, np.inf)
    return np.stack([(m[:, 2] * b[:, 0] - m[:, 1] * b[:, 1]) / det,
                     (m[:, 0] * b[:, 1] - m[:, 1] * b[:, 0]) / det], axis=1)


def kernel_phases(images: np.ndarray, plan: KPPlan, *, start: np.ndarray | None = None,
                  n_iter: int = 3) -> KPResult:
    """Kernel phases (nints, n_kp) of cut ``images`` (nints, ny, nx), each frame re-centred.

    Re-centring: ``start`` (nints, 2) (dx, dy) pixels (e.g. the crop's residual offsets;
    None: zero) removes a first phase ramp; ``n_iter`` rounds then fit the remaining ramp
    on uv points out to a growing radius and remove it, exactly, in the Fourier plane
    (``F exp(+2 pi i f . d)``); the kernel annihilates any ramp, so this only keeps the
    phases away from their wraps.
    """
    four = fourier_at_uv(images, plan)
    shifts = np.zeros((len(four), 2)) if start is None else np.array(start, float).reshape(-1, 2)
    fmax_all = np.hypot(*plan.freqs.T).max()
    ramp = np.exp(2j * np.pi * shifts @ plan.freqs.T)
    for it in range(n_iter):
        fmax = fmax_all * (it + 1) / n_iter + 1e-12
        d = _fit_shift(four * ramp, plan.freqs, fmax)
        shifts = shifts + d
        ramp = np.exp(2j * np.pi * shifts @ plan.freqs.T)
    four = four * ramp
    phases = np.angle(four)
    return KPResult(phases @ plan.K.T, phases, np.abs(four), shifts, four)


def phase_covariance(fourier: np.ndarray, variance: np.ndarray, plan: KPPlan) -> np.ndarray:
    """Covariance (n_uv, n_uv) rad^2 of the Fourier phases of one frame, to first order.

    ``fourier`` (n_uv,) is the frame's (or the mean frame's) transform and ``variance``
    (ny, nx) the per-pixel noise variance (independent pixels) in the images' unit squared.
    With ``a = conj(F) / |F|^2``, ``C_uv = sum_k var_k w_k^2 e^{-2 pi i (f_u - f_v) x_k}`` and
    ``P_uv`` the same at ``f_u + f_v``: ``cov = Re(a_u conj(a_v) C_uv - a_u a_v P_uv) / 2``.
    """
    ny, nx = plan.shape
    step = plan.lattice_step
    idx = np.rint(plan.freqs / step[None, :]).astype(int)
    span = np.abs(idx).max(axis=0) * 2
    di = np.arange(-span[0], span[0] + 1)
    dj = np.arange(-span[1], span[1] + 1)
    x = np.arange(nx) - (nx - 1) / 2.0
    y = np.arange(ny) - (ny - 1) / 2.0
    vw = np.asarray(variance, float) * plan.window**2
    gx = np.exp(-2j * np.pi * np.outer(x, di * step[0]))
    gy = np.exp(-2j * np.pi * np.outer(dj * step[1], y))
    grid = gy @ vw @ gx  # (len(dj), len(di))
    a = np.conj(fourier) / np.maximum(np.abs(fourier) ** 2, 1e-300)
    diff = grid[idx[:, None, 1] - idx[None, :, 1] + span[1], idx[:, None, 0] - idx[None, :, 0]
                + span[0]]
    summ = grid[idx[:, None, 1] + idx[None, :, 1] + span[1], idx[:, None, 0] + idx[None, :, 0]
                + span[0]]
    return 0.5 * np.real(a[:, None] * np.conj(a)[None, :] * diff - a[:, None] * a[None, :] * summ)


def kp_covariance(fourier: np.ndarray, variance: np.ndarray, plan: KPPlan) -> np.ndarray:
    """Covariance (n_kp, n_kp) rad^2 of one frame's kernel phases: ``K C_phase K^T``."""
    c = phase_covariance(fourier, variance, plan)
    return plan.K @ c @ plan.K.T


@dataclass(frozen=True)
class ExposureKP:
    """Kernel phases of every integration of an exposure and what their errors need.

    Attributes
    ----------
    kp : (nints, n_kp) float, rad
    shifts : (nints, 2) float, pixels (re-centring)
    fourier : (nints, n_uv) complex, re-centred transforms
    variance_sum : (ny, nx) float
        Sum over the usable integrations of the per-pixel noise variance (ERR squared).
    usable : (nints,) bool
        Integrations without missing pixels under the window.
    """

    kp: np.ndarray
    shifts: np.ndarray
    fourier: np.ndarray
    variance_sum: np.ndarray
    usable: np.ndarray


def exposure_kernel_phases(images, errors, plan: KPPlan, *, start: np.ndarray | None = None,
                           chunk: int = 256) -> ExposureKP:
    """:func:`kernel_phases` of a cube (nints, ny, nx), chunk by chunk (file-backed cubes
    stream); ``errors`` (same shape, or None) gives the per-pixel variance. Frames with a
    non-finite pixel where the window exceeds 1e-3 are marked unusable (their pixels are
    zeroed so the numbers stay finite)."""
    n = len(images)
    kp = np.empty((n, plan.K.shape[0]))
    shifts = np.empty((n, 2))
    four = np.empty((n, len(plan.freqs)), complex)
    usable = np.ones(n, bool)
    var_sum = np.zeros(plan.shape)
    inside = plan.window > 1e-3
    for a in range(0, n, chunk):
        sl = slice(a, min(a + chunk, n))
        img = np.asarray(images[sl], float)
        bad = ~np.isfinite(img)
        usable[sl] = ~(bad & inside).any(axis=(1, 2))
        img = np.where(bad, 0.0, img)
        res = kernel_phases(img, plan, start=None if start is None else start[sl])
        kp[sl], shifts[sl], four[sl] = res.kp, res.shifts, res.fourier
        if errors is not None:
            e = np.asarray(errors[sl], float) ** 2
            var_sum += np.where(np.isfinite(e), e, 0.0)[usable[sl]].sum(axis=0)
    return ExposureKP(kp, shifts, four, var_sum, usable)


def frame_chi2(kp: np.ndarray, cov: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Reduced chi2 (nints,) of each frame's kernel phases about the median of ``keep``."""
    med = np.median(kp[keep], axis=0)
    d = kp - med
    return np.einsum("ni,ij,nj->n", d, np.linalg.pinv(cov), d) / kp.shape[1]


def calibrate_kernel_phases(kp: np.ndarray, cov: np.ndarray, cal_kp: np.ndarray,
                            cal_cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Calibrated kernel phases (n_kp,) and covariance (n_kp, n_kp): the target's minus the
    plain mean of the calibrators' ``cal_kp`` (ncal, n_kp) (covariances ``cal_cov``
    (ncal, n_kp, n_kp)); the covariance adds the mean's, ``sum(cal_cov) / ncal^2``."""
    cal_kp = np.asarray(cal_kp, float).reshape(-1, len(kp))
    n = len(cal_kp)
    return (np.asarray(kp, float) - cal_kp.mean(axis=0),
            np.asarray(cov, float) + np.asarray(cal_cov, float).sum(axis=0) / n**2)


def saturated_core(dq, peak_xy: tuple[float, float], *, radius: float = 2.0,
                   bit: int = 2, chunk: int = 64) -> np.ndarray:
    """Integrations (nints,) bool whose DQ has ``bit`` (SATURATED) within ``radius``
    pixels of ``peak_xy`` (x, y); ``dq`` (nints, ny, nx) may be file-backed."""
    n, ny, nx = dq.shape
    yy, xx = np.mgrid[0:ny, 0:nx]
    near = np.hypot(xx - peak_xy[0], yy - peak_xy[1]) <= radius
    out = np.zeros(n, bool)
    for a in range(0, n, chunk):
        block = np.asarray(dq[a:a + chunk])
        out[a:a + len(block)] = ((block & bit) != 0)[:, near].any(axis=1)
    return out


def select_kp_frames(kp: np.ndarray, cov: np.ndarray, shifts: np.ndarray, usable: np.ndarray,
                     n_sigma: float) -> np.ndarray:
    """Frames (nints,) kept: usable, centring offset and kernel-phase chi2 not outliers.

    The chi2 of each frame about the median (with the per-frame covariance) is clipped on
    its high side only (``clip_columns`` of -chi2, low side); the re-centring shifts by
    ``clip_offsets``. ``n_sigma`` <= 0 keeps every usable frame.
    """
    keep = usable.copy()
    if n_sigma <= 0 or keep.sum() < 4:
        return keep
    _, z, _ = clip_offsets(shifts[:, 0], shifts[:, 1], keep, n_sigma, floor_px=0.01)
    keep &= z <= n_sigma
    chi2 = frame_chi2(kp, cov, keep)
    keep &= ~clip_columns(-chi2[:, None], keep, n_sigma, side="low").outliers("low")[:, 0]
    return keep
