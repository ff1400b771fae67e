"""The NIRISS non-redundant mask (NRM): holes, baselines, closure triangles and quads.

Hole centres are metres in the primary-mirror V2-V3 frame as designed
(Sivaramakrishnan et al. 2023). Index conventions used across ami3:

- holes are 0-based here (hole 1 of the paper is index 0);
- baselines are the pairs (m, n), m < n, in ``itertools.combinations`` order;
- closure triangles (i, j, k), i < j < k, use baselines ij, jk and ki;
- closure-amplitude quads (i, j, k, l) are |V_ij||V_kl| / (|V_ik||V_jl|) (ami-facts), with
  each of the 35 hole sets a < b < c < d written as (i, j, k, l) = (a, b, d, c). With the
  plain order (a, b, c, d) the 35 ratios span only 13 of the N(N-3)/2 = 14 independent
  closure amplitudes; with (a, b, d, c) they span all 14.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from itertools import combinations

import numpy as np

#: Hole centres (x, y) in metres, V2-V3 frame, holes 1..7 of the paper.
HOLE_CENTRES_M = np.array(
    [
        [0.00000, -2.64],
        [-2.28631, 0.00],
        [2.28631, -1.32],
        [-2.28631, 1.32],
        [-1.14315, 1.98],
        [2.28631, 1.32],
        [1.14315, 1.98],
    ]
)
#: Flat-to-flat size of each (hexagonal) hole, metres in the pupil.
HOLE_FLAT_TO_FLAT_M = 0.82

HOLE_SEGMENTS = ("B4", "C2", "B5", "B2", "C1", "B6", "C6")
#: Circumscribing pupil diameter used by STScI tools, metres.
NRM_CIRCUMSCRIBED_DIAMETER_M = 6.559348
#: JWST primary diameter, metres.
JWST_DIAMETER_M = 6.603464
#: Commissioning affine distortion of the pupil image (x scale, y scale, shears).
COMMISSIONING_DISTORTION = (0.992820, 0.998540, 0.00618605, -0.00727008)


@lru_cache(maxsize=None)
def baseline_pairs(n_holes: int = 7) -> tuple[tuple[int, int], ...]:
    """Hole pairs (m, n), m < n, of every baseline: 21 for 7 holes."""
    return tuple(combinations(range(n_holes), 2))


@lru_cache(maxsize=None)
def closure_triangles(n_holes: int = 7) -> tuple[tuple[int, int, int], ...]:
    """Hole triples (i, j, k), i < j < k: 35 closure triangles for 7 holes."""
    return tuple(combinations(range(n_holes), 3))


@lru_cache(maxsize=None)
def closure_quads(n_holes: int = 7) -> tuple[tuple[int, int, int, int], ...]:
    """Hole quadruples (i, j, k, l) = (a, b, d, c) for a < b < c < d: 35 quads for 7 holes."""
    return tuple((a, b, d, c) for a, b, c, d in combinations(range(n_holes), 4))


def _baseline_index(n_holes: int) -> dict[tuple[int, int], int]:
    return {pair: b for b, pair in enumerate(baseline_pairs(n_holes))}


@lru_cache(maxsize=None)
def triangle_baselines(n_holes: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """Baseline indices and signs of each triangle: ((ntri, 3) int, (ntri, 3) float).

    The closure phase is ``sum(sign * phase[index], axis=-1)`` = phi_ij + phi_jk - phi_ik.
    """
    idx = _baseline_index(n_holes)
    tris = closure_triangles(n_holes)
    index = np.array([[idx[(i, j)], idx[(j, k)], idx[(i, k)]] for i, j, k in tris])
    sign = np.tile([1.0, 1.0, -1.0], (len(tris), 1))
    return index, sign


@lru_cache(maxsize=None)
def quad_baselines(n_holes: int = 7) -> np.ndarray:
    """Baseline indices (nquad, 4) of each quad: numerator ij, kl; denominator ik, jl."""
    idx = _baseline_index(n_holes)
    def b(m: int, n: int) -> int:
        return idx[(min(m, n), max(m, n))]

    return np.array([[b(i, j), b(k, m), b(i, k), b(j, m)] for i, j, k, m in closure_quads(n_holes)])


def closure_phase_operator(n_holes: int = 7) -> np.ndarray:
    """Matrix (ntri, nbl) mapping baseline phases to closure phases."""
    index, sign = triangle_baselines(n_holes)
    op = np.zeros((len(index), len(baseline_pairs(n_holes))))
    for t, (b, s) in enumerate(zip(index, sign)):
        op[t, b] = s
    return op


def closure_amplitude_operator(n_holes: int = 7) -> np.ndarray:
    """Matrix (nquad, nbl) mapping log |V| to log closure amplitudes."""
    q = quad_baselines(n_holes)
    op = np.zeros((len(q), len(baseline_pairs(n_holes))))
    for r, (a, b, c, d) in enumerate(q):
        op[r, [a, b]] += 1.0
        op[r, [c, d]] -= 1.0
    return op


def _greedy_independent_rows(op: np.ndarray) -> tuple[int, ...]:
    rows: list[int] = []
    for r in range(op.shape[0]):
        if np.linalg.matrix_rank(op[rows + [r]]) == len(rows) + 1:
            rows.append(r)
    return tuple(rows)


@lru_cache(maxsize=None)
def independent_triangles(n_holes: int = 7) -> tuple[int, ...]:
    """Indices of a maximal independent set of triangles: (N-1)(N-2)/2 = 15 for 7 holes."""
    return _greedy_independent_rows(closure_phase_operator(n_holes))


@lru_cache(maxsize=None)
def independent_quads(n_holes: int = 7) -> tuple[int, ...]:
    """Indices of a maximal independent set of quads: N(N-3)/2 = 14 for 7 holes."""
    return _greedy_independent_rows(closure_amplitude_operator(n_holes))


def detector_hole_centres(
    hole_centres: np.ndarray = HOLE_CENTRES_M,
    *,
    rotation_deg: float = 0.0,
    scale: float = 1.0,
    distortion: tuple[float, float, float, float] | None = None,
) -> np.ndarray:
    """Hole centres (nholes, 2) in metres in the detector frame (x = column, y = row).

    The pupil image is point-reflected, (x, y) -> -(x, y) (ami-facts), then optionally
    distorted (x scale, y scale, x shear, y shear), rotated counter-clockwise by
    ``rotation_deg`` and scaled by ``scale``.
    """
    xy = -np.asarray(hole_centres, dtype=float)
    if distortion is not None:
        sx, sy, shx, shy = distortion
        xy = np.stack([sx * xy[:, 0] + shx * xy[:, 1], sy * xy[:, 1] + shy * xy[:, 0]], axis=1)
    t = np.deg2rad(rotation_deg)
    rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    return scale * xy @ rot.T


@dataclass(frozen=True)
class Mask:
    """The NRM geometry; ``hole_centres`` (nholes, 2) metres in the V2-V3 frame."""

    hole_centres: np.ndarray = field(default_factory=lambda: HOLE_CENTRES_M.copy())
    flat_to_flat: float = HOLE_FLAT_TO_FLAT_M
    segments: tuple[str, ...] = HOLE_SEGMENTS

    @property
    def n_holes(self) -> int:
        """Number of holes (7 for the NIRISS NRM)."""
        return len(self.hole_centres)

    @property
    def baselines(self) -> np.ndarray:
        """Baseline vectors (nbl, 2) metres, x_n - x_m for each pair (m, n)."""
        pairs = np.array(baseline_pairs(self.n_holes))
        return self.hole_centres[pairs[:, 1]] - self.hole_centres[pairs[:, 0]]

    @property
    def baseline_lengths(self) -> np.ndarray:
        """Baseline lengths (nbl,) metres."""
        return np.hypot(*self.baselines.T)

    @property
    def baseline_angles_deg(self) -> np.ndarray:
        """Baseline angles (nbl,) degrees from +V3 as tabulated in the AMI paper."""
        b = self.baselines
        return np.rad2deg(np.arctan2(b[:, 0], b[:, 1]))
