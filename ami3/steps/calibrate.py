"""The ``calibrate`` step: target observables calibrated by point-source calibrators.

How to call it (the target and the calibrators travel together through ``run()``, so the
framework still logs, stamps provenance and saves ``<science stem>_caloi.fits``):

    CalibrateStep(cfg, parent=pipe).run_with(target, [cal1, cal2])
    CalibrateStep(cfg).run((target, [cal1, cal2]))            # the same
    CalibrateStep(cfg).run(CalibrationInput(target, (cal1,)))  # the same
    CalibrateStep.call("sci_oi.fits", calibrators=["cal_oi.fits"], save_results=True)

Targets and calibrators are ``MeanObservables``, ``RawObservables`` (averaged first with
``ami3.steps.means.mean_product``, usable frames only) or
paths of ``*_oi.fits`` / ``*_rawoi.fits`` files. Calibrators given to ``run_with`` (or in
the tuple) win over the ``calibrators`` parameter; with none at all the product is the
*uncalibrated* target, flagged ``AMI3CAL = F``, ``CALSTAT = 'UNCALIBRATED'``, the reason
in ``CALREASN`` (a CALREASN card the target already carries, as the batch runner sets it,
is kept; else "no calibrator given"), saved as ``<stem>_un<suffix>.fits``
(``_uncaloi.fits``) so that it cannot be taken for a calibrated product, and a WARNING is
logged. The arithmetic is in :mod:`ami3.core.calibration`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ami3.core.calibration import (
    SCATTER_MODES,
    CalibrationResult,
    Measured,
    ObservableSet,
    calibrate,
    channel_phase_covariance,
)
from ami3.datamodels.calibrators import (
    REASON_KEY,
    check_compatible,
    pointing_offsets,
    pointing_status,
    record_calibration,
)
from ami3.datamodels.calibrators import product_name as _name
from ami3.datamodels.channels import channel_list
from ami3.errors import InputDataError
from ami3.stpipe import Param, Step
from ami3.stpipe.provenance import file_checksum

if TYPE_CHECKING:
    from astropy.io import fits

    from ami3.datamodels.observables import MeanObservables

#: An uncalibrated product's suffix is this prefix + the step's suffix (``_uncaloi``).
UNCALIBRATED_PREFIX = "un"


def is_uncalibrated(product: Any) -> bool:
    """Whether a product (or anything with a ``header``) says CALSTAT = UNCALIBRATED."""
    header = getattr(product, "header", None)
    return header is not None and str(header.get("CALSTAT", "")).strip() == "UNCALIBRATED"


def calibrate_output_path(step: Step, product: Any, suffix: str | None = None) -> Path:
    """Where a calibrate step saves ``product``: an uncalibrated one under its own suffix,
    ``UNCALIBRATED_PREFIX`` + the step's suffix."""
    if suffix is None and is_uncalibrated(product):
        suffix = UNCALIBRATED_PREFIX + (step.suffix or step.default_suffix)
    return Step.output_path(step, product, suffix)


@dataclass(frozen=True)
class CalibrationInput:
    """What ``CalibrateStep.run`` takes: the target and its calibrators (objects or paths)."""

    target: Any
    calibrators: tuple[Any, ...] = ()

    @property
    def filename(self) -> str:
        """The target's file name ("" when it has none)."""
        return getattr(self.target, "filename", "") or ""

    @property
    def header(self) -> fits.Header | None:
        """The target's header (None when it has none)."""
        return getattr(self.target, "header", None)


def load_observables(source: Any) -> MeanObservables:
    """A MeanObservables from a MeanObservables, a RawObservables or an OIFITS path."""
    from ami3.datamodels.observables import MeanObservables, RawObservables

    if isinstance(source, (str, os.PathLike)):
        from ami3.datamodels.oifits import read_oifits

        oi = read_oifits(source)
        kind = RawObservables if "AMI3_FRAMES" in oi.extra else MeanObservables
        source = kind.from_oifits(oi)
        source.filename = Path(source.filename).name
    if isinstance(source, RawObservables):
        from ami3.steps.means import mean_product

        if not source.usable.any():
            raise InputDataError(f"{source.filename}: no usable integration to average")
        return mean_product(source, source.usable)
    if not isinstance(source, MeanObservables):
        raise InputDataError(f"calibrate: cannot use a {type(source).__name__} as observables")
    return source


