"""The ``kpextract`` step: kernel phases of a cropped CLEARP exposure, frames selected,
averaged, with their covariance (KPFITS ``_kp.fits``).

The science is in :mod:`ami3.core.kernel` (model, cached) and :mod:`ami3.core.kpextract`
(transform, re-centring, covariance, frame selection with :mod:`ami3.core.clipping`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ami3._lazy import lazy_function
from ami3.errors import InputDataError
from ami3.stpipe import Param, Step

if TYPE_CHECKING:
    import numpy as np

    from ami3.datamodels.calints import Exposure
    from ami3.datamodels.kpfits import KernelPhaseProduct

#: Integrations below which the frame selection has nothing to compare against.
MIN_KP_INTEGRATIONS = 2


class KernelPhaseStep(Step):
    """Kernel phases per integration, frame selection and the exposure mean (CLEARP)."""

    class_alias = "kpextract"
    default_suffix = "kp"
    #: The kernel-phase errors come from ERR (the pipeline keeps it through badpix).
    reads_err = True
    input_loader = staticmethod(lazy_function("ami3.datamodels.calints:read_calints"))
    spec = (
        Param("pitch", float, 0.3, "grid spacing of the discrete pupil model, m",
              bounds=(0.1, 1.0)),
        Param("undersize", float, 1.0, "keep sub-apertures within this fraction of the "
              "pupil radius", bounds=(0.5, 1.0)),
        Param("min_redundancy", float, 0.03, "drop uv points whose redundancy is below "
              "this fraction of the largest (their phases wrap at low counts)",
              bounds=(0.0, 0.5)),
        Param("window_radius", float, 30.0, "super-Gaussian window 1/e radius, pixels (a "
              "narrower window biases companions' kernel phases: 0.8 percent of the signal at 20 "
              "px for 250 mas, 0.2 percent at 30)", bounds=(2.0, None)),
        Param("window_order", float, 8.0, "super-Gaussian exponent (flat inside: at 4 "
              "exp(-(r/R)^4) tilts a companion's PSF and biases its separation by ~2 sigma "
              "at 1e7 photons; 8 removes it)", bounds=(1.0, 20.0)),
        Param("clip_sigma", float, 5.0, "reject frames whose kernel-phase chi2 or centring "
              "offset is an outlier at this many sigma (0: keep all)", bounds=(0.0, None)),
        Param("chunk", int, 256, "integrations per batch", bounds=(1, None)),
        Param("threads", int, 1, "BLAS threads while extracting (0: as set)",
              bounds=(0, None)),
    )

    def process(self, exposure: Exposure) -> KernelPhaseProduct:
        """Kernel phases of every integration, their exposure mean and covariance."""
        import numpy as np

        from ami3.core.kernel import load_or_build_kernel
        from ami3.core.kpextract import (
            exposure_kernel_phases,
            kp_covariance,
            kp_plan,
            select_kp_frames,
        )
        from ami3.datamodels.cutouts import cut_centres
        from ami3.datamodels.headers import kernel_phase_header
        from ami3.datamodels.kpfits import KernelPhaseProduct
        from ami3.instrument import get_filter
        from ami3.threads import cpu_threads

        name = exposure.meta.filename
        if self.input_name in (None, "input"):
            self.input_name = name
        if exposure.meta.pupil != "CLEARP":
            raise InputDataError(f"{name}: PUPIL is {exposure.meta.pupil!r}; kernel phase "
                                 "needs CLEARP")
        try:
            filt = get_filter(exposure.meta.filter)
        except ValueError as exc:
            raise InputDataError(f"{name}: {exc}") from None
        if exposure.nints < MIN_KP_INTEGRATIONS:
            raise InputDataError(f"{name}: only {exposure.nints} integration(s); kernel "
                                 f"phase needs at least {MIN_KP_INTEGRATIONS}")
        scale = exposure.meta.pixel_scale
        with cpu_threads(self.threads or None):
            model = load_or_build_kernel(filt.name, pitch=self.pitch, undersize=self.undersize,
                                         min_redundancy=self.min_redundancy,
                                         pixel_scale_mas=tuple(scale))
            plan = kp_plan(model, exposure.sci.shape[1:], filt.pivot, scale,
                           window_radius=self.window_radius, window_order=self.window_order)
            m = exposure_kernel_phases(exposure.sci, exposure.err, plan,
                                       start=cut_centres(exposure), chunk=self.chunk)
            if not m.usable.any():
                raise InputDataError(f"{name}: no usable integration (missing pixels under "
                                     "the window in every frame)")
            var = _mean_variance(exposure, m, name)
            cov1 = kp_covariance(m.fourier[m.usable].mean(axis=0), var, plan)
            keep = select_kp_frames(m.kp, cov1, m.shifts, m.usable, self.clip_sigma)
            cvis = m.fourier[keep].mean(axis=0)
            cov1 = kp_covariance(cvis, var, plan)
        n = int(keep.sum())
        self.log.info("%s: %d kernel phases, %d/%d integrations kept, median sigma %.2e rad",
                      name, model.n_kp, n, exposure.nints, float(np.median(np.sqrt(
                          np.diag(cov1) / n))))
        from ami3.core.splodges import sky_uv

        uv_sky = sky_uv(plan.freqs, filt.pivot, scale, cd=exposure.meta.cd,
                        pa_aper=exposure.meta.pa_aper)
        return KernelPhaseProduct(
            kp=m.kp[keep].mean(axis=0), cov=cov1 / n, K=model.K, A=model.A, uv=model.uv,
            redundancy=model.redundancy, xy=model.xy, transmission=model.transmission,
            wavelength=filt.pivot, bandwidth=filt.bandwidth, pa_aper=exposure.meta.pa_aper,
            cvis=cvis, header=kernel_phase_header(exposure, model, n, self.window_radius,
                                      self.window_order), filename=name,
            uv_sky=uv_sky)


def _mean_variance(exposure: Exposure, m, name: str) -> np.ndarray:
    """Mean per-pixel variance of the usable frames: ERR squared, else the counts."""
    import numpy as np

    n = int(m.usable.sum())
    if exposure.err is not None and np.any(m.variance_sum > 0):
        return m.variance_sum / n
    raise InputDataError(f"{name}: no ERR extension; kernel-phase errors need it")


kpextract = KernelPhaseStep
