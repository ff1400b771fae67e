"""One simulated exposure: optics -> scene -> detector -> SimResult."""

from __future__ import annotations

import logging

import numpy as np

from ami3.errors import ConfigError
from ami3.instrument import DQ, SUB80_REFERENCE_ROWS, SUB80_SHAPE, Mask, aperture_pa, get_filter
from ami3.instrument.detector import CHARGE_MIGRATION_LIMIT_E
from ami3.simulate import calints_writer
from ami3.simulate.detector import (
    apply_defects,
    apply_ipc,
    draw_defects,
    flat_pattern,
    ipc_kernel,
    jitter_offsets,
    migrate_charge,
    noisy_electrons,
)
from ami3.simulate.optics import (
    OversampledImage,
    default_centre,
    oversampled_psf,
    pixel_spectrum,
    pixelate,
    shift_ramp,
)
from ami3.simulate.params import SimParams
from ami3.simulate.pupil import FullPupil, Pupil, make_full_pupil, make_pupil, wavefront_errors
from ami3.simulate.result import SimResult, SimTruth
from ami3.simulate.scene import EXTENDED_KINDS, SourceTruth, extended_visibility, place_sources

__all__ = ["scene_light", "simulate_exposure", "simulate_point_and_binary"]

log = logging.getLogger(__name__)


#: Segments of the full pupil (CLEARP), each with its own piston and tilt.
N_SEGMENTS = 18


def _pupil(params: SimParams) -> Pupil | FullPupil:
    mask = Mask(flat_to_flat=params.flat_to_flat_m)
    n = N_SEGMENTS if params.pupil == "CLEARP" else mask.n_holes
    pist, tilt = wavefront_errors(
        n, visit_seed=params.effective_visit_seed, seed=params.seed,
        piston_rms_nm=params.piston_rms_nm, tilt_rms_nm=params.tilt_rms_nm,
        drift_rms_nm=params.effective_drift_nm,
    )
    if params.pupil == "CLEARP":
        return make_full_pupil(rotation_deg=params.mask_rotation_deg, pistons_nm=pist,
                               tilts_nm=tilt, samples=4 * params.pupil_samples)
    return make_pupil(mask, rotation_deg=params.mask_rotation_deg, distortion=params.distortion,
                      pistons_nm=pist, tilts_nm=tilt, samples=params.pupil_samples)


#: Companions within this many pixels (per axis) of the primary reuse its PSF by an exact
#: band-limited shift (the grid is padded accordingly); farther ones get their own MFT.
NEAR_COMPANION_PX = 12.0


def scene_light(
    pupil: Pupil | FullPupil, params: SimParams, sources: tuple[SourceTruth, ...],
    jitter: np.ndarray,
) -> np.ndarray:
    """Pixel-integrated scene (nints, 80, 80): fraction of the scene photons per pixel.

    One polychromatic MFT of the primary; the primary is convolved with the extended
    profile of ``params.scene`` in the Fourier domain; near companions are the same PSF
    shifted (isoplanatic optics), far ones get their own MFT; ``jitter`` (nints, 2) shifts
    are band-limited shifts of the summed oversampled image.
    """
    if params.photons == 0:
        return np.zeros((params.nints,) + SUB80_SHAPE)
    wl, w = get_filter(params.filter).transmission(params.n_wavelengths)
    x0, y0 = sources[0].x, sources[0].y
    offsets = [(s.x - x0, s.y - y0) for s in sources[1:]]
    near = [max(abs(dx), abs(dy)) <= NEAR_COMPANION_PX for dx, dy in offsets]
    reach = max([max(abs(dx), abs(dy))
                 for (dx, dy), n in zip(offsets, near, strict=True) if n], default=0.0)
    margin = int(np.ceil(reach + np.abs(jitter).max(initial=0.0))) + 8

    def spectrum_at(x: float, y: float):
        grid = oversampled_psf(pupil, wl, w, (x, y), pixel_scale=params.pixel_scale_mas,
                               oversample=params.oversample, shape=SUB80_SHAPE, margin=margin)
        return grid, pixel_spectrum(grid, params.intrapixel_edge if params.intrapixel else 0.0)

    grid, unit = spectrum_at(x0, y0)
    coef = np.full(unit.shape, sources[0].flux_fraction, complex)
    if params.scene in EXTENDED_KINDS:
        coef *= _extended_transfer(grid, params)
    for src, (dx, dy), is_near in zip(sources[1:], offsets, near, strict=True):
        if is_near:
            coef += src.flux_fraction * shift_ramp(unit.shape, grid.oversample, dx, dy)
    total = unit * coef
    for src, is_near in zip(sources[1:], near, strict=True):
        if not is_near:
            total += src.flux_fraction * spectrum_at(src.x, src.y)[1]
    if not np.any(jitter):
        one = pixelate(total, grid)
        return np.broadcast_to(one, (params.nints,) + one.shape[1:]).copy()
    return pixelate(total, grid, jitter)


def _extended_transfer(grid: OversampledImage, params: SimParams) -> np.ndarray:
    ny, nx = grid.data.shape
    fy = np.fft.fftfreq(ny) * grid.oversample / params.pixel_scale_mas[1]  # cycles per mas
    fx = np.fft.fftfreq(nx) * grid.oversample / params.pixel_scale_mas[0]
    return extended_visibility(params.scene, params.size_mas, fx[None, :], fy[:, None],
                               ring_width_mas=params.ring_width_mas)


