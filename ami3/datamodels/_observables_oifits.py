"""OIFITS conversion of RawObservables (rawoi) and MeanObservables (oi); see observables.py."""

from __future__ import annotations

import re

import numpy as np
from astropy.io import fits
from astropy.table import Table

from ami3.datamodels.observation import RESPONSE_EXTNAME, ObservationInfo
from ami3.datamodels.oifits import (
    ObsContext,
    OIFits,
    make_array_table,
    make_corr_table,
    make_extra_table,
    make_q4_table,
    make_t3_table,
    make_target_table,
    make_vis2_table,
    make_vis_table,
    make_wavelength_table,
    primary_header,
)
from ami3.instrument import HOLE_FLAT_TO_FLAT_M, PIXEL_SCALE_MAS
from ami3.instrument.mask import baseline_pairs, closure_quads, closure_triangles

CORRNAME = "AMI3_CP"
_SKIP = re.compile(r"^(SIMPLE|BITPIX|NAXIS\d*|EXTEND|PCOUNT|GCOUNT|XTENSION|CHECKSUM|DATASUM"
                   r"|EXTNAME|BSCALE|BZERO|COMMENT|HISTORY|)$")
_FRAME_UNITS = {"MJD": "d", "DX": "pix", "DY": "pix"}


def _hole_positions(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Sky positions (7, 2) m of the holes, hole 0 at the origin, from the 21 (u, v)."""
    pairs = baseline_pairs(7)
    pos = np.zeros((7, 2))
    for b, (m, n) in enumerate(pairs):
        if m == 0:
            pos[n] = (u[b], v[b])
    return pos


def _geometry(u: np.ndarray, v: np.ndarray):
    pos = _hole_positions(u, v)
    tri = np.array(closure_triangles(7))
    quad = np.array(closure_quads(7))
    uv_bl = np.column_stack([u, v])
    uv_t3 = np.stack([pos[tri[:, 1]] - pos[tri[:, 0]], pos[tri[:, 2]] - pos[tri[:, 1]]], axis=1)
    uv_q4 = np.stack([pos[quad[:, k + 1]] - pos[quad[:, k]] for k in range(3)], axis=1)
    sta = (np.array(baseline_pairs(7)) + 1, tri + 1, quad + 1)
    return pos, (uv_bl, uv_t3, uv_q4), sta


def _primary(product, mjd_end: float) -> fits.Header:
    info = product.info
    h = primary_header(object=info.target or "UNKNOWN", date_obs=info.date_obs or "2000-01-01",
                       mjd_obs=info.mjd, mjd_end=mjd_end, insmode=f"NRM_{info.filter}",
                       prog_id=info.program or "UNKNOWN",
                       ra_deg=None if not np.isfinite(info.ra) else info.ra,
                       dec_deg=None if not np.isfinite(info.dec) else info.dec)
    for card in product.header.cards:
        if not _SKIP.match(card.keyword) and card.keyword not in h:
            h.append(card)
    if info.filter:  # AMICAL's OIFITS loader reads the filter from FILT
        h["FILT"] = (str(info.filter), "filter (as FILTER), for OIFITS readers")
    h["AMI3PAAP"] = (float(info.pa_aper), "[deg] aperture PA used for u, v")
    h["AMI3PSCX"] = (float(info.pixel_scale[0]), "[mas/pix] x pixel scale")
    h["AMI3PSCY"] = (float(info.pixel_scale[1]), "[mas/pix] y pixel scale")
    h["AMI3INTT"] = (float(info.int_time), "[s] integration time")
    h["AMI3PSF"] = (bool(info.is_psf), "calibrator (IS_PSF)")
    return h


def _common(product, mjd, int_time, mjd_end):
    info = product.info
    insname = f"NIRISS_{info.filter or 'UNKNOWN'}"
    pos, uvs, sta = _geometry(np.asarray(product.u), np.asarray(product.v))
    fov_arcsec = float(product.header.get("AMI3WRAD", 0.0)) / 1000.0
    hole_m = float(product.header.get("AMI3HOLE", HOLE_FLAT_TO_FLAT_M))
    array = make_array_table(pos, diameter_m=hole_m, fov_arcsec=fov_arcsec)
    target = make_target_table(info.target or "UNKNOWN", info.ra if np.isfinite(info.ra) else 0.0,
                               info.dec if np.isfinite(info.dec) else 0.0,
                               category="CAL" if info.is_psf else "SCI")
    wave = {insname: make_wavelength_table(insname, [product.wavelength], [product.bandwidth])}
    ctx = ObsContext(date_obs=info.date_obs or "2000-01-01", insname=insname, mjd=mjd,
                     int_time_s=int_time)
    oi = OIFits(primary=_primary(product, mjd_end), target=target, array=array,
                wavelength=wave, filename=product.filename)
    return oi, ctx, uvs, sta


def _sem_rows(x: np.ndarray) -> np.ndarray:
    """Per-integration error: the frame-to-frame standard deviation, repeated."""
    x = np.asarray(x, dtype=float)
    s = np.std(x, axis=0, ddof=1) if x.shape[0] > 1 else np.full(x.shape[1:], np.nan)
    return np.broadcast_to(s, x.shape)


def _phase_scatter(z: np.ndarray) -> np.ndarray:
    ref = np.angle(z.mean(axis=0))
    d = np.angle(z * np.exp(-1j * ref))
    return np.rad2deg(_sem_rows(d))


def raw_to_oifits(raw) -> OIFits:
    """Multi-integration OIFITS of a RawObservables."""
    mjd = np.asarray(raw.frames["MJD"], dtype=float)
    oi, ctx, (uv_bl, uv_t3, uv_q4), (s_bl, s_t3, s_q4) = _common(
        raw, mjd, raw.info.int_time, float(np.nanmax(mjd)) if mjd.size else raw.info.mjd)
    flag = ~np.asarray(raw.frames["USABLE"], dtype=bool)
    amp = np.abs(raw.vis)
    oi.vis.append(make_vis_table(amp, _sem_rows(amp), np.rad2deg(np.angle(raw.vis)),
                                 _phase_scatter(raw.vis), uv_m=uv_bl, sta_index=s_bl, ctx=ctx,
                                 flag=np.repeat(flag[:, None], amp.shape[1], axis=1)))
    oi.vis2.append(make_vis2_table(raw.v2, _sem_rows(raw.v2), uv_m=uv_bl, sta_index=s_bl,
                                   ctx=ctx, flag=np.repeat(flag[:, None], amp.shape[1], axis=1)))
    t3amp = np.abs(raw.bispectrum)
    oi.t3.append(make_t3_table(t3amp, _sem_rows(t3amp), raw.cp, _phase_scatter(raw.bispectrum),
                               uv_m=uv_t3, sta_index=s_t3, ctx=ctx,
                               flag=np.repeat(flag[:, None], t3amp.shape[1], axis=1)))
    oi.q4.append(make_q4_table(raw.ca, _sem_rows(raw.ca), uv_m=uv_q4, sta_index=s_q4, ctx=ctx,
                               flag=np.repeat(flag[:, None], raw.ca.shape[1], axis=1)))
    cols = {name: np.asarray(raw.frames[name]) for name in raw.frames.colnames}
    cols["V2BIAS"] = np.asarray(raw.v2_bias, dtype=float)
    oi.extra["AMI3_FRAMES"] = make_extra_table(
        "AMI3_FRAMES", cols, units={k: v for k, v in _FRAME_UNITS.items() if k in cols},
        comment="ami3 per-integration metrics of the extract step")
    _put_response(oi, raw.response)
    return oi


def _put_response(oi: OIFits, response) -> None:
    if response is not None:
        oi.extra[RESPONSE_EXTNAME] = response


def _get_response(oi: OIFits):
    tab = oi.extra.get(RESPONSE_EXTNAME)
    return None if tab is None else Table(tab, copy=True)


def _first(tables: list[Table], what: str, filename) -> Table:
    if not tables:
        from ami3.errors import InputDataError

        raise InputDataError(f"{filename or 'OIFITS'}: no {what} table")
    return tables[0]


def _info_from(oi: OIFits):
    h = oi.primary
    insname = next(iter(oi.wavelength))
    return ObservationInfo(
        target=str(h.get("OBJECT", "")), ra=float(h.get("RA", np.nan)),
        dec=float(h.get("DEC", np.nan)), mjd=float(h.get("MJD-OBS", np.nan)),
        int_time=float(h.get("AMI3INTT", 0.0)), filter=insname.replace("NIRISS_", ""),
        is_psf=bool(h.get("AMI3PSF", False)), pa_aper=float(h.get("AMI3PAAP", 0.0)),
        pixel_scale=(float(h.get("AMI3PSCX", PIXEL_SCALE_MAS[0])),
                     float(h.get("AMI3PSCY", PIXEL_SCALE_MAS[1]))),
        date_obs=str(h.get("DATE-OBS", "")), program=str(h.get("PROG_ID", "")))


def _wave(oi: OIFits) -> tuple[float, float]:
    w = next(iter(oi.wavelength.values()))
    return float(w["EFF_WAVE"][0]), float(w["EFF_BAND"][0])


def _col(tab: Table, name: str, nobs: int) -> np.ndarray:
    return np.asarray(tab[name], dtype=float)[:, 0].reshape(-1, nobs)


def raw_from_oifits(cls, oi: OIFits):
    """RawObservables from a rawoi OIFits."""
    vis_t, v2_t = _first(oi.vis, "OI_VIS", oi.filename), _first(oi.vis2, "OI_VIS2", oi.filename)
    t3_t, q4_t = _first(oi.t3, "OI_T3", oi.filename), _first(oi.q4, "OI_Q4", oi.filename)
    frames = oi.extra.get("AMI3_FRAMES")
    if frames is None:
        from ami3.errors import InputDataError

        raise InputDataError(f"{oi.filename or 'OIFITS'}: no AMI3_FRAMES table; not a rawoi")
    frames = Table(frames, copy=True)
    bias = np.asarray(frames["V2BIAS"], dtype=float) if "V2BIAS" in frames.colnames else \
        np.zeros(len(frames))
    if "V2BIAS" in frames.colnames:
        frames.remove_column("V2BIAS")
    frames["USABLE"] = np.asarray(frames["USABLE"], dtype=bool)
    vis = _col(vis_t, "VISAMP", 21) * np.exp(1j * np.deg2rad(_col(vis_t, "VISPHI", 21)))
    bis = _col(t3_t, "T3AMP", 35) * np.exp(1j * np.deg2rad(_col(t3_t, "T3PHI", 35)))
    wl, bw = _wave(oi)
    return cls(vis=vis, v2=_col(v2_t, "VIS2DATA", 21), v2_bias=bias, bispectrum=bis,
               cp=_col(t3_t, "T3PHI", 35), ca=_col(q4_t, "Q4AMP", 35), frames=frames,
               u=np.asarray(vis_t["UCOORD"][:21], dtype=float),
               v=np.asarray(vis_t["VCOORD"][:21], dtype=float), wavelength=wl, bandwidth=bw,
               info=_info_from(oi), header=oi.primary.copy(), filename=oi.filename or "",
               response=_get_response(oi))


def mean_to_oifits(mean) -> OIFits:
    """Per-exposure OIFITS v2 of a MeanObservables."""
    info = mean.info
    oi, ctx, (uv_bl, uv_t3, uv_q4), (s_bl, s_t3, s_q4) = _common(
        mean, info.mjd, info.int_time * max(int(mean.n_frames), 1), info.mjd)
    oi.vis.append(make_vis_table(mean.vis_amp, mean.vis_amp_err, mean.vis_phi, mean.vis_phi_err,
                                 uv_m=uv_bl, sta_index=s_bl, ctx=ctx))
    oi.vis2.append(make_vis2_table(mean.v2, mean.v2_err, uv_m=uv_bl, sta_index=s_bl, ctx=ctx))
    cov = np.asarray(mean.cp_cov, dtype=float)
    has_corr = bool(np.all(np.isfinite(cov)) and np.all(np.diag(cov) > 0))
    oi.t3.append(make_t3_table(mean.t3amp, mean.t3amp_err, mean.cp, mean.cp_err, uv_m=uv_t3,
                               sta_index=s_t3, ctx=ctx,
                               corrname=CORRNAME if has_corr else None,
                               corrindx={"T3PHI": np.arange(1, 36)} if has_corr else None))
    oi.q4.append(make_q4_table(mean.ca, mean.ca_err, uv_m=uv_q4, sta_index=s_q4, ctx=ctx))
    if has_corr:
        oi.corr.append(make_corr_table(CORRNAME, cov))
    _put_response(oi, mean.response)
    return oi


def mean_from_oifits(cls, oi: OIFits):
    """MeanObservables from an oi OIFits."""
    from ami3.datamodels.oifits import covariance_from_corr

    vis_t, v2_t = _first(oi.vis, "OI_VIS", oi.filename), _first(oi.vis2, "OI_VIS2", oi.filename)
    t3_t, q4_t = _first(oi.t3, "OI_T3", oi.filename), _first(oi.q4, "OI_Q4", oi.filename)

    def c(tab, name):
        return np.asarray(tab[name], dtype=float)[:, 0]

    cp_err = c(t3_t, "T3PHIERR")
    corr = [t for t in oi.corr if t.meta.get("CORRNAME") == t3_t.meta.get("CORRNAME")]
    if corr and "CORRINDX_T3PHI" in t3_t.colnames:
        cov = covariance_from_corr(corr[0], cp_err, int(t3_t["CORRINDX_T3PHI"][0]))
    else:
        cov = np.diag(cp_err**2)
    wl, bw = _wave(oi)
    return cls(vis_amp=c(vis_t, "VISAMP"), vis_amp_err=c(vis_t, "VISAMPERR"),
               vis_phi=c(vis_t, "VISPHI"), vis_phi_err=c(vis_t, "VISPHIERR"),
               v2=c(v2_t, "VIS2DATA"), v2_err=c(v2_t, "VIS2ERR"), t3amp=c(t3_t, "T3AMP"),
               t3amp_err=c(t3_t, "T3AMPERR"), cp=c(t3_t, "T3PHI"), cp_err=cp_err, cp_cov=cov,
               ca=c(q4_t, "Q4AMP"), ca_err=c(q4_t, "Q4AMPERR"),
               n_frames=int(oi.primary.get("AMI3NFRM", 0)),
               u=np.asarray(vis_t["UCOORD"], dtype=float),
               v=np.asarray(vis_t["VCOORD"], dtype=float),
               wavelength=wl, bandwidth=bw, info=_info_from(oi), header=oi.primary.copy(),
               filename=oi.filename or "", response=_get_response(oi))
