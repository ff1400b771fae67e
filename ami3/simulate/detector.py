"""Detector effects: flat-field error, Poisson and read noise, defects, DQ flags.

Every random draw has its own stream, ``numpy.random.default_rng([seed, stream])``, so
e.g. adding cosmic rays never changes the photon noise of the same seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ami3.instrument import DQ

__all__ = ["Defects", "STREAMS", "apply_defects", "draw_defects", "flat_pattern", "noisy_electrons",
           "jitter_offsets"]

#: Random-stream numbers (second entry of the seed sequence) per purpose.
STREAMS = {"drift": 1, "jitter": 2, "photon": 3, "read": 4, "bad": 5, "hot": 6, "cosmic": 7,
           "flat": 103}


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


def flat_pattern(shape: tuple[int, int], flat_error: float, visit_seed: int) -> np.ndarray:
    """Static multiplicative flat-field error (ny, nx): 1 + flat_error * N(0, 1)."""
    if flat_error <= 0:
        return np.ones(shape)
    rng = np.random.default_rng([int(visit_seed), STREAMS["flat"]])
    return 1.0 + flat_error * rng.standard_normal(shape)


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


def noisy_electrons(expected_e: np.ndarray, read_noise_e: float, seed: int) -> np.ndarray:
    """Poisson draw of ``expected_e`` (nints, ny, nx) e- plus Gaussian read noise."""
    photon = np.random.default_rng([int(seed), STREAMS["photon"]])
    read = np.random.default_rng([int(seed), STREAMS["read"]])
    counts = photon.poisson(np.maximum(expected_e, 0.0)).astype(float)
    return counts + read_noise_e * read.standard_normal(expected_e.shape)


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