def _candidates(params: SimParams, star_xy: tuple[float, float]) -> np.ndarray:
    ny, nx = SUB80_SHAPE
    yy, xx = np.mgrid[SUB80_REFERENCE_ROWS:ny, 0:nx]
    keep = np.ones(xx.shape, bool)
    if params.defect_radius_px is not None:
        keep = np.hypot(xx - star_xy[0], yy - star_xy[1]) <= params.defect_radius_px
    return np.stack([xx[keep], yy[keep]], axis=1)


def simulate_exposure(params: SimParams) -> SimResult:
    """Simulate one SUB80 NRM or CLEARP exposure; deterministic for given parameters.

    Units: SCI and ERR in DN/s = electrons / ``gain`` / (``ngroups`` * ``tframe``); see
    :class:`ami3.simulate.SimParams` for every parameter and
    :class:`ami3.simulate.SimResult` for the outputs.
    """
    pupil = _pupil(params)
    cx, cy = default_centre(SUB80_SHAPE)
    dx, dy = params.star_offset_px
    star = (cx + dx, cy + dy)
    sources = place_sources(star, params.all_companions, params.roll_deg, params.v3i_yang_deg,
                            params.pixel_scale_mas)
    jitter = jitter_offsets(params.nints, params.jitter_px, params.seed)
    light_e = scene_light(pupil, params, sources, jitter) * params.photons
    light_e[:, :SUB80_REFERENCE_ROWS, :] = 0.0
    try:
        defects = draw_defects(
            _candidates(params, star), params.nints, params.seed, bad=params.bad_pixels,
            hot=params.hot_pixels, cosmic=params.cosmic_rays,
            unflagged_cosmic=params.unflagged_cosmic_rays, hot_e=params.hot_pixel_e,
            cosmic_e=params.cosmic_ray_e)
    except ValueError as exc:
        raise ConfigError(f"simulation parameters: {exc}") from None
    sci, err, dq = _detect(light_e, params, defects)
    truth = SimTruth(params, sources, aperture_pa(params.roll_deg, params.v3i_yang_deg),
                     pupil.pistons_nm, pupil.tilts_nm, jitter, defects)
    conv = params.gain * params.integration_time
    phdr, shdr = calints_writer.build_headers(params, truth)
    return SimResult(sci, err, dq, light_e / conv, truth, phdr, shdr)


def _detect(light_e: np.ndarray, params: SimParams, defects) -> tuple[np.ndarray, ...]:
    """Electrons of the scene -> (sci, err float32 DN/s, dq uint32).

    Order: expected charge (scene, background, hot pixels) times the flat-field map ->
    charge migration up the ramp -> Poisson -> inter-pixel capacitance -> read noise ->
    cosmic rays and DQ.
    """
    rows = SUB80_REFERENCE_ROWS
    lam = light_e + params.background_e
    lam[:, :rows, :] = 0.0
    for (x, y), a in zip(defects.hot_pixels, defects.hot_pixel_e, strict=True):
        lam[:, y, x] += a
    if lam.max(initial=0.0) > CHARGE_MIGRATION_LIMIT_E:
        log.warning("brightest pixel %.0f e- per integration exceeds %.0f e- (charge migration)",
                    lam.max(), CHARGE_MIGRATION_LIMIT_E)
    if params.flat_error > 0:
        lam = lam * flat_pattern(lam.shape[1:], params.flat_error, params.effective_flat_seed,
                                 params.window_origin_px)
    if params.charge_migration:
        lam = migrate_charge(lam, params.ngroups, params.migration_strength)
        lam[:, :rows, :] = 0.0
    ipc = ipc_kernel(params.ipc_edge, params.ipc_diagonal) if params.ipc else None
    if params.noiseless:
        e = lam if ipc is None else apply_ipc(lam, ipc)
    else:
        e = noisy_electrons(lam, params.read_noise_e, params.seed, ipc)
    e, dq = apply_defects(e, defects, reference_rows=rows)
    var = (lam if params.noiseless else np.maximum(e, 0.0)) + params.read_noise_e**2
    conv = params.gain * params.integration_time
    bad = (dq & np.uint32(DQ.DO_NOT_USE)) != 0
    sci = np.where(bad, np.nan, e / conv).astype(np.float32)
    err = np.where(bad, np.nan, np.sqrt(var) / conv).astype(np.float32)
    return sci, err, dq


def simulate_point_and_binary(
    *, sep_mas: float = 200.0, pa_deg: float = 45.0, dmag: float = 3.0, **common,
) -> tuple[SimResult, SimResult]:
    """A point-source calibrator and a binary target sharing one visit (wavefront, flat).

    ``common`` holds any other :class:`SimParams` fields (e.g. nints, photons,
    piston_rms_nm, seed). The calibrator uses ``seed``, the binary ``seed + 1``; both use
    ``visit_seed`` (default: ``seed``).
    """
    base = SimParams(**common)
    visit = base.effective_visit_seed
    cal = base.replace(scene="point", is_psf=True, visit_seed=visit, target_name="SIM-CAL")
    sci = base.replace(scene="binary", sep_mas=sep_mas, pa_deg=pa_deg, dmag=dmag,
                       seed=base.seed + 1, visit_seed=visit, is_psf=False)
    return simulate_exposure(cal), simulate_exposure(sci)
