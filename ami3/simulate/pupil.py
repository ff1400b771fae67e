"""The NRM pupil in the detector frame: anti-aliased hexagonal holes and their wavefront.

Every hole is the same hexagon (flat sides top and bottom, flat-to-flat ``flat_to_flat``
metres, optionally rotated with the mask), drawn once on a small square tile of
``samples`` x ``samples`` points with its exact area coverage (anti-aliased edges). The
optics module places the tile at each hole centre analytically, so the tile can be fine
(default 64 points over ~1 m, 1.6 cm) while the transform stays cheap.

The wavefront of hole k, in nm, is
``W_k(s) = piston_k + tilt_k[0] * s_x / r + tilt_k[1] * s_y / r``
with ``s`` the position inside the hole (metres, detector frame) and ``r`` half the
flat-to-flat width: ``tilt_nm`` is the wavefront at the hole's flat edge.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ami3.instrument import Mask, detector_hole_centres
from ami3.instrument.mask import COMMISSIONING_DISTORTION

__all__ = [
    "FullPupil", "Pupil", "hexagon_coverage", "hexagon_vertices", "make_full_pupil", "make_pupil",
    "wavefront_errors",
]


def hexagon_vertices(flat_to_flat: float, rotation_deg: float = 0.0) -> np.ndarray:
    """Vertices (6, 2) metres, counter-clockwise, of a hexagon with flat top and bottom.

    With ``rotation_deg = 0`` the vertices lie at angles 0, 60, ..., 300 deg (left and
    right corners, flat sides at y = +-flat_to_flat / 2).
    """
    r_vertex = flat_to_flat / np.sqrt(3.0)
    ang = np.deg2rad(np.arange(6) * 60.0 + rotation_deg)
    return r_vertex * np.stack([np.cos(ang), np.sin(ang)], axis=1)


def _strip_fraction(t_hi: np.ndarray, t_lo: np.ndarray, wa: float, wb: float) -> np.ndarray:
    """Fraction of a square pixel with t_lo <= n.(p - c) <= t_hi (trapezoid CDF)."""
    def cdf(t: np.ndarray) -> np.ndarray:
        if wb < 1e-9 * wa:  # an axis-aligned side: the projection is uniform
            return np.clip((t + wa) / (2.0 * wa), 0.0, 1.0)
        g = lambda z: 0.5 * np.maximum(z, 0.0) ** 2  # noqa: E731
        return (g(t + wa + wb) - g(t - wa + wb) - g(t + wa - wb) + g(t - wa - wb)) / (4 * wa * wb)

    return np.clip(cdf(t_hi) - cdf(t_lo), 0.0, 1.0)


def hexagon_coverage(
    samples: int, pitch: float, flat_to_flat: float, *, rotation_deg: float = 0.0,
) -> np.ndarray:
    """Fraction (samples, samples) of each tile pixel inside a centred hexagon.

    The hexagon is the intersection of three strips |n_i . p| <= flat_to_flat / 2; the
    area of a square pixel inside each strip is computed exactly (trapezoid distribution
    of n_i . p over the square) and the three fractions are multiplied, which is exact
    wherever at most one side crosses a pixel (all but the six corner pixels).

    Parameters
    ----------
    samples : int
        Tile size; pixel (i, j) is centred at ``((j - (samples-1)/2) * pitch,
        (i - (samples-1)/2) * pitch)`` metres (x = column, y = row).
    pitch : float
        Tile pixel size, metres.
    flat_to_flat : float
        Hexagon width between flat sides, metres.
    rotation_deg : float
        Counter-clockwise rotation of the hexagon (0: flat sides top and bottom).
    """
    c = (np.arange(samples) - (samples - 1) / 2.0) * pitch
    xx, yy = np.meshgrid(c, c)
    half = flat_to_flat / 2.0
    cov = np.ones((samples, samples))
    for ang in (90.0, 30.0, -30.0):  # normals of the flat sides
        a = np.deg2rad(ang + rotation_deg)
        nx, ny = np.cos(a), np.sin(a)
        d = nx * xx + ny * yy
        wa, wb = sorted((abs(nx) * pitch / 2.0, abs(ny) * pitch / 2.0), reverse=True)
        cov *= _strip_fraction(half - d, -half - d, wa, wb)
    return cov


@dataclass(frozen=True)
class Pupil:
    """An NRM pupil in the detector frame.

    Attributes
    ----------
    centres : (nholes, 2) float, metres
        Hole centres (x, y) in the detector frame.
    tile : (n, n) float
        Coverage of one hole on its tile (1 inside, 0 outside, fractions on edges).
    pitch : float
        Tile pixel size, metres.
    flat_to_flat : float
        Hole flat-to-flat width, metres.
    pistons_nm : (nholes,) float
        Piston wavefront of each hole, nm.
    tilts_nm : (nholes, 2) float
        Tip/tilt of each hole (wavefront at the flat edge along x and y), nm.
    """

    centres: np.ndarray
    tile: np.ndarray
    pitch: float
    flat_to_flat: float
    pistons_nm: np.ndarray
    tilts_nm: np.ndarray

    @property
    def n_holes(self) -> int:
        """Number of holes."""
        return len(self.centres)

    @property
    def tile_coords(self) -> np.ndarray:
        """Tile pixel-centre coordinates (n,) metres, relative to the hole centre."""
        n = self.tile.shape[0]
        return (np.arange(n) - (n - 1) / 2.0) * self.pitch

    @property
    def hole_area(self) -> float:
        """Analytic hexagon area sqrt(3)/2 * flat_to_flat**2, m^2."""
        return float(np.sqrt(3.0) / 2.0 * self.flat_to_flat**2)

    @property
    def area(self) -> float:
        """Transmitting area of all holes, m^2."""
        return self.n_holes * self.hole_area


def make_pupil(
    mask: Mask | None = None, *, rotation_deg: float = 0.0, distortion: bool = False,
    pistons_nm: np.ndarray | None = None, tilts_nm: np.ndarray | None = None,
    samples: int = 64,
) -> Pupil:
    """Build the detector-frame pupil of ``mask`` (default: the NIRISS NRM, 0.82 m holes).

    Hole centres come from :func:`ami3.instrument.detector_hole_centres` (point
    reflection of the V2-V3 table, then the optional commissioning ``distortion`` and a
    counter-clockwise ``rotation_deg``); the hexagons rotate with the mask.
    """
    mask = Mask() if mask is None else mask
    centres = detector_hole_centres(
        mask.hole_centres, rotation_deg=rotation_deg,
        distortion=COMMISSIONING_DISTORTION if distortion else None,
    )
    nh = len(centres)
    f2f = float(mask.flat_to_flat)
    pitch = 1.06 * (2.0 * f2f / np.sqrt(3.0)) / samples
    tile = hexagon_coverage(samples, pitch, f2f, rotation_deg=rotation_deg)
    p = np.zeros(nh) if pistons_nm is None else np.asarray(pistons_nm, float).reshape(nh)
    t = np.zeros((nh, 2)) if tilts_nm is None else np.asarray(tilts_nm, float).reshape(nh, 2)
    return Pupil(centres, tile, pitch, f2f, p, t)


def wavefront_errors(
    n_holes: int, *, visit_seed: int, seed: int, piston_rms_nm: float, tilt_rms_nm: float,
    drift_rms_nm: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-hole pistons (nholes,) and tip/tilts (nholes, 2), nm.

    A static part drawn from ``visit_seed`` (rms ``piston_rms_nm`` / ``tilt_rms_nm``)
    plus a per-exposure drift drawn from ``seed`` (rms ``drift_rms_nm`` on the pistons,
    ``drift_rms_nm * tilt_rms_nm / piston_rms_nm`` on the tilts when the pistons are
    non-zero). The mean piston is removed (it has no effect).
    """
    static = np.random.default_rng([int(visit_seed), 101])
    drift = np.random.default_rng([int(seed), 1])
    pist = piston_rms_nm * static.standard_normal(n_holes)
    tilt = tilt_rms_nm * static.standard_normal((n_holes, 2))
    pist = pist + drift_rms_nm * drift.standard_normal(n_holes)
    ratio = tilt_rms_nm / piston_rms_nm if piston_rms_nm > 0 else 0.0
    tilt = tilt + drift_rms_nm * ratio * drift.standard_normal((n_holes, 2))
    return pist - pist.mean(), tilt


