"""OIFITS contents -> flat arrays for model fitting (one ``FitData`` per file).

Modelling reads OIFITS like a third-party tool would: through
``ami3.datamodels.oifits.read_oifits`` and the standard column names only. Every usable
(row, wavelength) cell of OI_VIS2 and OI_T3 becomes one element of a flat vector; flagged,
non-finite or zero-error cells are dropped. Closure phases are grouped by snapshot
(table, TARGET_ID, MJD) and wavelength channel so that the statistics can build each
group's closure operator from its own STA_INDEX.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ami3.errors import InputDataError
from ami3.modelling.window import FovWindow, window_from_header

log = logging.getLogger(__name__)

#: ``FovWindow.hole_m`` whose equal-area circle (x 1.05) is the 6.6 m full pupil: the
#: PSF envelope of a kernel-phase product.
FULL_PUPIL_ENVELOPE_M = 6.3
#: Header keyword (ami3 extract): F when the observables were taken at exact frequencies,
#: i.e. carry no bandwidth smearing; the model then does not smear either.
SMEAR_KEY = "AMI3SMR"
#: Header keyword (ami3): number of integrations averaged (sample size of OI_CORR).
NFRAMES_KEY = "AMI3NFRM"


@dataclass
class FitData:
    """Observables of one OIFITS file as flat arrays (SI units, radians for phases).

    Shapes: ``nv2`` V2 cells and ``ncp`` closure-phase cells.
    v2_u, v2_v : (nv2,) m; v2_wave, v2_band : (nv2,) m; v2, v2_err : (nv2,)
    cp_u1, cp_v1, cp_u2, cp_v2 : (ncp,) m; cp_wave, cp_band : (ncp,) m
    cp, cp_err : (ncp,) rad; cp_sta : (ncp, 3) int station indices;
    cp_group : (ncp,) int, one id per (snapshot, wavelength channel)
    v2_corrindx, cp_corrindx : (n,) int, 0-based index into ``corr`` or -1
    corr : (ncorr, ncorr) correlation matrix from OI_CORR, or None
    """

    name: str
    v2_u: np.ndarray
    v2_v: np.ndarray
    v2_wave: np.ndarray
    v2_band: np.ndarray
    v2: np.ndarray
    v2_err: np.ndarray
    cp_u1: np.ndarray
    cp_v1: np.ndarray
    cp_u2: np.ndarray
    cp_v2: np.ndarray
    cp_wave: np.ndarray
    cp_band: np.ndarray
    cp: np.ndarray
    cp_err: np.ndarray
    cp_sta: np.ndarray
    cp_group: np.ndarray
    v2_corrindx: np.ndarray | None = None
    cp_corrindx: np.ndarray | None = None
    corr: np.ndarray | None = None
    window: FovWindow = field(default_factory=FovWindow)
    filter_name: str = ""
    band_smeared: bool = True  # False when the extraction sampled exact frequencies
    #: integrations behind a sample covariance in OI_CORR (ami3: AMI3NFRM), if known
    nframes: int | None = None
    #: closure amplitudes (non-standard OI_Q4), (nca,) each; (nca, 3) legs; (nca, 4) sta
    ca_uv: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 2)))
    ca_wave: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ca_band: np.ndarray = field(default_factory=lambda: np.zeros(0))
    lca: np.ndarray = field(default_factory=lambda: np.zeros(0))  # log closure amplitude
    lca_err: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ca_sta: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), dtype=int))
    ca_group: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    #: the extraction's own response maps when its product has them (ami3's products do)
    response: Any = None
    #: kernel phases (KPFITS): (nkp,) rad, covariance (nkp, nkp), kernel (nkp, nkpuv) over
    #: the uv points kp_u, kp_v, kp_wave, kp_band (nkpuv,) m
    kp: np.ndarray = field(default_factory=lambda: np.zeros(0))
    kp_cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    kp_K: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    kp_u: np.ndarray = field(default_factory=lambda: np.zeros(0))
    kp_v: np.ndarray = field(default_factory=lambda: np.zeros(0))
    kp_wave: np.ndarray = field(default_factory=lambda: np.zeros(0))
    kp_band: np.ndarray = field(default_factory=lambda: np.zeros(0))
    #: wavelength (m) of the splodge-centre channel when the other channels sample the
    #: same splodges off centre (ami3 ``splodge_scales``; card AMI3CHAN), else None
    centre_wave: float | None = None

    def centre_channel(self) -> FitData:
        """The cells of the splodge-centre channel only (``self`` when not multi-scale)."""
        if self.centre_wave is None:
            return self
        near = 1e-6 * self.centre_wave
        out = self.subset(v2=np.abs(self.v2_wave - self.centre_wave) < near,
                          cp=np.abs(self.cp_wave - self.centre_wave) < near)
        ca = np.abs(self.ca_wave - self.centre_wave) < near
        for key in ("ca_uv", "ca_wave", "ca_band", "lca", "lca_err", "ca_sta", "ca_group"):
            setattr(out, key, getattr(self, key)[ca])
        out.centre_wave = None
        return out

    @property
    def nv2(self) -> int:
        """Number of squared visibilities."""
        return int(self.v2.size)

    @property
    def ncp(self) -> int:
        """Number of closure phases."""
        return int(self.cp.size)

    @property
    def nca(self) -> int:
        """Number of (log) closure amplitudes."""
        return int(self.lca.size)

    @property
    def nkp(self) -> int:
        """Number of kernel phases (0 for OIFITS data)."""
        return int(self.kp.size)

    @property
    def max_baseline(self) -> float:
        """Longest projected baseline, metres."""
        b = [np.hypot(self.v2_u, self.v2_v), np.hypot(self.cp_u1, self.cp_v1),
             np.hypot(self.cp_u2, self.cp_v2),
             np.hypot(self.cp_u1 + self.cp_u2, self.cp_v1 + self.cp_v2),
             np.hypot(self.kp_u, self.kp_v)]
        return float(max((x.max() for x in b if x.size), default=0.0))

    @property
    def min_wave(self) -> float:
        """Shortest wavelength of the V2 and CP points, metres."""
        w = np.concatenate([self.v2_wave, self.cp_wave, self.kp_wave])
        return float(w.min())

    def uv_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """All model (u, v, wave, band): V2 points, the three T3 legs, then the four
        closure-amplitude baselines, then the kernel phases' uv points,
        (nv2 + 3 ncp + 4 nca + nkpuv,).

        The third T3 leg is (-(u1 + u2), -(v1 + v2)) so that CP = arg(V1 V2 V3). A quad
        (s1, s2, s3, s4) with legs s1->s2, s2->s3, s3->s4 uses s1s2, s3s4 (numerator) and
        s1s3, s2s4 (denominator).
        """
        q = self.ca_uv
        ca = [q[:, 0], q[:, 2], q[:, 0] + q[:, 1], q[:, 1] + q[:, 2]]
        u = np.concatenate([self.v2_u, self.cp_u1, self.cp_u2, -(self.cp_u1 + self.cp_u2)]
                           + [c[:, 0] for c in ca] + [self.kp_u])
        v = np.concatenate([self.v2_v, self.cp_v1, self.cp_v2, -(self.cp_v1 + self.cp_v2)]
                           + [c[:, 1] for c in ca] + [self.kp_v])
        w = np.concatenate([self.v2_wave] + [self.cp_wave] * 3 + [self.ca_wave] * 4
                           + [self.kp_wave])
        b = np.concatenate([self.v2_band] + [self.cp_band] * 3 + [self.ca_band] * 4
                           + [self.kp_band])
        return u, v, w, b

    def subset(self, v2: np.ndarray | None = None, cp: np.ndarray | None = None) -> FitData:
        """Copy keeping only the V2 / CP cells selected by boolean masks or indices."""
        v2 = np.arange(self.nv2) if v2 is None else v2
        cp = np.arange(self.ncp) if cp is None else cp
        kw: dict[str, Any] = {"name": self.name, "corr": self.corr, "window": self.window,
                              "filter_name": self.filter_name,
                              "band_smeared": self.band_smeared, "nframes": self.nframes,
                              "response": self.response, "centre_wave": self.centre_wave}
        for key in ("v2_u", "v2_v", "v2_wave", "v2_band", "v2", "v2_err"):
            kw[key] = getattr(self, key)[v2]
        for key in ("cp_u1", "cp_v1", "cp_u2", "cp_v2", "cp_wave", "cp_band", "cp",
                    "cp_err", "cp_sta", "cp_group"):
            kw[key] = getattr(self, key)[cp]
        for key in ("ca_uv", "ca_wave", "ca_band", "lca", "lca_err", "ca_sta", "ca_group"):
            kw[key] = getattr(self, key)
        kw["v2_corrindx"] = None if self.v2_corrindx is None else self.v2_corrindx[v2]
        kw["cp_corrindx"] = None if self.cp_corrindx is None else self.cp_corrindx[cp]
        return FitData(**kw)


def _col(table: Any, name: str, nwave: int) -> np.ndarray:
    """Column as a (nrows, nwave) float array (1-D columns are broadcast)."""
    a = np.asarray(table[name], dtype=float)
    if a.ndim == 1:
        a = np.repeat(a[:, None], nwave, axis=1)
    return a


def _wave_table(oif: Any, table: Any, source: str) -> tuple[np.ndarray, np.ndarray]:
    insname = str(table.meta.get("INSNAME", "")).strip()
    waves = oif.wavelength
    key = next((k for k in waves if str(k).strip() == insname), None)
    if key is None:
        if len(waves) != 1:
            raise InputDataError(f"{source}: no OI_WAVELENGTH for INSNAME {insname!r}")
        key = next(iter(waves))
    wt = waves[key]
    return np.asarray(wt["EFF_WAVE"], dtype=float), np.asarray(wt["EFF_BAND"], dtype=float)


def _flag(table: Any, shape: tuple[int, int]) -> np.ndarray:
    if "FLAG" not in table.colnames:
        return np.zeros(shape, dtype=bool)
    f = np.asarray(table["FLAG"], dtype=bool)
    return np.broadcast_to(f.reshape(shape[0], -1), shape)


def _corrindx(table: Any, column: str, shape: tuple[int, int]) -> np.ndarray | None:
    if column not in table.colnames:
        return None
    c = np.asarray(table[column])
    start = np.where(np.ma.getmaskarray(table[column]), -1, np.ma.filled(c, 0)).astype(int)
    # CORRINDX gives the 1-based index of the row's first wavelength; channels follow.
    idx = start[:, None] - 1 + np.arange(shape[1])[None, :]
    return np.where(start[:, None] > 0, idx, -1)


def _usable(table: Any, shape: tuple[int, int], data: np.ndarray, err: np.ndarray,
            target_id: int) -> np.ndarray:
    """(nrows, nwave) bool: unflagged, finite, positive error, the wanted target."""
    ok = ~_flag(table, shape) & np.isfinite(data) & np.isfinite(err) & (err > 0)
    return ok & (np.asarray(table["TARGET_ID"]) == target_id)[:, None]


def _flatten_v2(oif: Any, source: str, target_id: int) -> dict[str, np.ndarray]:
    parts: dict[str, list[np.ndarray]] = {k: [] for k in
                                          ("u", "v", "wave", "band", "v2", "err", "ci")}
    for table in oif.vis2:
        wave, band = _wave_table(oif, table, source)
        n = len(table)
        shape = (n, wave.size)
        data, err = _col(table, "VIS2DATA", wave.size), _col(table, "VIS2ERR", wave.size)
        ok = _usable(table, shape, data, err, target_id)
        ci = _corrindx(table, "CORRINDX_VIS2DATA", shape)
        parts["u"].append(np.broadcast_to(np.asarray(table["UCOORD"], float)[:, None], shape)[ok])
        parts["v"].append(np.broadcast_to(np.asarray(table["VCOORD"], float)[:, None], shape)[ok])
        parts["wave"].append(np.broadcast_to(wave, shape)[ok])
        parts["band"].append(np.broadcast_to(band, shape)[ok])
        parts["v2"].append(data[ok])
        parts["err"].append(err[ok])
        parts["ci"].append((ci if ci is not None else np.full(shape, -1))[ok])
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in parts.items()}


def _flatten_t3(oif: Any, source: str, target_id: int) -> dict[str, np.ndarray]:
    keys = ("u1", "v1", "u2", "v2", "wave", "band", "cp", "err", "sta", "group", "ci")
    parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    next_group = 0
    for table in oif.t3:
        wave, band = _wave_table(oif, table, source)
        n = len(table)
        shape = (n, wave.size)
        cp, err = _col(table, "T3PHI", wave.size), _col(table, "T3PHIERR", wave.size)
        ok = _usable(table, shape, cp, err, target_id)
        snap_key = np.round(np.asarray(table["MJD"], float) * 86400.0, 1)
        _, snap = np.unique(snap_key, return_inverse=True)
        group = next_group + snap[:, None] * wave.size + np.arange(wave.size)[None, :]
        next_group = int(group.max()) + 1 if group.size else next_group
        ci = _corrindx(table, "CORRINDX_T3PHI", shape)
        for key, col in (("u1", "U1COORD"), ("v1", "V1COORD"), ("u2", "U2COORD"),
                         ("v2", "V2COORD")):
            parts[key].append(np.broadcast_to(np.asarray(table[col], float)[:, None], shape)[ok])
        sta = np.asarray(table["STA_INDEX"], dtype=int).reshape(n, 3)
        parts["sta"].append(np.broadcast_to(sta[:, None, :], shape + (3,))[ok])
        parts["wave"].append(np.broadcast_to(wave, shape)[ok])
        parts["band"].append(np.broadcast_to(band, shape)[ok])
        parts["cp"].append(np.deg2rad(cp[ok]))
        parts["err"].append(np.deg2rad(err[ok]))
        parts["group"].append(group[ok])
        parts["ci"].append((ci if ci is not None else np.full(shape, -1))[ok])
    out = {k: np.concatenate(v) if v else np.zeros(0) for k, v in parts.items()}
    if out["sta"].size == 0:
        out["sta"] = np.zeros((0, 3), dtype=int)
    out["group"] = out["group"].astype(int)
    return out


def _flatten_q4(oif: Any, source: str, target_id: int) -> dict[str, np.ndarray]:
    """Closure amplitudes of OI_Q4 tables as log amplitudes with errors err / amp."""
    keys = ("uv", "wave", "band", "lca", "err", "sta", "group")
    parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    next_group = 0
    for table in getattr(oif, "q4", None) or []:
        wave, band = _wave_table(oif, table, source)
        n = len(table)
        shape = (n, wave.size)
        amp, err = _col(table, "Q4AMP", wave.size), _col(table, "Q4AMPERR", wave.size)
        ok = _usable(table, shape, amp, err, target_id) & (amp > 0)
        _, snap = np.unique(np.round(np.asarray(table["MJD"], float) * 86400.0, 1),
                            return_inverse=True)
        group = next_group + snap[:, None] * wave.size + np.arange(wave.size)[None, :]
        next_group = int(group.max()) + 1 if group.size else next_group
        uv = np.stack([np.stack([np.asarray(table[f"U{k}COORD"], float),
                                 np.asarray(table[f"V{k}COORD"], float)], axis=1)
                       for k in (1, 2, 3)], axis=1)  # (n, 3, 2)
        parts["uv"].append(np.broadcast_to(uv[:, None], shape + (3, 2))[ok])
        sta = np.asarray(table["STA_INDEX"], dtype=int).reshape(n, 4)
        parts["sta"].append(np.broadcast_to(sta[:, None, :], shape + (4,))[ok])
        parts["wave"].append(np.broadcast_to(wave, shape)[ok])
        parts["band"].append(np.broadcast_to(band, shape)[ok])
        parts["lca"].append(np.log(np.where(ok, amp, 1.0))[ok])
        parts["err"].append((err / np.where(ok, amp, 1.0))[ok])
        parts["group"].append(group[ok])
    if not parts["lca"]:
        return {}
    return {k: np.concatenate(v) for k, v in parts.items()}


def _corr_matrix(oif: Any) -> np.ndarray | None:
    tables = getattr(oif, "corr", None) or []
    if not tables:
        return None
    if len(tables) > 1:
        log.warning("several OI_CORR tables; using only the first")
    t = tables[0]
    ndata = int(t.meta.get("NDATA", 0)) or int(max(np.max(t["IINDX"]), np.max(t["JINDX"])))
    c = np.eye(ndata)
    i = np.asarray(t["IINDX"], dtype=int) - 1
    j = np.asarray(t["JINDX"], dtype=int) - 1
    c[i, j] = c[j, i] = np.asarray(t["CORR"], dtype=float)
    return c


def fitdata_from_oifits(oif: Any, name: str = "", *, target_id: int | None = None,
                        fov: bool | None = None) -> FitData:
    """Flatten an ``OIFits`` object (the ``ami3.datamodels.oifits`` contract).

    Parameters
    ----------
    oif : OIFits-like object with ``primary``, ``target``, ``wavelength``, ``vis2``,
        ``t3`` and ``corr``.
    name : label used in messages and results.
    target_id : TARGET_ID to use; default the first of OI_TARGET.
    fov : model field-of-view attenuation; default: when the header records a window.
    """
    if target_id is None:
        ids = np.asarray(oif.target["TARGET_ID"]) if oif.target is not None else [1]
        target_id = int(ids[0])
        if len(ids) > 1:
            log.warning("%s: %d targets; fitting TARGET_ID %d only", name, len(ids), target_id)
    v2 = _flatten_v2(oif, name, target_id)
    t3 = _flatten_t3(oif, name, target_id)
    if v2["v2"].size == 0 and t3["cp"].size == 0:
        raise InputDataError(f"{name}: no usable OI_VIS2 or OI_T3 data")
    if t3["cp"].size == 0:
        t3["sta"] = np.zeros((0, 3), dtype=int)
    q4 = _flatten_q4(oif, name, target_id)
    ca = {} if not q4 else {"ca_uv": q4["uv"], "ca_wave": q4["wave"], "ca_band": q4["band"],
                            "lca": q4["lca"], "lca_err": q4["err"],
                            "ca_sta": q4["sta"].astype(int), "ca_group": q4["group"].astype(int)}
    corr = _corr_matrix(oif)
    window = window_from_header(getattr(oif, "primary", None)) if fov is not False else FovWindow()
    header = getattr(oif, "primary", None)
    problem = calibration_problem(header, name)
    if problem:
        log.warning("%s", problem)
    filt = str(header.get("FILTER", "")).strip() if header is not None else ""
    smeared = bool(header.get(SMEAR_KEY, True)) if header is not None else True
    nframes = header.get(NFRAMES_KEY) if header is not None else None
    from ami3.datamodels.observables import RESPONSE_EXTNAME
    from ami3.modelling.response import ProductResponse

    table = getattr(oif, "extra", {}).get(RESPONSE_EXTNAME) if fov is not False else None
    response = None
    if table is not None:
        try:
            response = ProductResponse.from_table(table)
        except (KeyError, ValueError, IndexError) as exc:
            log.warning("%s: unreadable %s table (%s); modelling the field from the "
                        "header's window cards instead",
                        name, RESPONSE_EXTNAME, exc)
    from ami3.datamodels.channels import CENTRE_CHANNEL_KEY

    centre_wave = None
    if header is not None and CENTRE_CHANNEL_KEY in header and oif.wavelength:
        waves = np.atleast_1d(np.asarray(next(iter(oif.wavelength.values()))["EFF_WAVE"], float))
        k = int(header[CENTRE_CHANNEL_KEY]) - 1
        if waves.size > 1 and 0 <= k < waves.size:
            centre_wave = float(waves[k])
    return FitData(
        name=name, v2_u=v2["u"], v2_v=v2["v"], v2_wave=v2["wave"], v2_band=v2["band"],
        v2=v2["v2"], v2_err=v2["err"], cp_u1=t3["u1"], cp_v1=t3["v1"], cp_u2=t3["u2"],
        cp_v2=t3["v2"], cp_wave=t3["wave"], cp_band=t3["band"], cp=t3["cp"],
        cp_err=t3["err"], cp_sta=t3["sta"].astype(int), cp_group=t3["group"],
        v2_corrindx=v2["ci"].astype(int) if corr is not None else None,
        cp_corrindx=t3["ci"].astype(int) if corr is not None else None,
        corr=corr, window=window, filter_name=filt, band_smeared=smeared,
        nframes=int(nframes) if nframes else None, response=response,
        centre_wave=centre_wave, **ca,
    )


def calibration_problem(header, name: str) -> str | None:
    """Why a file's observables are not calibrated: CALSTAT other than CALIBRATED, or an
    ami3 product (AMI3VER) without CALSTAT; None otherwise (other software's files)."""
    if header is None:
        return None
    calstat = str(header.get("CALSTAT", "")).strip()
    if calstat == "CALIBRATED":
        return None
    if calstat:
        reason = str(header.get("CALREASN", "")).strip()
        return (f"{name}: CALSTAT = {calstat}{f' ({reason})' if reason else ''}: fitting "
                "observables that are not calibrated; the instrument's own closure phases "
                "and visibilities bias the fit")
    if "AMI3VER" in header:
        return (f"{name}: an ami3 product without CALSTAT (not calibrated): fitting raw "
                "observables; the instrument's own closure phases and visibilities bias the fit")
    return None


def load_fitdata(path: str | os.PathLike, *, fov: bool | None = None) -> FitData:
    """Read one OIFITS file (v1 or v2), or a KPFITS kernel-phase file, into a ``FitData``."""
    from ami3.datamodels.kpfits import is_kpfits, read_kpfits
    from ami3.datamodels.oifits import read_oifits

    path = Path(path)
    if not path.is_file():
        raise InputDataError(f"{path}: no such file")
    if is_kpfits(path):
        return fitdata_from_kpfits(read_kpfits(path), name=path.name)
    return fitdata_from_oifits(read_oifits(path), name=path.name, fov=fov)


def fitdata_from_kpfits(product: Any, *, name: str = "") -> FitData:
    """``FitData`` holding only the kernel phases of a KPFITS product
    (:class:`ami3.datamodels.kpfits.KernelPhaseProduct`): its sky uv points (USKY, VSKY)
    at CWAVEL, exact frequencies (no band smearing); the extraction window (KPWRAD,
    KPWORD) attenuates a companion's flux by the scalar ``fov_attenuation``, with the
    full pupil's PSF as the envelope (:data:`FULL_PUPIL_ENVELOPE_M`)."""
    name = name or product.filename
    h = product.header
    window = FovWindow()
    if float(h.get("KPWRAD", 0.0)) > 0:  # the companion is seen through the window (scalar)
        window = FovWindow("supergauss", float(h["KPWRAD"]), float(h.get("KPWORD", 4.0)),
                           hole_m=FULL_PUPIL_ENVELOPE_M)
    if product.uv_sky is None:
        raise InputDataError(f"{name}: KPFITS UV-PLANE has no USKY/VSKY (sky baselines)")
    z0, z2 = np.zeros(0), np.zeros((0, 3), dtype=int)
    n = len(product.uv_sky)
    return FitData(
        name=name, v2_u=z0, v2_v=z0, v2_wave=z0, v2_band=z0, v2=z0, v2_err=z0,
        cp_u1=z0, cp_v1=z0, cp_u2=z0, cp_v2=z0, cp_wave=z0, cp_band=z0, cp=z0, cp_err=z0,
        cp_sta=z2, cp_group=np.zeros(0, dtype=int), filter_name=product.filter,
        band_smeared=False, window=window, kp=np.asarray(product.kp, float),
        kp_cov=np.asarray(product.cov, float), kp_K=np.asarray(product.K, float),
        kp_u=product.uv_sky[:, 0].copy(), kp_v=product.uv_sky[:, 1].copy(),
        kp_wave=np.full(n, product.wavelength), kp_band=np.full(n, product.bandwidth))
