"""The ``clip`` step: frame selection and sigma clipping, then the per-exposure mean again.

Takes the extraction's per-integration ``RawObservables`` (or a ``*_rawoi.fits`` path),
selects frames with :func:`ami3.core.clipping.select_frames` (on the centre channel) and
re-averages the kept ones, every channel, with :func:`ami3.steps.means.mean_product`.
The product is a ``MeanObservables`` (suffix ``oi``, replacing the extraction's first
average) that
also carries the table ``AMI3_CLIP``: one row per integration with KEEP, REASON and the
metrics and z-scores the decision used.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ami3.core.averaging import too_few_integrations
from ami3.core.clipping import (
    OBSERVABLES,
    ClipOptions,
    FrameMetrics,
    select_frames,
)
from ami3.errors import ConfigError, InputDataError, ProcessingError
from ami3.stpipe import Param, Step

if TYPE_CHECKING:
    from ami3.datamodels.observables import ClippedObservables, RawObservables

def load_raw(source) -> RawObservables:
    """A RawObservables from itself or from a ``*_rawoi.fits`` path."""
    from ami3.datamodels.observables import RawObservables

    if isinstance(source, (str, os.PathLike)):
        from ami3.datamodels.oifits import read_oifits

        oi = read_oifits(source)
        if "AMI3_FRAMES" not in oi.extra:
            raise InputDataError(f"{Path(source).name}: no per-integration observables "
                                 "(AMI3_FRAMES); clip needs the extract step's *_rawoi.fits")
        source = RawObservables.from_oifits(oi)
        source.filename = Path(source.filename or Path(str(oi.filename))).name
    if not isinstance(source, RawObservables):
        raise InputDataError(f"clip: needs per-integration RawObservables, got "
                             f"{type(source).__name__}")
    return source


def frame_metrics(raw: RawObservables) -> FrameMetrics:
    """The clipper's metrics from the extraction's frames table."""
    f = raw.frames
    return FrameMetrics(flux=np.asarray(f["FLUX"], float),
                        fringe_power=np.asarray(f["FRINGE_POWER"], float),
                        dx=np.asarray(f["DX"], float), dy=np.asarray(f["DY"], float),
                        bad_fraction=np.asarray(f["BADFRAC"], float),
                        usable=np.asarray(f["USABLE"], bool))


class ClipStep(Step):
    """Reject bad integrations (metrics and sigma clipping), then average the rest again."""

    class_alias = "clip"
    default_suffix = "oi"
    input_loader = staticmethod(load_raw)
    spec = (
        Param("flux_sigma", float, 5.0, "reject |flux - median| beyond this many sigmas "
              "(Gaussian-equivalent: t-matched for few integrations)", bounds=(0.5, None)),
        Param("flux_floor", float, 0.01, "smallest flux sigma, fraction of the median",
              bounds=(0.0, 1.0)),
        Param("power_sigma", float, 5.0, "reject fringe power below the median by this "
              "many sigmas", bounds=(0.5, None)),
        Param("power_floor", float, 0.01, "smallest fringe-power sigma, fraction of the "
              "median", bounds=(0.0, 1.0)),
        Param("offset_sigma", float, 5.0, "reject centring offsets from the median "
              "position beyond this many sigmas", bounds=(0.5, None)),
        Param("offset_floor", float, 0.02, "smallest centring sigma, pixels",
              bounds=(0.0, 10.0)),
        Param("max_bad_fraction", float, 0.05, "reject frames with a larger fraction of "
              "bad pixels", bounds=(0.0, 1.0)),
        Param("clip_sigma", float, 4.5, "clip each observable across integrations at this "
              "many sigmas (the whole frame goes)", bounds=(1.0, None)),
        Param("observables", list, ["cp", "v2"], "observables to clip", item=str,
              choices=OBSERVABLES),
        Param("max_iter", int, 10, "rounds of the iterated selection", bounds=(1, 100)),
        Param("keep_fraction", float, None, 'keep at most this fraction of the '
              'integrations, best fringe power first ("" = no limit)', bounds=(0.01, 1.0),
              nullable=True),
        Param("save_plots", bool, False, "write a PNG of the metrics per integration, "
              "rejected ones marked"),
    )

    def plot_names(self) -> tuple[str, ...]:
        """``clip`` (the metrics per integration) with ``save_plots``, else none."""
        return ("clip",) if self.save_plots else ()

    def _options(self) -> ClipOptions:
        try:
            return ClipOptions(
                flux_sigma=self.flux_sigma, flux_floor=self.flux_floor,
                power_sigma=self.power_sigma, power_floor=self.power_floor,
                offset_sigma=self.offset_sigma, offset_floor_px=self.offset_floor,
                max_bad_fraction=self.max_bad_fraction, clip_sigma=self.clip_sigma,
                observables=tuple(self.observables), max_iter=self.max_iter,
                keep_fraction=self.keep_fraction)
        except ValueError as exc:
            raise ConfigError(f"steps.clip: {exc} (valid observables: "
                              f"{', '.join(OBSERVABLES)})") from None

    def process(self, raw: RawObservables) -> ClippedObservables:
        """Select the integrations (flux, fringe power, centring, bad pixels, outlying
        observables) and average the kept ones; ProcessingError when too few survive."""
        from ami3.datamodels.observables import ClippedObservables, clip_table
        from ami3.steps.means import mean_product

        name = raw.filename or "input"
        opts = self._options()
        few = too_few_integrations(raw.nints)
        if few:
            raise InputDataError(f"{name}: {few}")
        try:
            sel = select_frames(frame_metrics(raw), cp=raw.cp, v2=raw.v2, ca=raw.ca,
                                options=opts)
        except ValueError as exc:
            raise InputDataError(f"{name}: {exc}") from None
        if too_few_integrations(sel.n_kept):
            raise ProcessingError(f"{name}: only {sel.n_kept} of {raw.nints} integrations "
                                  f"survive clipping (rejected: {sel.counts()}); loosen "
                                  "steps.clip")
        mean = mean_product(raw, sel.keep)  # the centre channel's selection for all
        table = clip_table(sel, np.asarray(raw.frames["INT"]))
        product = ClippedObservables(**{k: getattr(mean, k) for k in mean.__dataclass_fields__},
                                     clip_table=table)
        product.header["AMI3NREJ"] = (raw.nints - sel.n_kept, "integrations rejected by clip")
        product.header["AMI3CLPS"] = (opts.clip_sigma, "clip: observable threshold, sigma")
        self.log.info("%s: kept %d of %d integrations in %d rounds; rejected %s; CP rms %.3f "
                      "deg, median CP err %.3f deg", name, sel.n_kept, raw.nints, sel.n_iter,
                      sel.counts() or "none", float(np.sqrt(np.mean(mean.cp ** 2))),
                      float(np.median(mean.cp_err)))
        if self.save_plots:
            from ami3.plotting.clip import plot_clip

            path = plot_clip(sel, self.plot_path("clip"), title=f"{name}: frame selection")
            self.log.info("wrote %s", path)
        return product
