"""Per-baseline response of an extraction to off-axis sources.

Two kinds: the maps a product carries of its own extraction (``ProductResponse``: every
ami3 extraction writes the exact response of its linear map to the model point source,
in detector pixels, as the AMI3_RESPONSE table; read as data, like any other table), and
the maps of a windowed exact-frequency extraction derived here from first principles
(below), for products without the table. Both give the same ``WindowResponse`` interface
to ``SceneModel``. The first-principles maps are close near the centre but drift with
separation: for ami3's ``dft`` default in F480M (noiseless dmag-4 binaries), the closure
phases they predict miss by 0.2 / 0.7 / 2 / 5 / 12 / 15 % of the largest |CP| at 150 /
300 / 500 / 700 / 1000 / 1300 mas, where the product's table misses by <= 0.4 %. A fit
absorbs most of the difference into the companion's position: bright binaries fitted
through these maps come out up to 0.35 mas closer in (5-7 formal sigma at 1000-1300 mas),
within 0.07 mas (2.3 sigma) through the table (``benchmarks/wide_binaries.py``).

An extraction that multiplies the image by a window w centred at c (the PSF centre it
measured, i.e. the windowed photocentre of the scene) and takes the transform at the
splodge centres k_b = (u, v) / lambda0 records, for a unit point source at offset s,

    Z_b(s - c) e^{-2 pi i k_b.s},  Z_b(t) = sum_y H_b(y) w(y + t),  H_b = PSF e^{-2 pi i k_b.y}

and a zero-frequency (flux) term D(s - c) = sum_y PSF(y) w(y + t). Normalised by a point
source at the window centre, a scene of sources f_k at s_k (primary: f = 1, s = 0) gives

    V_b = sum_k f_k rho_b(s_k - c) e^{-2 pi i k_b.s_k} / sum_k f_k G(s_k - c),
    rho_b = Z_b / Z_b(0),  G = D / D(0).

A scalar attenuation (``models.fov_attenuation``) is the approximation rho_b = G and
c = 0. The exact rho_b differs from G per baseline (for the ami3 default window, radius
24 px, at 300 mas in F480M by ~0.1 % in amplitude and ~2e-3 rad in phase): the window
mixes neighbouring frequencies of the polychromatic splodge, whose fringe rate changes
across the band, and leaks a little of the neighbouring splodges. For a bright companion
the window centre c moves to the photocentre (dmag 3 at 300 mas: 17 mas), which raises
its apparent flux by ~0.2 %. At 1e9 photons both exceed the statistical errors.

The PSF model is polychromatic (top-hat band, ``nwave`` wavelengths), the hole envelope
an Airy pattern of the hexagon's area (as ``fov_attenuation``), fringes of every baseline
of the file at unit visibility, no wavefront errors; all maps are computed once per
geometry by FFT convolution on a sky grid and interpolated bilinearly.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy.special import j1

from ami3.instrument import RAD_PER_MAS
from ami3.modelling.window import FovWindow

MAS = RAD_PER_MAS
#: Window value below which it counts as zero when sizing the maps.
WINDOW_EPS = 1e-10


@dataclass(frozen=True)
class WindowResponse:
    """Maps on a square grid of offsets t = source - window centre (mas, east/north).

    axis : (n,) mas (both axes); rho : (npoints, n, n) complex; gain : (n, n);
    moment : (2, n, n) windowed first moment of a unit source about the window centre,
    mas, in units of the on-axis windowed flux. Offsets beyond the grid see no light.
    """

    axis: np.ndarray
    rho: np.ndarray
    gain: np.ndarray
    moment: np.ndarray
    #: windowed flux (n, n) that weights the centring when it is not ``gain`` (a fringe
    #: fit: its window places the fit, the fit gives the flux)
    centring_gain: np.ndarray | None = None
    #: (npoints,) row of ``rho`` for each point when points share maps (splodge-scale
    #: channels: one map per baseline), else None (one row per point)
    point_index: np.ndarray | None = None

    def _weights(self, dra: np.ndarray, ddec: np.ndarray):
        a, h = self.axis, self.axis[1] - self.axis[0]
        fx, fy = (np.asarray(dra, float) - a[0]) / h, (np.asarray(ddec, float) - a[0]) / h
        inside = (fx >= 0) & (fy >= 0) & (fx <= a.size - 1) & (fy <= a.size - 1)
        j0 = np.clip(np.floor(fx).astype(int), 0, a.size - 2)
        i0 = np.clip(np.floor(fy).astype(int), 0, a.size - 2)
        tx, ty = np.clip(fx - j0, 0, 1), np.clip(fy - i0, 0, 1)
        w = [(1 - tx) * (1 - ty), tx * (1 - ty), (1 - tx) * ty, tx * ty]
        idx = [(i0, j0), (i0, j0 + 1), (i0 + 1, j0), (i0 + 1, j0 + 1)]
        return [wk * inside for wk in w], idx

    def _interp(self, maps: np.ndarray, dra, ddec) -> np.ndarray:
        """Bilinear values (..., m) of maps (m, n, n) at offsets (...)."""
        w, idx = self._weights(dra, ddec)
        return sum(wk[..., None] * np.moveaxis(maps[:, i, j], 0, -1)
                   for wk, (i, j) in zip(w, idx, strict=True))

    def splodge(self, dra: np.ndarray, ddec: np.ndarray) -> np.ndarray:
        """rho_b (..., npoints) complex at offsets (...) mas from the window centre."""
        rho = self._interp(self.rho, dra, ddec)
        return rho if self.point_index is None else rho[..., self.point_index]

    def flux(self, dra: np.ndarray, ddec: np.ndarray) -> np.ndarray:
        """G (...) at offsets (...) mas from the window centre."""
        return self._interp(self.gain[None], dra, ddec)[..., 0]

    def first_moment(self, dra: np.ndarray, ddec: np.ndarray) -> np.ndarray:
        """Windowed first moment (..., 2) mas of unit sources at offsets (...)."""
        return self._interp(self.moment, dra, ddec)

    def centring_flux(self, dra: np.ndarray, ddec: np.ndarray) -> np.ndarray:
        """Windowed flux (...) that weights the centring, at offsets (...) mas."""
        maps = self.gain if self.centring_gain is None else self.centring_gain
        return self._interp(maps[None], dra, ddec)[..., 0]


@dataclass(frozen=True)
class DetectorResponse(WindowResponse):
    """A ``WindowResponse`` whose maps sit on a detector-pixel grid (``axis`` pixels, rows
    dy, columns dx), evaluated at sky offsets through ``to_pixels`` (2, 2) pixels/mas;
    ``moment`` is in sky mas."""

    to_pixels: np.ndarray = field(default_factory=lambda: np.eye(2))

    def _weights(self, dra: np.ndarray, ddec: np.ndarray):
        m = self.to_pixels
        dra, ddec = np.asarray(dra, float), np.asarray(ddec, float)
        return super()._weights(m[0, 0] * dra + m[0, 1] * ddec, m[1, 0] * dra + m[1, 1] * ddec)


@dataclass(frozen=True)
class ProductResponse:
    """An extraction's own response maps, read from its product (the ``AMI3_RESPONSE``
    table every ami3 extraction writes, ``ami3.datamodels.observables.response_table``).
    Exact at the grid's integer pixel offsets; bilinear interpolation between them adds
    up to ~1e-3 in rho (``dft``; ~4e-3 for the FFT-grid matched filters).

    offsets : (n,) pixels; rho : (nbl, n, n) complex; gain, centring_gain : (n, n);
    moment : (2, n, n) pixels; cd : (2, 2) mas/pixel; u, v : (nbl,) m of the baselines;
    smooth_px : radius (pixels) beyond which the maps vary within a pixel and the
    interpolation is unreliable (a ``fringe`` fit's reach less 1 pixel, card SMOOTHR), None:
    nowhere.
    """

    offsets: np.ndarray
    rho: np.ndarray
    gain: np.ndarray
    centring_gain: np.ndarray
    moment: np.ndarray
    cd: np.ndarray
    u: np.ndarray
    v: np.ndarray
    smooth_px: float | None = None

    @classmethod
    def from_table(cls, t) -> ProductResponse:
        """From the table (rows over dy, then dx, as written)."""
        dx = np.asarray(t["DX"], float)
        offsets = np.unique(dx)
        n = offsets.size
        nbl = np.asarray(t["RHO_RE"]).shape[1]
        rho = (np.asarray(t["RHO_RE"], float) + 1j * np.asarray(t["RHO_IM"], float)).T
        meta = t.meta
        cd = np.array([[meta["CD1_1"], meta["CD1_2"]], [meta["CD2_1"], meta["CD2_2"]]], float)
        u = np.array([meta[f"RU{b + 1:02d}"] for b in range(nbl)], float)
        v = np.array([meta[f"RV{b + 1:02d}"] for b in range(nbl)], float)
        return cls(offsets, rho.reshape(nbl, n, n), np.asarray(t["GAIN"], float).reshape(n, n),
                   np.asarray(t["CGAIN"], float).reshape(n, n),
                   np.asarray(t["MOMENT"], float).T.reshape(2, n, n), cd, u, v,
                   float(meta["SMOOTHR"]) if "SMOOTHR" in meta else None)

    @property
    def reach_mas(self) -> float:
        """Radius (mas) within which every sky offset lies on the maps (beyond it a model
        source may fall off them and see no light): the circle inside the sky image of
        the square of pixel offsets."""
        return self._sky_radius(float(np.max(np.abs(self.offsets))))

    @property
    def smooth_mas(self) -> float:
        """Radius (mas) within which the interpolated maps can be trusted."""
        return self.reach_mas if self.smooth_px is None else min(
            self.reach_mas, self._sky_radius(self.smooth_px))

    def _sky_radius(self, px: float) -> float:
        """The largest sky radius (mas) inside the sky image of a detector radius."""
        return px / float(np.max(np.hypot(*np.linalg.inv(self.cd).T)))

    def for_points(self, u: np.ndarray, v: np.ndarray, *, tol_m: float = 1e-3
                   ) -> DetectorResponse | None:
        """Maps for model points (u, v) (npoints,) m: each point's baseline, conjugated
        where the point is its mirror (V(-u) = conj V(u)); None when a point matches no
        baseline."""
        keys = []  # (baseline, mirrored) of each point
        for pu, pv in zip(u, v, strict=True):
            same = np.hypot(self.u - pu, self.v - pv) < tol_m
            mirror = np.hypot(self.u + pu, self.v + pv) < tol_m
            if same.any():
                keys.append((int(np.argmax(same)), False))
            elif mirror.any():
                keys.append((int(np.argmax(mirror)), True))
            else:
                return None
        unique = sorted(set(keys))
        rho = np.array([np.conj(self.rho[b]) if m else self.rho[b] for b, m in unique])
        index = None
        if len(unique) < len(keys):  # points sharing a baseline's maps: interpolate once
            row = {k: i for i, k in enumerate(unique)}
            index = np.array([row[k] for k in keys])
        else:
            rho = np.array([np.conj(self.rho[b]) if m else self.rho[b] for b, m in keys])
        moment = np.einsum("ij,jab->iab", self.cd, self.moment)  # pixels -> sky mas
        return DetectorResponse(self.offsets, rho, self.gain, moment, self.centring_gain,
                                index, np.linalg.inv(self.cd))


def window_profile(r: np.ndarray, window: FovWindow) -> np.ndarray:
    """Window value at radii ``r`` (mas)."""
    if window.kind == "none":
        return np.ones_like(r)
    rr = r / max(window.radius_mas, 1e-9)
    if window.kind == "supergauss":
        return np.exp(-(rr**window.order))
    if window.kind == "hanning":
        return np.where(rr < 1, np.cos(0.5 * np.pi * np.minimum(rr, 1)) ** 2, 0.0)
    if window.kind == "tophat":
        return (rr <= 1).astype(float)
    raise ValueError(f"unknown window kind {window.kind!r}; use none, supergauss, hanning, tophat")


def window_extent_mas(window: FovWindow) -> float:
    """Radius (mas) beyond which the window is zero (< ``WINDOW_EPS``)."""
    if window.kind == "supergauss":
        return window.radius_mas * (-np.log(WINDOW_EPS)) ** (1.0 / window.order)
    return window.radius_mas


def _psf(x: np.ndarray, y: np.ndarray, u: np.ndarray, v: np.ndarray, waves: np.ndarray,
         hole_m: float) -> np.ndarray:
    """Polychromatic PSF (ny, nx) at sky offsets x, y (rad) with fringes of baselines u, v."""
    n_holes = 0.5 * (1.0 + np.sqrt(1.0 + 8.0 * u.size))
    d_eq = hole_m * np.sqrt(2.0 * np.sqrt(3.0) / np.pi)
    rho = np.hypot(x[None, :], y[:, None])
    out = np.zeros_like(rho)
    for lam in waves:
        z = np.maximum(np.pi * rho * d_eq / lam, 1e-9)
        env = np.where(z < 1e-8, 1.0, (2.0 * j1(z) / z) ** 2)
        ex = np.exp(2j * np.pi * np.outer(u, x) / lam)  # (nb, nx)
        ey = np.exp(2j * np.pi * np.outer(v, y) / lam)  # (nb, ny)
        fringes = np.real(np.einsum("by,bx->yx", ey, ex))
        out += env * (n_holes + 2.0 * fringes)
    return out / waves.size


@lru_cache(maxsize=16)
def _response_cached(window: FovWindow, uv: tuple[tuple[float, float], ...], wave: float,
                     rel_band: float, nwave: int) -> WindowResponse:
    u, v = (np.array(c) for c in zip(*uv, strict=True))
    lam_min = wave * (1.0 - 0.5 * rel_band)
    bmax = float(np.max(np.hypot(u, v)))
    step = 0.2 * lam_min / bmax / MAS  # mas: H_b holds frequencies up to 2 B_max / lambda
    ext = window_extent_mas(window)
    half = int(np.ceil(2.0 * ext / step))
    axis = np.arange(-half, half + 1) * step
    x = axis * MAS
    waves = wave * (1.0 + rel_band * ((np.arange(nwave) + 0.5) / nwave - 0.5))
    psf = _psf(x, x, u, v, waves, window.hole_m)
    win = window_profile(np.hypot(axis[None, :], axis[:, None]), window)
    fw = np.fft.fft2(np.fft.ifftshift(win))

    def corr(h: np.ndarray, kernel_ft: np.ndarray = fw) -> np.ndarray:
        """sum_y h(y) k(y + t) for symmetric k (odd k: negate), t on the centre grid."""
        c = np.fft.fftshift(np.fft.ifft2(np.fft.fft2(np.fft.ifftshift(h)) * kernel_ft))
        return c[::-1, ::-1]  # conv(h, k)(-t)

    keep = slice(half - int(np.ceil(ext / step)), half + int(np.ceil(ext / step)) + 1)
    d = np.real(corr(psf))
    d0 = d[half, half]
    rho = np.empty((u.size,) + d[keep, keep].shape, complex)
    for b in range(u.size):
        hb = psf * np.exp(-2j * np.pi * (u[b] * x[None, :] + v[b] * x[:, None]) / wave)
        z = corr(hb)
        rho[b] = z[keep, keep] / z[half, half]
    moment = np.stack([-np.real(corr(psf, np.fft.fft2(np.fft.ifftshift(win * q))))
                       for q in (axis[None, :] + 0 * axis[:, None],
                                 axis[:, None] + 0 * axis[None, :])])
    return WindowResponse(axis[keep], rho, d[keep, keep] / d0, moment[:, keep, keep] / d0)


def window_response(window: FovWindow, u: np.ndarray, v: np.ndarray, wave: float,
                    band: float, *, nwave: int = 11) -> WindowResponse | None:
    """Response maps of ``window`` for the points (u, v) m at ``wave`` (band ``band``), m.

    None for no window or a fringe-fitting extractor (their envelope weighting is not a
    windowed transform).
    """
    if window.kind == "none" or window.envelope or window.radius_mas <= 0 or u.size == 0:
        return None
    uv = tuple((round(float(a), 9), round(float(b), 9)) for a, b in zip(u, v, strict=True))
    return _response_cached(window, uv, round(float(wave), 15), round(float(band / wave), 9),
                            int(nwave))


def window_centre(resp: WindowResponse, dra: np.ndarray, ddec: np.ndarray,
                  flux: np.ndarray, *, niter: int = 3) -> np.ndarray:
    """Window centre (..., 2) mas the extraction finds: the windowed photocentre of a
    unit primary at 0 and companions at (dra, ddec) (..., k) with flux ratios (..., k)."""
    flux = np.asarray(flux, float)
    c = np.zeros(flux.shape[:-1] + (2,))
    pos = np.stack(np.broadcast_arrays(np.asarray(dra, float), np.asarray(ddec, float)), -1)
    for _ in range(niter):
        t = pos - c[..., None, :]
        m = resp.first_moment(t[..., 0], t[..., 1])  # (..., k, 2)
        g = resp.centring_flux(t[..., 0], t[..., 1])
        m0 = resp.first_moment(-c[..., 0], -c[..., 1])
        g0 = resp.centring_flux(-c[..., 0], -c[..., 1])
        num = m0 + np.sum(flux[..., None] * m, axis=-2)
        den = g0 + np.sum(flux * g, axis=-1)
        c = c + num / den[..., None]
    return c
