"""Kernel-phase products in the KPFITS convention (Kammerer et al. 2023; jwst-kpi).

Layout (one wavelength; after frame averaging one frame):

========== ====== =================================================================
PRIMARY    header CONTENT = 'KPFITS1', FILTER, PUPIL, PA_APER, KPCALIB (T calibrated)
APERTURE   table  XXC, YYC (m, detector frame), TRM (transmission)
UV-PLANE   table  UUC, VVC (m, detector frame), RED (redundancy), USKY, VSKY (m, east
                  and north on the sky; ami3's addition)
KER-MAT    image  (n_kp, n_uv) kernel
BLM-MAT    image  (n_uv, n_sub) phase-transfer matrix
KP-DATA    image  (n_frames, 1, n_kp) kernel phases, rad
KP-SIGM    image  (n_frames, 1, n_kp) their errors, rad
KP-COV     image  (n_frames, 1, n_kp, n_kp) their covariance, rad^2
CWAVEL     table  CWAVEL, BWIDTH (m)
DETPA      table  DETPA (deg per frame): the aperture position angle
CVIS-DATA  image  (2, n_frames, 1, n_uv) real and imaginary mean Fourier transform
========== ====== =================================================================
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from astropy.io import fits
from astropy.table import Table

from ami3.datamodels.io import atomic_write_hdulist
from ami3.errors import InputDataError

__all__ = ["CONTENT", "KernelPhaseProduct", "is_kpfits", "read_kpfits"]

CONTENT = "KPFITS1"


@dataclass
class KernelPhaseProduct:
    """Kernel phases of one exposure (or calibrated), with their model.

    Attributes
    ----------
    kp : (n_kp,) float, rad; cov : (n_kp, n_kp) float, rad^2
    K : (n_kp, n_uv) float; A : (n_uv, n_sub) float
    uv : (n_uv, 2) float, m; redundancy : (n_uv,) float
    xy : (n_sub, 2) float, m; transmission : (n_sub,) float
    wavelength, bandwidth : float, m
    pa_aper : float, deg
    cvis : (n_uv,) complex, the mean re-centred Fourier transform
    uv_sky : (n_uv, 2) float, m, or None: the baselines on the sky (u east, v north)
    header : primary header (FILTER, PUPIL, provenance, ...)
    filename : name of the input it came from
    """

    kp: np.ndarray
    cov: np.ndarray
    K: np.ndarray
    A: np.ndarray
    uv: np.ndarray
    redundancy: np.ndarray
    xy: np.ndarray
    transmission: np.ndarray
    wavelength: float
    bandwidth: float
    pa_aper: float
    cvis: np.ndarray
    header: fits.Header = field(default_factory=fits.Header)
    filename: str = ""
    uv_sky: np.ndarray | None = None

    @property
    def sigma(self) -> np.ndarray:
        """(nkp,) 1-sigma errors of the kernel phases, rad (the covariance's diagonal)."""
        return np.sqrt(np.diag(self.cov))

    @property
    def filter(self) -> str:
        """The NIRISS filter name (FILTER card)."""
        return str(self.header.get("FILTER", "")).strip()

    @property
    def calibrated(self) -> bool:
        """True for a product calibrated by calibrator kernel phases (KPCALIB)."""
        return bool(self.header.get("KPCALIB", False))

    def replace(self, **changes) -> "KernelPhaseProduct":
        """A copy with ``changes`` applied (dataclasses.replace)."""
        return replace(self, **changes)

    def to_hdulist(self) -> fits.HDUList:
        """The KPFITS HDUs: APERTURE, UV-PLANE, KER-MAT, BLM-MAT, KP-DATA, KP-SIGM, KP-COV,
        CWAVEL, DETPA, CVIS-DATA."""
        ph = self.header.copy()
        ph["CONTENT"] = (CONTENT, "kernel-phase FITS (Kammerer et al. 2023)")
        ph["PA_APER"] = (float(self.pa_aper), "[deg] aperture position angle")
        ph["KPCALIB"] = (self.calibrated, "calibrated by calibrator kernel phases")
        hdus = [fits.PrimaryHDU(header=ph)]
        hdus.append(_table("APERTURE", XXC=self.xy[:, 0], YYC=self.xy[:, 1],
                           TRM=self.transmission))
        sky = {} if self.uv_sky is None else {"USKY": self.uv_sky[:, 0],
                                               "VSKY": self.uv_sky[:, 1]}
        hdus.append(_table("UV-PLANE", UUC=self.uv[:, 0], VVC=self.uv[:, 1],
                           RED=self.redundancy, **sky))
        hdus.append(fits.ImageHDU(self.K, name="KER-MAT"))
        hdus.append(fits.ImageHDU(self.A, name="BLM-MAT"))
        hdus.append(fits.ImageHDU(self.kp[None, None, :], name="KP-DATA"))
        hdus.append(fits.ImageHDU(self.sigma[None, None, :], name="KP-SIGM"))
        hdus.append(fits.ImageHDU(self.cov[None, None, :, :], name="KP-COV"))
        hdus.append(_table("CWAVEL", CWAVEL=[self.wavelength], BWIDTH=[self.bandwidth]))
        hdus.append(_table("DETPA", DETPA=[self.pa_aper]))
        cv = np.stack([self.cvis.real, self.cvis.imag])[:, None, None, :]
        hdus.append(fits.ImageHDU(cv, name="CVIS-DATA"))
        return fits.HDUList(hdus)

    def write(self, path: str | os.PathLike, overwrite: bool = False) -> Path:
        """Write the product atomically to ``path``; returns the path."""
        return atomic_write_hdulist(self.to_hdulist(), path, overwrite=overwrite)


def _table(name: str, **cols) -> fits.BinTableHDU:
    return fits.BinTableHDU(Table({k: np.asarray(v, float) for k, v in cols.items()}), name=name)


def is_kpfits(path: str | os.PathLike) -> bool:
    """True when ``path``'s primary header says CONTENT = 'KPFITS1'."""
    try:
        return str(fits.getheader(path).get("CONTENT", "")).strip() == CONTENT
    except (OSError, ValueError):
        return False


def read_kpfits(path: str | os.PathLike) -> KernelPhaseProduct:
    """Read a KPFITS file (the last frame of KP-DATA/KP-COV); InputDataError naming it."""
    path = Path(path)
    try:
        with fits.open(path) as hdul:
            ph = hdul[0].header.copy()
            if str(ph.get("CONTENT", "")).strip() != CONTENT:
                raise InputDataError(f"{path}: not a KPFITS file (CONTENT is "
                                     f"{ph.get('CONTENT', 'absent')!r})")
            ap, uvp = hdul["APERTURE"].data, hdul["UV-PLANE"].data
            cw = hdul["CWAVEL"].data
            cv = np.asarray(hdul["CVIS-DATA"].data, float)
            return KernelPhaseProduct(
                kp=np.asarray(hdul["KP-DATA"].data, float)[-1, 0],
                cov=np.asarray(hdul["KP-COV"].data, float)[-1, 0],
                K=np.asarray(hdul["KER-MAT"].data, float),
                A=np.asarray(hdul["BLM-MAT"].data, float),
                uv=np.stack([uvp["UUC"], uvp["VVC"]], axis=1).astype(float),
                redundancy=np.asarray(uvp["RED"], float),
                xy=np.stack([ap["XXC"], ap["YYC"]], axis=1).astype(float),
                transmission=np.asarray(ap["TRM"], float),
                wavelength=float(cw["CWAVEL"][0]), bandwidth=float(cw["BWIDTH"][0]),
                pa_aper=float(hdul["DETPA"].data["DETPA"][-1]),
                cvis=cv[0, -1, 0] + 1j * cv[1, -1, 0], header=ph, filename=path.name,
                uv_sky=np.stack([uvp["USKY"], uvp["VSKY"]], axis=1).astype(float)
                if "USKY" in uvp.columns.names else None)
    except (OSError, KeyError, IndexError, TypeError) as exc:
        raise InputDataError(f"{path}: unreadable KPFITS product ({exc})") from None
