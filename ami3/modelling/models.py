"""Scene models: point companions around a point or uniform-disk primary.

Sky convention (ami-facts): u east, v north (metres), offsets (dRA, dDec) in mas, and

    V(u, v) = (V_primary + sum_k f_k E_k) / (1 + sum_k f_k),
    E_k = < exp(-2 pi i (u dRA_k + v dDec_k) / lambda) >_band,

where the band average is exact for a top-hat band in wavenumber of width
EFF_BAND / EFF_WAVE^2: E = exp(-2 pi i sigma0 p) sinc(dsigma p) with p = u dRA + v dDec.
An image-plane window of the extraction (``FovWindow``) multiplies each companion term
by its response (``SceneModel.scene``: per baseline, window on the photocentre): the
product's own maps where it carries them, as every ami3 extraction's does
(``response.ProductResponse``); else, for exact-frequency products, the window's maps
derived from its header cards (``response.window_response``); a scalar
``fov_attenuation`` otherwise.
Observables are formed from the band-averaged complex visibility: V2 = |V|^2 and
CP = arg(V1 V2 V3) for the legs (u1, v1), (u2, v2), (-(u1 + u2), -(v1 + v2)).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.special import j1

from ami3.modelling.data import FitData, FovWindow
from ami3.modelling.response import (
    MAS,
    WindowResponse,
    window_centre,
    window_profile,
    window_response,
)


def companion_phasor(u: np.ndarray, v: np.ndarray, wave: np.ndarray, band: np.ndarray,
                     dra: np.ndarray, ddec: np.ndarray, *, smear: bool = True) -> np.ndarray:
    """Band-averaged phasor of a unit point source at (dRA, dDec) mas.

    u, v, wave, band : (n,) m; dra, ddec : (...) mas. Returns (..., n) complex.
    """
    p = (np.asarray(dra, float)[..., None] * u + np.asarray(ddec, float)[..., None] * v) * MAS
    e = np.exp((-2j * np.pi / wave) * p)
    if smear:
        e = e * np.sinc(p * (band / wave**2))
    return e


def ud_visibility(u: np.ndarray, v: np.ndarray, wave: np.ndarray, band: np.ndarray,
                  diameter_mas: float | np.ndarray, *, nsub: int = 5) -> np.ndarray:
    """Band-averaged uniform-disk visibility 2 J1(x) / x, x = pi theta |B| / lambda.

    u, v, wave, band : (n,) m; diameter_mas : scalar or (...). Returns (..., n) real.
    """
    d = np.asarray(diameter_mas, float)[..., None]
    q = np.hypot(u, v)
    sigma = 1.0 / wave + (band / wave**2) * (np.arange(nsub) + 0.5 - nsub / 2)[:, None] / nsub
    x = np.pi * d[..., None, :] * MAS * q * sigma
    safe = np.where(np.abs(x) < 1e-8, 1.0, x)
    vis = np.where(np.abs(x) < 1e-8, 1.0 - x**2 / 8.0, 2.0 * j1(safe) / safe)
    return vis.mean(axis=-2)


def fov_attenuation(sep_mas: np.ndarray, window: FovWindow, wave: float) -> np.ndarray:
    """Apparent/true flux ratio of a companion at ``sep_mas`` seen through ``window``.

    From first principles: the extraction multiplies the image I = P(x) + f P(x - r) by a
    window w(x) centred on the primary; every Fourier component (zero frequency and each
    splodge) of the companion term is then weighted by int w(x + r) P(x) dx instead of
    int w(x) P(x) dx. The PSF envelope P is the single-hole pattern, approximated by the
    Airy pattern of a circular hole of the hexagon's area. With ``window.envelope`` (a
    fringe-fitting extractor, whose model envelope is centred on the primary) the
    envelope weight enters once more.

    This scalar is the approximation ``SceneModel`` uses when it cannot do better; for
    exact-frequency products (``FitData.band_smeared`` False, one channel) it uses the
    per-baseline response and photocentre centring of ``ami3.modelling.response``.

    sep_mas : (...) mas; wave : m. Returns (...) in (0, 1].
    """
    sep = np.asarray(sep_mas, float)
    if window.kind == "none" and not window.envelope:
        return np.ones_like(sep)
    prof_r, prof_g = _attenuation_profile(window, round(float(wave), 12))
    return np.interp(sep, prof_r, prof_g, right=prof_g[-1])


@lru_cache(maxsize=32)
def _attenuation_profile(window: FovWindow, wave: float) -> tuple[np.ndarray, np.ndarray]:
    d_eq = window.hole_m * np.sqrt(2.0 * np.sqrt(3.0) / np.pi)  # circle of the hexagon's area
    lam_d = wave / d_eq / MAS  # mas
    rmax = 4.0 * max(window.radius_mas, lam_d) if window.kind != "none" else 4.0 * lam_d
    n = 257
    x = np.linspace(-rmax, rmax, n)
    xx, yy = np.meshgrid(x, x)
    rho = np.hypot(xx, yy)
    z = np.pi * rho / lam_d
    env = np.where(z < 1e-9, 1.0, (2 * j1(np.maximum(z, 1e-9)) / np.maximum(z, 1e-9)) ** 2)
    r_out = np.linspace(0.0, rmax, 64)
    w0 = window_profile(rho, window)
    norm = np.sum(w0 * env)
    g = np.array([np.sum(window_profile(np.hypot(xx + r, yy), window) * env) for r in r_out])
    g = g / norm
    if window.envelope:
        ze = np.pi * r_out / lam_d
        g = g * np.where(ze < 1e-9, 1.0, (2 * j1(np.maximum(ze, 1e-9)) / np.maximum(ze, 1e-9)))
    return r_out, np.clip(g, 0.0, 1.0)


class SceneModel:
    """Precomputed geometry of one ``FitData`` for fast model evaluation.

    The model is evaluated once per distinct (u, v, wave, band) point up to sign
    (V(-u) = conj V(u) for these real-sky models); V2 and the three legs of every closure
    phase are gathered from those points (for NIRISS: 21 points serve 21 V2 + 35 CP).

    Parameters
    ----------
    data : the observables.
    smear : apply bandwidth smearing.
    """

    def __init__(self, data: FitData, *, smear: bool = True) -> None:
        self.data = data
        self.smear = smear
        u, v, w, b = data.uv_points()
        sign = np.where((u > 0) | ((u == 0) & (v >= 0)), 1.0, -1.0)
        key = np.stack([np.round(sign * u, 6), np.round(sign * v, 6), np.round(w * 1e12),
                        np.round(b * 1e12)], axis=1)
        _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
        self.u, self.v = (sign * u)[first], (sign * v)[first]
        self.wave, self.band = w[first], b[first]
        self.nv2, self.ncp = data.nv2, data.ncp
        inverse = inverse.ravel()
        self.iv2 = inverse[:self.nv2]
        n3 = self.nv2 + 3 * self.ncp
        self.icp = inverse[self.nv2:n3].reshape(3, self.ncp)
        self.scp = sign[self.nv2:n3].reshape(3, self.ncp)
        self.nca = data.nca
        n4 = n3 + 4 * self.nca
        self.ica = inverse[n3:n4].reshape(4, self.nca)
        self.nkp = data.nkp
        self.ikp, self.skp = inverse[n4:], sign[n4:]
        self._ud_cache: dict[float, np.ndarray] = {}
        self.wave0 = float(np.median(w)) if w.size else 1e-6
        #: exact per-baseline window response (exact-frequency extractions in one channel)
        self.response: WindowResponse | None = None
        single = bool(self.u.size) and np.ptp(self.wave) == 0
        if data.response is not None and (single or data.centre_wave is not None):
            # the extraction's own maps (every ami3 product): its band smearing is in them;
            # splodge-scale channels (same u, v) get the centre channel's maps, an
            # approximation (the maps of a sample off the splodge centre differ slightly)
            self.response = data.response.for_points(self.u, self.v)
            self.smear = self.smear and self.response is None
        if self.response is None and not data.band_smeared and single and not data.nkp:
            self.response = window_response(data.window, self.u, self.v, self.wave0,
                                            float(np.median(self.band)))

    @property
    def npoints(self) -> int:
        """Number of model (u, v) points."""
        return int(self.u.size)

    def primary(self, diameter_mas: float = 0.0) -> np.ndarray:
        """Primary visibility at every model point, (npoints,) real."""
        key = round(float(diameter_mas), 9)
        if key not in self._ud_cache:
            if key == 0.0:
                self._ud_cache[key] = np.ones_like(self.u)
            else:
                self._ud_cache[key] = ud_visibility(self.u, self.v, self.wave, self.band, key)
            if len(self._ud_cache) > 8:
                self._ud_cache.pop(next(iter(self._ud_cache)))
        return self._ud_cache[key]

    def phasor(self, dra: np.ndarray, ddec: np.ndarray) -> np.ndarray:
        """Companion phasors (..., npoints) for offsets (...) mas."""
        return companion_phasor(self.u, self.v, self.wave, self.band, dra, ddec,
                                smear=self.smear)

    def attenuation(self, dra: np.ndarray, ddec: np.ndarray) -> np.ndarray:
        """FoV attenuation of the flux (...) for offsets (...) mas (1 without a window),
        with the window centred on the primary."""
        if self.response is not None:
            return self.response.flux(dra, ddec)
        return fov_attenuation(np.hypot(dra, ddec), self.data.window, self.wave0)

    def apparent_phasor(self, dra: np.ndarray, ddec: np.ndarray) -> np.ndarray:
        """Companion phasors as extracted (..., npoints): ``phasor`` times the window's
        per-baseline response (``response``) or its scalar attenuation, window centred on
        the primary. With ``attenuation`` g: V = (A + f e) / (n0 + f g)."""
        e = self.phasor(dra, ddec)
        if self.response is not None:
            return e * self.response.splodge(dra, ddec)
        return e * self.attenuation(dra, ddec)[..., None]

    def unit_phasor(self, dra: np.ndarray, ddec: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
        """(e (..., npoints), g (...)): the extracted companion per unit *apparent* flux
        ratio f' = f g, so that V = (A + f' e) / (n0 + f') (window on the primary)."""
        g = self.attenuation(dra, ddec)
        return self.apparent_phasor(dra, ddec) / np.maximum(g, 1e-300)[..., None], g

    def scene(self, prim: np.ndarray, dra: np.ndarray, ddec: np.ndarray,
              flux: np.ndarray) -> np.ndarray:
        """Normalised visibility (..., npoints) of a primary ``prim`` (npoints,) or
        (..., npoints) plus companions at (dra, ddec) (..., k) mas with true flux ratios
        (..., k), with the window centred on the scene's photocentre as the extraction
        centres it (``response.window_centre``)."""
        dra, ddec, flux = np.broadcast_arrays(*(np.asarray(x, float) for x in (dra, ddec, flux)))
        e = self.phasor(dra, ddec)  # (..., k, npoints)
        r = self.response
        if r is None:
            g = self.attenuation(dra, ddec) * flux
            return (prim + np.einsum("...k,...kn->...n", g, e)) / (1.0 + g.sum(-1))[..., None]
        c = window_centre(r, dra, ddec, flux)  # (..., 2)
        tx, ty = dra - c[..., None, 0], ddec - c[..., None, 1]
        num = prim * r.splodge(-c[..., 0], -c[..., 1]) + np.einsum(
            "...k,...kn->...n", flux, e * r.splodge(tx, ty))
        den = r.flux(-c[..., 0], -c[..., 1]) + np.sum(flux * r.flux(tx, ty), axis=-1)
        return num / den[..., None]

    def split(self, vis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Complex visibility (..., npoints) -> (V2 (..., nv2), CP (..., ncp) rad)."""
        v2 = np.abs(vis[..., self.iv2]) ** 2
        phi = np.angle(vis)
        cp = sum(self.scp[k] * phi[..., self.icp[k]] for k in range(3))
        return v2, np.asarray(cp) if self.ncp else np.zeros(vis.shape[:-1] + (0,))

    def split_derivative(self, vis: np.ndarray, dvis: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
        """Derivatives of (V2, CP) for a visibility derivative ``dvis`` (..., npoints)."""
        dv2 = 2.0 * np.real(np.conj(vis[..., self.iv2]) * dvis[..., self.iv2])
        dphi = np.imag(dvis / vis)
        dcp = sum(self.scp[k] * dphi[..., self.icp[k]] for k in range(3))
        return dv2, np.asarray(dcp) if self.ncp else np.zeros(vis.shape[:-1] + (0,))

    def split_ca(self, vis: np.ndarray) -> np.ndarray:
        """Log closure amplitudes (..., nca) of a complex visibility (..., npoints)."""
        la = np.log(np.abs(vis))
        i = self.ica
        return la[..., i[0]] + la[..., i[1]] - la[..., i[2]] - la[..., i[3]]

    def split_ca_derivative(self, vis: np.ndarray, dvis: np.ndarray) -> np.ndarray:
        """Derivative of the log closure amplitudes for ``dvis`` (..., npoints)."""
        dla = np.real(dvis / vis)
        i = self.ica
        return dla[..., i[0]] + dla[..., i[1]] - dla[..., i[2]] - dla[..., i[3]]

    def split_kp(self, vis: np.ndarray) -> np.ndarray:
        """Kernel phases (..., nkp) rad of a complex visibility (..., npoints)."""
        phi = np.angle(vis[..., self.ikp]) * self.skp
        return phi @ self.data.kp_K.T

    def split_kp_derivative(self, vis: np.ndarray, dvis: np.ndarray) -> np.ndarray:
        """Derivative of the kernel phases for ``dvis`` (..., npoints)."""
        dphi = np.imag(dvis[..., self.ikp] / vis[..., self.ikp]) * self.skp
        return dphi @ self.data.kp_K.T

    def binary(self, dra: np.ndarray, ddec: np.ndarray, flux: np.ndarray,
               diameter_mas: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """V2 and CP for one companion per batch element: dra, ddec, flux (...)."""
        dra, ddec, flux = np.broadcast_arrays(*(np.asarray(x, float) for x in (dra, ddec, flux)))
        vis = self.scene(self.primary(diameter_mas), dra[..., None], ddec[..., None],
                         flux[..., None])
        return self.split(vis)

    def multiple(self, dra: np.ndarray, ddec: np.ndarray, flux: np.ndarray,
                 diameter_mas: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """V2 and CP for several companions: dra, ddec, flux (ncomp,)."""
        dra, ddec, flux = (np.atleast_1d(np.asarray(x, float)) for x in (dra, ddec, flux))
        return self.split(self.scene(self.primary(diameter_mas), dra, ddec, flux))
