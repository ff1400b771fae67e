"""3-sigma contrast detection limits: Absil et al. (2011) maps and injection-recovery.

Both work on the data after the best-fit companion is removed (the caller puts it in the
terms' base scene) and are vectorised over positions (and injected fluxes).

- Absil: at every position the flux ratio f at which the model "scene + companion f"
  is worse than the scene alone by a 3-sigma chi2 difference for one parameter
  (Delta chi2 = 9, times s = max(1, reduced chi2 of the scene)).
- Injection-recovery: companions are injected into the companion-removed data at every
  position; each injected data set is refitted (flux free, position free over a small
  neighbourhood of the injection); an injection counts as recovered when the refit beats
  the single star by 3 sigma (Delta chi2 for 2 + 1 parameters) with a refitted flux
  within a factor 2 of the injected one. The limit is the faintest
  recovered flux ratio, found by bisection in log flux (vectorised over positions).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np
from scipy.stats import chi2 as chi2_dist

from ami3.modelling.floor import P_3SIGMA
from ami3.modelling.search import FLUX_MAX, FLUX_MIN, Grid, Profile, Term, fit_flux

log = logging.getLogger(__name__)



@dataclass
class LimitsResult:
    """Maps (nfiles, ny, nx) of 3-sigma flux-ratio limits (NaN outside the grid) and
    radial curves (nfiles, nbins) at ``sep_mas`` (nbins,), as medians over azimuth."""

    grid: Grid
    absil_map: np.ndarray
    injection_map: np.ndarray
    sep_mas: np.ndarray
    absil_curve: np.ndarray
    injection_curve: np.ndarray
    names: list[str]

    @staticmethod
    def dmag(flux: np.ndarray) -> np.ndarray:
        """Flux ratios -> magnitude differences ``-2.5 log10(flux)`` (flux clipped at 1e-12)."""
        return -2.5 * np.log10(np.clip(flux, 1e-12, None))


def _derivative_w(term: Term, vis: np.ndarray, e: np.ndarray, f: np.ndarray,
                  prof: Profile) -> np.ndarray:
    from ami3.modelling.search import _flux_derivative

    return term.whitened_derivative(_flux_derivative(term, vis, e, f), prof)


def absil_flux(term: Term, e: np.ndarray, threshold: float, *, newton: int = 4) -> np.ndarray:
    """Flux ratio (M,) at which chi2 rises by ``threshold`` over the base scene."""
    vis0 = np.broadcast_to(term.base / term.n0, e.shape)
    p0 = term.profiled(vis0[:1])
    r0 = p0.w
    chi0 = float(np.sum(r0 * r0))
    j0 = _derivative_w(term, vis0, e, np.zeros(e.shape[0]), p0)
    a = np.maximum(np.sum(j0 * j0, axis=-1), 1e-300)
    b = np.sum(j0 * r0, axis=-1)
    f = (b + np.sqrt(b * b + a * threshold)) / a
    f = np.clip(f, FLUX_MIN, FLUX_MAX)
    for _ in range(newton):
        vis = (term.base + f[:, None] * e) / (term.n0 + f)[:, None]
        prof = term.profiled(vis)
        rw = prof.w
        h = np.sum(rw * rw, axis=-1) - chi0 - threshold
        dh = -2.0 * np.sum(_derivative_w(term, vis, e, f, prof) * rw, axis=-1)
        f = np.clip(f - h / np.where(np.abs(dh) > 1e-300, dh, 1e-300), FLUX_MIN, FLUX_MAX)
    return f


def _single(term: Term) -> Term:
    """Copy of a term with the plain primary (no companion) as base."""
    return replace(term, base=term.model.primary(term.diameter_mas).astype(complex), n0=1.0)


def _recovered(term: Term, single: Term, d_v2: np.ndarray, d_cp: np.ndarray,
               d_lca: np.ndarray, x: np.ndarray, y: np.ndarray, f: np.ndarray,
               offs: np.ndarray, threshold: float, d_kp: np.ndarray | None = None
               ) -> np.ndarray:
    """Inject flux ratios ``f`` (M,) at (x, y) into the companion-removed data, refit
    (flux free, position over ``offs``), return whether each beats the single star."""
    v2s, cps = single.model.split(single.base)
    v2i, cpi = term.model.binary(x, y, f, term.diameter_mas)
    lca = None
    if term.whitener.use_ca:
        vis = term.model.scene(single.base, x[:, None], y[:, None], f[:, None])
        lca = d_lca + term.model.split_ca(vis) - term.model.split_ca(single.base)
    kp = None
    if term.whitener.use_kp:
        vis = term.model.scene(single.base, x[:, None], y[:, None], f[:, None])
        kp = d_kp + term.model.split_kp(vis) - term.model.split_kp(single.base)
    inj = replace(single, v2=d_v2 * v2i / v2s, cp=d_cp + cpi - cps, lca=lca, kp=kp)
    r0 = inj.whitened(np.broadcast_to(single.base, (x.size, single.base.size)))
    chi_single = np.sum(r0 * r0, axis=-1)
    best = np.full(x.size, np.inf)
    fbest = np.zeros(x.size)
    for ox, oy in offs:
        e, g = term.model.unit_phasor(x + ox, y + oy)
        f_app, c = fit_flux(inj, e)
        better = c < best
        best, fbest = np.where(better, c, best), np.where(better, f_app / g, fbest)
    # recovered: significant, and the refitted flux is the injected one (within x2), so
    # that residual structure of the data alone does not count as a recovery
    return (chi_single - best >= threshold) & (fbest > 0.5 * f) & (fbest < 2.0 * f)


def injection_flux(term: Term, dra: np.ndarray, ddec: np.ndarray, *, threshold: float,
                   start: np.ndarray, jitter: float, niter: int = 7, chunk: int = 512
                   ) -> np.ndarray:
    """Faintest recovered injected flux ratio (M,) at positions (M,) mas (NaN: never).

    Bisection in log flux, vectorised over positions, in the bracket [start / 8,
    start * 8] around a first guess (the Absil limit); ``niter`` = 7 halvings resolve
    the limit to 3 %.
    """
    single = _single(term)
    v2s, cps = single.model.split(single.base)
    v2b, cpb = term.model.split(term.base / term.n0)
    d_v2 = term.data.v2 * v2s / np.where(v2b == 0, 1.0, v2b)  # companion removed
    d_cp = term.data.cp - cpb + cps
    d_lca = term.data.lca - term.model.split_ca(term.base / term.n0) + term.model.split_ca(
        single.base)
    d_kp = None
    if term.whitener.use_kp:  # kernel phases with the companion removed
        d_kp = (term.data.kp - term.model.split_kp(term.base / term.n0)
                + term.model.split_kp(single.base))
    offs = np.array([[0.0, 0.0], [jitter, 0], [-jitter, 0], [0, jitter], [0, -jitter]])
    out = np.empty(dra.size)
    for s in range(0, dra.size, chunk):
        x, y = dra[s:s + chunk], ddec[s:s + chunk]
        lo = np.log(np.clip(start[s:s + chunk] / 8.0, FLUX_MIN, FLUX_MAX))
        hi = np.log(np.clip(start[s:s + chunk] * 8.0, FLUX_MIN, FLUX_MAX))
        ok_hi = _recovered(term, single, d_v2, d_cp, d_lca, x, y, np.exp(hi), offs, threshold,
                           d_kp)
        for _ in range(niter):
            mid = 0.5 * (lo + hi)
            ok = _recovered(term, single, d_v2, d_cp, d_lca, x, y, np.exp(mid), offs,
                            threshold, d_kp)
            hi, lo = np.where(ok, mid, hi), np.where(ok, lo, mid)
        out[s:s + chunk] = np.where(ok_hi, np.exp(hi), np.nan)
    return out


def detection_limits(terms: list[Term], grid: Grid, *, ndof: int, chi2_base: float,
                     jitter: float | None = None,
                     nbins: int | None = None) -> LimitsResult:
    """3-sigma limit maps and radial curves for every file (see module docstring)."""
    s = max(chi2_base / max(ndof, 1), 1.0)
    thr_absil = float(chi2_dist.isf(P_3SIGMA, 1)) * s
    thr_inj = float(chi2_dist.isf(P_3SIGMA, 3)) * s
    xx, yy = np.meshgrid(grid.dra, grid.ddec)
    sel = grid.inside.ravel()
    x, y = xx.ravel()[sel], yy.ravel()[sel]
    jitter = 0.5 * grid.step if jitter is None else jitter
    shape = (len(terms),) + xx.shape
    amap, imap = np.full(shape, np.nan), np.full(shape, np.nan)
    for k, t in enumerate(terms):
        e, g = t.model.unit_phasor(x, y)
        f_abs = absil_flux(t, e, thr_absil) / np.maximum(g, 1e-6)
        f_inj = injection_flux(t, x, y, threshold=thr_inj, start=f_abs, jitter=jitter)
        amap[k].ravel()[sel] = f_abs
        imap[k].ravel()[sel] = f_inj
    sep = np.hypot(x, y)
    nbins = nbins or max(int(np.ptp(sep) / grid.step), 1)
    edges = np.linspace(sep.min(), sep.max() + 1e-9, nbins + 1)
    which = np.digitize(sep, edges) - 1
    centres = 0.5 * (edges[1:] + edges[:-1])
    acurve = np.array([[_median(m.ravel()[sel][which == b]) for b in range(nbins)]
                       for m in amap])
    icurve = np.array([[_median(m.ravel()[sel][which == b]) for b in range(nbins)]
                       for m in imap])
    return LimitsResult(grid, amap, imap, centres, acurve, icurve, [t.data.name for t in terms])


def _median(a: np.ndarray) -> float:
    a = a[np.isfinite(a)]
    return float(np.median(a)) if a.size else float("nan")
