"""Statistics: independent closure phases, covariance, whitening, chi2 and significance.

Closure phases of one snapshot and wavelength are correlated (they share baselines) and
redundant (N(N-1)(N-2)/6 triangles span only (N-1)(N-2)/2 dimensions). The whitener
projects each group of closure phases onto an orthonormal basis U of the range of its
closure operator (built from the group's own STA_INDEX) and whitens with the projected
covariance U^T C U. C comes from OI_CORR when the file has one; otherwise from a
baseline-phase noise model: C = D^(1/2) R D^(1/2), with R the correlation of
T diag(s) T^T and s >= 0 the baseline phase variances fitted (NNLS) to the tabulated
T3PHIERR^2, so the tabulated errors are kept and the correlation implied by shared
baselines is added ("baseline"), or C = diag(T3PHIERR^2) ("diagonal"). An OI_CORR
covariance estimated from few integrations (ami3 records their number as AMI3NFRM) is
shrunk towards its diagonal (see ``shrink``). The default
"auto" uses the baseline model for groups of >= 5 stations (aperture masking: 35
triangles on 15 dimensions, where phase noise is baseline noise) and the diagonal one for
fewer stations (long-baseline arrays; on the real PIONIER 4-telescope file the diagonal
model gives reduced chi2 1.03 of the closure phases, the baseline model 1.27).
V2 are independent unless OI_CORR says otherwise. The number of degrees of freedom is
the rank actually used.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from itertools import combinations

import numpy as np
import scipy.sparse as sp
from scipy.optimize import nnls
from scipy.sparse.csgraph import connected_components
from scipy.special import ndtri_exp
from scipy.stats import chi2 as chi2_dist

from ami3.instrument import wrap_phase
from ami3.modelling.data import FitData

log = logging.getLogger(__name__)

#: Default observables; "ca" (log closure amplitudes, OI_Q4) is an alternative to V2
#: (both come from the same amplitudes, so using the two together double counts).
OBSERVABLES = frozenset({"v2", "cp"})
ALL_OBSERVABLES = frozenset({"v2", "cp", "ca", "kp"})
COV_MODELS = frozenset({"auto", "baseline", "diagonal"})
#: With ``cov_model="auto"``, groups with at least this many stations use the baseline model.
AUTO_MIN_STATIONS = 5


def closure_operator(sta: np.ndarray) -> np.ndarray:
    """Closure operator (ntri, nbl) of triangles given by station triples (ntri, 3).

    Baselines are the station pairs (a, b), a < b, among the stations present; the
    closure phase of (s1, s2, s3) is phi_12 + phi_23 + phi_31 (signs from pair order).
    """
    sta = np.asarray(sta, dtype=int).reshape(-1, 3)
    stations = np.unique(sta)
    pairs = {p: k for k, p in enumerate(combinations(stations.tolist(), 2))}
    op = np.zeros((len(sta), len(pairs)))
    for t, (a, b, c) in enumerate(sta.tolist()):
        for m, n in ((a, b), (b, c), (c, a)):
            if m == n:
                continue
            key = (min(m, n), max(m, n))
            op[t, pairs[key]] += 1.0 if m < n else -1.0
    return op


def closure_basis(sta: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Orthonormal basis (ntri, rank) of the range of the closure operator."""
    op = closure_operator(sta)
    if op.shape[1] == 0:
        return np.zeros((len(op), 0))
    u, s, _ = np.linalg.svd(op, full_matrices=False)
    return u[:, s > tol * max(s.max(initial=0.0), 1.0)]


