"""Companion search: vectorised chi2 grid with the flux ratio fitted at every position,
local least-squares refinement of the best minima, minima merging and joint multi-file fits.

Every file (filter) shares the companion position and has its own flux ratio. The model
of one file with a companion of apparent flux ratio f at position x is

    V = (A + f E(x)) / (n0 + f),

with A the complex visibility of everything already in the scene (primary, earlier
companions; total flux n0). At every grid cell f starts from the linear least-squares
solution (whitened derivative at f = 0) and takes ``newton`` exact Gauss-Newton steps.

V2 calibration scale (``Term.v2_scale``; by default for aperture masking, see
``make_terms``): the calibrated V2 of one file share the error of one transfer function.
The wavefront drifts between the target's and the calibrator's exposures, which no
per-exposure error bar (and no calibrator scatter term, with one or two calibrators) can
see, and within an exposure the frame-to-frame V2 errors share a common mode (simulated
NIRISS: mean inter-baseline correlation ~0.09, i.e. the mean V2 level 1.6-1.7x noisier
than the independent errors say; the rest of the 21 x 21 covariance is diagonal within
its sampling noise). The mean level is exactly what a companion's contrast moves
(mean V2 ~ 1 - 2 f), so taken at face value it makes flux errors too small. Every file
therefore gets a free factor s on its model V2 (data ~ s V2_model), profiled
analytically: with a the whitened residual at s = 1 and b the whitened model V2 (zeros
elsewhere), the best s = 1 + a.b / b.b and the profiled whitened residual is the
projection of a orthogonal to b (one degree of freedom fewer per file). Derivatives
follow the envelope theorem: the Jacobian is taken at the best s and projected, so
Gauss-Newton steps and the formal covariance are those of the joint fit with s
marginalised (Schur complement).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import minimum_filter
from scipy.optimize import least_squares, minimize_scalar

from ami3.instrument import HOLE_FLAT_TO_FLAT_M
from ami3.instrument.orientation import radec_to_sep_pa
from ami3.modelling.data import FitData
from ami3.modelling.models import MAS, SceneModel
from ami3.modelling.stats import (
    OBSERVABLES,
    Whitener,
    build_whitener,
    chi2_logsf,
    nsigma,
    nsigma_global,
)

log = logging.getLogger(__name__)

FLUX_MIN, FLUX_MAX = 1e-7, 1.0
#: Auto UD-diameter fitting only where lambda_min / B_max is below this (mas).
AUTO_DIAMETER_RES_MAS = 20.0


@dataclass
class Profile:
    """Whitened residuals with the V2 scale profiled (``Term.profiled``).

    w : (..., ndof) whitened residuals at the best scale; scale : (...,) the best V2
    factor; u : (..., ndof) unit whitened model-V2 direction (None: no scale);
    norm : (...,) length of the whitened model V2 (the marginal likelihood's 1 / norm).
    """

    w: np.ndarray
    scale: np.ndarray | float = 1.0
    u: np.ndarray | None = None
    norm: np.ndarray | float = 1.0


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
    kp: np.ndarray | None = None
    #: profile a free V2 calibration factor of this file (module notes)
    v2_scale: bool = True

    @property
    def scaled(self) -> bool:
        """Whether a V2 scale is profiled (it needs V2 in the fit)."""
        return self.v2_scale and self.whitener.use_v2

    @property
    def ndof(self) -> int:
        """Degrees of freedom of the whitened residuals, less the profiled V2 scale."""
        return self.whitener.ndof - int(self.scaled)

    def observables(self, vis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The model's (V2 (..., nv2), CP (..., ncp) rad) of a complex visibility (..., nuv)."""
        return self.model.split(vis)

    def _pad_v2(self, v2: np.ndarray) -> np.ndarray:
        """(..., n) residual-layout vector with ``v2`` in the V2 slots and zeros elsewhere."""
        n_other = self.whitener.ncp + self.whitener.nca
        return np.concatenate([v2, np.zeros(v2.shape[:-1] + (n_other,))], axis=-1)

    def profiled(self, vis: np.ndarray) -> Profile:
        """Whitened residuals (..., ndof) of a normalised complex visibility (..., nuv),
        with the file's V2 scale profiled when ``scaled``."""
        v2, cp = self.model.split(vis)
        lca = self.model.split_ca(vis) if self.whitener.use_ca else None
        kp = self.model.split_kp(vis) if self.whitener.use_kp else None
        a = self.whitener.whiten(self.residual(v2, cp, lca, kp))
        if not self.scaled:
            return Profile(a)
        b = self.whitener.whiten(self._pad_v2(v2))
        norm = np.maximum(np.linalg.norm(b, axis=-1), 1e-300)
        u = b / norm[..., None]
        ab = np.sum(a * u, axis=-1)
        return Profile(a - ab[..., None] * u, 1.0 + ab / norm, u, norm)

    def whitened(self, vis: np.ndarray) -> np.ndarray:
        """Whitened (V2 scale profiled) residuals (..., ndof) of a visibility (..., nuv)."""
        return self.profiled(vis).w

    def whitened_derivative(self, deriv: np.ndarray, prof: Profile) -> np.ndarray:
        """Whitened derivative (..., ndof) of the profiled residuals, from the derivative
        (..., n) of the model observables (residual layout) at the state ``prof``."""
        if prof.u is None:
            return self.whitener.whiten(deriv)
        d = np.array(deriv, dtype=float)
        d[..., :self.whitener.nv2] *= np.asarray(prof.scale)[..., None]
        j = self.whitener.whiten(d)
        return j - np.sum(j * prof.u, axis=-1)[..., None] * prof.u

    def residual(self, v2: np.ndarray, cp: np.ndarray, lca: np.ndarray | None = None,
                 kp: np.ndarray | None = None) -> np.ndarray:
        """Residuals (..., n) data minus model in the residual layout [V2, CP (rad, wrapped
        into [-pi, pi]), log CA, kernel phases (rad)], the observables used only."""
        parts = []
        if self.whitener.use_v2:
            parts.append((self.data.v2 if self.v2 is None else self.v2) - v2)
        if self.whitener.use_cp:
            d = self.data.cp if self.cp is None else self.cp
            r = d - cp
            parts.append(r - (2 * np.pi) * np.rint(r * (0.5 / np.pi)))
        if self.whitener.use_ca:
            parts.append((self.data.lca if self.lca is None else self.lca) - lca)
        if self.whitener.use_kp:
            parts.append((self.data.kp if self.kp is None else self.kp) - kp)
        return np.concatenate(parts, axis=-1)

    def chi2_base(self) -> float:
        """chi2 of the scene so far (``base / n0``, without the companion being fitted)."""
        w = self.whitened(self.base / self.n0)
        return float(np.sum(w * w))


def make_terms(datas: list[FitData], observables: set[str] = OBSERVABLES, *,
               cov_model: str = "auto", fit_diameter: bool | None = None,
               smear: bool = True, v2_scale: bool | None = None) -> list[Term]:
    """Terms with a single-star base and a UD diameter shared between files.

    ``v2_scale`` profiles a free V2 calibration factor per file (module notes);
    ``None`` (auto) does so where the primary is unresolved (lambda_min / B_max >=
    ``AUTO_DIAMETER_RES_MAS``, aperture masking: one pupil, one wavefront, so its drift
    between target and calibrator scales all V2 of a file alike). Long-baseline arrays
    keep the absolute V2: there they carry the diameter, and their transfer function
    differs from baseline to baseline (separate telescopes), not by one common factor.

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
    if v2_scale is None:
        v2_scale = resolution_mas(terms) >= AUTO_DIAMETER_RES_MAS
    for t in terms:
        t.v2_scale = bool(v2_scale)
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
    if term.whitener.use_kp:
        parts.append(term.model.split_kp_derivative(vis, dv))
    return np.concatenate(parts, axis=-1)


def fit_flux(term: Term, e: np.ndarray, *, newton: int = 2, fmax: float = FLUX_MAX
             ) -> tuple[np.ndarray, np.ndarray]:
    """Best apparent flux ratio and chi2 (M,) for companion phasors ``e`` (M, npoints).

    Linear least squares at f = 0 first, then ``newton`` exact Gauss-Newton steps.
    """
    f = np.zeros(e.shape[0])
    vis = np.broadcast_to(term.base / term.n0, e.shape)
    prof = term.profiled(vis[:1])  # the same for every cell at f = 0
    for _ in range(newton + 1):
        jw = term.whitened_derivative(_flux_derivative(term, vis, e, f), prof)
        step = np.sum(jw * prof.w, axis=-1) / np.maximum(np.sum(jw * jw, axis=-1), 1e-300)
        f = np.clip(f + step, FLUX_MIN, fmax)
        vis = (term.base + f[:, None] * e) / (term.n0 + f)[:, None]
        prof = term.profiled(vis)
    return f, np.sum(prof.w * prof.w, axis=-1)


def grid_chi2(terms: list[Term], dra: np.ndarray, ddec: np.ndarray, *, newton: int = 2,
              chunk: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """Joint chi2 (M,) and true flux ratios (M, nfiles) at positions (M,) mas."""
    dra, ddec = np.ravel(dra), np.ravel(ddec)
    chi2 = np.zeros(dra.size)
    flux = np.zeros((dra.size, len(terms)))
    for s in range(0, dra.size, chunk):
        sl = slice(s, s + chunk)
        for k, t in enumerate(terms):
            e, g = t.model.unit_phasor(dra[sl], ddec[sl])
            f_app, c = fit_flux(t, e, newton=newton)
            chi2[sl] += c
            flux[sl, k] = f_app / np.maximum(g, 1e-6)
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
        """Grid spacing, mas (1.0 for a one-column grid)."""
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
              step: float | None = None, box: tuple[float, float, float, float] | None = None,
              warn: bool = True) -> Grid:
    """Grid from a separation annulus or a box (dRA1, dRA2, dDec1, dDec2), mas.

    Defaults: step = lambda_min / (4 B_max) (half the Nyquist step of the longest
    baseline's fringe, so every chi2 valley holds grid cells); annulus
    from lambda_min / (2 B_max) to the smaller of the bandwidth-smearing radius
    R lambda / B_max and 1.2 lambda / D of the apertures (D from OI_ARRAY when present).
    ``warn``: log when the grid leaves a product's response maps (once per search).
    """
    res = resolution_mas(terms)
    step = float(step) if step else 0.25 * res
    if box is not None:
        x1, x2, y1, y2 = box
        dra = np.arange(min(x1, x2), max(x1, x2) + 0.5 * step, step)
        ddec = np.arange(min(y1, y2), max(y1, y2) + 0.5 * step, step)
        inside = np.ones((ddec.size, dra.size), dtype=bool)
        grid = Grid(dra, ddec, inside)
    else:
        rmin, rmax = sep_range if sep_range is not None else (0.5 * res, default_rmax(terms))
        n = int(np.ceil(rmax / step))
        axis = np.arange(-n, n + 1) * step
        rr = np.hypot(*np.meshgrid(axis, axis))
        grid = Grid(axis.copy(), axis.copy(), (rr >= rmin) & (rr <= rmax), (rmin, rmax))
    if warn:
        _warn_beyond_response(terms, grid)
    return grid


def _warn_beyond_response(terms: list[Term], grid: Grid) -> None:
    """Warn when the grid reaches past a product's response maps, where the model gives
    a companion no light (no sensitivity there; never a false detection). Half a grid
    step of slack: a box's axes may run that far past its edge."""
    rr = np.hypot(*np.meshgrid(grid.dra, grid.ddec))[grid.inside]
    far = float(rr.max()) if rr.size else 0.0
    for t in terms:
        r = t.data.response
        if r is not None and far > r.reach_mas + 0.5 * grid.step:
            log.warning("%s: the search reaches %.0f mas but the product's response maps "
                        "(AMI3_RESPONSE) cover %.0f mas; the model sees no companion beyond",
                        t.data.name, far, r.reach_mas)
        elif r is not None and far > r.smooth_mas:
            log.warning("%s: the search reaches %.0f mas but the product's extraction is "
                        "modelled reliably only within %.0f mas (fringe_reach); beyond, its "
                        "response varies within a pixel and the model is approximate",
                        t.data.name, far, r.smooth_mas)


def default_rmax(terms: list[Term]) -> float:
    """Outer search radius, mas (see ``make_grid``)."""
    out = []
    for t in terms:
        d = t.data
        w = np.concatenate([d.v2_wave, d.cp_wave, d.kp_wave])
        b = np.concatenate([d.v2_band, d.cp_band, d.kp_band])
        r_smear = float(np.median(w / np.maximum(b, 1e-12))) * d.min_wave / d.max_baseline
        if d.nkp and d.window.radius_mas > 0:  # kernel phase: half the window's radius
            out.append(min(r_smear / MAS, 0.5 * d.window.radius_mas))
            continue
        hole = d.window.hole_m if d.window.hole_m > 0 else HOLE_FLAT_TO_FLAT_M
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
    #: significance corrected for the search's effective number of trials
    nsigma_global: float = 0.0

    @property
    def sep_pa(self) -> tuple[float, float]:
        """(separation mas, position angle deg east of north in [0, 360)) of (dra, ddec)."""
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
    n_eff: float = 1.0  # effective number of independent trials of the grid


def search(terms: list[Term], grid: Grid, *, nrefine: int = 10, fit_diameter: bool = False,
           trials: bool = True) -> SearchResult:
    """Grid search, then refinement of the ``nrefine`` best local minima (merged).

    ``fit_diameter`` frees the UD diameter in the refinement (only where V2 are used);
    ``trials=False`` skips the look-elsewhere calibration (``n_eff`` NaN, no
    ``nsigma_global``), for searches whose significance is judged otherwise.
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
    ndof = sum(t.ndof for t in terms)
    cand = local_minima(chi2_map, nrefine)
    minima = [refine(terms, float(xx[i, j]), float(yy[i, j]), flux_map[i, j],
                     fit_diameter=fit_diameter) for i, j in cand]
    kept = [m for m in minima if grid.contains(m.dra, m.ddec)]
    if len(kept) < len(minima):
        log.info("%d refined minima left the search region and were dropped",
                 len(minima) - len(kept))
    minima = merge_minima(kept, 0.5 * resolution_mas(terms))
    npar = 2 + len(terms) + int(fit_diameter)
    n_eff = trials_factor(terms, xx.ravel()[sel], yy.ravel()[sel]) if trials else np.nan
    for m in minima:
        red = m.chi2 / max(ndof - npar, 1)
        m.nsigma = nsigma(chi2_single, m.chi2, 2 + len(terms), red)
        if trials:
            m.nsigma_global = nsigma_global(chi2_single, m.chi2, 2 + len(terms), n_eff, red)
    return SearchResult(grid, chi2_map, flux_map, chi2_single, ndof, minima, n_eff)


#: Noise draws of the look-elsewhere calibration (``trials_factor``).
TRIALS_DRAWS = 1000


def trials_factor(terms: list[Term], dra: np.ndarray, ddec: np.ndarray, *,
                  ndraw: int = TRIALS_DRAWS, seed: int = 0, chunk: int = 256) -> float:
    """Effective number of independent trials of a search over positions (M,) mas.

    Under the null hypothesis (the base scene, whitened residuals n ~ N(0, I)) and to
    first order in the flux, the best Delta chi2 at a position is the sum over files of
    max(0, j.n)^2 / |j|^2 (j: the whitened flux derivative at f = 0; fluxes are >= 0).
    Its maximum over the grid is drawn ``ndraw`` times (seeded); N_eff is the number of
    independent trials whose 95 % point, with the local tail of chi2(2 + nfiles) that
    ``nsigma`` uses, is the simulated one: 1 - (1 - p_local(t95))^N_eff = 0.05.
    """
    if dra.size == 0:
        return 1.0
    rng = np.random.default_rng(seed)
    noise = [rng.standard_normal((ndraw, t.whitener.ndof)).astype(np.float32) for t in terms]
    prof = [t.profiled(t.base[None] / t.n0) for t in terms]
    best = np.zeros(ndraw)
    for s in range(0, dra.size, chunk):
        tot = np.zeros((ndraw, min(chunk, dra.size - s)), np.float32)
        for t, n, p in zip(terms, noise, prof, strict=True):
            e, _ = t.model.unit_phasor(dra[s:s + chunk], ddec[s:s + chunk])
            vis = np.broadcast_to(t.base / t.n0, e.shape)
            j = t.whitened_derivative(_flux_derivative(t, vis, e, np.zeros(e.shape[0])), p)
            j = j / np.maximum(np.linalg.norm(j, axis=-1, keepdims=True), 1e-300)
            tot += np.maximum(n @ j.T.astype(np.float32), 0.0) ** 2
        best = np.maximum(best, tot.max(axis=1))
    p95 = float(np.exp(chi2_logsf(np.quantile(best, 0.95), 2 + len(terms))))
    return max(1.0, float(np.log(0.95) / np.log1p(-min(p95, 0.5))))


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
        x, y = np.array([dra]), np.array([ddec])
        if t.n0 == 1.0:  # primary only: the window follows the photocentre
            vis = t.model.scene(base, x, y, flux[k:k + 1])
        else:
            e, g = t.model.unit_phasor(x, y)
            vis = (base + flux[k] * g[0] * e[0]) / (t.n0 + flux[k] * g[0])
        out.append(t.whitened(vis))
    return np.concatenate(out)


def refine(terms: list[Term], dra: float, ddec: float, flux0: np.ndarray, *,
           fit_diameter: bool = False) -> Minimum:
    """Local least-squares fit of (dRA, dDec, true flux per file[, UD diameter]) from
    the start (dra, ddec, flux0)."""
    f0 = np.clip(np.asarray(flux0, float), 2 * FLUX_MIN, 0.99)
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
        vis = t.model.scene(t.model.primary(t.diameter_mas), q[:, 0], q[:, 1], q[:, 2 + k])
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
