"""Calibration arithmetic: target observables against one or more point-source calibrators.

Pure functions on arrays; phases in radians. An observable is a :class:`Measured`
(values, 1-sigma errors, optional covariance of the flattened values) and has a *kind*:

- ``"ratio"`` (V2, visibility amplitude, T3 amplitude, closure amplitude): the target is
  divided by the combined calibrator;
- ``"phase"`` (closure phase, visibility phase): the combined calibrator is subtracted and
  the result wrapped to [-pi, pi).

Combining calibrators (per element k, calibrators j = 1..M)
-----------------------------------------------------------
Inverse-variance weights ``w_jk = 1 / s_jk^2`` (s the calibrator's own error; a NaN value
or a non-positive error gives weight 0), normalised ``W_jk = w_jk / sum_j w_jk``.
The combined calibrator is ``c_k = sum_j W_jk c_jk`` (for phases the deviations from the
circular mean are averaged, so values near +-pi do not cancel). Its statistical variance
is ``1 / sum_j w_jk`` and, with calibrator covariances ``C_j``, its covariance is
``sum_j (W_j W_j^T) o C_j`` (o: element-wise product; exact because the weights are fixed
by the errors, not by the data).

Calibrator-to-calibrator scatter: real calibrators disagree by more than their errors
(wavefront drift between exposures). The excess variance per element is the
DerSimonian-Laird moment estimate

    tau2_k = max(0, (Q_k - (M - 1)) / (S1_k - S2_k / S1_k)),
    Q_k = sum_j w_jk (c_jk - c_k)^2,  S1 = sum_j w_jk,  S2 = sum_j w_jk^2,

(zero with a single calibrator: it cannot be estimated). For two calibrators this is
``max(0, ((c_1 - c_2)^2 - s_1^2 - s_2^2) / 2)``. That is ``scatter="element"``; it is
noisy with few calibrators (a t-like tail: with five calibrators the reduced chi2 of the
result comes out near 2). The default ``scatter="pooled"`` assumes one excess variance
for all elements of an observable and pools the moments,
``tau2 = max(0, sum_k (Q_k - (M_k - 1)) / sum_k (S1_k - S2_k / S1_k))``, for phases in
radians^2; for ratios in relative terms (``tau2_k = tau2_rel c_k^2``: transfer-function
errors are multiplicative), i.e. with ``S1, S2`` computed from ``w_jk c_k^2``.
``scatter="none"`` sets tau2 = 0. The model is that every exposure, the target
included, carries an independent systematic of variance tau2. Hence:

Calibrated errors
-----------------
phase:  ``x = wrap(t - c)``, ``var = s_t^2 + 1/S1 + tau2 (1 + sum_j W_j^2)``
ratio:  ``r = t / c``, ``var = (s_t^2 + r^2 (1/S1 + tau2 (1 + sum_j W_j^2))) / c^2``
        (first-order propagation; the target's systematic is scaled by ``r`` because
        transfer-function errors are multiplicative).

The ``tau2 sum_j W_j^2`` term is the scatter of the combined calibrator, the extra
``tau2`` the target's own. ``scatter="none"`` drops both (pure statistical errors).

Covariance (e.g. the 35 x 35 closure phases, into OI_CORR)
----------------------------------------------------------
phase:  ``C = C_t + sum_j (W_j W_j^T) o C_j + diag(tau2 (1 + sum_j W_j^2))``
ratio:  the same with ``C_t`` scaled by ``1/(c c^T)`` and the calibrator terms by
        ``r r^T / (c c^T)``.
The scatter term is diagonal: two or three calibrators cannot estimate its correlations.
A calibrator without covariance contributes ``diag(s_j^2)``; a target without one gives
no output covariance.

Discrepant calibrators
----------------------
:func:`find_discrepant` tests each calibrator against the *others* (leave-one-out, so a
bad calibrator influences neither its reference nor the scatter estimate it is judged
by): calibrator j is calibrated by the others with the formulas above (so the variance
of each element is ``s_jk^2 + var(c_-j,k) + tau2_-j,k``) and its chi-square against a
point source (phase 0, ratio 1) is summed over the chosen observables, using the full
covariance where there is one (pseudo-inverse on its range: the 35 closure phases have
rank 15), then converted to a one-sided Gaussian z-score; the worst calibrator with
``z > sigma`` is dropped and the test repeats while at least three remain. With two
calibrators nothing can say which one is wrong; their disagreement then enters tau2.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields

import numpy as np

from ami3.instrument import wrap_phase

log = logging.getLogger(__name__)

RATIO = "ratio"
PHASE = "phase"
KINDS = frozenset({RATIO, PHASE})


@dataclass(frozen=True)
class Measured:
    """One observable of one exposure.

    value : (...) float array (phases in radians)
    err : (...) float array, 1-sigma, same shape
    cov : (n, n) float array or None, covariance of ``value.ravel()`` (n = value.size)
    """

    value: np.ndarray
    err: np.ndarray
    cov: np.ndarray | None = None

    def __post_init__(self) -> None:
        value = np.asarray(self.value, dtype=float)
        err = np.asarray(self.err, dtype=float)
        if value.shape != err.shape:
            raise ValueError(f"value {value.shape} and err {err.shape} must have one shape")
        object.__setattr__(self, "value", value)
        object.__setattr__(self, "err", err)
        if self.cov is not None:
            cov = np.asarray(self.cov, dtype=float)
            if cov.shape != (value.size, value.size):
                raise ValueError(f"cov {cov.shape} must be ({value.size}, {value.size})")
            object.__setattr__(self, "cov", cov)

    def full_cov(self) -> np.ndarray:
        """The covariance, or ``diag(err^2)`` when there is none."""
        return self.cov if self.cov is not None else np.diag(self.err.ravel() ** 2)


@dataclass(frozen=True)
class Combined:
    """Calibrators combined by inverse-variance weighting (see the module notes).

    value, var_stat, tau2, chi2 : (...) float arrays, shape of one calibrator's values
    weights : (ncal, ...) normalised weights W (sum 1 over calibrators)
    cov : (n, n) statistical covariance of ``value.ravel()`` (no scatter term), or None
    """

    value: np.ndarray
    var_stat: np.ndarray
    tau2: np.ndarray
    weights: np.ndarray
    chi2: np.ndarray
    cov: np.ndarray | None = None

    @property
    def ncal(self) -> int:
        """Number of calibrators combined."""
        return int(self.weights.shape[0])

    @property
    def sum_w2(self) -> np.ndarray:
        """Sum over calibrators of the squared weights, shape of one calibrator's values."""
        return np.sum(self.weights**2, axis=0)

    @property
    def var(self) -> np.ndarray:
        """Variance of the combined calibrator: statistical plus scatter."""
        return self.var_stat + self.tau2 * self.sum_w2


