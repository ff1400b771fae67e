"""Per-integration NRM observables: complex visibilities, V2, bispectra, CP, CA.

For every integration (batched in torch, streamed in chunks so memory stays flat):

1. find the PSF centre c to sub-pixel precision from the phase slope of the image's
   transform at the lowest frequencies (inside the zero-baseline peak, where the OTF is
   real and positive, so hole pistons do not enter); start from the crop step's centres
   when given. The window is re-centred on c at each iteration, so a centrosymmetric
   PSF stays centrosymmetric and no integer-pixel centring floor remains;
2. window the image at c and take its transform at the splodges (matrix DFT at the exact
   frequencies, or a full FFT and matched-filter weights for the grid methods), with the
   phase referenced to c (the residual tip/tilt removed);
3. V = S / S(0) / T, with T the same filter's response to a model point source, so a
   point source gives |V| ~ 1 and closure amplitudes ~ 1;
4. V2 = |V|^2 - bias, the bias from the mean power at frequencies outside the MTF support;
5. bispectrum V_ij V_jk conj(V_ik), closure phase, closure amplitudes.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace
from functools import lru_cache, partial

import numpy as np
import torch

from ami3.core.averaging import closure_amplitudes
from ami3.core.cubes import Progress, chunks
from ami3.core.fringes import (
    COS,
    N_BASELINES,
    NOISE_SAMPLE,
    SIN,
    TILT,
    FringeOperator,
    centred_point_source,
    fringe_operator,
    smooth_reach,
)
from ami3.core.names import FRINGE_MAX_REACH, FRINGE_WEIGHTS  # noqa: F401  (re-exported)
from ami3.core.response import ResponseMaps, padded_point_source, response_maps
from ami3.core.splodges import (
    GRID_METHODS,
    METHODS,
    SplodgeGeometry,
    grid_weights,
    model_point_source,
    noise_frequencies,
    splodge_geometry,
)
from ami3.core.windows import WINDOW_KINDS, centred_windows, pixel_coordinates
from ami3.instrument import HOLE_FLAT_TO_FLAT_M, get_filter
from ami3.instrument.mask import triangle_baselines
from ami3.threads import cpu_threads

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ExtractOptions:
    """How to extract; every field hashable (plans are cached on it).

    method : one of METHODS; window : one of WINDOW_KINDS; window_radius : pixels;
    window_order : super-Gaussian exponent; rotation_deg, scale : mask rotation and
    magnification; flat_to_flat : hole size, m; n_noise : noise-bias frequencies;
    pixel_mtf : include the pixel-box transfer in the point-source model;
    n_iter : centring iterations (None: 2 with given centres, 4 without);
    fringe_weights : ``fringe`` method only: "noise" (photon + read noise fitted to the
    data) or "uniform" pixel weights; fringe_reach : ``fringe`` only, pixels: flux and
    visibilities exact for point sources up to this far from the centre
    (``ami3.core.fringes.faithful_projection``; 0, the default: the plain fit).
    """

    method: str = "dft"
    window: str = "supergauss"
    window_radius: float = 24.0
    window_order: float = 4.0
    rotation_deg: float = 0.0
    scale: float = 1.0
    flat_to_flat: float = HOLE_FLAT_TO_FLAT_M
    n_noise: int = 16
    pixel_mtf: bool = True
    n_iter: int | None = None
    fringe_weights: str = "noise"
    fringe_reach: float = 0.0

    def __post_init__(self) -> None:
        if self.fringe_weights not in FRINGE_WEIGHTS:
            raise ValueError(f"unknown fringe_weights {self.fringe_weights!r}; use one of "
                             f"{', '.join(FRINGE_WEIGHTS)}")
        if not 0.0 <= self.fringe_reach <= FRINGE_MAX_REACH:
            raise ValueError(f"fringe_reach must be 0-{FRINGE_MAX_REACH:g} pixels, got "
                             f"{self.fringe_reach}")
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; use one of {', '.join(METHODS)}")
        if self.window not in WINDOW_KINDS:
            raise ValueError(f"unknown window {self.window!r}; use one of "
                             f"{', '.join(WINDOW_KINDS)}")


@dataclass(frozen=True)
class ExtractionPlan:
    """Everything precomputed for one (shape, pixel scale, filter, options).

    freq : (ncol, 2) cycles/pixel of the DFT columns: DC, tilt x, tilt y, [21 splodges for
    ``dft``], then ``n_noise`` noise frequencies. transfer : (21,) point-source response.
    bias_factor : (21,) noise power of each splodge estimate relative to one frequency's.
    """

    geom: SplodgeGeometry
    options: ExtractOptions
    freq: np.ndarray
    grid_index: np.ndarray | None
    grid_weight: np.ndarray | None
    transfer: np.ndarray
    bias_factor: np.ndarray
    _kernels: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def n_splodge_cols(self) -> int:
        """DFT columns for the 21 splodges: 21 for the ``dft`` method, else 0."""
        return 21 if self.options.method == "dft" else 0

    def kernel(self, device, dtype, window_centre: tuple[float, float] | None = None
               ) -> torch.Tensor:
        """Real DFT kernel (npix, 2 ncol) [cos | -sin] on ``device`` (cached).

        With ``window_centre`` (cx, cy) the window centred there is folded in.
        """
        if window_centre is not None:
            key = (str(device), dtype, round(float(window_centre[0]), 6),
                   round(float(window_centre[1]), 6))
            if key not in self._kernels:
                if len(self._kernels) > 8:
                    self._kernels.clear()
                o = self.options
                c = torch.as_tensor([window_centre], dtype=torch.float64)
                w = centred_windows(self.geom.shape, c, o.window, o.window_radius,
                                    o.window_order).reshape(-1, 1)
                k = w * self.kernel("cpu", torch.float64)
                self._kernels[key] = k.to(device=device, dtype=dtype)
            return self._kernels[key]
        key = (str(device), dtype)
        if key not in self._kernels:
            x, y = pixel_coordinates(self.geom.shape)
            xx = x.numpy()[None, :] + 0.0 * y.numpy()[:, None]
            yy = y.numpy()[:, None] + 0.0 * x.numpy()[None, :]
            arg = 2 * np.pi * (np.outer(xx.ravel(), self.freq[:, 0]) +
                               np.outer(yy.ravel(), self.freq[:, 1]))
            k = np.concatenate([np.cos(arg), -np.sin(arg)], axis=1)
            self._kernels[key] = torch.as_tensor(k, dtype=dtype, device=device)
        return self._kernels[key]

    def grid_tensors(self, device, dtype):
        """(index (21, P) long, weight (21, P), k (21, P, 2) signed cycles/pixel) on device."""
        key = ("grid", str(device), dtype)
        if key not in self._kernels:
            ny, nx = self.geom.shape
            idx = self.grid_index
            kx = np.fft.fftfreq(nx)[idx % nx]
            ky = np.fft.fftfreq(ny)[idx // nx]
            self._kernels[key] = (torch.as_tensor(idx, device=device),
                                  torch.as_tensor(self.grid_weight, dtype=dtype, device=device),
                                  torch.as_tensor(np.stack([kx, ky], -1), dtype=dtype,
                                                  device=device))
        return self._kernels[key]


TILT_COLS = slice(1, 3)


def _build_freq(geom: SplodgeGeometry, opts: ExtractOptions) -> np.ndarray:
    ny, nx = geom.shape
    base = [np.array([[0.0, 0.0], [1.0 / nx, 0.0], [0.0, 1.0 / ny]])]
    if opts.method == "dft":
        base.append(geom.freq)
    base.append(noise_frequencies(geom.shape, geom.pixel_scale, geom.filter_name,
                                  opts.n_noise, opts.flat_to_flat))
    return np.concatenate(base, axis=0)


@lru_cache(maxsize=16)
def make_plan(shape: tuple[int, int], pixel_scale: tuple[float, float], filter_name: str,
              options: ExtractOptions = ExtractOptions()) -> ExtractionPlan:
    """The cached extraction plan (kernels, noise frequencies, point-source transfer)."""
    geom = splodge_geometry(shape, pixel_scale, filter_name, rotation_deg=options.rotation_deg,
                            scale=options.scale, flat_to_flat=options.flat_to_flat)
    index = weight = None
    bias = np.ones(21)
    if options.method in GRID_METHODS:
        index, weight = grid_weights(geom, options.method)
        bias = np.sum(weight**2, axis=1)
    plan = ExtractionPlan(geom, options, _build_freq(geom, options), index, weight,
                          np.ones(21), bias)
    if options.method == "fringe":  # the fit's basis is the point source: V = 1 exactly
        return plan
    psf = torch.as_tensor(model_point_source(geom, pixel_mtf=options.pixel_mtf)[None])
    zero = torch.zeros((1, 2), dtype=torch.float64)
    raw = measure_chunk(psf, zero, plan, n_iter=0)
    transfer = (raw.splodges.abs() / raw.dc[:, None]).numpy()[0]
    log.debug("point-source transfer of %s: %s", options.method, np.round(transfer, 4))
    return ExtractionPlan(geom, options, plan.freq, index, weight, transfer, bias)


@dataclass
class ChunkResult:
    """Raw transforms of a chunk: dc (B,), splodges (B, 21) complex referenced to the
    centre, noise_power (B,), centres (B, 2) pixels from the cut centre."""

    dc: torch.Tensor
    splodges: torch.Tensor
    noise_power: torch.Tensor
    centres: torch.Tensor


def _dft(g: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
    """Complex transform (B, ncol) of windowed images (B, ny, nx)."""
    z = g.reshape(g.shape[0], -1) @ kernel
    n = kernel.shape[1] // 2
    return torch.complex(z[:, :n], z[:, n:])


def _recentre(images, centres, plan: ExtractionPlan, kernel, n_iter: int) -> torch.Tensor:
    o = plan.options
    f = torch.as_tensor(plan.freq[TILT_COLS], dtype=images.dtype, device=images.device)
    ktilt = torch.cat([kernel[:, :3], kernel[:, plan.freq.shape[0]:plan.freq.shape[0] + 3]], 1)
    c = centres.to(images.dtype)
    for _ in range(n_iter):
        g = images * centred_windows(plan.geom.shape, c, o.window, o.window_radius, o.window_order)
        z = _dft(g, ktilt)[:, 1:3]
        ref = torch.exp(2j * math.pi * (c[:, 0:1] * f[:, 0] + c[:, 1:2] * f[:, 1]))
        phi = torch.angle(z * ref)
        c = c - torch.stack([phi[:, 0] / (2 * math.pi * f[0, 0]),
                             phi[:, 1] / (2 * math.pi * f[1, 1])], dim=1)
    return c


def _reference(z: torch.Tensor, freq: np.ndarray, c: torch.Tensor) -> torch.Tensor:
    """Move the phase reference of transforms z (B, n) at ``freq`` (n, 2) to centres c."""
    f = torch.as_tensor(freq, dtype=c.dtype, device=c.device)
    return z * torch.exp(2j * math.pi * (c[:, 0:1] * f[:, 0] + c[:, 1:2] * f[:, 1]))


def _finish(z: torch.Tensor, g: torch.Tensor | None, c: torch.Tensor,
            plan: ExtractionPlan) -> ChunkResult:
    ns = plan.n_splodge_cols
    if plan.options.method == "dft":
        spl = _reference(z[:, 3:3 + ns], plan.freq[3:3 + ns], c)
    else:
        spl = _grid_splodges(g, c, plan)
    noise = z[:, 3 + ns:]
    return ChunkResult(dc=z[:, 0].real, splodges=spl,
                       noise_power=(noise.abs() ** 2).mean(dim=1), centres=c)


def measure_chunk(images: torch.Tensor, centres: torch.Tensor, plan: ExtractionPlan,
                  n_iter: int = 2) -> ChunkResult:
    """Raw splodge transforms of a chunk of images (B, ny, nx) (NaN-free), one window
    per integration re-centred ``n_iter`` times from ``centres`` (B, 2) (cx, cy), pixels
    from the cut centre. Exact for any spread of centres; see :func:`measure_chunk_fixed`.
    """
    o = plan.options
    kernel = plan.kernel(images.device, images.dtype)
    c = _recentre(images, centres, plan, kernel, n_iter)
    g = images * centred_windows(plan.geom.shape, c, o.window, o.window_radius, o.window_order)
    return _finish(_dft(g, kernel), g, c, plan)


def measure_chunk_fixed(images: torch.Tensor, window_centre: tuple[float, float],
                        plan: ExtractionPlan) -> ChunkResult:
    """As :func:`measure_chunk` with one window at ``window_centre`` for every image.

    The window is folded into the DFT kernel, so an integration costs one small matrix
    product. Each image's centre comes from its lowest-frequency phase slope and the
    splodge phases are referenced to it; the window offset from a PSF centre enters the
    closure phases only at second order, so use this when the centres spread by
    <~0.1 pixel (the crop step's single cut).
    """
    kernel = plan.kernel(images.device, images.dtype, window_centre)
    z = _dft(images, kernel)
    cm = torch.as_tensor(window_centre, dtype=images.dtype, device=images.device)[None]
    ft = plan.freq[TILT_COLS]
    phi = torch.angle(_reference(z[:, TILT_COLS], ft, cm.expand(z.shape[0], 2)))
    c = cm - torch.stack([phi[:, 0] / (2 * math.pi * ft[0, 0]),
                          phi[:, 1] / (2 * math.pi * ft[1, 1])], dim=1)
    g = None
    if plan.options.method in GRID_METHODS:
        o = plan.options
        g = images * centred_windows(plan.geom.shape, cm, o.window, o.window_radius,
                                     o.window_order)
    return _finish(z, g, c, plan)


def _grid_splodges(g: torch.Tensor, c: torch.Tensor, plan: ExtractionPlan) -> torch.Tensor:
    idx, w, k = plan.grid_tensors(g.device, g.dtype)
    spec = torch.fft.fft2(g).reshape(g.shape[0], -1)
    vals = spec[:, idx]  # (B, 21, P)
    ny, nx = plan.geom.shape
    cx = c[:, None, None, 0] + (nx - 1) / 2.0
    cy = c[:, None, None, 1] + (ny - 1) / 2.0
    phase = 2 * math.pi * (k[None, ..., 0] * cx + k[None, ..., 1] * cy)
    return (vals * torch.exp(1j * phase) * w[None]).sum(dim=-1)


def rough_centres(images: torch.Tensor) -> torch.Tensor:
    """Integer-pixel first guesses (B, 2): the brightest pixel, from the cut centre."""
    b, ny, nx = images.shape
    flat = torch.nan_to_num(images, nan=-np.inf).reshape(b, -1).argmax(dim=1)
    x, y = pixel_coordinates((ny, nx), dtype=images.dtype, device=images.device)
    return torch.stack([x[flat % nx], y[flat // nx]], dim=1)


@dataclass
class RawMeasurement:
    """Per-integration observables of one exposure (numpy), before any metadata.

    vis : (nints, 21) complex; v2 : (nints, 21); v2_bias : (nints,)
    bispectrum : (nints, 35) complex; cp : (nints, 35) deg; ca : (nints, 35)
    flux : (nints,) windowed zero-frequency flux (image units)
    centres : (nints, 2) PSF centre (cx, cy), pixels from the cut centre
    badfrac : (nints,) fraction of non-finite pixels (set to 0 before the transform)
    usable : (nints,) bool; plan : the ExtractionPlan used
    read_ratio : ``fringe`` method with noise weights: the weights' read-noise term
        (``ami3.core.fringes.FringeOperator``), else None
    response : the extraction's response to off-centre sources, exact for the model
        point source (``ami3.core.response.ResponseMaps``); None for undersampled filters
    """

    vis: np.ndarray
    v2: np.ndarray
    v2_bias: np.ndarray
    bispectrum: np.ndarray
    cp: np.ndarray
    ca: np.ndarray
    flux: np.ndarray
    centres: np.ndarray
    badfrac: np.ndarray
    usable: np.ndarray
    plan: ExtractionPlan
    read_ratio: float | None = None
    response: ResponseMaps | None = None


def observables_from_chunk(raw: ChunkResult, plan: ExtractionPlan):
    """(vis, v2, v2_bias, bispectrum) tensors of a chunk's raw transforms."""
    t = torch.as_tensor(plan.transfer, dtype=raw.dc.dtype, device=raw.dc.device)
    bf = torch.as_tensor(plan.bias_factor, dtype=raw.dc.dtype, device=raw.dc.device)
    dc = raw.dc[:, None]
    vis = raw.splodges / (dc * t)
    bias = raw.noise_power[:, None] * bf / (dc * t) ** 2
    return vis, vis.abs() ** 2 - bias, bias.mean(dim=1), _bispectra(vis)


def _bispectra(vis: torch.Tensor) -> torch.Tensor:
    """Bispectra (B, 35) V_ij V_jk conj(V_ik) of visibilities (B, 21)."""
    index, _ = triangle_baselines(7)
    i = torch.as_tensor(index, device=vis.device)
    return vis[:, i[:, 0]] * vis[:, i[:, 1]] * vis[:, i[:, 2]].conj()


def fringe_observables(theta: torch.Tensor, op: FringeOperator, plan: ExtractionPlan):
    """(vis, v2, v2_bias, bispectrum, dc, centres) of fringe-fit coefficients (B, 45).

    V = (theta_C + i theta_S) / theta_E, its phase moved from the basis centre ``op.centre``
    to each integration's centre, delta = tilt_gain^-1 theta_tilt / theta_E
    (``ami3.core.fringes.FringeOperator``; a phase factor, so |V| gains no noise). The V2
    bias follows from the coefficients' noise covariance ``op.cov`` (45, 45) to second
    order in the noise of Z = theta_C + i theta_S and E = theta_E:
    (var Z + 3 |V|^2 var E - 4 Re(V* cov(Z, E))) / E^2.
    """
    dc, cov = theta[:, 0], op.cov
    unmix = torch.as_tensor(np.linalg.inv(op.tilt_gain).T, dtype=theta.dtype,
                            device=theta.device)
    shift = (theta[:, TILT] / dc[:, None]) @ unmix
    vis = _reference(torch.complex(theta[:, COS], theta[:, SIN]) / dc[:, None],
                     plan.geom.freq, shift)
    d = np.diag(cov)
    as_t = partial(torch.as_tensor, device=theta.device)
    var_z = as_t(d[COS] + d[SIN], dtype=theta.dtype)
    cov_ze = as_t(cov[COS, 0] + 1j * cov[SIN, 0], dtype=vis.dtype)
    bias = (var_z[None, :] + 3.0 * vis.abs() ** 2 * float(cov[0, 0])
            - 4.0 * (vis.conj() * cov_ze[None, :]).real) / dc[:, None] ** 2
    c = shift + torch.as_tensor(op.centre, dtype=theta.dtype, device=theta.device)[None]
    return vis, vis.abs() ** 2 - bias, bias.mean(dim=1), _bispectra(vis), dc, c


def _as_tensor(x, device, dtype) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.to(device=device, dtype=dtype)
    return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)


