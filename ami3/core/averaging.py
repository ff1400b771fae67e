"""Per-exposure means of per-integration interferometric observables, with honest errors.

Conventions (ami-facts):

- closure phases come from the *mean complex bispectrum* (never from averaging angles);
- the mean power is the mean of the per-integration bias-corrected V2;
- every standard error is the frame-to-frame scatter divided by sqrt(n_used);
- the closure-phase covariance (ntri, ntri), deg^2, is the covariance of the bispectrum
  components perpendicular to each mean bispectrum, divided by n_used |B_i| |B_j|
  (the linearised error of arg(mean B)); its diagonal is cp_err**2.

An optional boolean ``keep`` mask (nints,) selects the integrations to use, so the clip
step can call :func:`mean_observables` again with its own selection.
All inputs may be numpy arrays or torch tensors; outputs are numpy (float64/complex128).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ami3.instrument.mask import quad_baselines


@dataclass
class ObservableMeans:
    """Per-exposure means and standard errors (plain arrays, no metadata).

    vis_amp, vis_amp_err : (nbl,) mean |V| and its standard error
    vis_phi, vis_phi_err : (nbl,) deg, phase of the mean complex V (tip/tilt removed per
        integration) and its linearised standard error
    v2, v2_err : (nbl,) mean bias-corrected V2 and standard error
    t3amp, t3amp_err : (ntri,) |mean bispectrum| and standard error
    cp, cp_err : (ntri,) deg, arg(mean bispectrum) and standard error
    cp_cov : (ntri, ntri) deg^2 covariance of the mean closure phases
    ca, ca_err : (nquad,) closure amplitudes from the mean V2,
        sqrt(V2_ij V2_kl / (V2_ik V2_jl)), with errors from the scatter of per-frame
        log closure amplitudes
    n_used : number of integrations averaged
    keep : (nints,) bool, the integrations used
    """

    vis_amp: np.ndarray
    vis_amp_err: np.ndarray
    vis_phi: np.ndarray
    vis_phi_err: np.ndarray
    v2: np.ndarray
    v2_err: np.ndarray
    t3amp: np.ndarray
    t3amp_err: np.ndarray
    cp: np.ndarray
    cp_err: np.ndarray
    cp_cov: np.ndarray
    ca: np.ndarray
    ca_err: np.ndarray
    n_used: int
    keep: np.ndarray


#: Integrations an exposure needs: its errors are the scatter between them.
MIN_INTEGRATIONS = 2


def too_few_integrations(n: int) -> str | None:
    """Why ``n`` integrations cannot give observables with honest errors (None if they can)."""
    if n >= MIN_INTEGRATIONS:
        return None
    return (f"only {n} integration{'s' if n != 1 else ''}; the errors come from the scatter "
            f"between integrations, so at least {MIN_INTEGRATIONS} are needed")


def _numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _sem(x: np.ndarray) -> np.ndarray:
    """Standard error of the mean along axis 0 (ddof = 1); NaN when fewer than 2 rows."""
    n = x.shape[0]
    if n < 2:
        return np.full(x.shape[1:], np.nan)
    return np.std(x, axis=0, ddof=1) / np.sqrt(n)


def complex_mean(z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mean of complex samples z (n, m): (|mean|, amp error, phase rad, phase-error cov).

    The phase covariance (m, m) rad^2 is that of the components of z perpendicular to the
    mean, over n |mean_i| |mean_j|; the amplitude error is the scatter of the parallel
    component over sqrt(n).
    """
    n = z.shape[0]
    mean = z.mean(axis=0)
    amp = np.abs(mean)
    rot = z * np.exp(-1j * np.angle(mean))[None, :]
    par, perp = rot.real, rot.imag
    if n < 2:
        nan = np.full(z.shape[1], np.nan)
        return amp, nan, np.angle(mean), np.full((z.shape[1],) * 2, np.nan)
    amp_err = np.std(par, axis=0, ddof=1) / np.sqrt(n)
    cov = np.cov(perp, rowvar=False, ddof=1) / n
    cov = np.atleast_2d(cov) / np.outer(amp, amp)
    return amp, amp_err, np.angle(mean), cov


