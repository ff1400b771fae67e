"""Kernel phase (Martinache 2010): a discrete pupil model, its phase-transfer matrix and
the kernel (left null space) by SVD.

Model: the pupil is a square grid of grey sub-apertures of pitch ``pitch`` (metres, the
detector frame of :mod:`ami3.instrument.clearp`), each with its CLEARP transmission. Every
pair (m, n) of sub-apertures gives the baseline ``x_n - x_m``, an integer multiple of the
pitch; pairs with the same baseline (redundancy) are merged into one uv point, kept in
the half plane (j > 0, or j = 0 and i > 0 for the lattice index (i, j)). To first order the
Fourier phase at uv point u is ``Phi_u = (A phi)_u`` with ``phi`` the sub-aperture phases
and ``A[u, m] = sum over pairs (m, n) of u of w_mn / R_u``, ``A[u, n] = -...`` (weights
``w_mn = t_m t_n``, ``R_u`` their sum: the redundancy). The sign matches the simulator's
convention (a piston phi_n on n gives the phase phi_m - phi_n at +(x_n - x_m) / lambda).
The kernel ``K`` (n_kp, n_uv) spans the left null space of A: ``K A = 0``, rows
orthonormal.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ami3 import __version__
from ami3.instrument import PIXEL_SCALE_MAS, RAD_PER_MAS, get_filter
from ami3.instrument.clearp import PUPIL_RADIUS_M, clearp_coverage

__all__ = [
    "KernelModel", "build_kernel", "discrete_pupil", "kernel_cache_dir", "load_or_build_kernel",
    "phase_transfer",
]

log = logging.getLogger(__name__)

#: Sub-apertures transmitting less than this fraction are left out of the model.
MIN_TRANSMISSION = 0.5
#: Cache format; bump when the model changes meaning.
CACHE_FORMAT = 1


def discrete_pupil(pitch: float = 0.3, *, undersize: float = 1.0,
                   min_transmission: float = MIN_TRANSMISSION) -> tuple[np.ndarray, np.ndarray]:
    """Grey sub-apertures of the CLEARP pupil in the detector frame.

    Parameters
    ----------
    pitch : float
        Grid spacing, metres.
    undersize : float
        Keep only sub-apertures within ``undersize`` x the pupil's outer radius
        (:data:`ami3.instrument.clearp.PUPIL_RADIUS_M`).

    Returns
    -------
    xy : (n_sub, 2) float, metres
        Sub-aperture centres (x, y), detector frame (the point reflection of V2-V3).
    transmission : (n_sub,) float
        Transmitted fraction of each sub-aperture's square cell.
    """
    n = 2 * int(np.ceil(PUPIL_RADIUS_M / pitch)) + 1  # odd: a cell centred on the pupil centre
    cov = clearp_coverage(n, pitch, supersample=8)
    c = (np.arange(n) - (n - 1) / 2.0) * pitch
    xx, yy = np.meshgrid(-c, -c)  # V2-V3 cell (i, j) -> detector (-x, -y)
    keep = (cov >= min_transmission) & (np.hypot(xx, yy) <= undersize * PUPIL_RADIUS_M)
    return np.stack([xx[keep], yy[keep]], axis=1), cov[keep]


def phase_transfer(xy: np.ndarray, transmission: np.ndarray,
                   pitch: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The uv points, their redundancy and the phase-transfer matrix of a grid pupil.

    Returns
    -------
    uv_index : (n_uv, 2) int
        Lattice index (i, j) of each uv point: baseline ``(i, j) * pitch`` metres.
    redundancy : (n_uv,) float
        Sum of ``t_m t_n`` over the pairs of each uv point.
    A : (n_uv, n_sub) float
        Phase-transfer matrix (module docstring), rows normalised by the redundancy.
    """
    ij = np.rint(xy / pitch).astype(int)
    m, n = np.triu_indices(len(xy), k=1)
    d = ij[n] - ij[m]
    flip = (d[:, 1] < 0) | ((d[:, 1] == 0) & (d[:, 0] < 0))
    d[flip] *= -1
    m, n = np.where(flip, n, m), np.where(flip, m, n)
    w = transmission[m] * transmission[n]
    uv_index, row = np.unique(d, axis=0, return_inverse=True)
    row = row.ravel()
    red = np.bincount(row, weights=w, minlength=len(uv_index))
    a = np.zeros((len(uv_index), len(xy)))
    np.add.at(a, (row, m), w)
    np.add.at(a, (row, n), -w)
    return uv_index, red, a / red[:, None]


@dataclass(frozen=True)
class KernelModel:
    """A discrete pupil model with its kernel.

    Attributes
    ----------
    xy, transmission : (n_sub, 2), (n_sub,) float
        Sub-aperture centres (metres, detector frame) and transmissions.
    uv_index : (n_uv, 2) int
        Lattice index of each uv point; ``uv`` = uv_index * pitch metres.
    redundancy : (n_uv,) float
    A : (n_uv, n_sub) float
        Phase-transfer matrix.
    K : (n_kp, n_uv) float
        Kernel, orthonormal rows, ``K @ A ~ 0``.
    pitch : float
        Grid spacing, metres.
    provenance : dict
        How the model was built (parameters, ami3 version, hash).
    """

    xy: np.ndarray
    transmission: np.ndarray
    uv_index: np.ndarray
    redundancy: np.ndarray
    A: np.ndarray
    K: np.ndarray
    pitch: float
    provenance: dict

    @property
    def uv(self) -> np.ndarray:
        """Baselines (n_uv, 2) metres (u, v) in the detector frame."""
        return self.uv_index * self.pitch

    @property
    def n_kp(self) -> int:
        """Number of kernel phases (rows of the kernel matrix K)."""
        return self.K.shape[0]


