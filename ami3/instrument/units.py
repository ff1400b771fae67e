"""Angle units and phase wrapping: the one place for radians per milliarcsecond."""

from __future__ import annotations

import numpy as np

#: Radians per milliarcsecond.
RAD_PER_MAS = np.pi / 180.0 / 3.6e6
#: Milliarcseconds per degree.
MAS_PER_DEG = 3.6e6


def wrap_phase(x: np.ndarray) -> np.ndarray:
    """Wrap phases in radians to [-pi, pi) (float64 array of the input's shape)."""
    return (np.asarray(x, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi
