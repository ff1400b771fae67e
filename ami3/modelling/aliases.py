"""Alias lattice of a companion position and the honest verdict on competing positions.

At one wavelength lambda the phase of a companion at x (radians on the sky) on baseline
u (metres) is 2 pi u.x / lambda. Where every baseline of a file is an integer
combination of two vectors (aperture masks: the hole centres lie on a lattice), shifting
x by any L with u.L / lambda integer for all u leaves every V2 and closure phase as it
was: L runs over the dual lattice of the baselines, scaled by lambda. For the NIRISS
mask (hole x multiples of 1.14315 m, y of 0.66 m, ami-facts "Aliasing") this is the
hexagonal lattice of spacing lambda / 1.14315 m and its sqrt(3) multiples. The lattice
is found from the file's own (u, v), so it follows the sky rotation and any affine
distortion of the pupil (an affine image of a lattice is a lattice); a set of baselines
that is not commensurate (long-baseline arrays) has no alias within the field.

Bandwidth smearing, the field-of-view response and samples away from the splodge
centres break the degeneracy; how well is measured by refitting at every lattice
equivalent of the best position (``lattice_alternatives``). The verdict
(``is_ambiguous``): the best position is the answer only when the companion is detected
at >= ``UNAMBIGUOUS_NSIGMA`` and every alternative is >= ``AMBIGUOUS_DCHI2`` behind
(chi2 scaled by max(1, chi2_red), as the significances are).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ami3.instrument.orientation import radec_to_sep_pa
from ami3.modelling.models import MAS

#: Alternatives closer than this (scaled delta chi2) to the best leave the answer open.
AMBIGUOUS_DCHI2 = 25.0
#: Below this significance the position is never given as the answer.
UNAMBIGUOUS_NSIGMA = 10.0
#: A shift is a lattice vector when every baseline's phase moves by an integer number of
#: turns within this many turns.
LATTICE_TOL_TURNS = 0.02


def _unique_baselines(u: np.ndarray, v: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """Distinct baselines (n, 2) m (to 1 mm), each once up to sign, zero ones dropped."""
    b = np.stack([u, v], axis=-1)
    b = b[np.hypot(b[:, 0], b[:, 1]) > tol]
    flip = (b[:, 0] < -tol) | ((np.abs(b[:, 0]) <= tol) & (b[:, 1] < 0))
    b[flip] *= -1
    _, first = np.unique(np.rint(b * 1e3).astype(np.int64), axis=0, return_index=True)
    return b[np.sort(first)]


def lattice_vectors(u: np.ndarray, v: np.ndarray, wave: float, rmax_mas: float, *,
                    tol: float = LATTICE_TOL_TURNS) -> np.ndarray:
    """Nonzero shifts L (k, 2) mas (dRA, dDec), |L| <= ``rmax_mas``, that move the phase
    of every baseline (u, v) (m) by an integer number of turns at ``wave`` (m).

    Candidates come from the two shortest well-crossed baselines b1, b2: L = lambda
    [b1; b2]^-1 (p, q) for integers p, q (a superset of the dual lattice of all
    baselines), kept where every other baseline is integral too. With sky coordinates
    (dRA, dDec) the phase of baseline (u, v) is 2 pi (u dRA + v dDec) / lambda, the
    convention of ``models.companion_phasor``. Sorted by length.
    """
    b = _unique_baselines(np.ravel(u), np.ravel(v))
    if len(b) < 2 or rmax_mas <= 0:
        return np.zeros((0, 2))
    order = np.argsort(np.hypot(b[:, 0], b[:, 1]))
    b1 = b[order[0]]
    cross = [abs(b1[0] * c[1] - b1[1] * c[0]) / (np.hypot(*b1) * np.hypot(*c)) for c in b]
    ok = [k for k in order[1:] if cross[k] > 0.3]
    if not ok:
        return np.zeros((0, 2))
    m = np.array([b1, b[ok[0]]])
    rmax = rmax_mas * MAS
    nmax = int(np.ceil(np.max(np.hypot(m[:, 0], m[:, 1])) * rmax / wave)) + 1
    p, q = np.meshgrid(np.arange(-nmax, nmax + 1), np.arange(-nmax, nmax + 1))
    pq = np.stack([p.ravel(), q.ravel()], axis=-1).astype(float)
    shifts = wave * np.linalg.solve(m, pq.T).T  # (n, 2) radians
    turns = shifts @ b.T / wave
    integral = np.all(np.abs(turns - np.rint(turns)) < tol, axis=1)
    r = np.hypot(shifts[:, 0], shifts[:, 1])
    keep = integral & (r > 0.5 * wave / np.max(np.hypot(b[:, 0], b[:, 1]))) & (r <= rmax)
    out = shifts[keep] / MAS
    return out[np.argsort(np.hypot(out[:, 0], out[:, 1]), kind="stable")]


def effective_wave(wave: np.ndarray, band: np.ndarray) -> float:
    """Band-weighted mean wavelength (m) of a file's cells."""
    w = np.asarray(band, float)
    w = np.where(w > 0, w, 1.0)
    return float(np.sum(wave * w) / np.sum(w))


@dataclass
class Alternative:
    """A competing companion position: refitted at a lattice equivalent of the best
    (``lattice`` True) or another listed minimum. ``dchi2`` = chi2 - chi2(best);
    ``dchi2_scaled`` divided by max(1, chi2_red). Fluxes are true flux ratios."""

    dra: float
    ddec: float
    flux: np.ndarray
    chi2: float
    dchi2: float
    dchi2_scaled: float
    lattice: bool
    in_search: bool = True
    #: the refined ``search.Minimum`` behind it
    minimum: Any = field(default=None, repr=False, compare=False)

    @property
    def sep_pa(self) -> tuple[float, float]:
        """(separation mas, position angle deg east of north in [0, 360)) of (dra, ddec)."""
        s, p = radec_to_sep_pa(self.dra, self.ddec)
        return float(s), float(p)


def is_ambiguous(nsigma: float, alternatives: list[Alternative]) -> bool:
    """True unless the best is >= ``UNAMBIGUOUS_NSIGMA`` and every alternative is
    >= ``AMBIGUOUS_DCHI2`` behind (scaled)."""
    if not np.isfinite(nsigma) or nsigma < UNAMBIGUOUS_NSIGMA:
        return True
    return any(a.dchi2_scaled < AMBIGUOUS_DCHI2 for a in alternatives)