def closure_amplitude_basis(sta: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Orthonormal basis (nquad, rank) of the range of the log closure-amplitude operator
    of quads (s1, s2, s3, s4): log|V12| + log|V34| - log|V13| - log|V24|."""
    sta = np.asarray(sta, dtype=int).reshape(-1, 4)
    stations = np.unique(sta)
    pairs = {p: k for k, p in enumerate(combinations(stations.tolist(), 2))}
    op = np.zeros((len(sta), max(len(pairs), 1)))
    for r, (a, b, c, d) in enumerate(sta.tolist()):
        for (m, n), sgn in (((a, b), 1), ((c, d), 1), ((a, c), -1), ((b, d), -1)):
            op[r, pairs[(min(m, n), max(m, n))]] += sgn
    u, sv, _ = np.linalg.svd(op, full_matrices=False)
    return u[:, sv > tol * max(sv.max(initial=0.0), 1.0)]


def _baseline_correlation(sta: np.ndarray, var: np.ndarray) -> np.ndarray:
    """Correlation (ntri, ntri) implied by independent baseline phase noise."""
    op = closure_operator(sta)
    s, _ = nnls(np.abs(op), var)
    if not np.any(s > 0):
        return np.eye(len(var))
    cov = (op * s) @ op.T
    d = np.sqrt(np.clip(np.diag(cov), 1e-300, None))
    corr = cov / np.outer(d, d)
    return np.where(np.outer(d, d) > 1e-150, corr, np.eye(len(var)))


@dataclass
class Whitener:
    """Linear map from residuals (n,) to whitened independent residuals (ndof,).

    matrix : (ndof, n) sparse; nv2, ncp : residual layout [V2 used, CP used];
    use_v2, use_cp : which observables are used; ndof : rank.
    """

    matrix: sp.csr_matrix
    use_v2: bool
    use_cp: bool
    nv2: int
    ncp: int
    use_ca: bool = False
    nca: int = 0
    use_kp: bool = False
    nkp: int = 0

    @property
    def ndof(self) -> int:
        """Number of whitened residuals (the rank of the covariance kept)."""
        return int(self.matrix.shape[0])

    def residual(self, data: FitData, v2: np.ndarray | None, cp: np.ndarray | None,
                 lca: np.ndarray | None = None) -> np.ndarray:
        """Residuals (..., n) of model V2 / CP (rad) / log CA against the data, CP wrapped."""
        parts = []
        if self.use_v2:
            parts.append(data.v2 - v2)
        if self.use_cp:
            parts.append(wrap_phase(data.cp - cp))
        if self.use_ca:
            parts.append(data.lca - lca)
        return np.concatenate(parts, axis=-1)

    def whiten(self, r: np.ndarray) -> np.ndarray:
        """Whitened residuals (..., ndof) of residuals (..., n)."""
        shape = r.shape
        flat = r.reshape(-1, shape[-1])
        out = (self.matrix @ flat.T).T
        return np.asarray(out).reshape(shape[:-1] + (self.ndof,))

    def chi2(self, data: FitData, v2: np.ndarray | None, cp: np.ndarray | None,
             lca: np.ndarray | None = None) -> np.ndarray:
        """chi2 (...) of a model."""
        w = self.whiten(self.residual(data, v2, cp, lca))
        return np.sum(w * w, axis=-1)


def _covariance(data: FitData, use_v2: bool, use_cp: bool, cov_model: str,
                use_ca: bool = False, use_corr: bool = True) -> np.ndarray:
    err, cidx = [], []
    if use_v2:
        err.append(data.v2_err)
        cidx.append(data.v2_corrindx if data.v2_corrindx is not None else np.full(data.nv2, -1))
    if use_cp:
        err.append(data.cp_err)
        cidx.append(data.cp_corrindx if data.cp_corrindx is not None else np.full(data.ncp, -1))
    if use_ca:
        err.append(data.lca_err)
        cidx.append(np.full(data.nca, -1))
    e = np.concatenate(err)
    ci = np.concatenate(cidx).astype(int)
    corr = np.eye(e.size)
    have = (ci >= 0) & use_corr
    if data.corr is not None and np.any(have):
        sel = np.flatnonzero(have)
        corr[np.ix_(sel, sel)] = data.corr[np.ix_(ci[sel], ci[sel])]
    if use_cp and cov_model != "diagonal":
        off = data.nv2 if use_v2 else 0
        for g in np.unique(data.cp_group):
            rows = np.flatnonzero(data.cp_group == g)
            if rows.size < 2 or np.all(have[off + rows]):
                continue  # OI_CORR already gives this group's correlations
            if cov_model == "auto" and np.unique(data.cp_sta[rows]).size < AUTO_MIN_STATIONS:
                continue
            r = _baseline_correlation(data.cp_sta[rows], data.cp_err[rows] ** 2)
            corr[np.ix_(off + rows, off + rows)] = r
    return corr * np.outer(e, e)


def build_whitener(data: FitData, observables: frozenset[str] | set[str] = OBSERVABLES,
                   *, cov_model: str = "auto") -> Whitener:
    """Whitener for the chosen observables of one file (see module docstring).

    Log closure amplitudes ("ca") are projected onto the range of their closure operator
    (from the quads' STA_INDEX) with the diagonal covariance of Q4AMPERR / Q4AMP.
    """
    bad = set(observables) - ALL_OBSERVABLES
    if bad or cov_model not in COV_MODELS:
        raise ValueError(f"observables must be in {sorted(OBSERVABLES)} (got {sorted(bad)}) "
                         f"and cov_model in {sorted(COV_MODELS)}")
    use_v2 = "v2" in observables and data.nv2 > 0
    use_cp = "cp" in observables and data.ncp > 0
    use_ca = "ca" in observables and data.nca > 0
    if data.nkp > 0:  # a kernel-phase product holds nothing else: its kernel phases
        return kernel_whitener(data)
    if not (use_v2 or use_cp or use_ca):
        raise ValueError(f"{data.name}: none of {sorted(observables)} present")
    cov = _covariance(data, use_v2, use_cp, cov_model, use_ca)
    n = cov.shape[0]
    off = data.nv2 if use_v2 else 0
    # projection blocks: V2 cells are their own basis; each CP group gets its closure basis
    proj_cols: list[tuple[np.ndarray, np.ndarray]] = [(np.array([i]), np.ones((1, 1)))
                                                      for i in range(off)]
    if use_cp:
        for g in np.unique(data.cp_group):
            rows = np.flatnonzero(data.cp_group == g)
            proj_cols.append((off + rows, closure_basis(data.cp_sta[rows])))
    if use_ca:
        off_ca = off + (data.ncp if use_cp else 0)
        for g in np.unique(data.ca_group):
            rows = np.flatnonzero(data.ca_group == g)
            proj_cols.append((off_ca + rows, closure_amplitude_basis(data.ca_sta[rows])))
    adj = sp.coo_matrix(cov != 0)
    links = [sp.coo_matrix((np.ones(len(r) - 1), (r[:-1], r[1:])), shape=(n, n))
             for r, _ in proj_cols if len(r) > 1]
    graph = (adj + sum(links, sp.coo_matrix((n, n)))).tocsr()
    ncomp, label = connected_components(graph, directed=False)
    nsamp = data.nframes if data.corr is not None else None
    return Whitener(_assemble(cov, proj_cols, label, ncomp, nsamp), use_v2, use_cp,
                    data.nv2 if use_v2 else 0, data.ncp if use_cp else 0, use_ca,
                    data.nca if use_ca else 0)


def kernel_whitener(data: FitData) -> Whitener:
    """Whitener of a file's kernel phases: the inverse Cholesky factor of their covariance,
    ``w = L^-1 r`` with ``C = L L^T`` (whitened residuals independent, unit variance)."""
    chol = np.linalg.cholesky(np.asarray(data.kp_cov, float))
    inv = np.linalg.solve(chol, np.eye(len(chol)))
    return Whitener(sp.csr_matrix(inv), False, False, 0, 0, use_kp=True, nkp=data.nkp)


def shrink(cov: np.ndarray, nsamp: int | None, target: np.ndarray | None = None
           ) -> np.ndarray:
    """Shrink a sample covariance (k, k) from ``nsamp`` samples towards ``target``.

    A covariance estimated from n integrations has rank <= n - 1; with k >~ n its small
    eigenvalues are pure estimation noise and whitening by them fakes significances. The
    target (default: the diagonal of ``cov``) gets weight min(1, k / n); no shrinkage
    when n is unknown. (Shrinking towards the baseline-phase model instead was tried and
    did worse on 10-frame synthetic covariances: chi2/dof 1.61 against 1.42.)
    """
    if not nsamp or cov.shape[0] < 2:
        return cov
    lam = min(1.0, cov.shape[0] / float(nsamp))
    target = np.diag(np.diag(cov)) if target is None else target
    return (1.0 - lam) * cov + lam * target


def _assemble(cov: np.ndarray, proj_cols: list[tuple[np.ndarray, np.ndarray]],
              label: np.ndarray, ncomp: int, nsamp: int | None = None,
              target: np.ndarray | None = None) -> sp.csr_matrix:
    by_comp: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
    for rows, basis in proj_cols:
        if basis.shape[1]:
            by_comp.setdefault(int(label[rows[0]]), []).append((rows, basis))
    blocks_r, blocks_c, blocks_v = [], [], []
    nrow = 0
    for comp in range(ncomp):
        items = by_comp.get(comp, [])
        if not items:
            continue
        idx = np.concatenate([r for r, _ in items])
        p = np.zeros((idx.size, sum(b.shape[1] for _, b in items)))
        i0 = j0 = 0
        for rows, basis in items:
            p[i0:i0 + len(rows), j0:j0 + basis.shape[1]] = basis
            i0, j0 = i0 + len(rows), j0 + basis.shape[1]
        tp = None if target is None else p.T @ target[np.ix_(idx, idx)] @ p
        cp = shrink(p.T @ cov[np.ix_(idx, idx)] @ p, nsamp, tp)
        lam, vec = np.linalg.eigh(cp)
        keep = lam > 1e-12 * lam.max()
        w = (vec[:, keep] / np.sqrt(lam[keep])).T @ p.T  # (k, len(idx))
        rr, cc = np.meshgrid(np.arange(w.shape[0]) + nrow, idx, indexing="ij")
        blocks_r.append(rr.ravel())
        blocks_c.append(cc.ravel())
        blocks_v.append(w.ravel())
        nrow += w.shape[0]
    mat = sp.coo_matrix((np.concatenate(blocks_v), (np.concatenate(blocks_r),
                         np.concatenate(blocks_c))), shape=(nrow, cov.shape[0]))
    return mat.tocsr()


def chi2_logsf(x: np.ndarray | float, dof: int | float) -> np.ndarray:
    """log P(chi2_dof > x), accurate far in the tail (asymptotic form where scipy gives -inf)."""
    x = np.asarray(x, float)
    out = np.asarray(chi2_dist.logsf(x, dof), float)
    tail = ~np.isfinite(out) & (x > 0)
    if np.any(tail):
        from scipy.special import gammaln

        k = dof / 2.0
        xt = x[tail] / 2.0
        # Gamma(k, x) ~ x^(k-1) e^-x (1 + (k-1)/x + (k-1)(k-2)/x^2)
        series = 1.0 + (k - 1.0) / xt + (k - 1.0) * (k - 2.0) / xt**2
        out[tail] = (k - 1.0) * np.log(xt) - xt + np.log(series) - gammaln(k)
    return out


def sigma_from_logp(logp: np.ndarray | float) -> np.ndarray:
    """Two-sided Gaussian-equivalent significance of a p-value given as log(p)."""
    logp = np.minimum(np.asarray(logp, float), 0.0)
    return np.maximum(-ndtri_exp(logp - np.log(2.0)), 0.0)


def nsigma(chi2_null: float, chi2_alt: float, dof_diff: int, chi2_red_alt: float = 1.0
           ) -> float:
    """Significance of the alternative model (e.g. binary) over the null (single star).

    The chi2 difference is divided by max(1, reduced chi2 of the alternative) - errors
    are inflated, never shrunk, for data dominated by systematics (Absil et al. 2011) -
    and referred to a chi2 distribution with ``dof_diff`` degrees of freedom. The tail
    probability is handled in log space, so large significances are not capped.
    """
    d = max(chi2_null - chi2_alt, 0.0) / max(chi2_red_alt, 1.0)
    return float(sigma_from_logp(chi2_logsf(d, dof_diff)))


def nsigma_global(chi2_null: float, chi2_alt: float, dof_diff: int, n_eff: float,
                  chi2_red_alt: float = 1.0) -> float:
    """``nsigma`` corrected for a search over ``n_eff`` effectively independent trials:
    p_global = 1 - (1 - p_local)^n_eff (look-elsewhere effect of a grid search)."""
    d = max(chi2_null - chi2_alt, 0.0) / max(chi2_red_alt, 1.0)
    logp = float(chi2_logsf(d, dof_diff))
    n = max(float(n_eff), 1.0)
    if logp > -30.0:
        p = min(float(np.exp(logp)), 1.0 - 1e-16)
        logp = float(np.log(-np.expm1(n * np.log1p(-p))))
    else:
        logp = logp + float(np.log(n))
    return float(sigma_from_logp(min(logp, 0.0)))
