"""Interferometric observables of one exposure: per integration (rawoi) and per exposure (oi).

``RawObservables`` holds what the extract step measures in every integration;
``MeanObservables`` the per-exposure means with errors. Both are products (``header``,
``filename``, ``write()``) and convert to and from :class:`ami3.datamodels.oifits.OIFits`:

- rawoi: a multi-integration OIFITS v2 file, one row per baseline (triangle, quad) per
  integration, TIME/MJD per row, the per-integration metrics in the extra binary table
  ``AMI3_FRAMES``;
- oi: a per-exposure OIFITS v2 file with OI_VIS (amplitude and phase), OI_VIS2, OI_T3
  (with real T3AMP), OI_Q4 (closure amplitudes, non-standard) and OI_CORR (the 35x35
  closure-phase correlation matrix referenced by OI_T3's CORRINDX_T3PHI).

Several spectral channels (``side_channels``): the extraction can sample every splodge
at s times its centre frequency as well; sampling baseline B at s x its frequency is
observing it at wavelength lambda / s, so each scale is an OI_WAVELENGTH channel
(EFF_WAVE = lambda / s, the same UCOORD/VCOORD) of the same tables, and OI_CORR holds the
closure-phase correlations within and between channels. The product object is the
centre channel (s = 1, what a single-channel file holds); ``side_channels`` are the
others (objects of the same class, one channel each, no response table). The card
``AMI3CHAN`` names the centre channel (1-based) in the files.

Index conventions follow ``ami3.instrument.mask``: baselines are hole pairs (m, n), m < n,
in ``baseline_pairs()`` order; triangles (i, j, k) in ``closure_triangles()`` order with
closure phase arg(V_ij V_jk conj(V_ik)); quads in ``closure_quads()`` order. STA_INDEX in
the files is hole index + 1.

u, v are metres on the sky (u towards east, v towards north) such that a model
V(u, v) = sum_k F_k exp(-2 pi i (u dRA_k + v dDec_k) / lambda) reproduces the data at
lambda = ``wavelength`` (OI_WAVELENGTH EFF_WAVE).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from astropy.io import fits
from astropy.table import Table

from ami3.datamodels.channels import CENTRE_CHANNEL_KEY, centre_index, channel_list
from ami3.datamodels.observation import RESPONSE_EXTNAME, ObservationInfo
from ami3.instrument.mask import baseline_pairs, closure_quads, closure_triangles

#: Column names every ``frames`` table has (more may follow).
FRAME_COLUMNS = ("INT", "MJD", "FLUX", "FRINGE_POWER", "DX", "DY", "BADFRAC", "USABLE")
#: EXTNAME of the per-integration metrics table in a rawoi file.
FRAMES_EXTNAME = "AMI3_FRAMES"
__all__ = ["CENTRE_CHANNEL_KEY", "FRAMES_EXTNAME", "FRAME_COLUMNS", "MeanObservables",
           "RawObservables", "centre_index", "channel_list", "response_table"]
@dataclass
class RawObservables:
    """Per-integration observables of one exposure (the ``rawoi`` product).

    vis : (nints, nbl) complex, visibilities normalised by the zero-frequency power and
        by the instrument's point-source transfer (a perfect point source gives |V| ~ 1),
        residual tip/tilt removed (phase referenced to the PSF centre)
    v2 : (nints, nbl) float, |V|^2 minus the noise bias (same normalisation)
    v2_bias : (nints,) float, the bias subtracted from each integration's V2
    bispectrum : (nints, ntri) complex, V_ij V_jk conj(V_ik)
    cp : (nints, ntri) float, deg, arg(bispectrum)
    ca : (nints, nquad) float, per-integration closure amplitudes from |V|
    frames : astropy Table (nints rows) with at least FRAME_COLUMNS: INT (0-based),
        MJD, FLUX (windowed DC flux, DN/s), FRINGE_POWER (mean |V|^2), DX, DY (PSF
        centre, pixels from the cut centre), BADFRAC (fraction of NaN pixels), USABLE
    u, v : (nbl,) m on the sky (east, north); wavelength, bandwidth : m
    info : ObservationInfo
    header : fits.Header, the primary header (provenance, AMI3* window/method cards)
    filename : the original input file name (used for naming products)
    response : astropy Table (EXTNAME ``RESPONSE_EXTNAME``) or None: how the extraction
        sees a source away from the PSF centre (``ami3.core.response``)
    """

    vis: np.ndarray
    v2: np.ndarray
    v2_bias: np.ndarray
    bispectrum: np.ndarray
    cp: np.ndarray
    ca: np.ndarray
    frames: Table
    u: np.ndarray
    v: np.ndarray
    wavelength: float
    bandwidth: float
    info: ObservationInfo = field(default_factory=ObservationInfo)
    header: fits.Header = field(default_factory=fits.Header)
    filename: str = ""
    response: Table | None = None
    #: the other splodge-scale channels (RawObservables each, empty side_channels)
    side_channels: list = field(default_factory=list)

    @property
    def nints(self) -> int:
        """Number of integrations."""
        return int(self.vis.shape[0])

    @property
    def baselines(self) -> tuple[tuple[int, int], ...]:
        """The 21 hole pairs (m, n), m < n, in the order of the baseline axis."""
        return baseline_pairs(7)

    @property
    def triangles(self) -> tuple[tuple[int, int, int], ...]:
        """The 35 hole triples (i, j, k), i < j < k, in the order of the closure-phase axis."""
        return closure_triangles(7)

    @property
    def quads(self) -> tuple[tuple[int, int, int, int], ...]:
        """The 35 hole quadruples (i, j, k, l) in the order of the closure-amplitude axis."""
        return closure_quads(7)

    @property
    def usable(self) -> np.ndarray:
        """(nints,) bool, the frames table's USABLE column."""
        return np.asarray(self.frames["USABLE"], dtype=bool)

    def to_oifits(self):
        """A multi-integration OIFITS v2 (``OIFits``); see the module docstring."""
        from ami3.datamodels._observables_oifits import raw_to_oifits

        return raw_to_oifits(self)

    @classmethod
    def from_oifits(cls, oi) -> "RawObservables":
        """Inverse of :meth:`to_oifits` (needs the AMI3_FRAMES table)."""
        from ami3.datamodels._observables_oifits import raw_from_oifits

        return raw_from_oifits(cls, oi)

    def write(self, path: str | os.PathLike, overwrite: bool = False) -> Path:
        """Write the rawoi OIFITS file atomically."""
        from ami3.datamodels.oifits import write_oifits

        write_oifits(self.to_oifits(), path, overwrite=overwrite)
        return Path(path)


