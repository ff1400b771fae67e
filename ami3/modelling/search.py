"""Companion search: vectorised chi2 grid with the flux ratio fitted at every position,
local least-squares refinement of the best minima, minima merging and joint multi-file fits.

Every file (filter) shares the companion position and has its own flux ratio. The model
of one file with a companion of apparent flux ratio f at position x is

    V = (A + f E(x)) / (n0 + f),

with A the complex visibility of everything already in the scene (primary, earlier
companions; total flux n0). At every grid cell f starts from the linear least-squares
solution (whitened derivative at f = 0) and takes ``newton`` exact Gauss-Newton steps.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import minimum_filter
from scipy.optimize import least_squares, minimize_scalar

from ami3.instrument.orientation import radec_to_sep_pa
from ami3.modelling.data import FitData
from ami3.modelling.models import MAS, SceneModel
from ami3.modelling.stats import OBSERVABLES, Whitener, build_whitener, nsigma

log = logging.getLogger(__name__)

FLUX_MIN, FLUX_MAX = 1e-7, 1.0
#: Auto UD-diameter fitting only where lambda_min / B_max is below this (mas).
AUTO_DIAMETER_RES_MAS = 20.0


@dataclass
class Term:
    """One file in a fit: data, model geometry, whitener and the base scene."""

    data: FitData
    model: SceneModel
    whitener: Whitener
    base: np.ndarray  # (nuv,) complex visibility of the scene so far (unnormalised)
    n0: float  # total flux of the scene so far (primary = 1)
    diameter_mas: float = 0.0
    v2: np.ndarray | None = None  # data actually fitted (may differ from data: injection)
    cp: np.ndarray | None = None
    lca: np.ndarray | None = None

    def observables(self, vis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.model.split(vis)

    def whitened(self, vis: np.ndarray) -> np.ndarray:
        """Whitened residuals (..., ndof) of a normalised complex visibility (..., nuv)."""
        v2, cp = self.model.split(vis)
        lca = self.model.split_ca(vis) if self.whitener.use_ca else None
        r = self.residual(v2, cp, lca)
        return self.whitener.whiten(r)

    def residual(self, v2: np.ndarray, cp: np.ndarray, lca: np.ndarray | None = None
                 ) -> np.ndarray:
        parts = []
        if self.whitener.use_v2:
            parts.append((self.data.v2 if self.v2 is None else self.v2) - v2)
        if self.whitener.use_cp:
            d = self.data.cp if self.cp is None else self.cp
            r = d - cp
            parts.append(r - (2 * np.pi) * np.rint(r * (0.5 / np.pi)))
        if self.whitener.use_ca:
            parts.append((self.data.lca if self.lca is None else self.lca) - lca)
        return np.concatenate(parts, axis=-1)

    def chi2_base(self) -> float:
        w = self.whitened(self.base / self.n0)
        return float(np.sum(w * w))


def make_terms(datas: list[FitData], observables: set[str] = OBSERVABLES, *,
               cov_model: str = "auto", fit_diameter: bool | None = None,
               smear: bool = True) -> list[Term]:
    """Terms with a single-star base and a UD diameter shared between files.

    ``fit_diameter=None`` (auto) fits the diameter when V2 are used and the array can
    resolve a star (lambda_min / B_max < ``AUTO_DIAMETER_RES_MAS``, long-baseline
    interferometry); for aperture masking (lambda / B_max ~ 100 mas) the primary is a
    point and a free diameter would only absorb the companion's V2 signal.
    """
    terms = []
    for d in datas:
        model = SceneModel(d, smear=smear and d.band_smeared)
        w = build_whitener(d, observables, cov_model=cov_model)
        terms.append(Term(d, model, w, model.primary(0.0).astype(complex), 1.0))
    if fit_diameter is None:
        fit_diameter = (any(t.whitener.use_v2 for t in terms)
                        and resolution_mas(terms) < AUTO_DIAMETER_RES_MAS)
    if fit_diameter:
        diam = fit_single_diameter(terms)
        for t in terms:
            t.diameter_mas = diam
            t.base = t.model.primary(diam).astype(complex)
    return terms


def resolution_mas(terms: list[Term]) -> float:
    """lambda_min / B_max over all files, mas."""
    return min(t.data.min_wave / max(t.data.max_baseline, 1e-9) for t in terms) / MAS


def fit_single_diameter(terms: list[Term]) -> float:
    """Uniform-disk diameter (mas) minimising the summed chi2 of the single-star model."""
    dmax = resolution_mas(terms)

    def cost(d: float) -> float:
        return sum(float(np.sum(t.whitened(t.model.primary(d).astype(complex)) ** 2))
                   for t in terms)

    res = minimize_scalar(cost, bounds=(0.0, dmax), method="bounded",
                          options={"xatol": 1e-4 * dmax})
    d = float(res.x) if cost(float(res.x)) < cost(0.0) else 0.0
    log.info("single-star uniform-disk diameter %.4f mas", d)
    return d


def _flux_derivative(term: Term, vis: np.ndarray, e: np.ndarray, f: np.ndarray
                     ) -> np.ndarray:
    """d(V2, CP)/df (..., nobs) of V = (A + f E)/(n0 + f) at the current ``vis``."""
    dv = (e * term.n0 - term.base) / (term.n0 + f[..., None]) ** 2
    dv2, dcp = term.model.split_derivative(vis, dv)
    parts = []
    if term.whitener.use_v2:
        parts.append(dv2)
    if term.whitener.use_cp:
        parts.append(dcp)
    if term.whitener.use_ca:
        parts.append(term.model.split_ca_derivative(vis, dv))
    return np.concatenate(parts, axis=-1)


def fit_flux(term: Term, e: np.ndarray, *, newton: int = 2, fmax: float = FLUX_MAX
             ) -> tuple[np.ndarray, np.ndarray]:
    """Best apparent flux ratio and chi2 (M,) for companion phasors ``e`` (M, npoints).

    Linear least squares at f = 0 first, then ``newton`` exact Gauss-Newton steps.
    """
    f = np.zeros(e.shape[0])
    vis = np.broadcast_to(term.base / term.n0, e.shape)
    rw = term.whitened(vis[:1])  # the same for every cell at f = 0
    for _ in range(newton + 1):
        jw = term.whitener.whiten(_flux_derivative(term, vis, e, f))
        step = np.sum(jw * rw, axis=-1) / np.maximum(np.sum(jw * jw, axis=-1), 1e-300)
        f = np.clip(f + step, FLUX_MIN, fmax)
        vis = (term.base + f[:, None] * e) / (term.n0 + f)[:, None]
        rw = term.whitened(vis)
    return f, np.sum(rw * rw, axis=-1)


def grid_chi2(terms: list[Term], dra: np.ndarray, ddec: np.ndarray, *, newton: int = 2,
              chunk: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """Joint chi2 (M,) and true flux ratios (M, nfiles) at positions (M,) mas."""
    dra, ddec = np.ravel(dra), np.ravel(ddec)
    chi2 = np.zeros(dra.size)
    flux = np.zeros((dra.size, len(terms)))
    for s in range(0, dra.size, chunk):
        sl = slice(s, s + chunk)
        for k, t in enumerate(terms):
            g = t.model.attenuation(dra[sl], ddec[sl])
            e = t.model.phasor(dra[sl], ddec[sl])
            f_app, c = fit_flux(t, e * g[:, None], newton=newton)
            chi2[sl] += c
            flux[sl, k] = f_app
    return chi2, flux


@dataclass
class Grid:
    """Search grid: dra (nx,), ddec (ny,) mas; ``inside`` (ny, nx) cells searched."""

    dra: np.ndarray
    ddec: np.ndarray
    inside: np.ndarray
    sep_limits: tuple[float, float] | None = None  # annulus (min, max) mas, if one

    @property
    def step(self) -> float:
        return float(abs(self.dra[1] - self.dra[0])) if self.dra.size > 1 else 1.0

    def contains(self, dra: float, ddec: float, margin: float = 1.0) -> bool:
        """Whether a position lies within ``margin`` grid steps of a searched cell."""
        i = np.clip(np.searchsorted(self.ddec, ddec), 0, self.ddec.size - 1)
        j = np.clip(np.searchsorted(self.dra, dra), 0, self.dra.size - 1)
        lo_i, hi_i = max(i - 1 - int(margin), 0), i + 1 + int(margin)
        lo_j, hi_j = max(j - 1 - int(margin), 0), j + 1 + int(margin)
        if self.sep_limits is not None:
            r = float(np.hypot(dra, ddec))
            if not (self.sep_limits[0] - margin * self.step <= r
                    <= self.sep_limits[1] + margin * self.step):
                return False
        inside_box = (self.dra[0] - margin * self.step <= dra <= self.dra[-1] + margin * self.step
                      and self.ddec[0] - margin * self.step <= ddec
                      <= self.ddec[-1] + margin * self.step)
        return bool(inside_box and self.inside[lo_i:hi_i, lo_j:hi_j].any())


def make_grid(terms: list[Term], *, sep_range: tuple[float, float] | None = None,
              step: float | None = None, box: tuple[float, float, float, float] | None = None
              ) -> Grid:
    """Grid from a separation annulus or a box (dRA1, dRA2, dDec1, dDec2), mas.

    Defaults: step = lambda_min / (4 B_max) (half the Nyquist step of the longest
    baseline's fringe, so every chi2 valley holds grid cells); annulus
    from lambda_min / (2 B_max) to the smaller of the bandwidth-smearing radius
    R lambda / B_max and 1.2 lambda / D of the apertures (D from OI_ARRAY when present).
    """
    res = resolution_mas(terms)
    step = float(step) if step else 0.25 * res
    if box is not None:
        x1, x2, y1, y2 = box
        dra = np.arange(min(x1, x2), max(x1, x2) + 0.5 * step, step)
        ddec = np.arange(min(y1, y2), max(y1, y2) + 0.5 * step, step)
        inside = np.ones((ddec.size, dra.size), dtype=bool)
        return Grid(dra, ddec, inside)
    rmin, rmax = sep_range if sep_range is not None else (0.5 * res, default_rmax(terms))
    n = int(np.ceil(rmax / step))
    axis = np.arange(-n, n + 1) * step
    rr = np.hypot(*np.meshgrid(axis, axis))
    return Grid(axis.copy(), axis.copy(), (rr >= rmin) & (rr <= rmax), (rmin, rmax))


def default_rmax(terms: list[Term]) -> float:
    """Outer search radius, mas (see ``make_grid``)."""
    out = []
    for t in terms:
        d = t.data
        w = np.concatenate([d.v2_wave, d.cp_wave])
        b = np.concatenate([d.v2_band, d.cp_band])
        r_smear = float(np.median(w / np.maximum(b, 1e-12))) * d.min_wave / d.max_baseline
        hole = d.window.hole_m if d.window.hole_m > 0 else 0.82
        out.append(min(r_smear, 1.2 * float(np.max(w)) / hole) / MAS)
    return float(min(out))


@dataclass
class Minimum:
    """One refined chi2 minimum. Fluxes are true flux ratios, one per file."""

    dra: float
    ddec: float
    flux: np.ndarray
    chi2: float
    diameter_mas: float = 0.0
    cov: np.ndarray | None = None  # formal covariance of [dra, ddec, flux..., (diam)]
    nsigma: float = 0.0

    @property
    def sep_pa(self) -> tuple[float, float]:
        s, p = radec_to_sep_pa(self.dra, self.ddec)
        return float(s), float(p)


@dataclass
class SearchResult:
    """Grid chi2 map (ny, nx; NaN outside), flux map (ny, nx, nfiles) and minima."""

    grid: Grid
    chi2_map: np.ndarray
    flux_map: np.ndarray
    chi2_single: float
    ndof: int
    minima: list[Minimum] = field(default_factory=list)


def search(terms: list[Term], grid: Grid, *, nrefine: int = 10, fit_diameter: bool = False
           ) -> SearchResult:
    """Grid search, then refinement of the ``nrefine`` best local minima (merged).

    ``fit_diameter`` frees the UD diameter in the refinement (only where V2 are used).
    """
    fit_diameter = fit_diameter and any(t.whitener.use_v2 for t in terms)
    xx, yy = np.meshgrid(grid.dra, grid.ddec)
    sel = grid.inside.ravel()
    c, f = grid_chi2(terms, xx.ravel()[sel], yy.ravel()[sel])
    chi2_map = np.full(xx.size, np.nan)
    chi2_map[sel] = c
    flux_map = np.full((xx.size, len(terms)), np.nan)
    flux_map[sel] = f
    chi2_map = chi2_map.reshape(xx.shape)
    flux_map = flux_map.reshape(xx.shape + (len(terms),))
    chi2_single = sum(t.chi2_base() for t in terms)
    ndof = sum(t.whitener.ndof for t in terms)
    cand = local_minima(chi2_map, nrefine)
    minima = [refine(terms, float(xx[i, j]), float(yy[i, j]), flux_map[i, j],
                     fit_diameter=fit_diameter) for i, j in cand]
    kept = [m for m in minima if grid.contains(m.dra, m.ddec)]
    if len(kept) < len(minima):
        log.info("%d refined minima left the search region and were dropped",
                 len(minima) - len(kept))
    minima = merge_minima(kept, 0.5 * resolution_mas(terms))
    npar = 2 + len(terms) + int(fit_diameter)
    for m in minima:
        m.nsigma = nsigma(chi2_single, m.chi2, 2 + len(terms), m.chi2 / max(ndof - npar, 1))
    return SearchResult(grid, chi2_map, flux_map, chi2_single, ndof, minima)


def local_minima(chi2_map: np.ndarray, n: int) -> list[tuple[int, int]]:
    """Indices of the ``n`` lowest local minima (3x3 neighbourhood) of a map."""
    m = np.where(np.isfinite(chi2_map), chi2_map, np.inf)
    is_min = (m == minimum_filter(m, size=3, mode="nearest")) & np.isfinite(m)
    idx = np.argwhere(is_min)
    order = np.argsort(m[is_min], kind="stable")[:n]
    return [tuple(int(v) for v in idx[k]) for k in order]


def merge_minima(minima: list[Minimum], radius: float) -> list[Minimum]:
    """Sort by chi2 and drop minima within ``radius`` mas of a better one."""
    out: list[Minimum] = []
    for m in sorted(minima, key=lambda m: m.chi2):
        if all(np.hypot(m.dra - o.dra, m.ddec - o.ddec) > radius for o in out):
            out.append(m)
    return out


def _joint_residuals(p: np.ndarray, terms: list[Term], fit_diameter: bool) -> np.ndarray:
    dra, ddec = p[0], p[1]
    flux = p[2:2 + len(terms)]
    out = []
    for k, t in enumerate(terms):
        base = t.base
        if fit_diameter:
            base = base + (t.model.primary(p[-1]) - t.model.primary(t.diameter_mas))
        g = t.model.attenuation(np.array([dra]), np.array([ddec]))[0]
        e = t.model.phasor(np.array([dra]), np.array([ddec]))[0]
        vis = (base + flux[k] * g * e) / (t.n0 + flux[k] * g)
        out.append(t.whitened(vis))
    return np.concatenate(out)


def refine(terms: list[Term], dra: float, ddec: float, flux_app: np.ndarray, *,
           fit_diameter: bool = False) -> Minimum:
    """Local least-squares fit of (dRA, dDec, flux per file[, UD diameter])."""
    g0 = np.array([t.model.attenuation(np.array([dra]), np.array([ddec]))[0] for t in terms])
    f0 = np.clip(np.asarray(flux_app) / np.maximum(g0, 1e-6), 2 * FLUX_MIN, 0.99)
    p0 = [dra, ddec, *f0]
    lo = [-np.inf, -np.inf] + [FLUX_MIN] * len(terms)
    hi = [np.inf, np.inf] + [FLUX_MAX] * len(terms)
    if fit_diameter:
        d0 = terms[0].diameter_mas
        p0.append(max(d0, 1e-3))
        lo.append(0.0)
        hi.append(4.0 * resolution_mas(terms))
    res = least_squares(_joint_residuals, np.array(p0), args=(terms, fit_diameter),
                        bounds=(lo, hi), x_scale="jac", method="trf")
    cov = None
    try:
        cov = np.linalg.inv(res.jac.T @ res.jac)
    except np.linalg.LinAlgError:
        log.warning("singular Jacobian at (%.1f, %.1f) mas; no formal errors", dra, ddec)
    flux = np.asarray(res.x[2:2 + len(terms)])
    diam = float(res.x[-1]) if fit_diameter else terms[0].diameter_mas
    return Minimum(float(res.x[0]), float(res.x[1]), flux, float(2 * res.cost), diam, cov)


def _multi_residuals(p: np.ndarray, terms: list[Term], ncomp: int) -> np.ndarray:
    nf = len(terms)
    q = p.reshape(ncomp, 2 + nf)
    out = []
    for k, t in enumerate(terms):
        g = t.model.attenuation(q[:, 0], q[:, 1])
        f = q[:, 2 + k] * g
        e = t.model.phasor(q[:, 0], q[:, 1])
        vis = (t.model.primary(t.diameter_mas) + f @ e) / (1.0 + f.sum())
        out.append(t.whitened(vis))
    return np.concatenate(out)


def refine_multi(terms: list[Term], comps: list[Minimum]) -> list[Minimum]:
    """Joint least-squares refinement of several companions (UD diameter fixed).

    ``terms`` must carry the single-star base; returns one ``Minimum`` per companion,
    each with the joint chi2 and its block of the joint formal covariance.
    """
    nf = len(terms)
    p0 = np.concatenate([[m.dra, m.ddec, *np.clip(m.flux, 2 * FLUX_MIN, FLUX_MAX)]
                         for m in comps])
    lo = np.tile([-np.inf, -np.inf] + [FLUX_MIN] * nf, len(comps))
    hi = np.tile([np.inf, np.inf] + [FLUX_MAX] * nf, len(comps))
    res = least_squares(_multi_residuals, p0, args=(terms, len(comps)), bounds=(lo, hi),
                        x_scale="jac", method="trf")
    try:
        cov = np.linalg.inv(res.jac.T @ res.jac)
    except np.linalg.LinAlgError:
        cov = np.full((p0.size, p0.size), np.nan)
    q = res.x.reshape(len(comps), 2 + nf)
    n = 2 + nf
    return [Minimum(float(r[0]), float(r[1]), r[2:].copy(), float(2 * res.cost),
                    terms[0].diameter_mas, cov[k * n:(k + 1) * n, k * n:(k + 1) * n])
            for k, r in enumerate(q)]