def closure_amplitudes(vis_amp: np.ndarray, quads: np.ndarray | None = None) -> np.ndarray:
    """Closure amplitudes (..., nquad) |V_ij||V_kl| / (|V_ik||V_jl|) from amplitudes (..., nbl).

    ``quads`` (nquad, 4) baseline indices (numerator ij, kl; denominator ik, jl), by
    default ``ami3.instrument.mask.quad_baselines()``.
    """
    q = quad_baselines() if quads is None else np.asarray(quads)
    a = np.asarray(vis_amp)
    return a[..., q[:, 0]] * a[..., q[:, 1]] / (a[..., q[:, 2]] * a[..., q[:, 3]])


def _select(keep, nints: int) -> np.ndarray:
    if keep is None:
        return np.ones(nints, dtype=bool)
    keep = _numpy(keep).astype(bool)
    if keep.shape != (nints,):
        raise ValueError(f"keep must have shape ({nints},), got {keep.shape}")
    if not keep.any():
        raise ValueError("keep selects no integration")
    return keep


def mean_observables(vis, v2, bispectrum, *, keep=None,
                     quads: np.ndarray | None = None) -> ObservableMeans:
    """Per-exposure means of per-integration observables.

    Parameters
    ----------
    vis : (nints, nbl) complex, normalised complex visibilities
    v2 : (nints, nbl) float, bias-corrected squared visibilities
    bispectrum : (nints, ntri) complex
    keep : (nints,) bool, optional; integrations to use (default all)
    quads : (nquad, 4) int, optional; baseline indices of the closure-amplitude quads

    Returns
    -------
    ObservableMeans
    """
    vis, v2, bis = _numpy(vis), _numpy(v2).astype(float), _numpy(bispectrum)
    keep = _select(keep, vis.shape[0])
    vis, v2, bis = vis[keep].astype(complex), v2[keep], bis[keep].astype(complex)
    n = int(keep.sum())
    amp = np.abs(vis)
    _, _, vphi, vcov = complex_mean(vis)
    t3amp, t3amp_err, cp, cp_cov = complex_mean(bis)
    v2m = v2.mean(axis=0)
    ca = np.sqrt(np.abs(closure_amplitudes(v2m, quads)))
    log_ca = np.log(closure_amplitudes(np.maximum(amp, 1e-30), quads))
    ca_err = ca * _sem(log_ca)
    cp_cov_deg = np.rad2deg(np.rad2deg(cp_cov))
    return ObservableMeans(
        vis_amp=amp.mean(axis=0), vis_amp_err=_sem(amp),
        vis_phi=np.rad2deg(vphi), vis_phi_err=np.rad2deg(np.sqrt(np.diag(vcov))),
        v2=v2m, v2_err=_sem(v2),
        t3amp=t3amp, t3amp_err=t3amp_err,
        cp=np.rad2deg(cp), cp_err=np.sqrt(np.diag(cp_cov_deg)), cp_cov=cp_cov_deg,
        ca=ca, ca_err=ca_err, n_used=n, keep=keep,
    )


def channel_cp_covariance(bispectra, *, keep=None) -> np.ndarray:
    """Joint covariance (nchan * ntri, nchan * ntri) deg^2 of the mean closure phases of
    several channels measured in the same integrations (e.g. splodges sampled at several
    frequency scales), channel-major (index ``k * ntri + t``).

    ``bispectra``: sequence of nchan (nints, ntri) complex bispectra, one per channel;
    ``keep`` (nints,) bool as in :func:`mean_observables`. The linearised error of
    arg(mean B) as there, over all channels together: the diagonal blocks equal each
    channel's ``cp_cov``; the off-diagonal blocks are the correlations the shared pixels
    and noise induce between channels.
    """
    b = [_numpy(x).astype(complex) for x in bispectra]
    keep = _select(keep, b[0].shape[0])
    z = np.concatenate([x[keep] for x in b], axis=1)
    _, _, _, cov = complex_mean(z)
    return np.rad2deg(np.rad2deg(cov))
