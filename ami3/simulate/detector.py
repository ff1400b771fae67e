"""Detector effects: flat-field error, charge migration, inter-pixel capacitance, Poisson
and read noise, defects, DQ flags.

Every random draw has its own stream, ``numpy.random.default_rng([seed, stream])``, so
e.g. adding cosmic rays never changes the photon noise of the same seed.

Charge migration (the brighter-fatter effect) is followed up the ramp: the integration's
expected charge arrives in ``ngroups`` equal steps; at each step a pixel holding charge Q
(its charge before the step plus half the step's own arrival, i.e. at the step's middle)
sends the fraction ``min(strength * Q / q_ref, MIGRATION_CAP)`` of its new charge to its 4
edge neighbours in equal parts (only to neighbours inside the array, so the total is
conserved). The integration's value is the slope of the ramp between its first and last
group reads, times NGROUPS (the simulator's electrons-per-integration convention:
SCI = electrons / GAIN / (NGROUPS * TFRAME)). To first order in the strength the ramp is
a quadratic in time, and for a quadratic every weighting symmetric about the ramp's middle
(the jwst ramp fit's ordinary and "optimal" weights, uniform at low signal, ends-heavy
at high signal) gives this same slope, so the value matches the jwst ramp fit of a
noiseless ramp to that order. With one group there is no slope: the value is the single
read (its migration uses the half-step charge).

Inter-pixel capacitance couples the read voltages of neighbours: the (noisy) collected
charge is convolved with a 3 x 3 kernel summing to 1 (zero outside the array).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ami3.instrument import DQ
from ami3.instrument.detector import CHARGE_MIGRATION_LIMIT_E

__all__ = ["Defects", "FLAT_MARGIN", "MIGRATION_CAP", "STREAMS", "apply_defects", "apply_ipc",
           "draw_defects", "flat_pattern", "ipc_kernel", "jitter_offsets", "migrate_charge",
           "noisy_electrons"]

#: Largest fraction of a pixel's new charge that charge migration may deflect.
MIGRATION_CAP = 0.5

#: Random-stream numbers (second entry of the seed sequence) per purpose.
STREAMS = {"drift": 1, "jitter": 2, "photon": 3, "read": 4, "bad": 5, "hot": 6, "cosmic": 7,
           "flat": 103, "flat_surround": 104}

#: How far (pixels) the detector's flat-field map reaches beyond the subarray on each side.
FLAT_MARGIN = 24


@dataclass(frozen=True)
class Defects:
    """Defect positions (0-based pixels, x = column, y = row) and charges.

    Attributes
    ----------
    bad_pixels : (nbad, 2) int, (x, y)
        DO_NOT_USE pixels (NaN in SCI) in every integration.
    hot_pixels : (nhot, 2) int, (x, y); hot_pixel_e : (nhot,) float, e- per integration
        Unflagged extra signal in every integration.
    cosmic_rays : (ncr, 3) int, (integration, x, y); cosmic_ray_e : (ncr,) float, e-
        Hits flagged JUMP_DET.
    unflagged_cosmic_rays : (nucr, 3) int; unflagged_cosmic_ray_e : (nucr,) float
        Hits left unflagged.
    """

    bad_pixels: np.ndarray
    hot_pixels: np.ndarray
    hot_pixel_e: np.ndarray
    cosmic_rays: np.ndarray
    cosmic_ray_e: np.ndarray
    unflagged_cosmic_rays: np.ndarray
    unflagged_cosmic_ray_e: np.ndarray


def jitter_offsets(nints: int, jitter_px: float, seed: int) -> np.ndarray:
    """Per-integration pointing offsets (nints, 2) pixels (dx, dy), Gaussian rms ``jitter_px``."""
    if jitter_px <= 0:
        return np.zeros((nints, 2))
    rng = np.random.default_rng([int(seed), STREAMS["jitter"]])
    return jitter_px * rng.standard_normal((nints, 2))


def flat_pattern(shape: tuple[int, int], flat_error: float, visit_seed: int,
                 origin: tuple[int, int] = (0, 0)) -> np.ndarray:
    """Static multiplicative flat-field error (ny, nx): 1 + flat_error * N(0, 1).

    The map is fixed on the detector; ``origin`` (x, y) whole pixels moves the window
    read out (within ``FLAT_MARGIN``): the subarray's own pixels come from the ``flat``
    stream, the surrounding detector from ``flat_surround``.
    """
    if flat_error <= 0:
        return np.ones(shape)
    rng = np.random.default_rng([int(visit_seed), STREAMS["flat"]])
    core = 1.0 + flat_error * rng.standard_normal(shape)
    ox, oy = (int(v) for v in origin)
    if (ox, oy) == (0, 0):
        return core
    m = FLAT_MARGIN
    if max(abs(ox), abs(oy)) > m:
        raise ValueError(f"flat-field window origin {origin} beyond {m} pixels")
    around = np.random.default_rng([int(visit_seed), STREAMS["flat_surround"]])
    big = 1.0 + flat_error * around.standard_normal((shape[0] + 2 * m, shape[1] + 2 * m))
    big[m:m + shape[0], m:m + shape[1]] = core
    return big[m + oy:m + oy + shape[0], m + ox:m + ox + shape[1]]


def draw_defects(
    candidates: np.ndarray, nints: int, seed: int, *, bad: int, hot: int, cosmic: int,
    unflagged_cosmic: int, hot_e: float, cosmic_e: float,
) -> Defects:
    """Draw defect positions among ``candidates`` (ncand, 2) int (x, y) pixels.

    Bad and hot pixels are distinct pixels; cosmic-ray hits are distinct
    (integration, pixel) pairs away from bad pixels; flagged and unflagged hits differ.
    """
    ncand = len(candidates)
    rng_bad = np.random.default_rng([int(seed), STREAMS["bad"]])
    rng_hot = np.random.default_rng([int(seed), STREAMS["hot"]])
    rng_cr = np.random.default_rng([int(seed), STREAMS["cosmic"]])
    if bad + hot > ncand or cosmic + unflagged_cosmic > nints * (ncand - bad):
        raise ValueError(f"too many defects for {ncand} candidate pixels")
    order = rng_bad.permutation(ncand)
    bad_idx = np.sort(order[:bad])
    rest = order[bad:]
    hot_idx = np.sort(rng_hot.choice(rest, size=hot, replace=False)) if hot else rest[:0]
    hot_amp = hot_e * rng_hot.uniform(0.5, 1.5, size=hot)
    good = np.sort(rest)
    picks = rng_cr.choice(nints * len(good), size=cosmic + unflagged_cosmic, replace=False)
    amp = cosmic_e * rng_cr.uniform(0.5, 1.5, size=len(picks))
    hits = np.stack([picks // len(good), *candidates[good[picks % len(good)]].T], axis=1)
    hits = hits.reshape(-1, 3).astype(int)
    return Defects(
        candidates[bad_idx].reshape(-1, 2).astype(int),
        candidates[hot_idx].reshape(-1, 2).astype(int),
        hot_amp, hits[:cosmic], amp[:cosmic], hits[cosmic:], amp[cosmic:],
    )


def noisy_electrons(expected_e: np.ndarray, read_noise_e: float, seed: int,
                    ipc: np.ndarray | None = None) -> np.ndarray:
    """Poisson draw of ``expected_e`` (nints, ny, nx) e-, then the 3 x 3 ``ipc`` kernel
    (None: none), then Gaussian read noise."""
    photon = np.random.default_rng([int(seed), STREAMS["photon"]])
    read = np.random.default_rng([int(seed), STREAMS["read"]])
    counts = photon.poisson(np.maximum(expected_e, 0.0)).astype(float)
    if ipc is not None:
        counts = apply_ipc(counts, ipc)
    return counts + read_noise_e * read.standard_normal(expected_e.shape)


def ipc_kernel(edge: float, diagonal: float) -> np.ndarray:
    """Inter-pixel capacitance kernel (3, 3): ``edge`` to each of the 4 edge neighbours,
    ``diagonal`` to each corner, the rest (1 - 4 edge - 4 diagonal) stays; sums to 1."""
    k = np.full((3, 3), float(diagonal))
    k[0, 1] = k[1, 0] = k[1, 2] = k[2, 1] = float(edge)
    k[1, 1] = 1.0 - 4.0 * (float(edge) + float(diagonal))
    return k


def apply_ipc(charge: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """Convolve ``charge`` (..., ny, nx) with the (3, 3) ``kernel`` (zero outside the array)."""
    c = np.asarray(charge, float)
    pad = np.pad(c, [(0, 0)] * (c.ndim - 2) + [(1, 1), (1, 1)])
    ny, nx = c.shape[-2:]
    out = np.zeros_like(c)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            # charge at (y - dy, x - dx) couples into (y, x) with weight kernel[1 + dy, 1 + dx]
            out += kernel[1 + dy, 1 + dx] * pad[..., 1 - dy:1 - dy + ny, 1 - dx:1 - dx + nx]
    return out


def migrate_charge(
    expected_e: np.ndarray, ngroups: int, strength: float, *,
    q_ref: float = CHARGE_MIGRATION_LIMIT_E, cap: float = MIGRATION_CAP,
) -> np.ndarray:
    """Electrons per integration (..., ny, nx) after charge migration up the ramp.

    ``expected_e`` (..., ny, nx): the integration's charge without migration (it arrives
    in ``ngroups`` equal steps). A pixel holding Q deflects ``min(strength * Q / q_ref,
    cap)`` of each step's new charge to its edge neighbours (model in the module
    docstring); the result is (last read - first read) / (ngroups - 1) * ngroups, or the
    single read when ``ngroups == 1``. ``strength`` 0 returns the input unchanged.
    """
    lam = np.asarray(expected_e, float)
    if strength <= 0:
        return lam
    step = lam / ngroups
    ny, nx = lam.shape[-2:]
    # number of in-array edge neighbours of every pixel (4 inside, 3 on edges, 2 in corners)
    nb = np.full((ny, nx), 4.0)
    nb[0, :] -= 1
    nb[-1, :] -= 1
    nb[:, 0] -= 1
    nb[:, -1] -= 1
    room = np.where(nb > 0, 1.0, 0.0)  # a lone pixel has nowhere to send charge
    nb = np.maximum(nb, 1.0)
    q = np.zeros_like(lam)
    first = None
    for _ in range(ngroups):
        frac = np.minimum(strength * (q + 0.5 * step) / q_ref, cap) * room
        share = frac * step / nb
        q = q + step * (1.0 - frac)
        q[..., 1:, :] += share[..., :-1, :]
        q[..., :-1, :] += share[..., 1:, :]
        q[..., :, 1:] += share[..., :, :-1]
        q[..., :, :-1] += share[..., :, 1:]
        if first is None:
            first = q.copy()
    if ngroups == 1:
        return q
    return (q - first) * (ngroups / (ngroups - 1.0))


def apply_defects(
    electrons: np.ndarray, defects: Defects, *, reference_rows: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Add cosmic-ray charge and build DQ; return (electrons, dq (nints, ny, nx) uint32).

    Hot pixels must already be in the expected signal (they carry photon noise). DQ:
    reference rows REFERENCE_PIXEL | DO_NOT_USE; bad pixels DO_NOT_USE; flagged hits
    JUMP_DET. The caller sets DO_NOT_USE pixels to NaN.
    """
    e = electrons.copy()
    dq = np.zeros(e.shape, np.uint32)
    dq[:, :reference_rows, :] = np.uint32(DQ.REFERENCE_PIXEL | DQ.DO_NOT_USE)
    for hits, amps in ((defects.cosmic_rays, defects.cosmic_ray_e),
                       (defects.unflagged_cosmic_rays, defects.unflagged_cosmic_ray_e)):
        for (i, x, y), a in zip(hits, amps, strict=True):
            e[i, y, x] += a
    for i, x, y in defects.cosmic_rays:
        dq[i, y, x] |= np.uint32(DQ.JUMP_DET)
    for x, y in defects.bad_pixels:
        dq[:, y, x] |= np.uint32(DQ.DO_NOT_USE)
    return e, dq
