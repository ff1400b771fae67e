"""The ``extract`` step: per-integration (rawoi) and per-exposure (oi) NRM observables."""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from ami3._lazy import lazy_function
from ami3.core.averaging import too_few_integrations
from ami3.core.names import FRINGE_MAX_REACH, FRINGE_WEIGHTS, SPLODGE_METHODS, WINDOW_KINDS
from ami3.errors import ConfigError, InputDataError
from ami3.instrument import HOLE_FLAT_TO_FLAT_M, MAS_PER_DEG, get_filter
from ami3.instrument.orientation import exposure_cd
from ami3.stpipe import Param, Step, torch_device

if TYPE_CHECKING:  # the science (torch, scipy) is imported when a step runs
    from ami3.core.extraction import RawMeasurement
    from ami3.core.observables import ExtractOptions
    from ami3.datamodels.calints import Exposure
    from ami3.datamodels.observables import MeanObservables, RawObservables


#: Splodge-sampling scales an extraction accepts (``splodge_scales``).
SPLODGE_SCALE_BOUNDS = (0.8, 1.25)


def _check_scales(scales: list[float]) -> str | None:
    """Why ``splodge_scales`` is not usable (None when it is)."""
    lo, hi = SPLODGE_SCALE_BOUNDS
    if 1.0 not in scales:
        return "must contain 1.0 (the splodge centres)"
    if len(set(scales)) != len(scales):
        return "has a repeated value"
    if any(not lo <= s <= hi for s in scales):
        return f"values must lie in [{lo}, {hi}]"
    return None


#: The diagnostic plots ``save_plots`` writes: ``<stem>_extract_<tag>.png``.
PLOT_TAGS = ("power", "v2", "cp")