def observable_set(obs: MeanObservables) -> ObservableSet:
    """The core's view of a MeanObservables (phases in radians)."""
    rad = np.deg2rad
    cov = np.asarray(obs.cp_cov, dtype=float)
    cov = cov * rad(1.0) ** 2 if np.all(np.isfinite(cov)) else None
    return ObservableSet(
        v2=Measured(obs.v2, obs.v2_err), cp=Measured(rad(obs.cp), rad(obs.cp_err), cov),
        visamp=Measured(obs.vis_amp, obs.vis_amp_err),
        visphi=Measured(rad(obs.vis_phi), rad(obs.vis_phi_err)),
        t3amp=Measured(obs.t3amp, obs.t3amp_err), ca=Measured(obs.ca, obs.ca_err))


def calibrated_product(target: MeanObservables, cal: ObservableSet) -> MeanObservables:
    """The target with its observables replaced by the calibrated ones (degrees again)."""
    deg = np.rad2deg
    cp = cal.cp
    cov = cp.cov * deg(1.0) ** 2 if cp.cov is not None else np.diag(deg(cp.err) ** 2)
    return replace(
        target, v2=cal.v2.value, v2_err=cal.v2.err, cp=deg(cp.value), cp_err=deg(cp.err),
        cp_cov=cov, vis_amp=cal.visamp.value, vis_amp_err=cal.visamp.err,
        vis_phi=deg(cal.visphi.value), vis_phi_err=deg(cal.visphi.err),
        t3amp=cal.t3amp.value, t3amp_err=cal.t3amp.err, ca=cal.ca.value, ca_err=cal.ca.err,
        info=replace(target.info, is_psf=False), header=target.header.copy())


def calibrate_channels(target: MeanObservables, cals: list[MeanObservables],
                       result: CalibrationResult, centre: MeanObservables, *,
                       scatter: str) -> MeanObservables:
    """``centre`` (the calibrated centre channel, from ``result``) with every side channel
    of ``target`` calibrated by the same channel of the calibrators ``result`` kept, and
    the joint closure-phase covariance of the calibrated channels (None unless the target
    and every kept calibrator carry theirs)."""
    if not target.side_channels:
        return centre
    kept = [channel_list(cals[j]) for j in result.decision.kept]
    chans, weights, blocks = [], [], []
    for k, t in enumerate(channel_list(target)):
        r = result if t is target else calibrate(
            observable_set(t), [observable_set(c[k]) for c in kept], clip=False,
            scatter=scatter)
        p = centre if t is target else calibrated_product(t, r.observables)
        chans.append(p)
        weights.append(r.combined["cp"].weights.reshape(len(kept), -1))
        blocks.append(np.asarray(p.cp_cov, dtype=float))
    centre.side_channels = [p for p in chans if p is not centre]
    covs = [target.channel_cp_cov] + [cals[j].channel_cp_cov for j in result.decision.kept]
    centre.channel_cp_cov = None if any(c is None for c in covs) else channel_phase_covariance(
        covs[0], covs[1:], np.concatenate(weights, axis=1), blocks)
    return centre


def _checksum(source: Any) -> str | None:
    """First 16 hex digits of a calibrator file's SHA-256 (None for in-memory objects)."""
    return file_checksum(source)[:16] if isinstance(source, (str, os.PathLike)) else None


