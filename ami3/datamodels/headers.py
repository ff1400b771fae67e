"""Product headers: the input's primary cards carried over, then the cards describing how
a product was made (``AMI3*`` for the extraction, ``KP*`` for kernel phases)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from astropy.io import fits

if TYPE_CHECKING:
    from ami3.core.observables import ExtractOptions
    from ami3.datamodels.calints import Exposure

_STRUCTURAL = re.compile(r"^(SIMPLE|BITPIX|NAXIS\d*|EXTEND|PCOUNT|GCOUNT|XTENSION|CHECKSUM"
                         r"|DATASUM|EXTNAME|BSCALE|BZERO|BUNIT|COMMENT|HISTORY|)$")


def carried_cards(header: fits.Header) -> fits.Header:
    """A new header with the cards of an input's primary ``header`` that a product carries
    over (all but the structural ones, COMMENT and HISTORY)."""
    h = fits.Header()
    for card in header.cards:
        if not _STRUCTURAL.match(card.keyword):
            h.append(card)
    return h


def extraction_header(exposure: Exposure, opts: ExtractOptions,
                      read_ratio: float | None = None, instrument_model: str = "") -> fits.Header:
    """Input's primary cards plus the AMI3* cards describing the extraction (for the
    fringe fit also its weights' ``read_ratio``, ``ami3.core.fringes.FringeOperator``,
    and the instrument model file its basis came from)."""
    h = carried_cards(exposure.meta.header)
    scale = float(np.mean(exposure.meta.pixel_scale))
    fringe = opts.method == "fringe"
    h["AMI3WTYP"] = ("none" if fringe else opts.window, "image-plane window kind")
    h["AMI3WSIZ"] = (opts.window_radius, "[pix] window radius (1/e for supergauss)")
    h["AMI3WRAD"] = (opts.window_radius * scale, "[mas] window radius")
    h["AMI3WORD"] = (opts.window_order, "super-Gaussian exponent")
    h["AMI3EXTR"] = (("FRINGEFIT", "extractor: image-plane fringe fit") if fringe else
                     ("SPLODGE", "extractor: Fourier splodge sampling"))
    h["AMI3MTHD"] = (opts.method, "extraction method (dft = exact frequencies)")
    if fringe:
        h["AMI3FWGT"] = (opts.fringe_weights if read_ratio is not None else "uniform",
                         "fringe-fit pixel weights")
        h["AMI3FRCH"] = (opts.fringe_reach, "[pix] fringe fit exact for sources this near")
        h["AMI3IMOD"] = (Path(instrument_model).name[-44:] if instrument_model else "NONE",
                         "fringe basis model")
        if read_ratio is not None:
            h["AMI3FRDR"] = (min(float(read_ratio), 1e30),
                             "fringe weights: var ~ PSF fraction + this")
    h["AMI3SMR"] = (opts.method != "dft", "data band-smeared (F: exact frequencies)")
    h["AMI3HOLE"] = (opts.flat_to_flat, "[m] hole flat-to-flat")
    h["AMI3MROT"] = (opts.rotation_deg, "[deg] mask rotation used")
    h["AMI3MSCL"] = (opts.scale, "mask scale used")
    return h


def scale_header(header: fits.Header, scales: list[float]) -> None:
    """Record the splodge-sampling scales (card AMI3SPLS) when there are several."""
    if len(scales) > 1:
        header["AMI3SPLS"] = (",".join(f"{s:g}" for s in sorted(scales)),
                              "splodges also sampled at these x centre freq.")


def kernel_phase_header(exposure: Exposure, model, n_frames: int, radius_px: float,
                        order: float) -> fits.Header:
    """The kernel-phase product's header: the exposure's cards, the model's and the window's."""
    h = carried_cards(exposure.meta.header)
    prov = model.provenance
    h["KPPITCH"] = (prov["pitch_m"], "[m] discrete pupil model grid spacing")
    h["KPUNDSZ"] = (prov["undersize"], "pupil model undersize")
    h["KPMINRED"] = (prov["min_redundancy"], "uv points kept above this relative redundancy")
    h["KPHASH"] = (prov["hash"], "kernel model hash")
    h["KPNKP"] = (prov["n_kp"], "number of kernel phases")
    h["KPNFRAME"] = (n_frames, "integrations averaged")
    h["KPWSIZ"] = (radius_px, "[pix] super-Gaussian window 1/e radius")
    h["KPWRAD"] = (radius_px * float(np.mean(exposure.meta.pixel_scale)),
                   "[mas] super-Gaussian window 1/e radius")
    h["KPWORD"] = (order, "super-Gaussian exponent")
    return h

