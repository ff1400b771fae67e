"""The image-plane window an extraction applied, as its product's header records it
(read by the scene models and the response; its own module so neither imports the data
loader)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ami3.instrument import HOLE_FLAT_TO_FLAT_M

#: Header keywords the ami3 extract step writes to describe its image-plane window.
WINDOW_KEYS = {"type": "AMI3WTYP", "radius": "AMI3WRAD", "order": "AMI3WORD",
               "extractor": "AMI3EXTR", "hole": "AMI3HOLE"}


@dataclass(frozen=True)
class FovWindow:
    """Image-plane window an extraction applied around the PSF centre it measured (the
    scene's windowed photocentre, for ami3's extract step), for the FoV response.

    kind : {"none", "supergauss", "hanning", "tophat"}
    radius_mas : half-width at which a super-Gaussian falls to 1/e (or the Hanning /
        top-hat half width), mas.
    order : super-Gaussian exponent (4 for exp(-(r/R)^4)).
    envelope : also weight by the single-hole envelope (fringe-fitting extractors).
    hole_m : hole flat-to-flat size, metres, for the envelope.
    """

    kind: str = "none"
    radius_mas: float = 0.0
    order: float = 4.0
    envelope: bool = False
    hole_m: float = HOLE_FLAT_TO_FLAT_M


def window_from_header(header: Any) -> FovWindow:
    """The extraction window recorded by ami3's extract step, or none for other files."""
    if header is None or WINDOW_KEYS["type"] not in header:
        return FovWindow()
    kind = str(header[WINDOW_KEYS["type"]]).strip().lower()
    return FovWindow(
        kind=kind,
        radius_mas=float(header.get(WINDOW_KEYS["radius"], 0.0)),
        order=float(header.get(WINDOW_KEYS["order"], 4.0)),
        envelope=str(header.get(WINDOW_KEYS["extractor"], "")).strip().upper() == "FRINGEFIT",
        hole_m=float(header.get(WINDOW_KEYS["hole"], HOLE_FLAT_TO_FLAT_M)),
    )


__all__ = ["WINDOW_KEYS", "FovWindow", "window_from_header"]
