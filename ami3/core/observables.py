"""Per-integration NRM observables of a chunk of cut images: complex visibilities, V2,
bispectra (batched in torch).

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
5. bispectrum V_ij V_jk conj(V_ik); or all of these from the fringe fit's coefficients
   (:func:`fringe_observables`).

Streaming a whole exposure through these, placing its window, choosing the method and
the response maps: ``ami3.core.extraction``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from functools import lru_cache, partial

import numpy as np
import torch

from ami3.core.fringes import COS, SIN, TILT, FringeOperator
from ami3.core.names import FRINGE_MAX_REACH, FRINGE_WEIGHTS  # noqa: F401  (re-exported)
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
from ami3.instrument import HOLE_FLAT_TO_FLAT_M
from ami3.instrument.mask import triangle_baselines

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


def dft(g: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
    """Complex transform (B, ncol) of windowed images g (B, ny, nx) with a real kernel
    (ny nx, 2 ncol) [cos | -sin] (:meth:`ExtractionPlan.kernel`)."""
    z = g.reshape(g.shape[0], -1) @ kernel
    n = kernel.shape[1] // 2
    return torch.complex(z[:, :n], z[:, n:])


def recentre(images, centres, plan: ExtractionPlan, kernel, n_iter: int) -> torch.Tensor:
    """Centres (B, 2) (cx, cy) pixels from the cut centre of images (B, ny, nx), from
    ``centres`` (B, 2): ``n_iter`` times, the plan's window moved onto the phase slope of
    the windowed image's lowest frequencies (the tilt columns of ``kernel``)."""
    o = plan.options
    f = torch.as_tensor(plan.freq[TILT_COLS], dtype=images.dtype, device=images.device)
    ktilt = torch.cat([kernel[:, :3], kernel[:, plan.freq.shape[0]:plan.freq.shape[0] + 3]], 1)
    c = centres.to(images.dtype)
    for _ in range(n_iter):
        g = images * centred_windows(plan.geom.shape, c, o.window, o.window_radius, o.window_order)
        z = dft(g, ktilt)[:, 1:3]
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
    c = recentre(images, centres, plan, kernel, n_iter)
    g = images * centred_windows(plan.geom.shape, c, o.window, o.window_radius, o.window_order)
    return _finish(dft(g, kernel), g, c, plan)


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
    z = dft(images, kernel)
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
class ChunkObservables:
    """Observables of a chunk of B integrations (tensors).

    vis : (B, 21) complex; v2 : (B, 21); v2_bias : (B,); bispectrum : (B, 35) complex;
    flux : (B,) zero-frequency flux (image units); centres : (B, 2) PSF centre (cx, cy),
    pixels from the cut centre.
    """

    vis: torch.Tensor
    v2: torch.Tensor
    v2_bias: torch.Tensor
    bispectrum: torch.Tensor
    flux: torch.Tensor
    centres: torch.Tensor


def observables_from_chunk(raw: ChunkResult, plan: ExtractionPlan) -> ChunkObservables:
    """The observables of a chunk's raw transforms."""
    t = torch.as_tensor(plan.transfer, dtype=raw.dc.dtype, device=raw.dc.device)
    bf = torch.as_tensor(plan.bias_factor, dtype=raw.dc.dtype, device=raw.dc.device)
    dc = raw.dc[:, None]
    vis = raw.splodges / (dc * t)
    bias = raw.noise_power[:, None] * bf / (dc * t) ** 2
    return ChunkObservables(vis, vis.abs() ** 2 - bias, bias.mean(dim=1), _bispectra(vis),
                            raw.dc, raw.centres)


def _bispectra(vis: torch.Tensor) -> torch.Tensor:
    """Bispectra (B, 35) V_ij V_jk conj(V_ik) of visibilities (B, 21)."""
    index, _ = triangle_baselines(7)
    i = torch.as_tensor(index, device=vis.device)
    return vis[:, i[:, 0]] * vis[:, i[:, 1]] * vis[:, i[:, 2]].conj()


def fringe_observables(theta: torch.Tensor, op: FringeOperator, plan: ExtractionPlan
                       ) -> ChunkObservables:
    """The observables of fringe-fit coefficients theta (B, 45).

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
    return ChunkObservables(vis, vis.abs() ** 2 - bias, bias.mean(dim=1), _bispectra(vis),
                            dc, c)


