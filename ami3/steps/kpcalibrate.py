"""The ``kpcalibrate`` step: a target's kernel phases minus its calibrators' (``_calkp``).

Takes what ``calibrate`` takes (a target and its calibrators, products or paths) but
kernel-phase products (:class:`ami3.datamodels.kpfits.KernelPhaseProduct`); every
calibrator must share the target's filter and kernel (KPHASH). No calibrator: the
product is the target's, CALSTAT = 'UNCALIBRATED' (saved as ``_uncalkp``).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from ami3._lazy import lazy_function
from ami3.datamodels.calibrators import REASON_KEY
from ami3.errors import InputDataError
from ami3.steps.calibrate import CalibrateStep, CalibrationInput

if TYPE_CHECKING:
    from ami3.datamodels.kpfits import KernelPhaseProduct


def _load(obj: Any) -> KernelPhaseProduct:
    from ami3.datamodels.kpfits import KernelPhaseProduct, read_kpfits

    if isinstance(obj, KernelPhaseProduct):
        return obj
    return read_kpfits(Path(obj))


def _name(p: KernelPhaseProduct) -> str:
    return p.filename or "kernel-phase product"


def check_kernel_compatible(target: KernelPhaseProduct, cal: KernelPhaseProduct) -> None:
    """InputDataError unless ``cal`` has the target's filter and kernel model."""
    for key in ("FILTER", "KPHASH"):
        a, b = target.header.get(key), cal.header.get(key)
        if a != b:
            raise InputDataError(f"{_name(cal)}: {key} {b!r} differs from the target "
                                 f"{_name(target)}'s {a!r}; it cannot calibrate it")


class KernelCalibrateStep(CalibrateStep):
    """Calibrate a target's kernel phases by point-source calibrators' kernel phases."""

    class_alias = "kpcalibrate"
    default_suffix = "calkp"
    input_loader = staticmethod(lazy_function("ami3.datamodels.kpfits:read_kpfits"))
    spec = tuple(p for p in CalibrateStep.spec if p.name == "calibrators")

    def process(self, bundle: CalibrationInput) -> KernelPhaseProduct:
        """The target's kernel phases less the plain mean of its calibrators', covariances added."""
        import numpy as np

        from ami3.core.kpextract import calibrate_kernel_phases

        target = _load(bundle.target)
        cals = [_load(c) for c in bundle.calibrators]
        header = target.header.copy()
        if not cals:
            why = header.get(REASON_KEY, "no calibrator given")
            self.log.warning("%s: NO CALIBRATOR given (%s): the product holds the "
                             "UNCALIBRATED kernel phases", _name(target), why)
            header["CALSTAT"] = ("UNCALIBRATED", "no calibrator: raw kernel phases")
            header["KPCALIB"] = False
            return target.replace(header=header)
        for cal in cals:
            check_kernel_compatible(target, cal)
        kp, cov = calibrate_kernel_phases(target.kp, target.cov, np.stack([c.kp for c in cals]),
                                          np.stack([c.cov for c in cals]))
        self.log.info("%s calibrated by %s", _name(target), ", ".join(_name(c) for c in cals))
        header["CALSTAT"] = ("CALIBRATED", "calibrated by calibrator kernel phases")
        header["KPCALIB"] = True
        header["NCALUSED"] = (len(cals), "calibrators used")
        for n, cal in enumerate(cals, 1):
            header[f"KPCAL{n}"] = (_name(cal)[:68], "calibrator product")
        return target.replace(kp=kp, cov=cov, header=header,
                              cvis=target.cvis / np.mean([c.cvis for c in cals], axis=0))


kpcalibrate = KernelCalibrateStep
