"""Sky orientation of NIRISS images: detector offsets <-> (separation, PA), CD matrices.

Convention (ami-facts): PA east of north. With (dx, dy) the offset in pixels scaled by
the per-axis pixel scale, theta_det = atan2(-dx, dy) and PA = theta_det + PA_APER with
PA_APER = ROLL_REF + V3I_YANG (VPARITY = -1).
"""

from __future__ import annotations

import numpy as np

from ami3.instrument.detector import PIXEL_SCALE_MAS
from ami3.instrument.units import MAS_PER_DEG

NIRISS_V3I_YANG_DEG = 0.5613
NIRISS_VPARITY = -1


def aperture_pa(roll_ref: float, v3i_yang: float = NIRISS_V3I_YANG_DEG) -> float:
    """Aperture position angle PA_APER = ROLL_REF + V3I_YANG, degrees."""
    return float(roll_ref) + float(v3i_yang)


def _check_parity(vparity: int) -> None:
    if vparity != -1:
        raise ValueError(f"only VPARITY = -1 (NIRISS) is supported, got {vparity}")


def detector_to_sky(
    dx: np.ndarray | float,
    dy: np.ndarray | float,
    pa_aper: float,
    pixel_scale: tuple[float, float] = PIXEL_SCALE_MAS,
    vparity: int = NIRISS_VPARITY,
) -> tuple[np.ndarray, np.ndarray]:
    """Offsets (dx, dy) pixels -> (dRA, dDec) mas on the sky (dRA = east)."""
    _check_parity(vparity)
    x = np.asarray(dx, dtype=float) * pixel_scale[0]
    y = np.asarray(dy, dtype=float) * pixel_scale[1]
    p = np.deg2rad(pa_aper)
    dra = -x * np.cos(p) + y * np.sin(p)
    ddec = x * np.sin(p) + y * np.cos(p)
    return dra, ddec


def sky_to_detector(
    dra: np.ndarray | float,
    ddec: np.ndarray | float,
    pa_aper: float,
    pixel_scale: tuple[float, float] = PIXEL_SCALE_MAS,
    vparity: int = NIRISS_VPARITY,
) -> tuple[np.ndarray, np.ndarray]:
    """Sky offsets (dRA, dDec) mas -> detector offsets (dx, dy) pixels."""
    _check_parity(vparity)
    dra = np.asarray(dra, dtype=float)
    ddec = np.asarray(ddec, dtype=float)
    p = np.deg2rad(pa_aper)
    x = -dra * np.cos(p) + ddec * np.sin(p)
    y = dra * np.sin(p) + ddec * np.cos(p)
    return x / pixel_scale[0], y / pixel_scale[1]


def sep_pa_to_radec(sep_mas: np.ndarray | float, pa_deg: np.ndarray | float):
    """(separation mas, PA deg east of north) -> (dRA, dDec) mas."""
    p = np.deg2rad(pa_deg)
    return np.asarray(sep_mas) * np.sin(p), np.asarray(sep_mas) * np.cos(p)


def radec_to_sep_pa(dra: np.ndarray | float, ddec: np.ndarray | float):
    """(dRA, dDec) mas -> (separation mas, PA deg in [0, 360))."""
    return np.hypot(dra, ddec), np.mod(np.rad2deg(np.arctan2(dra, ddec)), 360.0)


def cd_matrix(
    pa_aper: float, pixel_scale: tuple[float, float] = PIXEL_SCALE_MAS
) -> np.ndarray:
    """CD matrix (2, 2) in deg/pixel: (dRA cos dec, dDec) = CD @ (dx, dy)."""
    p = np.deg2rad(pa_aper)
    xs, ys = (s / MAS_PER_DEG for s in pixel_scale)
    return np.array([[-xs * np.cos(p), ys * np.sin(p)], [xs * np.sin(p), ys * np.cos(p)]])


def exposure_cd(cd: np.ndarray | None, pa_aper: float,
                pixel_scale: tuple[float, float] = PIXEL_SCALE_MAS) -> np.ndarray:
    """An exposure's CD matrix (2, 2) deg/pixel: the header's ``cd`` when it has one,
    else :func:`cd_matrix` of PA_APER and the pixel scales."""
    return cd_matrix(pa_aper, pixel_scale) if cd is None else np.asarray(cd, dtype=float)


def pa_from_cd(cd: np.ndarray, dx: float = 0.0, dy: float = 1.0) -> float:
    """PA (deg, [0, 360)) of the detector direction (dx, dy) under a CD matrix."""
    dra, ddec = np.asarray(cd, dtype=float) @ np.array([dx, dy], dtype=float)
    return float(np.mod(np.rad2deg(np.arctan2(dra, ddec)), 360.0))


def pixel_scale_from_cd(cd: np.ndarray) -> tuple[float, float]:
    """Per-axis pixel scale (x, y) in mas/pixel from the column norms of a CD matrix."""
    cd = np.asarray(cd, dtype=float) * MAS_PER_DEG
    return float(np.hypot(*cd[:, 0])), float(np.hypot(*cd[:, 1]))
