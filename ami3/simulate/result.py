"""The simulated product of one exposure (its truth: :mod:`ami3.simulate.truth`)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from astropy.io import fits

from ami3.simulate import calints_writer
from ami3.simulate.params import SimParams
from ami3.simulate.truth import SimTruth

__all__ = ["SimResult", "SimTruth"]


@dataclass(frozen=True)
class SimResult:
    """A simulated calints exposure.

    Attributes
    ----------
    sci : (nints, 80, 80) float32, DN/s
        electrons / gain / (ngroups * tframe); NaN where DQ has DO_NOT_USE.
    err : (nints, 80, 80) float32, DN/s
        sqrt(max(signal, 0) + read_noise^2) in the same units; NaN where DO_NOT_USE.
    dq : (nints, 80, 80) uint32
        DQ bits of :class:`ami3.instrument.DQ`.
    noiseless : (nints, 80, 80) float64, DN/s
        The scene's light only (jitter included; no background, flat error, noise or
        defects); zero in the reference rows.
    truth : SimTruth
    primary_header, sci_header : astropy.io.fits.Header
        The cards written to the PRIMARY and SCI extensions (FILENAME set at write time).
    """

    sci: np.ndarray
    err: np.ndarray
    dq: np.ndarray
    noiseless: np.ndarray
    truth: SimTruth
    primary_header: fits.Header
    sci_header: fits.Header

    @property
    def params(self) -> SimParams:
        """The simulation parameters (``truth.params``)."""
        return self.truth.params

    @property
    def electrons_per_dn_s(self) -> float:
        """Factor from DN/s to electrons per integration: gain * ngroups * tframe."""
        return self.params.gain * self.params.integration_time

    def write(self, path: str | os.PathLike, *, overwrite: bool = False) -> Path:
        """Write the calints file (PRIMARY, SCI, ERR, DQ, TRUTH) atomically; return the path."""
        return calints_writer.write_calints(self, path, overwrite=overwrite)