def _weights(values: np.ndarray, errors: np.ndarray) -> np.ndarray:
    ok = np.isfinite(values) & np.isfinite(errors) & (errors > 0)
    return np.where(ok, 1.0 / np.where(ok, errors, 1.0) ** 2, 0.0)


SCATTER_MODES = frozenset({"pooled", "element", "none"})


def combine_calibrators(
    values: np.ndarray, errors: np.ndarray, *, kind: str,
    covs: Sequence[np.ndarray | None] | None = None, scatter: str = "pooled",
) -> Combined:
    """Inverse-variance weighted combination of M calibrators' observable.

    Parameters
    ----------
    values, errors : (ncal, ...) float arrays (radians for phases)
    kind : {"ratio", "phase"}
    covs : ncal covariances (n, n) of each calibrator's flattened values, or None
        entries; the combined covariance is built when any is given.
    scatter : {"pooled", "element", "none"}, how the calibrator-to-calibrator excess
        variance tau2 is estimated (module notes).
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {sorted(KINDS)}, not {kind!r}")
    if scatter not in SCATTER_MODES:
        raise ValueError(f"scatter must be one of {sorted(SCATTER_MODES)}, not {scatter!r}")
    c = np.asarray(values, dtype=float)
    s = np.asarray(errors, dtype=float)
    if c.shape != s.shape or c.ndim < 1 or c.shape[0] < 1:
        raise ValueError(f"values {c.shape} and errors {s.shape} must be equal (ncal, ...)")
    w = _weights(c, s)
    s1 = np.sum(w, axis=0)
    good = s1 > 0
    big_w = w / np.where(good, s1, 1.0)
    cz = np.where(w > 0, c, 0.0)
    if kind == PHASE:
        ref = np.angle(np.sum(big_w * np.exp(1j * cz), axis=0))
        mean = wrap_phase(ref + np.sum(big_w * wrap_phase(cz - ref), axis=0))
        resid = wrap_phase(cz - mean)
    else:
        mean = np.sum(big_w * cz, axis=0)
        resid = cz - mean
    mean = np.where(good, mean, np.nan)
    var_stat = np.where(good, 1.0 / np.where(good, s1, 1.0), np.nan)
    q = np.sum(w * resid**2, axis=0)
    scale = np.where(good, mean, 0.0) ** 2 if kind == RATIO else np.ones_like(q)
    tau2 = _excess_variance(w, q, scale, scatter)
    cov = _combined_cov(big_w, s, covs) if covs is not None and any(
        x is not None for x in covs) else None
    return Combined(value=mean, var_stat=var_stat, tau2=tau2, weights=big_w, chi2=q, cov=cov)


def _excess_variance(w: np.ndarray, q: np.ndarray, scale: np.ndarray, mode: str) -> np.ndarray:
    """DerSimonian-Laird tau2 per element (``scale``: tau2_k = tau2_rel * scale_k when pooled).

    w : (ncal, ...) weights; q : (...) Cochran's Q of each element.
    """
    m = np.sum(w > 0, axis=0)
    s1 = np.sum(w, axis=0)
    denom = s1 - np.sum(w**2, axis=0) / np.where(s1 > 0, s1, 1.0)
    usable = (m > 1) & (denom > 0)
    if mode == "none" or not np.any(usable):
        return np.zeros_like(q)
    if mode == "element":
        tau2 = np.where(usable, (q - (m - 1)) / np.where(usable, denom, 1.0), 0.0)
        return np.clip(tau2, 0.0, None)
    num = np.sum(np.where(usable, q - (m - 1), 0.0))
    den = np.sum(np.where(usable, denom * scale, 0.0))
    rel = max(num / den, 0.0) if den > 0 else 0.0
    return np.where(usable, rel * scale, 0.0)


def _combined_cov(big_w: np.ndarray, errors: np.ndarray,
                  covs: Sequence[np.ndarray | None]) -> np.ndarray:
    """sum_j (W_j W_j^T) o C_j, with diag(s_j^2) for a calibrator without covariance."""
    ncal = big_w.shape[0]
    if len(covs) != ncal:
        raise ValueError(f"{len(covs)} covariances for {ncal} calibrators")
    n = big_w[0].size
    total = np.zeros((n, n))
    for j in range(ncal):
        wj = big_w[j].ravel()
        cj = covs[j] if covs[j] is not None else np.diag(errors[j].ravel() ** 2)
        cj = np.where(np.outer(wj, wj) > 0, np.nan_to_num(cj), 0.0)
        total += np.outer(wj, wj) * cj
    return total


def apply_calibration(target: Measured, cal: Combined, *, kind: str) -> Measured:
    """Calibrate one target observable by the combined calibrator (module notes' formulas).

    The scatter terms use ``cal.tau2`` (zero when the combination was made with
    ``scatter="none"``). Returns a :class:`Measured` of the target's shape; its ``cov``
    is set when the target has one.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {sorted(KINDS)}, not {kind!r}")
    t, st = target.value, target.err
    if t.shape != cal.value.shape:
        raise ValueError(f"target shape {t.shape} differs from calibrator {cal.value.shape}")
    sys_var = cal.tau2 * (1.0 + cal.sum_w2)
    with np.errstate(invalid="ignore", divide="ignore"):
        if kind == PHASE:
            value = wrap_phase(t - cal.value)
            var = st**2 + cal.var_stat + sys_var
            jt = np.ones_like(t)
            jc = np.ones_like(t)
        else:
            value = t / cal.value
            jt = 1.0 / cal.value
            jc = value / cal.value
            var = st**2 * jt**2 + jc**2 * (cal.var_stat + sys_var)
    cov = None
    if target.cov is not None:
        jt_f, jc_f = jt.ravel(), jc.ravel()
        cal_cov = cal.cov if cal.cov is not None else np.diag(cal.var_stat.ravel())
        cov = (np.outer(jt_f, jt_f) * target.cov + np.outer(jc_f, jc_f) * cal_cov
               + np.diag((jc**2 * sys_var).ravel()))
    return Measured(value=value, err=np.sqrt(var), cov=cov)


#: Kind of each observable of an :class:`ObservableSet`.
OBSERVABLE_KINDS: Mapping[str, str] = {
    "v2": RATIO, "cp": PHASE, "visamp": RATIO, "visphi": PHASE, "t3amp": RATIO, "ca": RATIO,
}


@dataclass(frozen=True)
class ObservableSet:
    """The mean observables of one exposure (any may be None).

    v2, visamp : (nbl, ...) ; visphi : (nbl, ...) rad ; cp : (ntri, ...) rad ;
    t3amp : (ntri, ...) ; ca : (nquad, ...) closure amplitudes.
    """

    v2: Measured | None = None
    cp: Measured | None = None
    visamp: Measured | None = None
    visphi: Measured | None = None
    t3amp: Measured | None = None
    ca: Measured | None = None

    def present(self) -> tuple[str, ...]:
        """Names of the observables that are set, in field order."""
        return tuple(f.name for f in fields(self) if getattr(self, f.name) is not None)


@dataclass(frozen=True)
class ClipDecision:
    """Which calibrators were kept and rejected, with their leave-one-out tests.

    kept, rejected : calibrator indices (0-based, input order)
    z : (ncal,) one-sided Gaussian z-score of each calibrator's last test (NaN: untested)
    chi2, dof : (ncal,) the chi-square and degrees of freedom behind ``z``
    """

    kept: tuple[int, ...]
    rejected: tuple[int, ...] = ()
    z: np.ndarray = field(default_factory=lambda: np.zeros(0))
    chi2: np.ndarray = field(default_factory=lambda: np.zeros(0))
    dof: np.ndarray = field(default_factory=lambda: np.zeros(0))


@dataclass(frozen=True)
class CalibrationResult:
    """Calibrated observables and how they were obtained.

    observables : the calibrated target (observables the calibrators lack are dropped)
    combined : the combined calibrator of each observable, by name
    decision : which calibrators were used (see :class:`ClipDecision`)
    """

    observables: ObservableSet
    combined: dict[str, Combined]
    decision: ClipDecision


def _chi2_point_source(x: Measured, kind: str, rank_tol: float = 1e-10) -> tuple[float, int]:
    """Chi-square of ``x`` against a point source (phase 0, ratio 1), using its covariance."""
    d = (x.value - (0.0 if kind == PHASE else 1.0)).ravel()
    ok = np.isfinite(d) & np.isfinite(x.err.ravel()) & (x.err.ravel() > 0)
    if not np.any(ok):
        return 0.0, 0
    if x.cov is None:
        return float(np.sum((d[ok] / x.err.ravel()[ok]) ** 2)), int(ok.sum())
    evals, evecs = np.linalg.eigh(x.cov[np.ix_(ok, ok)])
    keep = evals > rank_tol * max(float(evals.max()), 0.0)
    proj = evecs[:, keep].T @ d[ok]
    return float(np.sum(proj**2 / evals[keep])), int(keep.sum())


def _z_from_chi2(chi2: float, dof: int) -> float:
    if dof <= 0:
        return float("nan")
    from scipy.special import ndtri_exp
    from scipy.stats import chi2 as chi2_dist  # lazy: scipy.stats costs ~1 s to import

    return float(-ndtri_exp(chi2_dist.logsf(chi2, dof)))


def leave_one_out(calibrators: Sequence[ObservableSet], j: int, others: Sequence[int], *,
                  observables: Sequence[str] = ("cp", "v2"),
                  scatter: str = "pooled") -> tuple[float, int]:
    """Chi-square (and dof) of calibrator ``j`` calibrated by ``others``, against a point source.

    A consistent calibrator calibrated by the others is a point source within the errors
    (its own, the others' and, unless ``scatter='none'``, the others' excess scatter).
    """
    total, dof = 0.0, 0
    for name in observables:
        mine = getattr(calibrators[j], name)
        theirs = [getattr(calibrators[i], name) for i in others]
        if mine is None or any(m is None for m in theirs):
            continue
        kind = OBSERVABLE_KINDS[name]
        comb = combine_calibrators(np.stack([m.value for m in theirs]),
                                   np.stack([m.err for m in theirs]), kind=kind,
                                   covs=[m.cov for m in theirs], scatter=scatter)
        c2, n = _chi2_point_source(apply_calibration(mine, comb, kind=kind), kind)
        total, dof = total + c2, dof + n
    return total, dof


def find_discrepant(calibrators: Sequence[ObservableSet], *, sigma: float = 5.0,
                    observables: Sequence[str] = ("cp", "v2"),
                    scatter: str = "pooled") -> ClipDecision:
    """Drop, one at a time, calibrators that the others reject at more than ``sigma``.

    Each remaining calibrator is tested by :func:`leave_one_out`; the worst is rejected
    when its z-score exceeds ``sigma``; repeat while at least three calibrators remain.
    Every rejection is logged at WARNING level with its chi-square.
    """
    ncal = len(calibrators)
    kept = list(range(ncal))
    rejected: list[int] = []
    z = np.full(ncal, np.nan)
    chi2 = np.full(ncal, np.nan)
    dof = np.zeros(ncal, dtype=int)
    if ncal < 3:
        log.info("calibrator clipping needs at least 3 calibrators (have %d); none tested", ncal)
    while len(kept) >= 3:
        for j in kept:
            chi2[j], dof[j] = leave_one_out(calibrators, j, [i for i in kept if i != j],
                                            observables=observables, scatter=scatter)
            z[j] = _z_from_chi2(chi2[j], int(dof[j]))
        worst = max(kept, key=lambda i: -np.inf if np.isnan(z[i]) else z[i])
        if not z[worst] > sigma:
            break
        log.warning("calibrator %d rejected: calibrated by the other %d it gives chi2 %.1f "
                    "for %d dof (z = %.1f > %.1f)", worst, len(kept) - 1, chi2[worst],
                    dof[worst], z[worst], sigma)
        kept.remove(worst)
        rejected.append(worst)
    return ClipDecision(kept=tuple(kept), rejected=tuple(rejected), z=z, chi2=chi2, dof=dof)


def calibrate(target: ObservableSet, calibrators: Sequence[ObservableSet], *,
              clip: bool = False, clip_sigma: float = 5.0, scatter: str = "pooled",
              clip_on: Sequence[str] = ("cp", "v2")) -> CalibrationResult:
    """Calibrate every observable of ``target`` by the (optionally clipped) calibrators.

    Parameters
    ----------
    target : ObservableSet of the science exposure
    calibrators : one ObservableSet per calibrator exposure (same shapes as the target)
    clip : reject discrepant calibrators first (:func:`find_discrepant`)
    clip_sigma : z-score above which a calibrator is rejected
    scatter : {"pooled", "element", "none"}: the calibrator-to-calibrator scatter term
    clip_on : observables the discrepancy test uses
    """
    if not calibrators:
        raise ValueError("calibrate needs at least one calibrator")
    decision = (find_discrepant(calibrators, sigma=clip_sigma, observables=clip_on,
                                scatter=scatter)
                if clip else ClipDecision(kept=tuple(range(len(calibrators)))))
    used = [calibrators[i] for i in decision.kept]
    out: dict[str, Measured] = {}
    combined: dict[str, Combined] = {}
    for name in target.present():
        theirs = [getattr(c, name) for c in used]
        if any(m is None for m in theirs):
            log.warning("observable %s: missing in a calibrator; left out of the product", name)
            continue
        kind = OBSERVABLE_KINDS[name]
        mine = getattr(target, name)
        covs = [m.cov for m in theirs] if mine.cov is not None else None
        combined[name] = combine_calibrators(np.stack([m.value for m in theirs]),
                                             np.stack([m.err for m in theirs]), kind=kind,
                                             covs=covs, scatter=scatter)
        out[name] = apply_calibration(mine, combined[name], kind=kind)
    if len(used) == 1:
        log.info("one calibrator: its scatter cannot be estimated; errors are statistical only")
    elif "cp" in combined:
        tau = np.sqrt(np.nanmedian(combined["cp"].tau2))
        log.info("calibrated with %d calibrators; median CP excess scatter %.3f deg",
                 len(used), np.rad2deg(tau))
    return CalibrationResult(observables=ObservableSet(**out), combined=combined,
                             decision=decision)


def channel_phase_covariance(target_cov: np.ndarray, cal_covs: Sequence[np.ndarray],
                             weights: np.ndarray, blocks: Sequence[np.ndarray]) -> np.ndarray:
    """Joint covariance (n, n) of calibrated phases of several channels calibrated one
    channel at a time (n = nchan * m, channel-major).

    target_cov : (n, n) the target's joint covariance; cal_covs : one (n, n) per used
    calibrator; weights : (ncal, n) each channel's combination weights W (as
    ``Combined.weights``), concatenated; blocks : nchan (m, m) covariances of each
    calibrated channel (statistical plus scatter terms). Calibrated phases are
    t - sum_j W_j c_j, so the statistical covariance is C_t + sum_j (W_j W_j^T) o C_j;
    its diagonal blocks are replaced by ``blocks`` (which add the calibrator-to-calibrator
    scatter, an excess variance within each channel: none is assumed between channels).
    """
    w = np.asarray(weights, dtype=float)
    total = np.asarray(target_cov, dtype=float) + _combined_cov(
        w, np.zeros_like(w), list(cal_covs))
    off = 0
    for b in blocks:
        m = b.shape[0]
        total[off:off + m, off:off + m] = b
        off += m
    if off != total.shape[0]:
        raise ValueError(f"blocks cover {off} of {total.shape[0]} elements")
    return total
