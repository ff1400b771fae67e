"""Extraction of one exposure: per-integration observables of a cube of cut images.

The driver around ``ami3.core.observables``: it places one window for the exposure (on the
windowed photocentre of the mean image) or re-centres one per integration when the
centres spread, dispatches to the chosen method (a Fourier method's transform at the
splodges, or the ``fringe`` fit's projection), streams the cube in chunks so memory stays
flat in NINTS, and computes the extraction's response maps; also the mask rotation/scale
search and the mean power spectrum for the plots.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, fields, replace

import numpy as np
import torch

from ami3.core.averaging import closure_amplitudes
from ami3.core.cubes import Progress, chunks
from ami3.core.fringes import (
    N_BASELINES,
    NOISE_SAMPLE,
    FringeOperator,
    centred_point_source,
    fringe_operator,
    smooth_reach,
)
from ami3.core.observables import (
    ChunkObservables,
    ExtractionPlan,
    ExtractOptions,
    dft,
    fringe_observables,
    make_plan,
    measure_chunk,
    measure_chunk_fixed,
    observables_from_chunk,
    recentre,
    rough_centres,
)
from ami3.core.response import ResponseMaps, padded_point_source, response_maps
from ami3.core.splodges import SplodgeGeometry, model_point_source
from ami3.core.windows import centred_windows, pixel_coordinates
from ami3.instrument import get_filter
from ami3.threads import cpu_threads

log = logging.getLogger(__name__)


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
    c = recentre(img, rough_centres(img), plan, plan.kernel(img.device, img.dtype), 5)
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


@dataclass
class _StreamedObservables:
    """The chunks' observables joined over the exposure (numpy), as
    :class:`~ami3.core.observables.ChunkObservables`, with badfrac (nints,) the fraction of
    missing pixels; the ``fringe`` method adds its weights' read-noise term, its fit
    operator and its basis's point source (None: the ideal mask's)."""

    vis: np.ndarray
    v2: np.ndarray
    v2_bias: np.ndarray
    bispectrum: np.ndarray
    flux: np.ndarray
    centres: np.ndarray
    badfrac: np.ndarray
    read_ratio: float | None = None
    operator: FringeOperator | None = None
    point_source: np.ndarray | None = None


def _collect(rows) -> _StreamedObservables:
    """The per-chunk (ChunkObservables, badfrac) pairs joined into arrays."""
    keys = [f.name for f in fields(ChunkObservables)]
    out: dict[str, list] = {k: [] for k in (*keys, "badfrac")}
    for obs, bad in rows:
        for key in keys:
            out[key].append(getattr(obs, key).detach().cpu().numpy())
        out["badfrac"].append(bad)
    return _StreamedObservables(**{k: np.concatenate(v, axis=0) for k, v in out.items()})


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
            yield fringe_observables(theta, op, plan), bad
            if tick:
                tick(sl.stop)

    return replace(_collect(rows()), read_ratio=op.read_ratio, operator=op,
                   point_source=None if custom is None else custom.point_source)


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
            yield observables_from_chunk(raw, plan), bad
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
        obs = _run_fringe(images, plan, window_centre=wc,
                          weighted=options.fringe_weights == "noise",
                          reach=options.fringe_reach, basis_builder=basis_builder, **kw)
        if _spread(obs.centres) > FIXED_WINDOW_MAX_SPREAD:  # jitter, or noisy centres
            log.info("centres spread by %.3f pixels: the fringe fit follows them to first "
                     "order only", _spread(obs.centres))
        use_fixed = True
    elif use_fixed:
        wc = _placement(images, centres, plan, device)
        obs = _run_chunks(images, plan, centres=None, window_centre=wc, n_iter=0, **kw)
        if fixed_window is None and _spread(obs.centres) > FIXED_WINDOW_MAX_SPREAD:
            log.info("centres spread by %.3f pixels: re-centring the window on every "
                     "integration", _spread(obs.centres))
            use_fixed, centres, n_iter = False, obs.centres, 2
            passes[0] += 1
    if not use_fixed:
        if centres is None:
            centres = np.zeros((nints, 2))
            n_iter = max(n_iter, 4)
        obs = _run_chunks(images, plan, centres=centres, window_centre=None, n_iter=n_iter, **kw)
    response = None
    # undersampled filters (F277W): the maps' band-limited shift aliases, and a table
    # known to be wrong is worse than none
    if want_response and get_filter(filter_name).nyquist:
        response = (fringe_response(plan, obs.operator, obs.point_source)
                    if options.method == "fringe"
                    else fourier_response(plan, wc if use_fixed else tuple(
                        float(v) for v in np.median(obs.centres, axis=0))))
    vis = obs.vis.astype(np.complex128)
    bis = obs.bispectrum.astype(np.complex128)
    ca = closure_amplitudes(np.abs(vis))
    usable = (np.all(np.isfinite(vis), axis=1) & (obs.flux > 0) & (obs.badfrac <= 0.01))
    return RawMeasurement(vis=vis, v2=obs.v2.astype(float), v2_bias=obs.v2_bias.astype(float),
                          bispectrum=bis, cp=np.rad2deg(np.angle(bis)), ca=ca,
                          flux=obs.flux.astype(float), centres=obs.centres.astype(float),
                          badfrac=obs.badfrac.astype(float), usable=usable, plan=plan,
                          read_ratio=obs.read_ratio, response=response)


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
    z = dft(g, k)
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
