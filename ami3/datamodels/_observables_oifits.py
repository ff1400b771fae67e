"""OIFITS conversion of RawObservables (rawoi) and MeanObservables (oi); see observables.py."""

from __future__ import annotations

import re

import numpy as np
from astropy.io import fits
from astropy.table import Table

from ami3.datamodels.channels import CENTRE_CHANNEL_KEY, centre_index, channel_list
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
    if product.side_channels:
        h[CENTRE_CHANNEL_KEY] = (centre_index(product) + 1, "channel of the splodge centres")
    elif CENTRE_CHANNEL_KEY in h:
        del h[CENTRE_CHANNEL_KEY]
    return h


def _stack(chans: list, get) -> np.ndarray:
    """``get(channel)`` of every channel stacked on a last (wavelength) axis."""
    return np.stack([np.asarray(get(c)) for c in chans], axis=-1)


def _file_order(ntri: int, nchan: int) -> np.ndarray:
    """Index into a channel-major vector (k * ntri + t) of each OI_CORR element, whose
    order is row-major over (triangle t, channel k): element t * nchan + k."""
    t, k = np.meshgrid(np.arange(ntri), np.arange(nchan), indexing="ij")
    return (k * ntri + t).ravel()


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
    chans = channel_list(product)
    wave = {insname: make_wavelength_table(insname, [c.wavelength for c in chans],
                                           [c.bandwidth for c in chans])}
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
    """Multi-integration OIFITS of a RawObservables (all its channels)."""
    mjd = np.asarray(raw.frames["MJD"], dtype=float)
    oi, ctx, (uv_bl, uv_t3, uv_q4), (s_bl, s_t3, s_q4) = _common(
        raw, mjd, raw.info.int_time, float(np.nanmax(mjd)) if mjd.size else raw.info.mjd)
    chans = channel_list(raw)
    flag = ~np.asarray(raw.frames["USABLE"], dtype=bool)

    def rows_flag(nobs: int) -> np.ndarray:
        return np.broadcast_to(flag[:, None, None], (flag.size, nobs, len(chans)))

    def stack(get):
        return _stack(chans, get)

    amp = stack(lambda c: np.abs(c.vis))
    oi.vis.append(make_vis_table(amp, stack(lambda c: _sem_rows(np.abs(c.vis))),
                                 stack(lambda c: np.rad2deg(np.angle(c.vis))),
                                 stack(lambda c: _phase_scatter(c.vis)), uv_m=uv_bl,
                                 sta_index=s_bl, ctx=ctx, flag=rows_flag(amp.shape[1])))
    oi.vis2.append(make_vis2_table(stack(lambda c: c.v2), stack(lambda c: _sem_rows(c.v2)),
                                   uv_m=uv_bl, sta_index=s_bl, ctx=ctx,
                                   flag=rows_flag(amp.shape[1])))
    t3amp = stack(lambda c: np.abs(c.bispectrum))
    oi.t3.append(make_t3_table(t3amp, stack(lambda c: _sem_rows(np.abs(c.bispectrum))),
                               stack(lambda c: c.cp),
                               stack(lambda c: _phase_scatter(c.bispectrum)), uv_m=uv_t3,
                               sta_index=s_t3, ctx=ctx, flag=rows_flag(t3amp.shape[1])))
    ca = stack(lambda c: c.ca)
    oi.q4.append(make_q4_table(ca, stack(lambda c: _sem_rows(c.ca)), uv_m=uv_q4,
                               sta_index=s_q4, ctx=ctx, flag=rows_flag(ca.shape[1])))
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


def _waves(oi: OIFits) -> tuple[np.ndarray, np.ndarray, int]:
    """EFF_WAVE, EFF_BAND (nchan,) m and the 0-based centre channel."""
    w = next(iter(oi.wavelength.values()))
    wave = np.atleast_1d(np.asarray(w["EFF_WAVE"], dtype=float))
    band = np.atleast_1d(np.asarray(w["EFF_BAND"], dtype=float))
    centre = int(oi.primary.get(CENTRE_CHANNEL_KEY, 1)) - 1 if wave.size > 1 else 0
    if not 0 <= centre < wave.size:
        from ami3.errors import InputDataError

        raise InputDataError(f"{oi.filename or 'OIFITS'}: {CENTRE_CHANNEL_KEY} = "
                             f"{centre + 1} outside the {wave.size} channels")
    return wave, band, centre


def _col(tab: Table, name: str, nobs: int, k: int = 0) -> np.ndarray:
    a = np.asarray(tab[name], dtype=float)
    return (a[:, k] if a.ndim == 2 else a).reshape(-1, nobs)


def _assemble_channels(products: list, centre: int):
    """The centre product with the others as its ``side_channels``."""
    main = products[centre]
    main.side_channels = [p for k, p in enumerate(products) if k != centre]
    return main


def raw_from_oifits(cls, oi: OIFits):
    """RawObservables (with its side channels) from a rawoi OIFits."""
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
    waves, bands, centre = _waves(oi)
    info, header = _info_from(oi), oi.primary.copy()
    products = []
    for k in range(waves.size):
        vis = _col(vis_t, "VISAMP", 21, k) * np.exp(1j * np.deg2rad(_col(vis_t, "VISPHI", 21, k)))
        bis = _col(t3_t, "T3AMP", 35, k) * np.exp(1j * np.deg2rad(_col(t3_t, "T3PHI", 35, k)))
        products.append(cls(
            vis=vis, v2=_col(v2_t, "VIS2DATA", 21, k), v2_bias=bias, bispectrum=bis,
            cp=_col(t3_t, "T3PHI", 35, k), ca=_col(q4_t, "Q4AMP", 35, k), frames=frames,
            u=np.asarray(vis_t["UCOORD"][:21], dtype=float),
            v=np.asarray(vis_t["VCOORD"][:21], dtype=float), wavelength=float(waves[k]),
            bandwidth=float(bands[k]), info=info, header=header, filename=oi.filename or "",
            response=_get_response(oi) if k == centre else None))
    return _assemble_channels(products, centre)