def _nyquist_keep(uv_index: np.ndarray, pitch: float, wl_min: float,
                  pixel_scale_mas: tuple[float, float], margin: float) -> np.ndarray:
    """Mask (n_uv,) of uv points below ``margin`` x the pixel Nyquist frequency at wl_min."""
    mas = RAD_PER_MAS
    fx = np.abs(uv_index[:, 0]) * pitch / wl_min * pixel_scale_mas[0] * mas
    fy = np.abs(uv_index[:, 1]) * pitch / wl_min * pixel_scale_mas[1] * mas
    return (fx < 0.5 * margin) & (fy < 0.5 * margin)


def build_kernel(filter_name: str, *, pitch: float = 0.3, undersize: float = 1.0,
                 nyquist_margin: float = 0.95, min_redundancy: float = 0.03,
                 pixel_scale_mas: tuple[float, float] = PIXEL_SCALE_MAS) -> KernelModel:
    """The kernel of the CLEARP model for ``filter_name``.

    uv points whose frequency at the band's shortest wavelength exceeds
    ``nyquist_margin`` x the pixel Nyquist frequency (they alias) or whose redundancy is
    below ``min_redundancy`` are dropped before the SVD (dropping rows of A keeps the
    remaining kernel exact). ``min_redundancy`` is a fraction of the largest redundancy:
    the rarest baselines carry so little power that their phases wrap at modest photon
    counts, and every kernel phase mixing them would inherit the wraps.
    """
    filt = get_filter(filter_name)
    xy, t = discrete_pupil(pitch, undersize=undersize)
    uv_index, red, a = phase_transfer(xy, t, pitch)
    keep = _nyquist_keep(uv_index, pitch, filt.wl_min, pixel_scale_mas, nyquist_margin)
    keep &= red >= min_redundancy * red.max()
    uv_index, red, a = uv_index[keep], red[keep], a[keep]
    from ami3.threads import cpu_threads

    with cpu_threads(1):  # one BLAS thread: several spin against each other on shared CPUs
        u, s, _ = np.linalg.svd(a, full_matrices=True)
    rank = int(np.sum(s > s.max() * 1e-10))
    kmat = np.ascontiguousarray(u[:, rank:].T)
    prov = {"filter": filt.name, "pupil": "CLEARP", "pitch_m": pitch, "undersize": undersize,
            "nyquist_margin": nyquist_margin, "min_redundancy": min_redundancy,
            "pixel_scale_mas": list(pixel_scale_mas), "ami3": __version__,
            "format": CACHE_FORMAT, "n_sub": int(len(xy)), "n_uv": int(len(uv_index)),
            "n_kp": int(kmat.shape[0])}
    prov["hash"] = hashlib.sha256(a.tobytes() + kmat.tobytes()).hexdigest()[:16]
    return KernelModel(xy, t, uv_index, red, a, kmat, pitch, prov)


def kernel_cache_dir() -> Path:
    """``$AMI3_CACHE/kernel`` (default ``~/.cache/ami3/kernel``)."""
    root = os.environ.get("AMI3_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "ami3")
    return Path(root) / "kernel"


def _cache_key(filter_name: str, **params) -> str:
    spec = json.dumps({"filter": filter_name.upper(), "pupil": "CLEARP", "format": CACHE_FORMAT,
                       "ami3": __version__, **params}, sort_keys=True)
    return hashlib.sha256(spec.encode()).hexdigest()[:16]


def load_or_build_kernel(filter_name: str, *, cache: bool = True, **params) -> KernelModel:
    """:func:`build_kernel`, saved once per filter, pupil and parameters and reused.

    The cache file (``kernel_cache_dir()/CLEARP_<filter>_<key>.npz``) holds the model and
    its provenance (JSON); a file that cannot be read is rebuilt. Writes are atomic.
    """
    key = _cache_key(filter_name, **params)
    path = kernel_cache_dir() / f"CLEARP_{filter_name.upper()}_{key}.npz"
    if cache and path.exists():
        try:
            with np.load(path) as z:
                prov = json.loads(str(z["provenance"]))
                return KernelModel(z["xy"], z["transmission"], z["uv_index"], z["redundancy"],
                                   z["A"], z["K"], float(z["pitch"]), prov)
        except (OSError, KeyError, ValueError) as exc:
            log.warning("kernel cache %s unreadable (%s); rebuilding", path, exc)
    model = build_kernel(filter_name, **params)
    if cache:
        _save(path, model)
    return model


def _save(path: Path, model: KernelModel) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
        with open(tmp, "wb") as fh:
            np.savez(fh, xy=model.xy, transmission=model.transmission, uv_index=model.uv_index,
                     redundancy=model.redundancy, A=model.A, K=model.K, pitch=model.pitch,
                     provenance=json.dumps(model.provenance))
        os.replace(tmp, path)
    except OSError as exc:  # a read-only cache is not an error: the model is rebuilt
        log.warning("kernel cache %s not written (%s)", path, exc)