class ExtractStep(Step):
    """Complex visibilities, V2, closure phases and amplitudes of every integration.

    Returns the RawObservables (``rawoi``) and saves the per-exposure MeanObservables as
    ``oi`` next to it (``save_extra``); after ``run`` the latter is also ``step.mean``.
    Input: an Exposure, ideally cut by the crop step (its CENTRES table seeds the PSF
    centres); u, v follow the exposure's CD matrix (else ROLL_REF + V3I_YANG).
    """

    class_alias = "extract"
    default_suffix = "rawoi"
    input_loader = staticmethod(lazy_function("ami3.datamodels.calints:read_calints"))
    spec = (
        Param("method", str, "dft", "splodge sampling: exact-frequency matrix DFT, matched "
              "filters on the FFT grid, or an image-plane fit of the fringes (fringe: "
              "lowest noise, companions attenuated by the hole envelope unless fringe_reach "
              "> 0)", choices=SPLODGE_METHODS),
        Param("fringe_weights", str, "noise", "fringe method's pixel weights: photon + read "
              "noise fitted to the data, or uniform", choices=FRINGE_WEIGHTS),
        Param("fringe_reach", float, 0.0, "fringe method: flux and visibilities exact (an "
              "ideal Fourier sample) for companions up to this far from the star, pixels; "
              "6 for 7-10 % more noise, its response maps then reliable to 5 px, ~330 mas in "
              "F480M; beyond, the response varies within a pixel, which the maps cannot "
              "follow (0: the plain fit, companions attenuated by the hole envelope, "
              "smoothly)", bounds=(0.0, FRINGE_MAX_REACH)),
        Param("instrument_model", str, "", "fringe method: build the fit's basis and "
              "response from this learned instrument model (*_instmodel.fits, made by "
              "ami3.forward for the data's filter, pupil and pixel scale); \"\" = the ideal "
              "mask"),
        Param("window", str, "supergauss", "image-plane window", choices=WINDOW_KINDS),
        Param("window_radius", float, 24.0, "window radius, pixels (1/e radius of the "
              "super-Gaussian, half width of the Hanning)", bounds=(2.0, 500.0)),
        Param("window_order", float, 4.0, "super-Gaussian exponent", bounds=(1.0, 20.0)),
        Param("device", str, "cpu", "torch device (cpu, cuda, cuda:1, ...)",
              validator=torch_device("cpu", "cuda")),
        Param("chunk", int, 256, "integrations per batch (memory stays flat)",
              bounds=(1, 100000)),
        Param("threads", int, 1, "CPU threads (torch and BLAS) while extracting (0: as set); "
              "1 is fastest on small or shared machines", bounds=(0, 256)),
        Param("mask_search", bool, False, "measure the mask rotation/scale from the data"),
        Param("rotation", float, 0.0, "mask rotation, deg (start of the search)",
              bounds=(-10.0, 10.0)),
        Param("scale", float, 1.0, "mask scale (start of the search)", bounds=(0.9, 1.1)),
        Param("rotation_range", float, 2.0, "search half-range, deg", bounds=(0.0, 10.0)),
        Param("scale_range", float, 0.02, "search half-range of the scale", bounds=(0.0, 0.1)),
        Param("flat_to_flat", float, HOLE_FLAT_TO_FLAT_M, "hole size, m", bounds=(0.5, 1.0)),
        Param("splodge_scales", list, [1.0], "sample every splodge at these multiples of its "
              "centre frequency, each written as an OI_WAVELENGTH channel at EFF_WAVE = "
              "lambda / scale (same u, v; OI_CORR holds the closure-phase covariance between "
              "channels); [0.95, 1.0, 1.05] breaks the lattice aliasing of one file (one "
              "extraction per scale; the response maps are the centre's, used for all)", item=float,
              validator=_check_scales),
        Param("save_plots", bool, False, "write diagnostic PNGs"),
        Param("save_oi", bool, True, "also write the per-exposure _oi.fits (off in the pipeline, "
              "where the clip step writes the final one)"),
    )

    def extra_suffixes(self) -> tuple[str, ...]:
        """``oi`` (the per-exposure mean observables) with ``save_oi``, else none."""
        return ("oi",) if self.save_oi else ()

    def plot_names(self) -> tuple[str, ...]:
        """The diagnostic plots (power spectrum, V2, closure phases) with ``save_plots``."""
        return tuple(f"extract_{tag}" for tag in PLOT_TAGS) if self.save_plots else ()

    def _options(self, exposure: Exposure) -> ExtractOptions:
        from ami3.core.extraction import search_mask
        from ami3.core.observables import ExtractOptions
        from ami3.datamodels.cutouts import cut_centres

        opts = ExtractOptions(method=self.method, window=self.window,
                              window_radius=self.window_radius, window_order=self.window_order,
                              rotation_deg=self.rotation, scale=self.scale,
                              flat_to_flat=self.flat_to_flat,
                              fringe_weights=self.fringe_weights,
                              fringe_reach=self.fringe_reach)
        if not self.mask_search:
            return opts
        fit = search_mask(exposure.sci, exposure.meta.pixel_scale, exposure.meta.filter,
                          centres=cut_centres(exposure), options=opts, device=self.device,
                          rotation_range=self.rotation_range, scale_range=self.scale_range)
        self.log.info("%s: mask rotation %.3f deg, scale %.4f (splodge power x%.4f)",
                      exposure.meta.filename, fit.rotation_deg, fit.scale, fit.power_gain)
        return ExtractOptions(**{**opts.__dict__, "rotation_deg": fit.rotation_deg,
                                 "scale": fit.scale})

    def _basis_builder(self, exposure: Exposure, opts: ExtractOptions):
        """The fringe basis from the instrument model file, for this exposure (one-line
        errors: another method, a file that is no model or one made for other data)."""
        from ami3.forward.basis import exposure_basis_builder

        name = exposure.meta.filename
        if opts.method != "fringe" or opts.fringe_reach > 0:
            raise ConfigError(f"{name}: instrument_model needs method = \"fringe\" with "
                              f"fringe_reach = 0 (got {opts.method!r}, {opts.fringe_reach:g})")
        return exposure_basis_builder(self.instrument_model, exposure)

    def process(self, exposure: Exposure) -> RawObservables:
        """Measure the per-integration observables (visibilities, V2, bispectrum, closure phases
        and amplitudes) of ``exposure``; returns them as RawObservables with the sky (u, v)
        and the response table."""
        from ami3.core.extraction import extract_raw
        from ami3.core.splodges import sky_uv
        from ami3.datamodels.calints import integration_mjd
        from ami3.datamodels.cutouts import cut_centres
        from ami3.datamodels.headers import extraction_header, scale_header
        from ami3.datamodels.observables import (
            ObservationInfo,
            RawObservables,
            frames_table,
            response_table,
        )
        from ami3.steps.means import mean_product

        name = exposure.meta.filename
        if self.input_name in (None, "input"):  # an Exposure has no ``filename`` attribute
            self.input_name = name
        try:
            filt = get_filter(exposure.meta.filter)
        except ValueError as exc:
            raise InputDataError(f"{name}: {exc}") from None
        few = too_few_integrations(exposure.nints)
        if few:
            raise InputDataError(f"{name}: {few}")
        if not filt.nyquist:
            self.log.warning("%s: %s is undersampled; long-baseline splodges alias and "
                             "overlap, so its observables are unreliable (and its products "
                             "carry no AMI3_RESPONSE table)", name, filt.name)
        if self.method == "fringe" and len(self.splodge_scales) > 1:
            raise ConfigError("steps.extract: splodge_scales needs a Fourier method (dft or "
                              "mft); the fringe fit models the fringes at the splodge centres")
        opts = self._options(exposure)
        centres = cut_centres(exposure)
        if centres is None:
            self.log.info("%s: no CENTRES table; measuring the PSF centres", name)
        builder = self._basis_builder(exposure, opts) if self.instrument_model else None
        m = extract_raw(exposure.sci, exposure.meta.pixel_scale, filt.name, centres=centres,
                        options=opts, device=self.device, chunk=self.chunk,
                        threads=self.threads or None, progress=self.progress,
                        basis_builder=builder)
        sides = [(s, extract_raw(exposure.sci, exposure.meta.pixel_scale, filt.name,
                                 centres=centres, options=replace(opts, scale=opts.scale * s),
                                 device=self.device, chunk=self.chunk,
                                 threads=self.threads or None, response=False))
                 for s in sorted(self.splodge_scales) if s != 1.0]
        for _, ms in sides:  # one frame selection for all channels
            m.usable &= ms.usable
        info = ObservationInfo.from_meta(exposure.meta)
        uv = sky_uv(m.plan.geom.freq, m.plan.geom.wavelength, exposure.meta.pixel_scale,
                    cd=exposure.meta.cd, pa_aper=exposure.meta.pa_aper)
        response = None
        if m.response is not None:
            cd = exposure_cd(exposure.meta.cd, exposure.meta.pa_aper, exposure.meta.pixel_scale)
            r = m.response
            response = response_table(r.offsets, r.rho, r.gain, r.centring_gain, r.moment,
                                      cd * MAS_PER_DEG, uv[:, 0], uv[:, 1], smooth_px=r.smooth_px)
        raw = RawObservables(
            vis=m.vis, v2=m.v2, v2_bias=m.v2_bias, bispectrum=m.bispectrum, cp=m.cp, ca=m.ca,
            frames=frames_table(m, integration_mjd(exposure, info.int_time)),
            u=uv[:, 0], v=uv[:, 1],
            wavelength=m.plan.geom.wavelength, bandwidth=filt.bandwidth, info=info,
            header=extraction_header(exposure, opts, m.read_ratio, self.instrument_model),
            filename=name,
            response=response)
        scale_header(raw.header, list(self.splodge_scales))
        # sampling at s x the centre frequency = observing at lambda / s on the same (u, v)
        raw.side_channels = [
            replace(raw, vis=ms.vis, v2=ms.v2, v2_bias=ms.v2_bias, bispectrum=ms.bispectrum,
                    cp=ms.cp, ca=ms.ca, wavelength=raw.wavelength / s,
                    bandwidth=raw.bandwidth / s, response=None, side_channels=[])
            for s, ms in sides]
        n_ok = int(m.usable.sum())
        if n_ok == 0:
            raise InputDataError(f"{name}: no usable integration (all frames bad)")
        mean = mean_product(raw, m.usable)
        self.log.info("%s: %d/%d usable integrations, mean |CP| rms %.3f deg, median CP err "
                      "%.3f deg", name, n_ok, exposure.nints, float(np.sqrt(np.mean(mean.cp**2))),
                      float(np.median(mean.cp_err)))
        if self.save_oi:
            self.save_extra(mean, "oi")
        self.mean = mean
        if self.save_plots:
            self._plots(exposure, m, mean)
        return raw

    def _plots(self, exposure: Exposure, m: RawMeasurement, mean: MeanObservables) -> None:
        from ami3.core.extraction import mean_power_spectrum
        from ami3.plotting.extract import plot_closure_phases, plot_power_spectrum, plot_v2

        power = mean_power_spectrum(exposure.sci, m.centres, m.plan)
        figures = (plot_power_spectrum(power, m.plan.geom), plot_v2(mean),
                   plot_closure_phases(mean))
        for fig, tag in zip(figures, PLOT_TAGS, strict=True):
            path = self.plot_path(f"extract_{tag}")
            fig.savefig(path, dpi=100)
            self.log.info("wrote %s", path)


extract = ExtractStep