def _joint_cov_valid(cov) -> bool:
    cov = np.asarray(cov, dtype=float)
    return bool(cov.ndim == 2 and np.all(np.isfinite(cov)) and np.all(np.diag(cov) > 0))


def mean_to_oifits(mean) -> OIFits:
    """Per-exposure OIFITS v2 of a MeanObservables (all its channels)."""
    info = mean.info
    oi, ctx, (uv_bl, uv_t3, uv_q4), (s_bl, s_t3, s_q4) = _common(
        mean, info.mjd, info.int_time * max(int(mean.n_frames), 1), info.mjd)
    chans = channel_list(mean)

    def stack(name):
        return _stack(chans, lambda c: getattr(c, name))

    oi.vis.append(make_vis_table(stack("vis_amp"), stack("vis_amp_err"), stack("vis_phi"),
                                 stack("vis_phi_err"), uv_m=uv_bl, sta_index=s_bl, ctx=ctx))
    oi.vis2.append(make_vis2_table(stack("v2"), stack("v2_err"), uv_m=uv_bl, sta_index=s_bl,
                                   ctx=ctx))
    nchan, ntri = len(chans), np.size(mean.cp)
    if nchan > 1:
        cov = mean.channel_cp_cov
        has_corr = cov is not None and _joint_cov_valid(cov)
        if has_corr:
            order = _file_order(ntri, nchan)
            cov = np.asarray(cov, dtype=float)[np.ix_(order, order)]
    else:
        cov = np.asarray(mean.cp_cov, dtype=float)
        has_corr = _joint_cov_valid(cov)
    oi.t3.append(make_t3_table(stack("t3amp"), stack("t3amp_err"), stack("cp"), stack("cp_err"),
                               uv_m=uv_t3, sta_index=s_t3, ctx=ctx,
                               corrname=CORRNAME if has_corr else None,
                               corrindx={"T3PHI": 1 + nchan * np.arange(ntri)}
                               if has_corr else None))
    oi.q4.append(make_q4_table(stack("ca"), stack("ca_err"), uv_m=uv_q4, sta_index=s_q4,
                               ctx=ctx))
    if has_corr:
        oi.corr.append(make_corr_table(CORRNAME, cov))
    _put_response(oi, mean.response)
    return oi


def mean_from_oifits(cls, oi: OIFits):
    """MeanObservables (with its side channels and their joint CP covariance) from an
    oi OIFits."""
    from ami3.datamodels.oifits import covariance_from_corr

    vis_t, v2_t = _first(oi.vis, "OI_VIS", oi.filename), _first(oi.vis2, "OI_VIS2", oi.filename)
    t3_t, q4_t = _first(oi.t3, "OI_T3", oi.filename), _first(oi.q4, "OI_Q4", oi.filename)
    waves, bands, centre = _waves(oi)
    nchan = waves.size

    def c(tab, name, k):
        a = np.asarray(tab[name], dtype=float)
        return a[:, k] if a.ndim == 2 else a

    ntri = len(t3_t)
    err = np.stack([c(t3_t, "T3PHIERR", k) for k in range(nchan)], axis=-1)  # (ntri, nchan)
    corr = [t for t in oi.corr if t.meta.get("CORRNAME") == t3_t.meta.get("CORRNAME")]
    joint = None
    if corr and "CORRINDX_T3PHI" in t3_t.colnames:
        file_cov = covariance_from_corr(corr[0], err.ravel(), int(t3_t["CORRINDX_T3PHI"][0]))
        order = np.argsort(_file_order(ntri, nchan))  # channel-major index -> file index
        joint = file_cov[np.ix_(order, order)]
    info, header = _info_from(oi), oi.primary.copy()
    products = []
    for k in range(nchan):
        cov = (joint[k * ntri:(k + 1) * ntri, k * ntri:(k + 1) * ntri] if joint is not None
               else np.diag(err[:, k] ** 2))
        products.append(cls(
            vis_amp=c(vis_t, "VISAMP", k), vis_amp_err=c(vis_t, "VISAMPERR", k),
            vis_phi=c(vis_t, "VISPHI", k), vis_phi_err=c(vis_t, "VISPHIERR", k),
            v2=c(v2_t, "VIS2DATA", k), v2_err=c(v2_t, "VIS2ERR", k),
            t3amp=c(t3_t, "T3AMP", k), t3amp_err=c(t3_t, "T3AMPERR", k),
            cp=c(t3_t, "T3PHI", k), cp_err=err[:, k], cp_cov=cov,
            ca=c(q4_t, "Q4AMP", k), ca_err=c(q4_t, "Q4AMPERR", k),
            n_frames=int(oi.primary.get("AMI3NFRM", 0)),
            u=np.asarray(vis_t["UCOORD"], dtype=float),
            v=np.asarray(vis_t["VCOORD"], dtype=float),
            wavelength=float(waves[k]), bandwidth=float(bands[k]), info=info, header=header,
            filename=oi.filename or "", response=_get_response(oi) if k == centre else None))
    main = _assemble_channels(products, centre)
    if nchan > 1:
        main.channel_cp_cov = joint
    return main
