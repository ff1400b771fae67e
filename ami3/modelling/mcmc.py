"""emcee posteriors of a companion: position, flux ratio per file, UD diameter (optional).

The likelihood is exp(-chi2 / (2 s)) with the whitened chi2 of ``stats`` and
s = max(1, reduced chi2 of the best fit): errors are inflated where the data are
dominated by systematics (real AMI data), never shrunk. A profiled V2 calibration scale
(``search.Term.v2_scale``) is marginalised with a flat prior (profile times 1 / |b|,
b the whitened model V2). Sampling is vectorised over
walkers and seeded.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import emcee
import numpy as np

from ami3.instrument.orientation import radec_to_sep_pa
from ami3.modelling.search import FLUX_MIN, Minimum, Term, resolution_mas

log = logging.getLogger(__name__)


@dataclass
class McmcResult:
    """Flattened post-burn-in samples and summaries.

    samples : (nsamp, ndim) of ``names``; derived : (nsamp, 2 + nfiles) sep_mas, pa_deg,
    dmag per file; median, lo, hi : 50/16/84 percentiles of ``derived_names``.
    """

    names: list[str]
    samples: np.ndarray
    derived_names: list[str]
    derived: np.ndarray
    median: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    nwalkers: int
    nsteps: int
    burn: int
    tau: np.ndarray
    acceptance: float
    scale: float

    def summary(self) -> dict[str, dict[str, float]]:
        """Per derived parameter: its median and the distances to the 16th (``minus``) and 84th
        (``plus``) percentiles."""
        return {n: {"median": float(m), "minus": float(m - lo), "plus": float(hi - m)}
                for n, m, lo, hi in zip(self.derived_names, self.median, self.lo, self.hi,
                                        strict=True)}


def _log_prob(p: np.ndarray, terms: list[Term], fit_diameter: bool, scale: float,
              dmax: float) -> np.ndarray:
    nf = len(terms)
    dra, ddec, flux = p[:, 0], p[:, 1], p[:, 2:2 + nf]
    ok = np.all((flux > FLUX_MIN) & (flux <= 1.0), axis=1)
    if fit_diameter:
        ok &= (p[:, -1] >= 0) & (p[:, -1] <= dmax)
    chi2 = np.zeros(len(p))
    lognorm = np.zeros(len(p))
    for k, t in enumerate(terms):
        base = np.broadcast_to(t.base, (len(p), t.base.size))
        if fit_diameter:
            diam = np.where(ok, p[:, -1], 0.0)
            base = base + (_ud(t, diam) - t.model.primary(t.diameter_mas))
        if t.n0 == 1.0:  # primary only: the window follows the photocentre
            vis = t.model.scene(base, dra[:, None], ddec[:, None], flux[:, k:k + 1])
        else:
            e, g = t.model.unit_phasor(dra, ddec)
            f = flux[:, k] * g
            vis = (base + f[:, None] * e) / (t.n0 + f)[:, None]
        prof = t.profiled(vis)
        chi2 += np.sum(prof.w * prof.w, axis=-1)
        # the V2 scale is marginalised (flat prior), not just profiled: a factor 1 / |b|
        lognorm += np.log(prof.norm)
    return np.where(ok, -0.5 * chi2 / scale - lognorm, -np.inf)


def _ud(term: Term, diam: np.ndarray) -> np.ndarray:
    from ami3.modelling.models import ud_visibility

    m = term.model
    return ud_visibility(m.u, m.v, m.wave, m.band, diam)


def autocorr_time(chain: np.ndarray, c: float = 5.0) -> np.ndarray:
    """Integrated autocorrelation time (ndim,) of a chain (nsteps, nwalkers, ndim).

    The walker-averaged normalised autocorrelation function (FFT) summed up to the
    first window M >= c tau (Sokal's automatic windowing, as in the emcee docs).
    """
    n = chain.shape[0]
    x = chain - chain.mean(axis=0, keepdims=True)
    nfft = 1 << (2 * n - 1).bit_length()
    f = np.fft.rfft(x, n=nfft, axis=0)
    acf = np.fft.irfft(f * np.conj(f), n=nfft, axis=0)[:n].mean(axis=1)  # (n, ndim)
    acf = acf / np.where(acf[:1] > 0, acf[:1], 1.0)
    taus = 2.0 * np.cumsum(acf, axis=0) - 1.0
    out = np.empty(chain.shape[2])
    for d in range(chain.shape[2]):
        window = np.arange(n) >= c * taus[:, d]
        m = int(np.argmax(window)) if window.any() else n - 1
        out[d] = taus[m, d]
    return out


def run_mcmc(terms: list[Term], best: Minimum, *, ndof: int, fit_diameter: bool = False,
             nwalkers: int = 32, nsteps: int = 1500, seed: int = 0) -> McmcResult:
    """Sample around ``best`` (the refined least-squares minimum)."""
    nf = len(terms)
    fit_diameter = fit_diameter and any(t.whitener.use_v2 for t in terms)
    p0 = np.array([best.dra, best.ddec, *best.flux] + ([best.diameter_mas] if fit_diameter
                                                         else []))
    ndim = p0.size
    npar = ndim
    scale = max(best.chi2 / max(ndof - npar, 1), 1.0)
    if best.cov is not None and best.cov.shape == (ndim, ndim):
        sig = np.sqrt(np.clip(np.diag(best.cov), 1e-12, None) * scale)
    else:
        sig = np.abs(p0) * 1e-2 + 1e-3
    rng = np.random.default_rng(seed)
    start = p0 + 0.1 * sig * rng.standard_normal((nwalkers, ndim))
    start[:, 2:2 + nf] = np.clip(np.abs(start[:, 2:2 + nf]), 2 * FLUX_MIN, 1.0)
    if fit_diameter:
        start[:, -1] = np.abs(start[:, -1])
    dmax = 4.0 * resolution_mas(terms)
    sampler = emcee.EnsembleSampler(nwalkers, ndim, _log_prob, vectorize=True,
                                    args=(terms, fit_diameter, scale, dmax))
    sampler.random_state = np.random.RandomState(seed).get_state()
    # walkers are independent draws; the raw coordinates mix mas and 1e-3 flux scales,
    # which trips emcee's condition-number check without harming the sampler
    sampler.run_mcmc(start, nsteps, progress=False, skip_initial_state_check=True)
    tau = autocorr_time(sampler.get_chain())
    burn = int(min(max(5 * np.nanmax(tau), nsteps // 4), nsteps // 2))
    thin = max(int(np.nanmin(tau) // 2), 1)
    chain = sampler.get_chain(discard=burn, thin=thin, flat=True)
    return _summarise(chain, best, nf, fit_diameter, nwalkers, nsteps, burn, tau,
                      float(np.mean(sampler.acceptance_fraction)), scale)


def _summarise(chain: np.ndarray, best: Minimum, nf: int, fit_diameter: bool,
               nwalkers: int, nsteps: int, burn: int, tau: np.ndarray, acc: float,
               scale: float) -> McmcResult:
    names = ["dra_mas", "ddec_mas"] + [f"flux_ratio_{k}" for k in range(nf)]
    names += ["diameter_mas"] if fit_diameter else []
    sep, pa = radec_to_sep_pa(chain[:, 0], chain[:, 1])
    pa_best = best.sep_pa[1]
    pa = (pa - pa_best + 180.0) % 360.0 - 180.0 + pa_best  # unwrap around the best PA
    dmag = -2.5 * np.log10(chain[:, 2:2 + nf])
    derived = np.column_stack([sep, pa, dmag] + ([chain[:, -1]] if fit_diameter else []))
    dnames = ["sep_mas", "pa_deg"] + [f"dmag_{k}" for k in range(nf)]
    dnames += ["diameter_mas"] if fit_diameter else []
    lo, med, hi = np.percentile(derived, [15.865, 50.0, 84.135], axis=0)
    log.info("emcee: %d walkers x %d steps, burn-in %d, tau %s, acceptance %.2f",
             nwalkers, nsteps, burn, np.round(tau, 1), acc)
    return McmcResult(names, chain, dnames, derived, med, lo, hi, nwalkers, nsteps, burn,
                      tau, acc, scale)
