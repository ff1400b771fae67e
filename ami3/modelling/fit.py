"""Orchestration of a companion fit: search, refinement, uncertainties, significance,
residual (second-companion) search, optional emcee posteriors and detection limits."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import numpy as np

from ami3.instrument.orientation import radec_to_sep_pa
from ami3.modelling.aliases import (
    AMBIGUOUS_DCHI2,
    UNAMBIGUOUS_NSIGMA,
    Alternative,
    effective_wave,
    is_ambiguous,
    lattice_vectors,
)
from ami3.modelling.data import FitData
from ami3.modelling.limits import LimitsResult, detection_limits
from ami3.modelling.mcmc import McmcResult, run_mcmc
from ami3.modelling.search import (
    Grid,
    Minimum,
    SearchResult,
    Term,
    default_rmax,
    grid_chi2,
    make_grid,
    make_terms,
    merge_minima,
    refine,
    refine_multi,
    resolution_mas,
    search,
)
from ami3.modelling.stats import OBSERVABLES, nsigma, nsigma_global

log = logging.getLogger(__name__)

LN10 = np.log(10.0)


#: ``ami3 fit --v2-scale`` / ``steps.fit.v2_scale`` values -> ``FitOptions.v2_scale``.
V2_SCALE_CHOICES = {"auto": None, "on": True, "off": False}


@dataclass(frozen=True)
class FitOptions:
    """Options of ``fit_companion`` (distances in mas).

    observables : subset of {"v2", "cp", "ca"} (ca: closure amplitudes of OI_Q4, an
        alternative to V2); sep_range : (min, max) annulus; step : grid
    step; box : (dRA1, dRA2, dDec1, dDec2) search box (overrides sep_range); cov_model :
    "auto", "baseline" or "diagonal" (see ``stats``); fit_diameter : fit a UD primary
    (None: when V2 are used); smear : bandwidth smearing; nrefine : minima refined;
    residual_search : look for a second companion; mcmc, limits : run them;
    v2_scale : profile a free V2 calibration factor per file (``search`` module notes;
    False trusts the absolute V2 calibration; None: for aperture masking, see
    ``make_terms``).
    """

    observables: frozenset[str] = OBSERVABLES
    sep_range: tuple[float, float] | None = None
    step: float | None = None
    box: tuple[float, float, float, float] | None = None
    cov_model: str = "auto"
    fit_diameter: bool | None = None
    smear: bool = True
    nrefine: int = 10
    residual_search: bool = True
    mcmc: bool = False
    mcmc_walkers: int = 32
    mcmc_steps: int = 1500
    limits: bool = False
    limits_step: float | None = None  # default: search step, at most 50 cells across
    seed: int = 0
    v2_scale: bool | None = None


@dataclass
class Companion:
    """Best-fit companion with formal and chi2-scaled 1-sigma errors.

    ``*_err`` are the formal errors times sqrt(max(1, chi2_red)) (systematics-aware);
    ``*_err_formal`` come from the least-squares covariance alone.
    """

    dra_mas: float
    ddec_mas: float
    sep_mas: float
    pa_deg: float
    flux_ratio: np.ndarray  # (nfiles,)
    dmag: np.ndarray
    sep_err_formal: float
    pa_err_formal: float
    flux_err_formal: np.ndarray
    dmag_err_formal: np.ndarray
    error_scale: float
    diameter_mas: float
    chi2: float
    nsigma: float
    #: ``nsigma`` corrected for the look-elsewhere effect of the search (its trials)
    nsigma_global: float = float("nan")

    @property
    def sep_err(self) -> float:
        """Separation error, mas (formal times ``error_scale``)."""
        return self.sep_err_formal * self.error_scale

    @property
    def pa_err(self) -> float:
        """Position-angle error, deg (formal times ``error_scale``)."""
        return self.pa_err_formal * self.error_scale

    @property
    def flux_err(self) -> np.ndarray:
        """Flux-ratio errors (nfiles,) (formal times ``error_scale``)."""
        return self.flux_err_formal * self.error_scale

    @property
    def dmag_err(self) -> np.ndarray:
        """Magnitude-difference errors (nfiles,) (formal times ``error_scale``)."""
        return self.dmag_err_formal * self.error_scale


@dataclass
class FitResult:
    """Everything ``fit_companion`` found. ``minima`` are the competing solutions
    (aliases), best first, each with chi2 and significance; ``alternatives`` the refits
    at every lattice equivalent of the best in the field and the other minima close to
    it; ``ambiguous`` the verdict of ``aliases.is_ambiguous`` (then no position is the
    answer: ``best`` is only the lowest chi2 among ``alternatives``)."""

    names: list[str]
    observables: list[str]
    best: Companion
    minima: list[Minimum]
    chi2_single: float
    ndof: int
    chi2_red: float
    search: SearchResult
    second: Companion | None = None
    mcmc: McmcResult | None = None
    limits: LimitsResult | None = None
    diameter_single_mas: float = 0.0
    notes: list[str] = field(default_factory=list)
    #: (nfiles,) best-fit V2 calibration factor of each file (NaN: not profiled)
    v2_scale: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ambiguous: bool = True
    alternatives: list[Alternative] = field(default_factory=list)


def companion_from_minimum(m: Minimum, ndof: int, npar: int) -> Companion:
    """Errors, sep/PA/dmag and their propagation from a refined minimum."""
    sep, pa = radec_to_sep_pa(m.dra, m.ddec)
    nf = m.flux.size
    cov = m.cov if m.cov is not None else np.full((2 + nf, 2 + nf), np.nan)
    jac = np.array([[m.dra / sep, m.ddec / sep],
                    [np.rad2deg(m.ddec / sep**2), -np.rad2deg(m.dra / sep**2)]])
    c_sp = jac @ cov[:2, :2] @ jac.T
    ferr = np.sqrt(np.diag(cov)[2:2 + nf])
    scale = float(np.sqrt(max(m.chi2 / max(ndof - npar, 1), 1.0)))
    return Companion(
        dra_mas=m.dra, ddec_mas=m.ddec, sep_mas=float(sep), pa_deg=float(pa),
        flux_ratio=m.flux, dmag=-2.5 * np.log10(m.flux),
        sep_err_formal=float(np.sqrt(c_sp[0, 0])), pa_err_formal=float(np.sqrt(c_sp[1, 1])),
        flux_err_formal=ferr, dmag_err_formal=2.5 / LN10 * ferr / m.flux,
        error_scale=scale, diameter_mas=m.diameter_mas, chi2=m.chi2, nsigma=m.nsigma,
        nsigma_global=m.nsigma_global,
    )


def _with_companion(terms: list[Term], m: Minimum) -> list[Term]:
    """Terms whose base scene includes the companion ``m`` (and its UD diameter)."""
    out = []
    for k, t in enumerate(terms):
        x, y = np.array([m.dra]), np.array([m.ddec])
        e, g = t.model.unit_phasor(x, y)
        f = m.flux[k] * g[0]  # apparent flux ratio (window on the primary)
        base = t.model.primary(m.diameter_mas) + f * e[0]
        out.append(replace(t, base=base, n0=1.0 + f, diameter_mas=m.diameter_mas))
    return out


#: Minima of a centre-channel search whose all-channel chi2 (flux profiled at the centre
#: channel's position) is within this multiple of ``AMBIGUOUS_DCHI2`` (scaled) of the
#: best are refitted on all channels; the others keep that chi2 (an upper bound), and so
#: do all when the best is below ``UNAMBIGUOUS_NSIGMA`` (the verdict is "ambiguous").
RESCORE_MARGIN = 4.0


def _rescored(terms: list[Term], res: SearchResult, fit_diameter: bool) -> SearchResult:
    """``res`` (a search of the splodge-centre channels) scored on all channels of
    ``terms``: every minimum's chi2 with its fluxes profiled at its position, the
    competitive ones refined again (``RESCORE_MARGIN``), then degrees of freedom and
    significances."""
    chi2_single = sum(t.chi2_base() for t in terms)
    ndof = sum(t.ndof for t in terms)
    npar = 2 + len(terms) + int(fit_diameter)
    x = np.array([m.dra for m in res.minima])
    y = np.array([m.ddec for m in res.minima])
    chi2, flux = grid_chi2(terms, x, y)
    k = int(np.argmin(chi2))
    first = refine(terms, x[k], y[k], flux[k], fit_diameter=fit_diameter)
    red = max(first.chi2 / max(ndof - npar, 1), 1.0)
    near = chi2 - first.chi2 < RESCORE_MARGIN * AMBIGUOUS_DCHI2 * red
    if nsigma(chi2_single, first.chi2, 2 + len(terms), red) < UNAMBIGUOUS_NSIGMA:
        near[:] = False  # ambiguous whatever the others' exact chi2: no refits
    kept = []
    for i, (m, c, f) in enumerate(zip(res.minima, chi2, flux, strict=True)):
        m = first if i == k else (
            refine(terms, m.dra, m.ddec, f, fit_diameter=fit_diameter) if near[i] else
            replace(m, flux=np.asarray(f, float), chi2=float(c), cov=None))
        if res.grid.contains(m.dra, m.ddec):
            kept.append(m)
    minima = sorted(merge_minima(kept, 0.5 * resolution_mas(terms)), key=lambda m: m.chi2)
    for m in minima:
        red = m.chi2 / max(ndof - npar, 1)
        m.nsigma = nsigma(chi2_single, m.chi2, 2 + len(terms), red)
        m.nsigma_global = nsigma_global(chi2_single, m.chi2, 2 + len(terms), res.n_eff, red)
    return replace(res, minima=minima, chi2_single=chi2_single, ndof=ndof)


def fit_companion(datas: list[FitData], options: FitOptions = FitOptions()) -> FitResult:
    """Search for one companion jointly in ``datas`` (one position, one flux per file).

    Files with several splodge-scale channels (``FitData.centre_wave``) are searched on
    their centre channel (the grid, its trials factor, the residual search's grid), and
    every minimum and lattice alternative is then refitted and scored on all channels.
    """
    def make(ds: list[FitData]) -> list[Term]:
        return make_terms(ds, set(options.observables), cov_model=options.cov_model,
                          fit_diameter=options.fit_diameter, smear=options.smear,
                          v2_scale=options.v2_scale)

    terms = make(datas)
    centre = [d.centre_channel() for d in datas]
    multi = any(c is not d for c, d in zip(centre, datas, strict=True))
    search_terms = make(centre) if multi else terms
    fit_d = bool(terms[0].diameter_mas > 0 or options.fit_diameter) and any(
        t.whitener.use_v2 for t in terms)
    grid = make_grid(search_terms, sep_range=options.sep_range, step=options.step,
                     box=options.box)
    log.info("grid %d x %d (%d cells), step %.3g mas", grid.dra.size, grid.ddec.size,
             int(grid.inside.sum()), grid.step)
    res = search(search_terms, grid, nrefine=options.nrefine, fit_diameter=fit_d)
    if multi and res.minima:
        res = _rescored(terms, res, fit_d)
    if not res.minima:
        from ami3.errors import ProcessingError

        raise ProcessingError(f"{datas[0].name}: the search found no minimum")
    npar = 2 + len(terms) + int(fit_d)
    alts = alternatives(terms, res, grid, res.minima[0].chi2 / max(res.ndof - npar, 1),
                        fit_diameter=fit_d)
    better = [a.minimum for a in alts if a.in_search and a.dchi2 < 0]
    if better:  # a lattice refit went deeper than the grid's minima: it is the best
        m = min(better, key=lambda m: m.chi2)
        red = m.chi2 / max(res.ndof - npar, 1)
        m.nsigma = nsigma(res.chi2_single, m.chi2, 2 + len(terms), red)
        m.nsigma_global = nsigma_global(res.chi2_single, m.chi2, 2 + len(terms), res.n_eff,
                                        red)
        res.minima.insert(0, m)
        alts = alternatives(terms, res, grid, red, fit_diameter=fit_d)
    best = companion_from_minimum(res.minima[0], res.ndof, npar)
    used = sorted({o for t in terms for o, u in (("v2", t.whitener.use_v2),
                                                 ("cp", t.whitener.use_cp),
                                                 ("ca", t.whitener.use_ca),
                                                 ("kp", t.whitener.use_kp)) if u})
    out = FitResult([d.name for d in datas], used, best, res.minima, res.chi2_single,
                    res.ndof, best.chi2 / max(res.ndof - npar, 1), res,
                    diameter_single_mas=terms[0].diameter_mas)
    log.info("best: sep %.3f mas, PA %.2f deg, flux ratio %s, %.1f sigma, chi2_red %.3f",
             best.sep_mas, best.pa_deg, np.round(best.flux_ratio, 6), best.nsigma,
             out.chi2_red)
    out.alternatives = alts
    out.ambiguous = is_ambiguous(best.nsigma, out.alternatives)
    if out.ambiguous:
        log.info("ambiguous: %d alternative position(s) within reach of the best",
                 sum(a.dchi2_scaled < AMBIGUOUS_DCHI2 for a in out.alternatives))
    with_comp = _with_companion(terms, res.minima[0])
    out.v2_scale = np.array([float(np.ravel(t.profiled(t.base[None] / t.n0).scale)[0])
                             if t.scaled else np.nan for t in with_comp])
    if np.any(np.isfinite(out.v2_scale)):
        log.info("V2 calibration factors (profiled): %s", np.round(out.v2_scale, 5))
    if options.residual_search:
        grid_comp = _with_companion(search_terms, res.minima[0]) if multi else with_comp
        out.second = _second_companion(terms, grid_comp, grid, res, npar)
    if options.mcmc:
        out.mcmc = run_mcmc(terms, res.minima[0], ndof=res.ndof, fit_diameter=fit_d,
                            nwalkers=options.mcmc_walkers, nsteps=options.mcmc_steps,
                            seed=options.seed)
    if options.limits:
        out.limits = _limits(terms, with_comp, best, res, options)
    return out


def alternatives(terms: list[Term], res: SearchResult, grid: Grid, chi2_red: float, *,
                 fit_diameter: bool = False) -> list[Alternative]:
    """Refits at every lattice equivalent of the best minimum in the field, and the other
    listed minima, as ``Alternative``s sorted by chi2.

    The field is the default search annulus or the searched one, whichever reaches
    further: a narrowed search range (a prior) never hides an alias. Lattice vectors come
    from each file's baselines at its effective wavelength (its splodge-centre channel's
    where it has splodge-scale channels; ``aliases``; the union over files: several
    filters each have their own lattice). A refit that falls back onto
    the best (within half a resolution element) is dropped.
    """
    best = res.minima[0]
    res_mas = resolution_mas(terms)
    rr = np.hypot(*np.meshgrid(grid.dra, grid.ddec))[grid.inside]
    rfield = max(default_rmax(terms), float(rr.max()) if rr.size else 0.0)
    r_best = float(np.hypot(best.dra, best.ddec))
    shifts: list[np.ndarray] = []
    for t in terms:
        u, v, _, _ = t.data.uv_points()
        wave = t.data.centre_wave or effective_wave(  # splodge-scale files: the centre's
            np.concatenate([t.data.v2_wave, t.data.cp_wave, t.data.kp_wave]),
            np.concatenate([t.data.v2_band, t.data.cp_band, t.data.kp_band]))
        for sh in lattice_vectors(u, v, wave, rfield + r_best):
            if all(np.hypot(*(sh - o)) > 0.25 * res_mas for o in shifts):
                shifts.append(sh)
    scale = max(float(chi2_red), 1.0)
    found: list[Alternative] = []

    def add(m, lattice: bool) -> None:
        near = [a for a in found if np.hypot(a.dra - m.dra, a.ddec - m.ddec) < 0.5 * res_mas]
        if np.hypot(m.dra - best.dra, m.ddec - best.ddec) < 0.5 * res_mas:
            return
        if near:
            if m.chi2 >= near[0].chi2:
                near[0].lattice |= lattice
                return
            found.remove(near[0])
            lattice |= near[0].lattice
        d = m.chi2 - best.chi2
        found.append(Alternative(m.dra, m.ddec, np.asarray(m.flux, float), m.chi2, d,
                                 d / scale, lattice, grid.contains(m.dra, m.ddec), m))

    for sh in shifts:
        x, y = best.dra + sh[0], best.ddec + sh[1]
        if not 0.5 * res_mas <= np.hypot(x, y) <= rfield:
            continue
        add(refine(terms, x, y, best.flux, fit_diameter=fit_diameter), True)
    for m in res.minima[1:]:
        add(m, False)
    return sorted(found, key=lambda a: a.chi2)


def _second_companion(terms: list[Term], with_comp: list[Term], grid, res: SearchResult,
                      npar: int) -> Companion | None:
    """Grid search with the best companion in the scene (``with_comp``: may hold only the
    centre channels), then a joint refinement of both on ``terms``."""
    # the pair's significance comes from the joint refinement below, not the grid's trials
    r2 = search(with_comp, grid, nrefine=3, fit_diameter=False, trials=False)
    if not r2.minima:
        return None
    first, second = refine_multi(terms, [res.minima[0], r2.minima[0]])
    npar2 = npar + 2 + len(terms)
    second.nsigma = nsigma(res.minima[0].chi2, second.chi2, 2 + len(terms),
                           second.chi2 / max(res.ndof - npar2, 1))
    log.info("residual search: sep %.2f mas, PA %.1f deg, %.1f sigma (joint refit moved the "
             "first companion to sep %.2f mas, PA %.1f deg)", *second.sep_pa, second.nsigma,
             *first.sep_pa)
    return companion_from_minimum(second, res.ndof, npar2)


def _limits(terms: list[Term], with_comp: list[Term], best: Companion, res: SearchResult,
            options: FitOptions) -> LimitsResult:
    base = with_comp if best.nsigma >= 3.0 else terms
    chi2_base = best.chi2 if best.nsigma >= 3.0 else res.chi2_single
    if best.nsigma < 3.0:
        log.info("best companion below 3 sigma: limits computed on the data as they are")
    g = res.grid
    span = max(np.ptp(g.dra), np.ptp(g.ddec))
    step = options.limits_step or max(g.step, span / 50.0)
    if options.sep_range is None and options.box is None:  # the search's own annulus
        r = np.hypot(*np.meshgrid(g.dra, g.ddec))[g.inside]
        grid = make_grid(terms, sep_range=(float(r.min()), float(r.max())), step=step,
                         warn=False)
    else:  # the search has warned about this range already
        grid = make_grid(terms, sep_range=options.sep_range, step=step, box=options.box,
                         warn=False)
    return detection_limits(base, grid, ndof=res.ndof, chi2_base=chi2_base)
