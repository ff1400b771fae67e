"""NIRISS AMI filters: pivot wavelength, half-power range and a transmission model."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Filter:
    """A NIRISS filter; wavelengths in metres."""

    name: str
    pivot: float
    fractional_width: float
    wl_min: float
    wl_max: float
    bright_limit_vega: float
    nyquist: bool

    @property
    def bandwidth(self) -> float:
        """Half-power width, metres."""
        return self.wl_max - self.wl_min

    def transmission(self, n_wavelengths: int = 11) -> tuple[np.ndarray, np.ndarray]:
        """Wavelengths (n,) metres and normalised weights (n,) of the band.

        Top-hat over the half-power range, sampled at bin centres; the weights sum to 1.
        """
        if n_wavelengths < 1:
            raise ValueError(f"n_wavelengths must be >= 1, got {n_wavelengths}")
        edges = np.linspace(self.wl_min, self.wl_max, n_wavelengths + 1)
        wl = 0.5 * (edges[1:] + edges[:-1])
        return wl, np.full(n_wavelengths, 1.0 / n_wavelengths)


FILTERS: dict[str, Filter] = {
    f.name: f
    for f in (
        Filter("F277W", 2.776e-6, 0.263, 2.413e-6, 3.142e-6, 7.5, False),
        Filter("F380M", 3.828e-6, 0.054, 3.726e-6, 3.931e-6, 4.6, True),
        Filter("F430M", 4.286e-6, 0.050, 4.182e-6, 4.395e-6, 4.0, True),
        Filter("F480M", 4.817e-6, 0.063, 4.669e-6, 4.971e-6, 3.6, True),
    )
}


def get_filter(name: str) -> Filter:
    """The filter called ``name`` (case-insensitive); ValueError listing the known ones."""
    key = str(name).strip().upper()
    if key not in FILTERS:
        raise ValueError(f"unknown NIRISS AMI filter {name!r}; known: {', '.join(FILTERS)}")
    return FILTERS[key]