#: Side of the square grid that holds the full pupil, metres (the segments reach ~3.3 m).
FULL_PUPIL_EXTENT_M = 6.8


@dataclass(frozen=True)
class FullPupil:
    """The full JWST pupil through CLEARP, sampled on a square grid in the detector frame.

    Attributes
    ----------
    transmission : (n, n) float
        Transmitted fraction of each grid cell (anti-aliased edges; struts and PAR
        included); cell (i, j) is centred at ``coords[j], coords[i]`` metres (x, y).
    pitch : float
        Grid cell size, metres.
    segment : (n, n) int
        Index of the segment (0..17) under each cell, -1 where none.
    segment_centres : (18, 2) float, metres
        Segment centres in the detector frame.
    pistons_nm, tilts_nm : (18,), (18, 2) float, nm
        Per-segment piston and tip/tilt (wavefront at the segment's flat edge).
    """

    transmission: np.ndarray
    pitch: float
    segment: np.ndarray
    segment_centres: np.ndarray
    pistons_nm: np.ndarray
    tilts_nm: np.ndarray

    @property
    def coords(self) -> np.ndarray:
        """Cell-centre coordinates (n,) metres along either axis."""
        n = self.transmission.shape[0]
        return (np.arange(n) - (n - 1) / 2.0) * self.pitch

    @property
    def area(self) -> float:
        """Transmitting area, m^2."""
        return float(self.transmission.sum() * self.pitch**2)

    def wavefront_nm(self) -> np.ndarray:
        """Wavefront (n, n) nm: each segment's piston plus its tilt across the segment."""
        from ami3.instrument.clearp import SEGMENT_FLAT_TO_FLAT_M

        c = self.coords
        xx, yy = np.meshgrid(c, c)
        w = np.zeros(self.transmission.shape)
        r = SEGMENT_FLAT_TO_FLAT_M / 2.0
        for k, (cx, cy) in enumerate(self.segment_centres):
            on = self.segment == k
            w[on] = (self.pistons_nm[k] + self.tilts_nm[k, 0] * (xx[on] - cx) / r
                     + self.tilts_nm[k, 1] * (yy[on] - cy) / r)
        return w


