"""Bad-pixel correction by Fourier power minimisation (Ireland 2013, MNRAS 433, 1718).

An NRM image has no signal outside the mask's MTF support. On the DFT grid of a working
window, ``Z`` is the complement of that support (``ami3.core.mtf.mtf_support``, with the
aliases of frequencies beyond Nyquist folded in, made Hermitian-symmetric) and ``P_Z``
the orthogonal projector onto it in image space:
``P_Z[i, j] = p((r_i - r_j) mod shape)`` with ``p = ifft2(1_Z)`` real, ``p[0, 0] = |Z| / N``.

For a bad-pixel set ``B`` the values ``x_B`` minimising ``|P_Z x|^2`` solve the normal
equations ``M x_B = -(P_Z x_g)_B`` with ``M = P_Z[B, B]`` and ``x_g`` the image with ``B``
zeroed. For any image ``y`` equal to the data off ``B`` this is the Newton step
``y_B <- y_B - M^-1 (P_Z y)_B``, so one projector call per iteration serves both the
solve and the detection of new outliers in the high-passed residual ``P_Z y``.

With white noise ``sigma`` the corrected values err from the noiseless truth with
covariance ``sigma^2 (M^-1 - 1)``; we report ``sqrt(diag M^-1)`` as the ERR inflation factor
(the error of a measured pixel plus that of the solve).

Everything is torch, batched over integrations, on the ``device`` asked for.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as nnf

from ami3.core.mtf import mtf_support
from ami3.instrument.detector import AMI_BAD_BITS

log = logging.getLogger(__name__)

#: MAD of a unit normal.
_MAD_TO_SIGMA = 1.482602218505602
#: Below this null-region fraction (|Z| / N) the correction is poorly constrained and
#: model errors dominate (F277W at the NIRISS pixel scale: ~8 %); a warning says so.
MIN_NULL_FRACTION = 0.2
#: Above this many candidates in one round the ringing test is skipped (pairwise cost).
_MAX_CANDIDATE_PAIRS = 4096
#: Values used for the robust noise scale (a strided subsample of the residuals).
_SCALE_SAMPLES = 50_000


# -- the Fourier null region ---------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class NullRegion:
    """The Fourier null region Z of a working window.

    mask : (ny, nx) bool, fft2 order, True where no NRM signal can be
    kernel : (ny, nx) float64, the projector kernel ``p = ifft2(1_Z).real``
    """

    mask: np.ndarray
    kernel: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        """The working window's shape (ny, nx)."""
        return tuple(self.mask.shape)

    @property
    def fraction(self) -> float:
        """|Z| / N, also ``P_Z[i, i]``."""
        return float(self.kernel[0, 0])

    @property
    def size(self) -> int:
        """|Z|, the number of real constraints on the bad-pixel values."""
        return int(self.mask.sum())


def _point_reflect(a: np.ndarray) -> np.ndarray:
    """a[-k] for an fft2-ordered array."""
    ny, nx = a.shape
    return a[(-np.arange(ny)) % ny][:, (-np.arange(nx)) % nx]


def region_from_support(support: np.ndarray) -> NullRegion:
    """NullRegion from a boolean support (ny, nx) in fft2 order (symmetrised)."""
    support = np.asarray(support, bool)
    z = ~(support | _point_reflect(support))
    kernel = np.fft.ifft2(z.astype(float)).real
    z.setflags(write=False)
    kernel.setflags(write=False)
    return NullRegion(mask=z, kernel=kernel)


def aliased_support(shape: tuple[int, int], pixel_scale_mas: tuple[float, float],
                    filter_name: str, *, threshold: float = 1e-3, dilate: int = 0,
                    n_wavelengths: int = 3, oversample: int = 3,
                    pupil: str = "NRM") -> np.ndarray:
    """MTF support (ny, nx), fft2 order, folded back from beyond the Nyquist frequency.

    An undersampled band (F277W) puts signal at frequencies above Nyquist, which the
    detector aliases onto the grid; the support is computed on a grid ``oversample``
    times wider in frequency (same spacing) and wrapped modulo the grid.
    """
    ny, nx = shape
    big = mtf_support((oversample * ny, oversample * nx),
                      (pixel_scale_mas[0] / oversample, pixel_scale_mas[1] / oversample),
                      filter_name, threshold=threshold, dilate=dilate,
                      n_wavelengths=n_wavelengths, pupil=pupil)
    folded = np.zeros(shape, bool)
    rows = np.arange(oversample * ny) % ny
    cols = np.arange(oversample * nx) % nx
    np.logical_or.at(folded, (rows[:, None], cols[None, :]), big)
    return folded


