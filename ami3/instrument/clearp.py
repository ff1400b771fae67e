"""The full JWST pupil seen through NIRISS CLEARP: segments, struts and the PAR obscuration.

Geometry in the primary-mirror V2-V3 frame, metres (the frame of the NRM hole table):

- 18 hexagonal segments (flat sides top and bottom, as the NRM holes) on a hexagonal
  lattice of pitch 1.32 m (the NRM table's spacing), each 1.313 m flat to flat (7 mm gaps);
  the central lattice site is empty (secondary mirror).
- The telescope's secondary-mirror struts: one along +V3 and two at 210 and 330 deg.
- The CLEARP pupil alignment reference (PAR): a central disc (the pupil's inner edge) and
  its holding structure, a vertical strut wider than the telescope's and lying over it,
  and two diagonal struts at 235 and 305 deg that do not coincide with the telescope's.
  Sizes are chosen so that the disc hides 3.8 % and the holder 2.1 % of the reflective
  surface (5.9 % in all; ami-facts). The strut angles are approximate.
- The outer edge of CLEARP is oversized (~4 %) and so does not clip the segments.

Everything here depends on numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "CLEARP_PAR_RADIUS_M", "CLEARP_STRUTS", "PUPIL_RADIUS_M", "SEGMENT_FLAT_TO_FLAT_M",
    "SEGMENT_PITCH_M", "TELESCOPE_STRUTS", "ClearPupil", "clearp_coverage", "clearp_inside",
    "segment_centres",
]

#: Segment lattice pitch and segment flat-to-flat width, metres.
SEGMENT_PITCH_M = 1.32
SEGMENT_FLAT_TO_FLAT_M = 1.313
#: Outer radius of the pupil (a ring-2 segment's far corner), metres.
PUPIL_RADIUS_M = 2 * SEGMENT_PITCH_M + SEGMENT_FLAT_TO_FLAT_M / np.sqrt(3.0)
#: Radius of the PAR's central disc, metres (hides 3.8 % of the segments' area).
CLEARP_PAR_RADIUS_M = 0.9015
#: (angle deg from +V2 towards +V3, full width m) of the secondary-mirror struts.
TELESCOPE_STRUTS = ((90.0, 0.05), (210.0, 0.05), (330.0, 0.05))
#: (angle deg, full width m) of the PAR holder's struts (hide 2.1 % with the disc's 3.8 %).
CLEARP_STRUTS = ((90.0, 0.117), (235.0, 0.07), (305.0, 0.07))


def segment_centres() -> np.ndarray:
    """Centres (18, 2) metres, V2-V3 frame, of the primary's segments (rings 1 and 2)."""
    p = SEGMENT_PITCH_M
    a = np.array([np.sqrt(3.0) / 2.0 * p, 0.5 * p])  # lattice vectors of flat-top hexagons
    b = np.array([0.0, p])
    out = []
    for i in range(-2, 3):
        for j in range(-2, 3):
            k = -i - j
            ring = max(abs(i), abs(j), abs(k))
            if 1 <= ring <= 2:
                out.append(i * a + j * b)
    return np.array(out)


def _in_hexagons(x: np.ndarray, y: np.ndarray, centres: np.ndarray, f2f: float) -> np.ndarray:
    inside = np.zeros(np.broadcast(x, y).shape, bool)
    half = f2f / 2.0
    for cx, cy in centres:
        dx, dy = x - cx, y - cy
        ok = np.abs(dy) <= half
        for ang in (30.0, -30.0):
            t = np.deg2rad(ang)
            ok &= np.abs(np.cos(t) * dx + np.sin(t) * dy) <= half
        inside |= ok
    return inside


def _on_struts(x: np.ndarray, y: np.ndarray, struts) -> np.ndarray:
    hit = np.zeros(np.broadcast(x, y).shape, bool)
    for ang, width in struts:
        t = np.deg2rad(ang)
        along = np.cos(t) * x + np.sin(t) * y
        across = -np.sin(t) * x + np.cos(t) * y
        hit |= (along > 0) & (np.abs(across) <= width / 2.0)
    return hit


def clearp_inside(x: np.ndarray, y: np.ndarray, *, par: bool = True) -> np.ndarray:
    """True where a point (V2-V3 metres) of the pupil transmits.

    ``par=False``: the telescope alone (segments less its struts), without the CLEARP
    obscuration.
    """
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = _in_hexagons(x, y, segment_centres(), SEGMENT_FLAT_TO_FLAT_M)
    ok &= ~_on_struts(x, y, TELESCOPE_STRUTS)
    if par:
        ok &= np.hypot(x, y) > CLEARP_PAR_RADIUS_M
        ok &= ~_on_struts(x, y, CLEARP_STRUTS)
    return ok


def clearp_coverage(n: int, pitch: float, *, supersample: int = 4, par: bool = True) -> np.ndarray:
    """Transmitted fraction (n, n) of each cell of a centred square grid over the pupil.

    Cell (i, j) is centred at ``((j - (n-1)/2) pitch, (i - (n-1)/2) pitch)`` metres in the
    V2-V3 frame (x = column); each cell is sampled at ``supersample``**2 points.
    """
    c = (np.arange(n) - (n - 1) / 2.0) * pitch
    sub = (np.arange(supersample) + 0.5) / supersample - 0.5
    fine = (c[:, None] + sub[None, :] * pitch).ravel()
    xx, yy = np.meshgrid(fine, fine)
    ins = clearp_inside(xx, yy, par=par).astype(float)
    return ins.reshape(n, supersample, n, supersample).mean(axis=(1, 3))


@dataclass(frozen=True)
class ClearPupil:
    """Summary of the CLEARP geometry (areas in m^2, from a fine sampling)."""

    segments_area: float
    telescope_area: float
    clearp_area: float

    @property
    def obscured_fraction(self) -> float:
        """Fraction of the reflective surface (segments) hidden by the struts and PAR."""
        return 1.0 - self.clearp_area / self.segments_area

    @classmethod
    def measure(cls, n: int = 1400) -> "ClearPupil":
        """Areas from an ``n`` x ``n`` point sampling of a 7 m square."""
        pitch = 7.0 / n
        c = (np.arange(n) - (n - 1) / 2.0) * pitch
        xx, yy = np.meshgrid(c, c)
        seg = _in_hexagons(xx, yy, segment_centres(), SEGMENT_FLAT_TO_FLAT_M)
        tel = clearp_inside(xx, yy, par=False)
        clp = clearp_inside(xx, yy)
        a = pitch * pitch
        return cls(float(seg.sum() * a), float(tel.sum() * a), float(clp.sum() * a))