class CalibrateStep(Step):
    """Calibrate a target's observables by point-source calibrators of the same filter.

    V2, visibility amplitudes, T3 amplitudes and closure amplitudes are divided by the
    inverse-variance weighted calibrators, closure and visibility phases subtracted;
    errors and the closure-phase covariance (OI_CORR) add target, calibrator and
    calibrator-to-calibrator scatter terms (see ami3.core.calibration).
    """

    class_alias = "calibrate"
    default_suffix = "caloi"
    input_loader = staticmethod(load_observables)
    path_params = ("output_dir", "calibrators")
    spec = (
        Param("calibrators", list, [], "calibrator *_oi.fits files, used when the step is "
              "given only the target", item=str),
        Param("clip_calibrators", bool, False, "reject calibrators that the others reject "
              "(leave-one-out chi-square test; needs >= 3 calibrators)"),
        Param("clip_sigma", float, 5.0, "z-score above which a calibrator is rejected",
              bounds=(1.0, None)),
        Param("scatter", str, "pooled", "calibrator-to-calibrator scatter term: one excess "
              "variance per observable (pooled), per element, or none",
              choices=tuple(sorted(SCATTER_MODES))),
    )

    def output_path(self, product: Any, suffix: str | None = None) -> Path:
        """Where ``product`` goes (:func:`calibrate_output_path`: an uncalibrated one apart)."""
        return calibrate_output_path(self, product, suffix)

    def run_with(self, target: Any, calibrators: Any) -> MeanObservables:
        """Run on ``target`` with these ``calibrators`` (a sequence; may be empty)."""
        return self.run(CalibrationInput(target, tuple(calibrators)))

    def run(self, input: Any) -> Any:
        """Run on ``input`` (see :meth:`resolve_input`); returns the calibrated observables."""
        product = super().run(input)
        return product.target if isinstance(product, CalibrationInput) else product

    def resolve_input(self, input: Any) -> CalibrationInput:
        """A CalibrationInput from ``input``: one already, a (target, calibrators) pair, or a
        target alone (calibrators from the ``calibrators`` parameter); the target is read if a
        path."""
        if isinstance(input, tuple) and len(input) == 2 and isinstance(input[1], (list, tuple)):
            input = CalibrationInput(input[0], tuple(input[1]))
        if not isinstance(input, CalibrationInput):
            input = CalibrationInput(input, tuple(self.calibrators))
        target = super().resolve_input(input.target)
        self.input_paths += tuple(Path(c) for c in input.calibrators
                                  if isinstance(c, (str, os.PathLike)))
        return CalibrationInput(target, tuple(input.calibrators))

    def process(self, bundle: CalibrationInput) -> MeanObservables:
        """Calibrate the target by the calibrators (the UNCALIBRATED product when there are
        none); the header records the calibrators used and whether their pointing matches."""
        target = load_observables(bundle.target)
        cals = [load_observables(c) for c in bundle.calibrators]
        for cal in cals:
            check_compatible(target, cal)
        if not cals:
            self.log.warning("%s: NO CALIBRATOR given (%s): the product holds the UNCALIBRATED "
                             "observables (AMI3CAL = F, CALSTAT = 'UNCALIBRATED')", _name(target),
                             target.header.get(REASON_KEY, "no calibrator given"))
            product = replace(target, info=replace(target.info, is_psf=False),
                              header=target.header.copy())
            record_calibration(product.header, target, cals, None, scatter=self.scatter,
                               clip=self.clip_calibrators, checksums=[])
            return product
        self.log.info("%s calibrated by %s", _name(target), ", ".join(_name(c) for c in cals))
        result = calibrate(observable_set(target), [observable_set(c) for c in cals],
                           clip=self.clip_calibrators, clip_sigma=self.clip_sigma,
                           scatter=self.scatter)
        for j in result.decision.rejected:
            self.log.warning("calibrator %s rejected as discrepant (z = %.1f)",
                             _name(cals[j]), result.decision.z[j])
        product = calibrate_channels(target, cals, result,
                                     calibrated_product(target, result.observables),
                                     scatter=self.scatter)
        offsets = pointing_offsets(target, cals)
        if pointing_status(offsets, list(result.decision.kept)) == "MISMATCHED":
            from ami3.datamodels.calints import POINTING_TOL_ARCSEC

            far = [f'{_name(cals[j])} ({offsets[j]:.3f}")' for j in result.decision.kept
                   if offsets[j] > POINTING_TOL_ARCSEC]
            self.log.warning("%s calibrated ACROSS POINTINGS (CALPOINT = 'MISMATCHED'): %s "
                             "not at its XOFFSET/YOFFSET", _name(target), ", ".join(far))
        record_calibration(product.header, target, cals, result, scatter=self.scatter,
                           clip=self.clip_calibrators,
                           checksums=[_checksum(c) for c in bundle.calibrators])
        return product