@lru_cache(maxsize=16)
def _null_region_cached(shape: tuple[int, int], pixel_scale: tuple[float, float],
                        filter_name: str, threshold: float, dilate: int,
                        n_wavelengths: int, pupil: str) -> NullRegion:
    return region_from_support(aliased_support(shape, pixel_scale, filter_name,
                                               threshold=threshold, dilate=dilate,
                                               n_wavelengths=n_wavelengths, pupil=pupil))


def null_region(shape: tuple[int, int], pixel_scale_mas: tuple[float, float],
                filter_name: str, *, threshold: float = 1e-3, dilate: int = 0,
                n_wavelengths: int = 3, pupil: str = "NRM") -> NullRegion:
    """Z for a window ``shape`` (ny, nx), pixel scales (x, y) mas, filter; cached.

    ``pupil``: "NRM" (the mask's MTF) or "CLEARP" (the full pupil's transfer-function
    support, :func:`ami3.core.mtf.clearp_support`).

    The support is where the band-averaged MTF (``ami3.core.mtf``, ``n_wavelengths``
    across the band) exceeds ``threshold``, grown by ``dilate`` Fourier pixels, including
    the aliases of frequencies beyond Nyquist (:func:`aliased_support`).
    """
    return _null_region_cached(tuple(int(s) for s in shape),
                               tuple(round(float(s), 4) for s in pixel_scale_mas),
                               str(filter_name).upper(), float(threshold), int(dilate),
                               int(n_wavelengths), str(pupil).strip().upper() or "NRM")


def bad_pixel_mask(sci: np.ndarray, dq: np.ndarray | None, bits: int = int(AMI_BAD_BITS)
                   ) -> np.ndarray:
    """Bad pixels (nints, ny, nx) bool: ``dq & bits`` set, or SCI not finite."""
    bad = ~np.isfinite(sci)
    if dq is not None:
        bad |= (np.asarray(dq, np.uint32) & np.uint32(bits)) != 0
    return bad


# -- the projector ---------------------------------------------------------------------------
class ZProjector:
    """``P_Z`` applied to a batch of images by real matrix DFTs, without transposes.

    Along x a real DFT to the non-negative frequencies k < ``nx // 2 + 1`` (one GEMM
    giving a (re/im, k, B, ny) layout); along y, for each such column k, the circulant
    (ny, ny) complex operator ``G_k = F^H diag(Z[:, k]) F / ny`` (batched GEMMs with k as
    the batch); then the inverse real DFT along x (one GEMM). Columns where ``G_k`` is 0
    are skipped; when more columns are wholly in Z (``G_k = 1``) than wholly outside it,
    the complement is used instead, ``P_Z y = y - P_S y`` with only the columns touching
    the support S (F480M on 69x69: 26 of 35 columns, ~1.0 M multiply-adds an image
    instead of 1.3 M).
    """

    def __init__(self, region: NullRegion, *, device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float32) -> None:
        ny, nx = region.shape
        nk = nx // 2 + 1
        z = region.mask[:, :nk].astype(float)
        self.complement = int((z == 1).all(0).sum()) > int((z == 0).all(0).sum())
        if self.complement:
            z = 1.0 - z
        cols = np.flatnonzero(z.any(0))  # the columns with G_k != 0
        ang = 2 * np.pi * np.outer(cols, np.arange(nx)) / nx  # (nc, nx)
        w = np.where((cols == 0) | (2 * cols == nx), 1.0, 2.0)[:, None]
        fx = np.stack([np.cos(ang), -np.sin(ang)], 0)  # (2, nc, nx)
        ix = fx * w / nx
        # G_k is circulant: G_k[a, b] = ifft(Z[:, k])[(a - b) mod ny]
        gen = np.fft.ifft(z[:, cols], axis=0)  # (ny, nc)
        lag = (np.arange(ny)[:, None] - np.arange(ny)[None, :]) % ny
        gt = np.moveaxis(gen[lag], 2, 0).transpose(0, 2, 1)  # (nc, ny, ny): G_k^T
        kw = dict(device=device, dtype=dtype)
        self.fx = torch.as_tensor(fx.reshape(2 * len(cols), nx), **kw)
        self.ix = torch.as_tensor(ix.reshape(2 * len(cols), nx), **kw)
        self.grt = torch.as_tensor(np.ascontiguousarray(gt.real), **kw)
        self.git = torch.as_tensor(np.ascontiguousarray(gt.imag), **kw)
        self.shape, self.nk, self.cols = (ny, nx), nk, cols

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        """P_Z images, (B, ny, nx) -> (B, ny, nx)."""
        b = images.shape[0]
        (ny, nx), nc = self.shape, len(self.cols)
        flat = images.reshape(b * ny, nx)
        if nc == 0:
            return images.clone() if self.complement else torch.zeros_like(images)
        a = (self.fx @ flat.T).view(2, nc, b, ny)
        c = torch.empty(2, nc, b, ny, dtype=a.dtype, device=a.device)
        torch.bmm(a[0], self.grt, out=c[0])
        c[0].baddbmm_(a[1], self.git, alpha=-1)
        torch.bmm(a[0], self.git, out=c[1])
        c[1].baddbmm_(a[1], self.grt)
        c = c.view(2 * nc, b * ny)
        if self.complement:
            return torch.addmm(flat, c.T, self.ix, alpha=-1).view(b, ny, nx)
        return (c.T @ self.ix).view(b, ny, nx)