#: Spread (pixels, 2nd-98th percentile) of the centres above which windows follow each frame.
FIXED_WINDOW_MAX_SPREAD = 0.1


def _clean(x, device, dtype) -> tuple[torch.Tensor, np.ndarray]:
    """Tensor of a chunk with non-finite pixels set to 0, and their fraction per image."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    finite = np.isfinite(x)
    bad = 1.0 - finite.mean(axis=(1, 2))
    if bad.any():
        x = np.where(finite, x, 0.0)
    return _as_tensor(x, device, dtype), bad


def _mean_image(images) -> np.ndarray:
    """Mean (ny, nx) of the first (up to 64) integrations, non-finite pixels set to 0."""
    mean = np.nanmean(np.asarray(images[:64], dtype=float), axis=0)
    return np.where(np.isfinite(mean), mean, 0.0)


def _window_centre(images, centres, plan, device, mean: np.ndarray | None = None
                   ) -> tuple[float, float]:
    """One window centre for the exposure: median of the centres, else measured on the
    mean of the first (up to 64) integrations (``mean``, when already at hand)."""
    if centres is not None:
        return tuple(float(v) for v in np.median(np.asarray(centres, dtype=float), axis=0))
    img = _as_tensor((_mean_image(images) if mean is None else mean)[None], device,
                     torch.float64)
    c = _recentre(img, rough_centres(img), plan, plan.kernel(img.device, img.dtype), 5)
    return tuple(float(v) for v in c[0].cpu().numpy())


#: Fixed-point iterations of the window onto the mean image's windowed photocentre.
PHOTOCENTRE_ITER = 8


def _placement(images, centres, plan: ExtractionPlan, device) -> tuple[float, float]:
    """The centre (cx, cy) pixels at which the plan's window sits on the windowed
    photocentre of the mean of the first (up to 64) integrations, iterated from
    :func:`_window_centre`.

    This is the placement the products' response tables model
    (``ami3.modelling.response.window_centre``). For a point source it is the centre of
    symmetry. For a bright companion far out, a phase-slope centre (the crop step's, or
    the tilt columns') follows the companion less, and the companion's apparent flux
    would then be mis-modelled by the window's slope there (~10 % per pixel at 20 pixels).
    Without a window (``none``) :func:`_window_centre`'s centre is kept.
    """
    if plan.options.window == "none":
        return _window_centre(images, centres, plan, device)
    mean = _mean_image(images)
    start = _window_centre(images, centres, plan, device, mean)
    x, y = (a.numpy() for a in pixel_coordinates(plan.geom.shape))
    c = tuple(float(v) for v in start)
    for _ in range(PHOTOCENTRE_ITER):
        wi = _placed_window(plan, c) * mean
        total = float(np.sum(wi))
        if not total > 0:
            return start
        c = (float(np.sum(wi * x[None, :])) / total, float(np.sum(wi * y[:, None])) / total)
    return c


def _spread(c: np.ndarray) -> float:
    lo, hi = np.percentile(c, [2, 98], axis=0)
    return float(np.max(hi - lo))


#: What each chunk contributes, in order: vis, v2, V2 bias, bispectra, zero-frequency flux,
#: centres, fraction of missing pixels.
_CHUNK_KEYS = ("vis", "v2", "bias", "bis", "dc", "c", "bad")


def _collect(rows) -> dict[str, np.ndarray]:
    """The per-chunk tuples (``_CHUNK_KEYS`` order; tensors or arrays) joined into arrays."""
    out: dict[str, list] = {k: [] for k in _CHUNK_KEYS}
    for row in rows:
        for key, val in zip(_CHUNK_KEYS, row, strict=True):
            out[key].append(val.detach().cpu().numpy() if isinstance(val, torch.Tensor)
                            else val)
    return {k: np.concatenate(v, axis=0) for k, v in out.items()}


def _run_fringe(images, plan, *, device, dtype, chunk, window_centre, weighted, reach,
                tick=None, basis_builder=None):
    """As :func:`_run_chunks` for the ``fringe`` method: one fit operator for the exposure,
    noise-weighted from its first NOISE_SAMPLE integrations, those without missing pixels
    where any are complete (whatever ``chunk``; ``ami3.core.fringes``); also the weights'
    read-noise term and the fit's response maps. ``basis_builder``: see
    :func:`extract_raw`."""
    sample, bad = _clean(images[:NOISE_SAMPLE], "cpu", torch.float64)
    sample = sample.numpy()
    clean = sample[bad == 0] if np.any(bad == 0) else sample
    custom = None if basis_builder is None else basis_builder(window_centre,
                                                              _mean_image(images))
    offset = None if custom is None else custom.offset
    if offset is not None:
        clean = clean - offset[None]
    op = fringe_operator(plan.geom, window_centre, clean, weighted=weighted, reach=reach,
                         basis=None if custom is None else custom.basis,
                         gradient=None if custom is None else custom.gradient)
    if op.noise is not None:
        log.debug("fringe fit noise: var = %.4g model + %.4g", op.noise.a, op.noise.b)
    proj = torch.as_tensor(op.operator.T, dtype=dtype, device=device)
    theta0 = None if offset is None else torch.as_tensor(
        op.operator @ offset.ravel(), dtype=dtype, device=device)

    def rows():
        for sl in chunks(np.shape(images)[0], chunk):
            img, bad = _clean(images[sl], device, dtype)
            theta = img.reshape(img.shape[0], -1) @ proj
            if theta0 is not None:
                theta = theta - theta0[None]
            vis, v2, bias, bis, dc, c = fringe_observables(theta, op, plan)
            yield vis, v2, bias, bis, dc, c, bad
            if tick:
                tick(sl.stop)

    cat = _collect(rows())
    cat["read_ratio"] = op.read_ratio
    cat["operator"] = op
    cat["point_source"] = None if custom is None else custom.point_source
    return cat


def fringe_response(plan: ExtractionPlan, op: FringeOperator,
                    point_source: np.ndarray | None = None) -> ResponseMaps:
    """Response maps of the fringe fit ``op``: its projection rows (E, C, S) on the
    basis's own point source (``point_source`` (Ny, Nx) on the padded grid when the basis
    came from an instrument model), the window placed at the basis centre; with a reach,
    where they stay smooth (``ami3.core.fringes.smooth_reach``)."""
    kernels = op.operator[:1 + 2 * N_BASELINES].reshape(-1, *plan.geom.shape)
    psf = centred_point_source(plan.geom) if point_source is None else point_source
    maps = response_maps(psf, kernels,
                         _placed_window(plan, op.centre), op.centre, plan.geom.freq)
    return replace(maps, smooth_px=smooth_reach(plan.options.fringe_reach))


def _placed_window(plan: ExtractionPlan, centre: tuple[float, float]) -> np.ndarray:
    """The plan's window (ny, nx) centred at ``centre`` (cx, cy) pixels from the cut's
    centre."""
    o = plan.options
    c = torch.as_tensor([centre], dtype=torch.float64)
    return centred_windows(plan.geom.shape, c, o.window, o.window_radius,
                           o.window_order)[0].numpy()


def fourier_kernels(plan: ExtractionPlan, centre: tuple[float, float],
                    w: np.ndarray | None = None) -> np.ndarray:
    """Real kernels (43, ny, nx) of a Fourier method with its window ``w`` (ny, nx; default
    the plan's) at ``centre`` (cx, cy) pixels from the cut's centre: the flux (windowed
    zero frequency), then the real and the imaginary parts of the 21 splodge estimates,
    phases referenced to ``centre`` (the linear map ``ami3.core.response.response_maps``
    takes)."""
    ny, nx = plan.geom.shape
    w = _placed_window(plan, centre) if w is None else w
    cx, cy = centre
    x, y = (a.numpy() for a in pixel_coordinates((ny, nx)))
    if plan.options.method == "dft":  # w e^{-2 pi i k_b . (x - c)}
        f = plan.freq[3:3 + N_BASELINES]
        z = (np.exp(-2j * np.pi * f[:, 1, None, None] * (y[:, None] - cy))
             * np.exp(-2j * np.pi * f[:, 0, None, None] * (x[None, :] - cx))) * w
    else:  # the matched filter over the splodge's FFT pixels, as _grid_splodges
        _, wt, kk = (a.numpy() for a in plan.grid_tensors("cpu", torch.float64))
        ex = np.exp(-2j * np.pi * kk[..., 0, None] * (x - cx))  # (21, P, nx)
        ey = np.exp(-2j * np.pi * kk[..., 1, None] * (y - cy))  # (21, P, ny)
        z = np.matmul(np.swapaxes(ey * wt[..., None], 1, 2), ex) * w
    return np.concatenate([w[None], z.real, z.imag])


def fourier_response(plan: ExtractionPlan, centre: tuple[float, float]) -> ResponseMaps:
    """Response maps of a Fourier method with its window at ``centre``: exact for the
    model point source (band-sampled more coarsely, ``RESPONSE_WAVELENGTHS``). Where the
    window followed each integration, ``centre`` is their median: the maps move by ~2e-4
    per 0.1 pixel of centre."""
    psf = padded_point_source(plan.geom)  # the sky's sources are pixel-integrated
    w = _placed_window(plan, centre)
    return response_maps(psf, fourier_kernels(plan, centre, w), w, centre, plan.geom.freq)


def _run_chunks(images, plan, *, device, dtype, chunk, centres, window_centre, n_iter,
                tick=None):
    def rows():
        for sl in chunks(np.shape(images)[0], chunk):
            img, bad = _clean(images[sl], device, dtype)
            if window_centre is not None:
                raw = measure_chunk_fixed(img, window_centre, plan)
            else:
                raw = measure_chunk(img, _as_tensor(centres[sl], device, dtype), plan,
                                    n_iter=n_iter)
            yield *observables_from_chunk(raw, plan), raw.dc, raw.centres, bad
            if tick:
                tick(sl.stop)

    return _collect(rows())


def extract_raw(images, pixel_scale: tuple[float, float], filter_name: str, *,
                centres=None, options: ExtractOptions = ExtractOptions(),
                device: str = "cpu", chunk: int = 256,
                dtype: torch.dtype = torch.float32,
                fixed_window: bool | None = None, threads: int | None = 1,
                progress: Progress | None = None, basis_builder=None,
                response: bool = True) -> RawMeasurement:
    """Per-integration observables of a cube of cut images.

    Parameters
    ----------
    images : (nints, ny, nx) float array or tensor, any flux unit (NaN = missing)
    pixel_scale : (x, y) mas/pixel; filter_name : NIRISS filter
    centres : (nints, 2) float, optional; PSF centre (cx, cy) guesses, pixels from the cut
        centre ((nx - 1) / 2, (ny - 1) / 2); measured when absent
    options : ExtractOptions; device : "cpu" or "cuda"; chunk : integrations per batch
    dtype : torch.float32 (fast) or torch.float64
    fixed_window : one window for all integrations (fast path) or one re-centred window
        per integration; None: fixed unless the centres spread by more than
        FIXED_WINDOW_MAX_SPREAD pixels
    threads : torch and BLAS CPU threads while extracting (None: as set)
    progress : called with (integrations done, total) after each chunk; a second pass
        (re-centred windows) counts on from the first, its total then doubled
    basis_builder : ``fringe`` only: called as ``f(window_centre, mean_image)``, returns
        an object with ``basis`` (45, ny, nx), ``gradient`` (2, ny, nx), ``offset``
        (ny, nx, subtracted from every image) and ``point_source`` (padded grid) that
        replace the ideal mask's (an instrument model's, ``ami3.forward.basis``)
    response : also compute the response maps (``RawMeasurement.response``; None if False)
    """
    with cpu_threads(threads if str(device) == "cpu" else None):
        return _extract_raw(images, pixel_scale, filter_name, centres=centres, options=options,
                            device=device, chunk=chunk, dtype=dtype, fixed_window=fixed_window,
                            progress=progress, basis_builder=basis_builder,
                            want_response=response)


def _extract_raw(images, pixel_scale, filter_name, *, centres, options, device, chunk, dtype,
                 fixed_window, progress=None, basis_builder=None,
                 want_response=True) -> RawMeasurement:
    nints, ny, nx = np.shape(images)
    plan = make_plan((ny, nx), tuple(float(s) for s in pixel_scale), filter_name, options)
    n_iter = options.n_iter if options.n_iter is not None else (2 if centres is not None else 4)
    passes = [0]  # passes over the cube finished (progress counts on across passes)

    def tick(k: int) -> None:
        progress(passes[0] * nints + k, (passes[0] + 1) * nints)

    kw = dict(device=device, dtype=dtype, chunk=chunk, tick=tick if progress else None)
    spread = None if centres is None else _spread(np.asarray(centres, dtype=float))
    use_fixed = fixed_window if fixed_window is not None else (
        spread is None or spread <= FIXED_WINDOW_MAX_SPREAD)
    if options.method == "fringe":
        wc = _placement(images, centres, plan, device)
        cat = _run_fringe(images, plan, window_centre=wc,
                          weighted=options.fringe_weights == "noise",
                          reach=options.fringe_reach, basis_builder=basis_builder, **kw)
        if _spread(cat["c"]) > FIXED_WINDOW_MAX_SPREAD:  # jitter, or noisy centres
            log.info("centres spread by %.3f pixels: the fringe fit follows them to first "
                     "order only", _spread(cat["c"]))
        use_fixed = True
    elif use_fixed:
        wc = _placement(images, centres, plan, device)
        cat = _run_chunks(images, plan, centres=None, window_centre=wc, n_iter=0, **kw)
        if fixed_window is None and _spread(cat["c"]) > FIXED_WINDOW_MAX_SPREAD:
            log.info("centres spread by %.3f pixels: re-centring the window on every "
                     "integration", _spread(cat["c"]))
            use_fixed, centres, n_iter = False, cat["c"], 2
            passes[0] += 1
    if not use_fixed:
        if centres is None:
            centres = np.zeros((nints, 2))
            n_iter = max(n_iter, 4)
        cat = _run_chunks(images, plan, centres=centres, window_centre=None, n_iter=n_iter, **kw)
    response = None
    # undersampled filters (F277W): the maps' band-limited shift aliases, and a table
    # known to be wrong is worse than none
    if want_response and get_filter(filter_name).nyquist:
        response = (fringe_response(plan, cat["operator"], cat["point_source"])
                    if options.method == "fringe"
                    else fourier_response(plan, wc if use_fixed else tuple(
                        float(v) for v in np.median(cat["c"], axis=0))))
    vis = cat["vis"].astype(np.complex128)
    bis = cat["bis"].astype(np.complex128)
    ca = closure_amplitudes(np.abs(vis))
    usable = (np.all(np.isfinite(vis), axis=1) & (cat["dc"] > 0) & (cat["bad"] <= 0.01))
    return RawMeasurement(vis=vis, v2=cat["v2"].astype(float), v2_bias=cat["bias"].astype(float),
                          bispectrum=bis, cp=np.rad2deg(np.angle(bis)), ca=ca,
                          flux=cat["dc"].astype(float), centres=cat["c"].astype(float),
                          badfrac=cat["bad"].astype(float), usable=usable, plan=plan,
                          read_ratio=cat.get("read_ratio"), response=response)


@dataclass(frozen=True)
class MaskFit:
    """Result of the mask rotation/scale search.

    rotation_deg, scale : best values; power_gain : splodge power at the best values over
    that at the starting values; grid_power : (nrot, nscale) relative power of the coarse
    grid; rotations, scales : the coarse grid axes.
    """

    rotation_deg: float
    scale: float
    power_gain: float
    grid_power: np.ndarray
    rotations: np.ndarray
    scales: np.ndarray


def _splodge_power(g: torch.Tensor, geom: SplodgeGeometry, rots, scales) -> np.ndarray:
    """Mean (over frames) summed splodge power (nrot, nscale) of windowed images g."""
    from ami3.core.splodges import detector_frequencies
    from ami3.instrument import Mask, detector_hole_centres

    freqs = [detector_frequencies(detector_hole_centres(Mask().hole_centres, rotation_deg=r,
                                                        scale=s), geom.pixel_scale,
                                  geom.wavelength) for r in rots for s in scales]
    f = np.concatenate(freqs, axis=0)
    x, y = pixel_coordinates(geom.shape, dtype=g.dtype, device=g.device)
    ft = torch.as_tensor(f, dtype=g.dtype, device=g.device)
    xx = x.repeat(len(y))[:, None]
    yy = y.repeat_interleave(len(x))[:, None]
    arg = 2 * math.pi * (xx * ft[:, 0] + yy * ft[:, 1])
    k = torch.cat([torch.cos(arg), -torch.sin(arg)], dim=1)
    z = _dft(g, k)
    dc = g.reshape(g.shape[0], -1).sum(dim=1)
    p = (z.abs() ** 2 / dc[:, None] ** 2).mean(dim=0).reshape(len(rots) * len(scales), -1)
    return p.sum(dim=1).cpu().numpy().reshape(len(rots), len(scales))


def _best(g, geom, r0, s0, rotation_range, scale_range) -> tuple[float, float, np.ndarray]:
    rots = r0 + np.linspace(-rotation_range, rotation_range, 9)
    scales = s0 + np.linspace(-scale_range, scale_range, 9)
    coarse = _splodge_power(g, geom, rots, scales)
    i, j = np.unravel_index(np.argmax(coarse), coarse.shape)
    fr = rots[i] + np.linspace(-1, 1, 9) * (rots[1] - rots[0])
    fs = scales[j] + np.linspace(-1, 1, 9) * (scales[1] - scales[0])
    fine = _splodge_power(g, geom, fr, fs)
    a, b = np.unravel_index(np.argmax(fine), fine.shape)
    return float(fr[a]), float(fs[b]), coarse


def search_mask(images, pixel_scale: tuple[float, float], filter_name: str, *,
                centres=None, options: ExtractOptions = ExtractOptions(),
                rotation_range: float = 2.0, scale_range: float = 0.02,
                n_frames: int = 16, device: str = "cpu") -> MaskFit:
    """Mask rotation (deg) and scale maximising the mean splodge power of the data.

    A coarse 9 x 9 grid over +-``rotation_range`` and 1 +- ``scale_range`` around the
    options' values, then a 9 x 9 grid of quarter steps around the best point. The same
    search on the model point source (whose optimum is pulled inwards by the pixel and
    window transfer) calibrates the bias: the result is data optimum minus model optimum.
    """
    n = min(int(n_frames), np.shape(images)[0])
    img, _ = _clean(np.asarray(images[:n]), device, torch.float32)
    plan = make_plan(tuple(img.shape[1:]), tuple(float(s) for s in pixel_scale), filter_name,
                     options)
    o = options
    wc = _window_centre(images, centres, plan, device)
    cm = torch.as_tensor([wc], dtype=img.dtype, device=img.device)
    g = img * centred_windows(plan.geom.shape, cm, o.window, o.window_radius, o.window_order)
    model = torch.as_tensor(model_point_source(plan.geom, pixel_mtf=o.pixel_mtf)[None],
                            dtype=img.dtype, device=img.device)
    gm = model * centred_windows(plan.geom.shape, torch.zeros_like(cm), o.window,
                                 o.window_radius, o.window_order)
    r0, s0 = o.rotation_deg, o.scale
    rd, sd, coarse = _best(g, plan.geom, r0, s0, rotation_range, scale_range)
    rm, sm, _ = _best(gm, plan.geom, r0, s0, rotation_range, scale_range)
    rot, scale = r0 + rd - rm, s0 * sd / sm
    base = _splodge_power(g, plan.geom, [r0], [s0])[0, 0]
    best = _splodge_power(g, plan.geom, [rot], [scale])[0, 0]
    fit = MaskFit(float(rot), float(scale), float(best / base), coarse / base,
                  r0 + np.linspace(-rotation_range, rotation_range, 9),
                  s0 + np.linspace(-scale_range, scale_range, 9))
    log.info("mask search: rotation %.3f deg, scale %.4f (model-calibrated), splodge power "
             "x%.4f of the nominal", fit.rotation_deg, fit.scale, fit.power_gain)
    return fit


def mean_power_spectrum(images, centres, plan: ExtractionPlan, n_frames: int = 50) -> np.ndarray:
    """Mean |FFT|^2 (ny, nx), fftshifted, of up to ``n_frames`` windowed integrations."""
    n = min(int(n_frames), np.shape(images)[0])
    img = torch.as_tensor(np.nan_to_num(np.asarray(images[:n], dtype=float)))
    c = torch.as_tensor(np.asarray(centres[:n], dtype=float))
    o = plan.options
    g = img * centred_windows(plan.geom.shape, c, o.window, o.window_radius, o.window_order)
    p = (torch.fft.fft2(g).abs() ** 2).mean(dim=0).numpy()
    return np.fft.fftshift(p)