def make_full_pupil(
    *, rotation_deg: float = 0.0, pistons_nm: np.ndarray | None = None,
    tilts_nm: np.ndarray | None = None, samples: int = 256, supersample: int = 3,
) -> FullPupil:
    """The CLEARP pupil (:mod:`ami3.instrument.clearp`) on ``samples`` x ``samples`` cells.

    The detector frame is the point reflection of the V2-V3 frame, rotated
    counter-clockwise by ``rotation_deg`` (as :func:`ami3.instrument.detector_hole_centres`).
    """
    from ami3.instrument.clearp import clearp_inside, segment_centres

    pitch = FULL_PUPIL_EXTENT_M / samples
    c = (np.arange(samples) - (samples - 1) / 2.0) * pitch
    sub = (np.arange(supersample) + 0.5) / supersample - 0.5
    fine = (c[:, None] + sub[None, :] * pitch).ravel()
    xx, yy = np.meshgrid(fine, fine)
    t = np.deg2rad(rotation_deg)
    # detector (x, y) -> V2-V3: undo the rotation, then the point reflection
    u = -(np.cos(t) * xx + np.sin(t) * yy)
    v = -(-np.sin(t) * xx + np.cos(t) * yy)
    ins = clearp_inside(u, v).astype(float)
    trans = ins.reshape(samples, supersample, samples, supersample).mean(axis=(1, 3))
    seg_v2v3 = segment_centres()
    centres = detector_hole_centres(seg_v2v3, rotation_deg=rotation_deg)
    cx, cy = np.meshgrid(c, c)
    d2 = (cx[..., None] - centres[:, 0]) ** 2 + (cy[..., None] - centres[:, 1]) ** 2
    seg = np.where(trans > 0, np.argmin(d2, axis=-1), -1)
    ns = len(centres)
    p = np.zeros(ns) if pistons_nm is None else np.asarray(pistons_nm, float).reshape(ns)
    tl = np.zeros((ns, 2)) if tilts_nm is None else np.asarray(tilts_nm, float).reshape(ns, 2)
    return FullPupil(trans, pitch, seg, centres, p, tl)
