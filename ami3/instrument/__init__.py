"""NIRISS AMI instrument model: the one place for mask, filter, detector and sky facts.

Everything here depends on numpy only.
"""

from ami3.instrument.detector import (
    DQ,
    GAIN,
    PIXEL_SCALE_MAS,
    READ_NOISE_E,
    SUB80_REFERENCE_ROWS,
    SUB80_SHAPE,
    TFRAME_SUB80,
)
from ami3.instrument.filters import FILTERS, Filter, get_filter
from ami3.instrument.mask import (
    HOLE_CENTRES_M,
    HOLE_FLAT_TO_FLAT_M,
    HOLE_SEGMENTS,
    JWST_DIAMETER_M,
    NRM_CIRCUMSCRIBED_DIAMETER_M,
    Mask,
    baseline_pairs,
    closure_quads,
    closure_triangles,
    detector_hole_centres,
    independent_quads,
    independent_triangles,
)
from ami3.instrument.orientation import (
    NIRISS_V3I_YANG_DEG,
    NIRISS_VPARITY,
    aperture_pa,
    cd_matrix,
    detector_to_sky,
    exposure_cd,
    pa_from_cd,
    sky_to_detector,
)
from ami3.instrument.units import MAS_PER_DEG, RAD_PER_MAS, wrap_phase

__all__ = [
    "DQ", "GAIN", "PIXEL_SCALE_MAS", "READ_NOISE_E", "SUB80_SHAPE", "SUB80_REFERENCE_ROWS",
    "TFRAME_SUB80", "FILTERS", "Filter", "get_filter", "HOLE_CENTRES_M", "HOLE_FLAT_TO_FLAT_M",
    "HOLE_SEGMENTS", "RAD_PER_MAS", "MAS_PER_DEG", "wrap_phase",
    "JWST_DIAMETER_M", "NRM_CIRCUMSCRIBED_DIAMETER_M", "Mask", "baseline_pairs",
    "closure_quads", "closure_triangles", "detector_hole_centres", "independent_quads",
    "independent_triangles", "NIRISS_V3I_YANG_DEG", "NIRISS_VPARITY", "aperture_pa",
    "cd_matrix", "detector_to_sky", "exposure_cd", "pa_from_cd", "sky_to_detector",
]