@dataclass
class MeanObservables:
    """Per-exposure observables (the ``oi`` product).

    vis_amp, vis_amp_err : (nbl,) mean |V| (normalised as in RawObservables)
    vis_phi, vis_phi_err : (nbl,) deg, phase of the mean V
    v2, v2_err : (nbl,) bias-corrected mean power and standard error
    t3amp, t3amp_err : (ntri,) |mean bispectrum|
    cp, cp_err : (ntri,) deg, arg(mean bispectrum) and standard error
    cp_cov : (ntri, ntri) deg^2, covariance of the mean closure phases
    ca, ca_err : (nquad,) closure amplitudes and errors
    n_frames : integrations used; keep : (nints,) bool mask of those used
    u, v : (nbl,) m on the sky; wavelength, bandwidth : m
    info, header, filename, response, side_channels : as in RawObservables
    channel_cp_cov : joint closure-phase covariance of all channels (see the field)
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
    n_frames: int
    u: np.ndarray
    v: np.ndarray
    wavelength: float
    bandwidth: float
    keep: np.ndarray | None = None
    info: ObservationInfo = field(default_factory=ObservationInfo)
    header: fits.Header = field(default_factory=fits.Header)
    filename: str = ""
    response: Table | None = None
    #: the other splodge-scale channels (MeanObservables each, empty side_channels)
    side_channels: list = field(default_factory=list)
    #: (nchan * ntri, nchan * ntri) deg^2 closure-phase covariance of all channels in
    #: ``channel_list`` order, channel-major; None when single-channel
    channel_cp_cov: np.ndarray | None = None

    _MEAN_FIELDS = ("vis_amp", "vis_amp_err", "vis_phi", "vis_phi_err", "v2", "v2_err",
                    "t3amp", "t3amp_err", "cp", "cp_err", "cp_cov", "ca", "ca_err")

    @classmethod
    def from_raw(cls, raw: RawObservables, means: Any) -> "MeanObservables":
        """Combine a RawObservables' metadata with ``ami3.core.averaging.ObservableMeans``.

        Typical use (extract and clip steps)::

            means = mean_observables(raw.vis, raw.v2, raw.bispectrum, keep=mask)
            product = MeanObservables.from_raw(raw, means)

        Side channels are not averaged here (``ami3.steps.means.mean_product`` does).
        """
        values = {k: np.asarray(getattr(means, k)) for k in cls._MEAN_FIELDS}
        header = raw.header.copy()
        header["AMI3NFRM"] = (int(means.n_used), "integrations averaged")
        return cls(**values, n_frames=int(means.n_used), u=np.asarray(raw.u).copy(),
                   v=np.asarray(raw.v).copy(), wavelength=raw.wavelength,
                   bandwidth=raw.bandwidth, keep=np.asarray(means.keep).copy(),
                   info=raw.info, header=header, filename=raw.filename,
                   response=raw.response)

    @property
    def cp_corr(self) -> np.ndarray:
        """(ntri, ntri) closure-phase correlation matrix."""
        s = np.sqrt(np.diag(self.cp_cov))
        return self.cp_cov / np.outer(s, s)

    def to_oifits(self):
        """A per-exposure OIFITS v2 (``OIFits``); see the module docstring."""
        from ami3.datamodels._observables_oifits import mean_to_oifits

        return mean_to_oifits(self)

    @classmethod
    def from_oifits(cls, oi) -> "MeanObservables":
        """Inverse of :meth:`to_oifits`."""
        from ami3.datamodels._observables_oifits import mean_from_oifits

        return mean_from_oifits(cls, oi)

    def write(self, path: str | os.PathLike, overwrite: bool = False) -> Path:
        """Write the oi OIFITS file atomically."""
        from ami3.datamodels.oifits import write_oifits

        write_oifits(self.to_oifits(), path, overwrite=overwrite)
        return Path(path)


#: EXTNAME of the clip step's per-integration selection table.
CLIP_EXTNAME = "AMI3_CLIP"


@dataclass
class ClippedObservables(MeanObservables):
    """A MeanObservables that also writes the frame-selection table (EXTNAME AMI3_CLIP).

    (The clip step's product; kept until MeanObservables grows a general ``tables`` field.)
    """

    clip_table: Table = field(default_factory=Table)

    def to_oifits(self):
        """The OIFITS data of the mean observables, plus the AMI3_CLIP frame-selection table."""
        from ami3.datamodels.oifits import make_extra_table

        oi = super().to_oifits()
        t = self.clip_table
        oi.extra[CLIP_EXTNAME] = make_extra_table(
            CLIP_EXTNAME, {name: np.asarray(t[name]) for name in t.colnames},
            units={name: str(t[name].unit) for name in t.colnames if t[name].unit},
            comment="ami3 clip step: integrations kept and rejected (REASON)")
        return oi


def response_table(offsets: np.ndarray, rho: np.ndarray, gain: np.ndarray,
                   centring_gain: np.ndarray, moment: np.ndarray, cd_mas: np.ndarray,
                   u: np.ndarray, v: np.ndarray, *, smooth_px: float | None = None) -> Table:
    """The ``RESPONSE_EXTNAME`` table of an extraction's response to a unit point source
    at detector offsets (DX, DY) pixels from the PSF centre it fitted.

    offsets : (n,) pixels of both axes; rho : (nbl, n, n) complex, per baseline (the
    order of ``u``, ``v``: (nbl,) m on the sky) and over its value on axis, with the
    source's own phase exp(-2 pi i (u dRA + v dDec) / lambda) taken out; gain (n, n):
    flux over its value on axis; centring_gain (n, n), moment (2, n, n) pixels: the
    centring window's flux and first moment of the source over the on-axis windowed flux;
    cd_mas : (2, 2) mas/pixel, (dRA cos Dec, dDec) = cd_mas (dx, dy). Rows run over dy,
    then dx; values are float32. ``smooth_px``: the maps vary smoothly enough for
    interpolation only within this radius (card SMOOTHR; ``fringe`` with a reach), else
    everywhere.
    """
    dy, dx = np.meshgrid(offsets, offsets, indexing="ij")
    nbl = rho.shape[0]
    flat = rho.reshape(nbl, -1).T
    t = Table({"DX": dx.ravel().astype(np.float32), "DY": dy.ravel().astype(np.float32),
               "RHO_RE": flat.real.astype(np.float32), "RHO_IM": flat.imag.astype(np.float32),
               "GAIN": gain.ravel().astype(np.float32),
               "CGAIN": centring_gain.ravel().astype(np.float32),
               "MOMENT": moment.reshape(2, -1).T.astype(np.float32)})
    for name in ("DX", "DY", "MOMENT"):
        t[name].unit = "pix"
    t.meta["EXTNAME"] = RESPONSE_EXTNAME
    for (i, j), value in np.ndenumerate(np.asarray(cd_mas, dtype=float)):
        t.meta[f"CD{i + 1}_{j + 1}"] = float(value)
    for b in range(nbl):
        t.meta[f"RU{b + 1:02d}"] = float(u[b])
        t.meta[f"RV{b + 1:02d}"] = float(v[b])
    if smooth_px is not None:
        t.meta["SMOOTHR"] = float(smooth_px)
    t.meta["COMMENT"] = ["ami3 extraction response to off-centre point sources "
                         "(DX, DY pixels; CDi_j mas/pixel; RUnn, RVnn m)"]
    return t


def frames_table(m, mjd: np.ndarray) -> Table:
    """Per-integration metrics (RawObservables.frames, ``FRAME_COLUMNS``) of an extraction
    ``m`` (``ami3.core.extraction.RawMeasurement``) at the integrations' mid-times ``mjd``
    (nints,)."""
    t = Table()
    t["INT"] = np.arange(len(m.flux), dtype=np.int32)
    t["MJD"] = mjd
    t["FLUX"] = m.flux
    t["FRINGE_POWER"] = np.mean(m.v2, axis=1)
    t["DX"], t["DY"] = m.centres[:, 0], m.centres[:, 1]
    t["BADFRAC"] = m.badfrac
    t["USABLE"] = m.usable
    return t


def clip_table(sel, ints: np.ndarray) -> Table:
    """The AMI3_CLIP table of a frame selection ``sel`` (``ami3.core.clipping.FrameSelection``)
    of the integrations ``ints``: one row per integration, KEEP, REASON, the metrics and
    their robust z-scores."""
    m = sel.metrics
    t = Table()
    t["INT"] = np.asarray(ints, dtype=np.int32)
    t["KEEP"] = sel.keep
    t["REASON"] = np.array(sel.reasons(), dtype=str) if len(ints) else np.array([], dtype="U1")
    t["FLUX"], t["FLUX_Z"] = np.asarray(m.flux, float), sel.flux_z
    t["FRINGE_POWER"], t["POWER_Z"] = np.asarray(m.fringe_power, float), sel.power_z
    t["OFFSET"], t["OFFSET_Z"] = sel.offset, sel.offset_z
    t["BADFRAC"] = np.asarray(m.bad_fraction, float)
    t["MAX_OBS_Z"], t["N_OUTLIERS"] = sel.max_obs_z, sel.n_outliers.astype(np.int32)
    t["FLUX"].unit = "DN/s"
    t["OFFSET"].unit = "pixel"
    return t
