"""Per-exposure means of a RawObservables and all its splodge-scale channels."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ami3.core.averaging import channel_cp_covariance, mean_observables
from ami3.datamodels.channels import channel_list

if TYPE_CHECKING:
    from ami3.datamodels.observables import MeanObservables, RawObservables


def mean_product(raw: RawObservables, keep: np.ndarray | None = None) -> MeanObservables:
    """``MeanObservables`` of ``raw`` over the integrations ``keep`` (nints,) bool (default
    all), every side channel averaged over the same integrations and, with side channels,
    the joint closure-phase covariance of all channels (``channel_cp_cov``)."""
    from ami3.datamodels.observables import MeanObservables

    def one(r: RawObservables) -> MeanObservables:
        return MeanObservables.from_raw(r, mean_observables(r.vis, r.v2, r.bispectrum,
                                                            keep=keep))

    mean = one(raw)
    if raw.side_channels:
        mean.side_channels = [one(r) for r in raw.side_channels]
        mean.channel_cp_cov = channel_cp_covariance(
            [c.bispectrum for c in channel_list(raw)], keep=keep)
    return mean