@lru_cache(maxsize=8)
def _projector(region: NullRegion, device: str, dtype: torch.dtype) -> ZProjector:
    return ZProjector(region, device=device, dtype=dtype)


def residual_noise(region: NullRegion, sigma: np.ndarray) -> np.ndarray:
    """Standard deviation (ny, nx) of ``P_Z n`` for independent noise of std ``sigma``.

    ``var(P_Z n)_i = sum_j p(r_i - r_j)^2 sigma_j^2``, a periodic convolution.
    """
    k2 = np.fft.fft2(region.kernel ** 2)
    var = np.fft.ifft2(np.fft.fft2(np.asarray(sigma, float) ** 2) * k2).real
    return np.sqrt(np.maximum(var, 1e-30))


# -- the linear solve ------------------------------------------------------------------------
@dataclass
class SolveResult:
    """Newton step for one batch: ``y_B -= delta``.

    delta : (B, nb) values to subtract at the listed pixels
    inflation : (B, nb) sqrt(diag M^-1), the ERR factor of each corrected pixel
    ok : (B,) bool, the factorisation succeeded
    """

    delta: torch.Tensor
    inflation: torch.Tensor
    ok: torch.Tensor


def _kernel_at(kernel: torch.Tensor, ia: torch.Tensor, ib: torch.Tensor) -> torch.Tensor:
    """kernel[(ya - yb) % ny, (xa - xb) % nx] for flat indices broadcast against each other."""
    ny, nx = kernel.shape
    dy = torch.remainder(ia // nx - ib // nx, ny)
    dx = torch.remainder(ia % nx - ib % nx, nx)
    return kernel[dy, dx]


def _factor(m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Cholesky factor, success flag and sqrt(diag M^-1) of (..., nb, nb) SPD matrices."""
    chol, info = torch.linalg.cholesky_ex(m)
    ok = info == 0
    eye = torch.eye(m.shape[-1], dtype=m.dtype, device=m.device).expand_as(m)
    safe = torch.where(ok[..., None, None], chol, eye)
    linv = torch.linalg.solve_triangular(safe, eye, upper=False)
    return safe, ok, torch.sqrt((linv ** 2).sum(-2))


def solve_shared(kernel: torch.Tensor, idx: torch.Tensor, images: torch.Tensor
                 ) -> SolveResult:
    """Values at bad pixels ``idx`` (nb,) flat, shared by all images (B, N) zero there.

    One factorisation; the right-hand sides ``(P_Z x_g)_B`` come from a (B, N) x (N, nb)
    product with the projector rows, no FFT.
    """
    n = images.shape[-1]
    m = _kernel_at(kernel, idx[:, None], idx[None, :])
    chol, ok, infl = _factor(m)
    rows = _kernel_at(kernel, idx[:, None], torch.arange(n, device=idx.device)[None, :])
    rhs = images @ rows.T  # (B, nb)
    delta = torch.cholesky_solve(rhs.T, chol).T
    b = images.shape[0]
    return SolveResult(delta=delta, inflation=infl.expand(b, -1), ok=ok.expand(b))


def solve_batched(kernel: torch.Tensor, idx: torch.Tensor, valid: torch.Tensor,
                  resid_b: torch.Tensor) -> SolveResult:
    """Newton step for per-image bad sets padded to nb: idx, valid (B, nb); resid_b (B, nb).

    ``resid_b`` is ``(P_Z y)`` at the listed pixels; padded entries get an identity row.
    """
    m = _kernel_at(kernel, idx[:, :, None], idx[:, None, :])
    vv = valid[:, :, None] & valid[:, None, :]
    eye = torch.eye(idx.shape[1], dtype=m.dtype, device=m.device)
    m = torch.where(vv, m, eye.expand_as(m))
    chol, ok, infl = _factor(m)
    rhs = torch.where(valid, resid_b, torch.zeros_like(resid_b))
    delta = torch.cholesky_solve(rhs[..., None], chol)[..., 0]
    return SolveResult(delta=delta * valid, inflation=infl, ok=ok)


def padded_indices(mask: torch.Tensor, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat indices (B, width) of the True entries of ``mask`` (B, N), and their validity."""
    rows, cols = torch.nonzero(mask, as_tuple=True)
    pos = (torch.cumsum(mask, 1) - 1)[rows, cols]
    idx = torch.zeros(mask.shape[0], width, dtype=torch.long, device=mask.device)
    valid = torch.zeros(mask.shape[0], width, dtype=torch.bool, device=mask.device)
    idx[rows, pos] = cols
    valid[rows, pos] = True
    return idx, valid


# -- the iteration -------------------------------------------------------------------------
@dataclass(frozen=True)
class BadPixOptions:
    """Knobs of :func:`correct_bad_pixels`.

    n_sigma : detection threshold on the noise-normalised high-pass residual, in units of
        its robust (MAD) scale
    max_iter : detection/re-solve rounds at most
    detect : look for new outliers at all
    max_bad_fraction : an integration with more bad pixels than this fraction of |Z| is
        unusable (the null region cannot constrain them)
    max_inflation : an integration whose worst corrected pixel has sqrt(diag M^-1) above
        this is unusable (ill-posed, e.g. a large bad cluster)
    edge : pixels this close to the window border are not searched for new outliers (the
        DFT's periodic wrap puts the truncated PSF wings there); they are still corrected
        when flagged
    chunk : integrations processed together (memory); the detection threshold is set by
        the first chunk and kept for the others
    min_scale : floor on the robust scale, so that noiseless or over-smooth data (MAD near
        0) never flag pixels below ``n_sigma * min_scale`` expected sigmas
    """

    n_sigma: float = 5.0
    max_iter: int = 10
    detect: bool = True
    max_bad_fraction: float = 0.25
    max_inflation: float = 10.0
    edge: int = 2
    chunk: int = 256
    min_scale: float = 1.0


@dataclass
class BadPixResult:
    """Outcome of :func:`correct_bad_pixels` for one exposure.

    images : (nints, ny, nx) float32, corrected (unusable integrations as given)
    bad : (nints, ny, nx) bool, bad on input (DQ bits or not finite)
    new : (nints, ny, nx) bool, outliers found by the detection
    inflation : (nints, ny, nx) float32, ERR factor sqrt(diag M^-1) of corrected pixels, 1
        elsewhere
    usable : (nints,) bool, the correction succeeded
    reasons : why each unusable integration is unusable ("" for usable ones)
    n_iter : detection rounds run
    noise_scale : robust scale of the noise-normalised residual (1 when the expected noise
        is right)
    """

    images: np.ndarray
    bad: np.ndarray
    new: np.ndarray
    inflation: np.ndarray
    usable: np.ndarray
    reasons: tuple[str, ...]
    n_iter: int
    noise_scale: float

    @property
    def n_flagged(self) -> np.ndarray:
        """(nints,) bad pixels on input."""
        return self.bad.sum(axis=(1, 2))

    @property
    def n_new(self) -> np.ndarray:
        """(nints,) newly found outliers."""
        return self.new.sum(axis=(1, 2))

    @property
    def n_corrected(self) -> np.ndarray:
        """(nints,) pixels replaced (0 for unusable integrations)."""
        return np.where(self.usable, (self.bad | self.new).sum(axis=(1, 2)), 0)


class _State:
    """Working tensors of one chunk of integrations (flattened images).

    ``out`` and ``inflation`` are the chunk's slices of the result arrays (float32); on
    the CPU in float32 the working tensors are views of them (no copies), elsewhere
    :meth:`finish` copies back.
    """

    def __init__(self, images: np.ndarray, out: np.ndarray, inflation: np.ndarray,
                 bad: np.ndarray, region: NullRegion, device: str | torch.device,
                 dtype: torch.dtype) -> None:
        nints, n = out.shape[0], out.shape[1] * out.shape[2]
        kw = dict(device=device, dtype=dtype)
        self.out, self.out_inflation = out, inflation
        src = out if dtype == torch.float32 else np.asarray(images, dtype=np.float64)
        self.y = torch.from_numpy(src).reshape(nints, n).to(**kw)
        if self.y.data_ptr() == src.ctypes.data and src is not out:
            self.y = self.y.clone()  # never write into the caller's array
        self.inflation = torch.from_numpy(inflation).reshape(nints, n).to(**kw)
        flat_bad = bad.reshape(nints, n)
        self.bad = torch.from_numpy(flat_bad.copy()).to(device)
        if np.count_nonzero(flat_bad):  # (the whole-array count is the fast one)
            self.counts = torch.from_numpy(np.count_nonzero(flat_bad, axis=1)).to(device)
            self.y.masked_fill_(self.bad, 0.0)
        else:
            self.counts = torch.zeros(nints, dtype=torch.long, device=device)
        self.usable = torch.ones(nints, dtype=torch.bool, device=device)
        self.reasons = [""] * nints
        self.kernel = torch.as_tensor(np.array(region.kernel), **kw)

    def finish(self, images: np.ndarray) -> np.ndarray:
        """Write the corrected images and ERR factors back; (nints,) usable."""
        usable = self.usable.cpu().numpy()
        for tensor, array in ((self.y, self.out), (self.inflation, self.out_inflation)):
            flat = array.reshape(tensor.shape)
            if tensor.data_ptr() != torch.from_numpy(flat).data_ptr():
                flat[...] = tensor.cpu().numpy()
        self.out[~usable] = images[~usable]
        self.out_inflation[~usable] = 1.0
        return usable

    def fail(self, ids: torch.Tensor, why: str) -> None:
        for i in ids.tolist():
            if self.usable[i]:
                self.reasons[i] = why
        self.usable[ids] = False

    def check_counts(self, ids: torch.Tensor, limit: int,
                     nb: torch.Tensor | None = None) -> torch.Tensor:
        """Mark integrations with too many bad pixels unusable; return the others.

        ``nb`` : bad-pixel counts of all rows when already known.
        """
        nb = self.bad[ids].sum(1) if nb is None else nb[ids]
        over = ids[nb > limit]
        if len(over):
            self.fail(over, f"more bad pixels than the null region can constrain "
                            f"(> {limit} of {self.bad.shape[1]})")
        return ids[nb <= limit]


def _take(t: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
    """Rows ``ids`` (sorted, unique) of ``t``; no copy when they are all the rows."""
    return t if ids.numel() == t.shape[0] else t[ids]


def _apply(state: _State, sel: torch.Tensor, idx: torch.Tensor, valid: torch.Tensor,
           res: SolveResult, max_inflation: float) -> None:
    """Write a Newton step and the ERR factors for integrations ``sel``."""
    y = state.y[sel]
    y.scatter_add_(1, idx, -res.delta)
    state.y[sel] = y
    infl = torch.ones_like(y)
    infl.scatter_add_(1, idx, (res.inflation - 1) * valid)
    state.inflation[sel] = infl
    worst = torch.where(valid, res.inflation, torch.zeros_like(res.inflation)).amax(1)
    state.fail(sel[~res.ok], "the bad-pixel system is singular")
    bad = sel[res.ok & (worst > max_inflation)]
    if len(bad):
        state.fail(bad, f"ill-posed correction (ERR inflation > {max_inflation:g})")


def _solve_all(state: _State, ids: torch.Tensor, resid: torch.Tensor | None,
               proj: ZProjector, max_inflation: float) -> None:
    """Re-solve every bad pixel of integrations ``ids`` (resid: P_Z y for them, or None)."""
    if len(ids) == 0:
        return
    ny, nx = proj.shape
    bad = _take(state.bad, ids)
    if resid is None and bool((bad == bad[:1]).all()):
        idx = torch.nonzero(bad[0])[:, 0]
        res = solve_shared(state.kernel, idx, _take(state.y, ids))
        valid = torch.ones(len(ids), len(idx), dtype=torch.bool, device=idx.device)
        _apply(state, ids, idx.expand(len(ids), -1), valid, res, max_inflation)
        return
    if resid is None:
        resid = proj(_take(state.y, ids).view(-1, ny, nx)).reshape(len(ids), -1)
    width = (bad.sum(1) + 7) // 8 * 8
    for w in torch.unique(width).tolist():
        part = width == w
        sel = ids[part]
        idx, valid = padded_indices(bad[part], int(w))
        res = solve_batched(state.kernel, idx, valid, torch.gather(resid[part], 1, idx))
        _apply(state, sel, idx, valid, res, max_inflation)


def _robust_scale(resid: torch.Tensor, inv_noise: torch.Tensor, bad: torch.Tensor) -> float:
    """1.4826 x median |resid / noise| over good pixels, from a strided subsample."""
    step = max(1, resid.numel() // _SCALE_SAMPLES)
    pos = torch.arange(0, resid.numel(), step, device=resid.device)
    vals = (resid.reshape(-1)[::step] * inv_noise[pos % resid.shape[1]]).abs_()
    vals = vals[~bad.reshape(-1)[::step]]
    return float(_MAD_TO_SIGMA * vals.median()) if vals.numel() else 1.0


def _local_maxima(z: torch.Tensor, above: torch.Tensor, bad: torch.Tensor,
                  shape: tuple[int, int]) -> torch.Tensor:
    """Entries of ``above`` (B, N), not ``bad``, whose z is >= all 8 neighbours."""
    ny, nx = shape
    b, i = torch.nonzero(above, as_tuple=True)
    good = ~bad[b, i]
    b, i = b[good], i[good]
    out = torch.zeros_like(above)
    if len(b) == 0:
        return out
    y, x, val = i // nx, i % nx, z[b, i]
    keep = torch.ones_like(val, dtype=torch.bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy or dx:
                j = (y + dy).clamp(0, ny - 1) * nx + (x + dx).clamp(0, nx - 1)
                keep &= z[b, j] <= val
    out[b[keep], i[keep]] = True
    return out


def _suppress_ringing(new: torch.Tensor, z: torch.Tensor, resid: torch.Tensor,
                      kernel: torch.Tensor, inv_noise: torch.Tensor, thr: float
                      ) -> torch.Tensor:
    """Drop candidates explained by the ringing of stronger ones in the same image.

    An outlier of residual r_s adds ``r_s p(d) / p(0)`` at distance d; a candidate is kept
    when its z minus the summed ringing of every stronger candidate still exceeds the
    threshold (CLEAN-like: the rest are found next round if real).
    """
    b, i = torch.nonzero(new, as_tuple=True)
    if len(b) < 2 or len(b) > _MAX_CANDIDATE_PAIRS:
        return new
    zc, rc = z[b, i], resid[b, i].abs()
    stronger = (b[:, None] == b[None, :]) & (zc[None, :] > zc[:, None])  # [candidate, s]
    ratio = _kernel_at(kernel, i[:, None], i[None, :]).abs() / kernel[0, 0]
    ring = (stronger * ratio * rc[None, :]).sum(1) * inv_noise[i]
    keep = zc - ring > thr
    out = torch.zeros_like(new)
    out[b[keep], i[keep]] = True
    return out


def _detect(state: _State, ids: torch.Tensor, proj: ZProjector, noise: _NoiseWeights,
            threshold: float | None, options: BadPixOptions
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, float]:
    """New outliers (len(ids), N) of integrations ``ids``, which have any (len(ids),),
    their residual and the scale.

    A pixel is new when its |residual| / expected noise exceeds the threshold and is the
    largest in its 3x3 neighbourhood (a bright outlier's ringing is not flagged; the
    re-solve reveals any real neighbour on the next round). Pixels within
    ``options.edge`` of the border have zero weight; only the images whose largest
    weighted residual exceeds the threshold are searched pixel by pixel.
    """
    ny, nx = proj.shape
    resid = proj(_take(state.y, ids).view(-1, ny, nx)).reshape(len(ids), -1)
    bad = _take(state.bad, ids)
    if threshold is None:
        scale = max(_robust_scale(resid, noise.inv, bad), options.min_scale)
        thr = options.n_sigma * scale
    else:
        scale, thr = threshold / options.n_sigma, threshold
    z = noise.weighted(resid)  # ~0 at solved bad pixels and the edge
    rows = torch.nonzero(z.amax(1) > thr)[:, 0]
    new = torch.zeros_like(bad)
    has = torch.zeros(len(ids), dtype=torch.bool, device=bad.device)
    if len(rows):
        zr = z[rows]
        cand = _local_maxima(zr, zr > thr, bad[rows], (ny, nx))
        found = _suppress_ringing(cand, zr, resid[rows], state.kernel, noise.inv, thr)
        new[rows] = found
        has[rows] = found.any(1)
    return new, has, resid, scale


@dataclass
class _NoiseWeights:
    """inv : (N,) 1 / std of the residual; searched : the same, 0 within the edge.

    ``weighted(resid)`` gives ``|resid * searched|`` in a buffer reused across chunks.
    """

    inv: torch.Tensor
    searched: torch.Tensor
    _buffer: torch.Tensor | None = None

    def weighted(self, resid: torch.Tensor) -> torch.Tensor:
        if self._buffer is None or self._buffer.numel() < resid.numel():
            self._buffer = torch.empty(resid.numel(), dtype=resid.dtype, device=resid.device)
        z = self._buffer[:resid.numel()].view(resid.shape)
        return torch.mul(resid, self.searched, out=z).abs_()


def _noise_weights(region: NullRegion, sigma: np.ndarray, edge: int,
                   device: str | torch.device, dtype: torch.dtype) -> _NoiseWeights:
    inv = 1.0 / residual_noise(region, sigma)
    searched = inv.copy()
    if edge > 0:
        for sl in (np.s_[:edge, :], np.s_[-edge:, :], np.s_[:, :edge], np.s_[:, -edge:]):
            searched[sl] = 0.0
    kw = dict(device=device, dtype=dtype)
    return _NoiseWeights(torch.as_tensor(inv.ravel(), **kw),
                         torch.as_tensor(searched.ravel(), **kw))


class BadPixCorrector:
    """:func:`correct_bad_pixels` one block of integrations at a time, in order.

    The blocks must be the exposure's consecutive ``options.chunk``-integration chunks
    (the last may be shorter): the detection threshold is set by the first and kept for
    the others, exactly as :func:`correct_bad_pixels` does over the whole cube. After the
    last block ``n_iter`` and ``noise_scale`` describe the whole exposure.
    """

    def __init__(self, region: NullRegion, sigma: np.ndarray,
                 options: BadPixOptions = BadPixOptions(), *,
                 device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32) -> None:
        if region.fraction < MIN_NULL_FRACTION:
            log.warning("the Fourier null region is only %.0f %% of the plane (undersampled "
                        "band?): corrected pixel values are poorly constrained",
                        100 * region.fraction)
        if np.shape(sigma) != region.shape:
            raise ValueError(f"sigma must be {region.shape}, got {np.shape(sigma)}")
        self.region, self.options, self.device, self.dtype = region, options, device, dtype
        self.proj = _projector(region, str(device), dtype)
        self.noise = _noise_weights(region, sigma, options.edge, device, dtype)
        self.threshold: float | None = None
        self.n_iter = 0
        self.done = 0  # integrations corrected so far

    @property
    def noise_scale(self) -> float:
        """Robust scale of the noise-normalised residual (1 when the expected noise is right;
        1.0 before the first block sets the threshold)."""
        return 1.0 if self.threshold is None else self.threshold / self.options.n_sigma

    def __call__(self, images: np.ndarray, bad: np.ndarray) -> BadPixResult:
        """Correct the next block ``images`` (m, ny, nx) with known-bad mask ``bad``."""
        images = np.asarray(images)
        if images.ndim != 3 or images.shape[1:] != self.region.shape:
            raise ValueError(f"images must be (nints, {self.region.shape[0]}, "
                             f"{self.region.shape[1]}), got {images.shape}; build the "
                             "NullRegion for the window shape")
        if len(images) > self.options.chunk:
            raise ValueError(f"a block holds at most options.chunk = {self.options.chunk} "
                             f"integrations, got {len(images)}")
        bad_known = np.broadcast_to(np.asarray(bad, bool), images.shape)
        flagged = np.isfinite(images, out=np.empty(images.shape, bool))
        np.logical_not(flagged, out=flagged)
        flagged |= bad_known
        out = np.array(images, dtype=np.float32)
        new = np.zeros(images.shape, bool)
        inflation = np.ones(images.shape, np.float32)
        state = _State(images, out, inflation, flagged, self.region, self.device, self.dtype)
        n_iter, self.threshold = _correct_chunk(state, new, self.region, self.proj,
                                                self.noise, self.options, self.threshold)
        usable = state.finish(images)
        self.n_iter = max(self.n_iter, n_iter)
        for i in np.flatnonzero(~usable):
            log.warning("integration %d: bad-pixel correction impossible: %s",
                        self.done + i, state.reasons[i])
        self.done += len(images)
        return BadPixResult(images=out, bad=flagged, new=new, inflation=inflation,
                            usable=usable, reasons=tuple(state.reasons), n_iter=n_iter,
                            noise_scale=self.noise_scale)


def correct_bad_pixels(images: np.ndarray, bad: np.ndarray, sigma: np.ndarray,
                       region: NullRegion, options: BadPixOptions = BadPixOptions(), *,
                       device: str | torch.device = "cpu",
                       dtype: torch.dtype = torch.float32) -> BadPixResult:
    """Correct known bad pixels and find new ones, integration by integration (batched).

    Parameters
    ----------
    images : (nints, ny, nx) float array, DN/s; NaN allowed (treated as bad)
    bad : (nints, ny, nx) bool, pixels known bad (e.g. from :func:`bad_pixel_mask`)
    sigma : (ny, nx) float, expected noise per pixel (same unit as images), used to
        normalise the high-pass residual; its overall scale does not matter (MAD)
    region : the window's null region, ``region.shape == (ny, nx)``
    options : thresholds and limits, see :class:`BadPixOptions`
    device, dtype : where and in what precision torch computes

    Returns
    -------
    BadPixResult (the chunks of :class:`BadPixCorrector`, joined)
    """
    images = np.asarray(images)
    if images.ndim != 3 or images.shape[1:] != region.shape:
        raise ValueError(f"images must be (nints, {region.shape[0]}, {region.shape[1]}), "
                         f"got {images.shape}; build the NullRegion for the window shape")
    bad_known = np.broadcast_to(np.asarray(bad, bool), images.shape)
    corrector = BadPixCorrector(region, sigma, options, device=device, dtype=dtype)
    parts = [corrector(images[lo:lo + options.chunk], bad_known[lo:lo + options.chunk])
             for lo in range(0, images.shape[0], options.chunk)]
    if not parts:
        empty = np.zeros(images.shape, bool)
        return BadPixResult(images=np.array(images, np.float32), bad=empty, new=empty,
                            inflation=np.ones(images.shape, np.float32),
                            usable=np.ones(0, bool), reasons=(), n_iter=0, noise_scale=1.0)
    return BadPixResult(
        images=np.concatenate([p.images for p in parts]),
        bad=np.concatenate([p.bad for p in parts]),
        new=np.concatenate([p.new for p in parts]),
        inflation=np.concatenate([p.inflation for p in parts]),
        usable=np.concatenate([p.usable for p in parts]),
        reasons=tuple(r for p in parts for r in p.reasons),
        n_iter=corrector.n_iter, noise_scale=corrector.noise_scale)


def _correct_chunk(state: _State, new_out: np.ndarray, region: NullRegion, proj: ZProjector,
                   noise: _NoiseWeights, options: BadPixOptions, threshold: float | None
                   ) -> tuple[int, float | None]:
    """The iteration on one chunk of integrations; the threshold carries across chunks.

    Fills ``new_out`` (nints, ny, nx) with the outliers found; returns the rounds run and
    the threshold.
    """
    limit = int(options.max_bad_fraction * region.size)
    device = state.y.device
    everyone = torch.arange(state.y.shape[0], device=device)
    nb = state.counts
    ids = state.check_counts(everyone, limit, nb)
    _solve_all(state, ids[nb[ids] > 0], None, proj, options.max_inflation)
    new_total = None
    check, n_iter = everyone[state.usable], 0
    while options.detect and len(check) and n_iter < options.max_iter:
        n_iter += 1
        new, has, resid, scale = _detect(state, check, proj, noise, threshold, options)
        threshold = options.n_sigma * scale
        if not bool(has.any()):
            break
        if new_total is None:
            new_total = torch.zeros_like(state.bad)
        sel = check[has]
        state.bad[sel] |= new[has]
        new_total[sel] |= new[has]
        keep = state.check_counts(sel, limit)
        _solve_all(state, keep, resid[has][torch.isin(sel, keep)], proj, options.max_inflation)
        check = keep[state.usable[keep]]
    if new_total is not None:
        new_out[...] = new_total.reshape(new_out.shape).cpu().numpy()
    return n_iter, threshold


# -- the comparison baseline -----------------------------------------------------------------
def gaussian_interpolation(images: np.ndarray, bad: np.ndarray, *, stddev: float = 1.0
                           ) -> np.ndarray:
    """The AMICAL approach: bad pixels from a Gaussian-weighted mean of good neighbours.

    Normalised convolution with a (8 stddev + 1)-square Gaussian kernel, as
    ``astropy.convolution.interpolate_replace_nans(image, Gaussian2DKernel(stddev))``.

    images, bad : (nints, ny, nx); returns (nints, ny, nx) float32.
    """
    x = torch.as_tensor(np.asarray(images), dtype=torch.float64)
    good = torch.as_tensor(~np.asarray(bad) & np.isfinite(images), dtype=torch.float64)
    half = int(4 * stddev)
    t = torch.arange(-half, half + 1, dtype=torch.float64)
    g = torch.exp(-0.5 * (t / stddev) ** 2)
    k = (g[:, None] * g[None, :])[None, None]
    num = nnf.conv2d((torch.nan_to_num(x) * good)[:, None], k, padding=half)[:, 0]
    den = nnf.conv2d(good[:, None], k, padding=half)[:, 0]
    fill = num / torch.clamp(den, min=1e-300)
    return torch.where(good.bool(), x, fill).numpy().astype(np.float32)
