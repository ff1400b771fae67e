"""NIRISS AMI instrument model: the one place for mask, filter, detector and sky facts.

Everything here depends on numpy only; the names are imported from their modules on first use.
"""

from ami3._lazy import lazy_exports

#: Public name -> the module defining it, imported on first use (the command line's
#: defaults need :mod:`ami3.instrument.detector` only, not numpy).
_HOMES = {
    "DQ": "detector", "GAIN": "detector", "PIXEL_SCALE_MAS": "detector",
    "READ_NOISE_E": "detector", "SUB80_REFERENCE_ROWS": "detector", "SUB80_SHAPE": "detector",
    "TFRAME_SUB80": "detector", "FILTERS": "filters", "Filter": "filters",
    "get_filter": "filters", "HOLE_CENTRES_M": "mask", "HOLE_SEGMENTS": "mask",
    "JWST_DIAMETER_M": "mask", "NRM_CIRCUMSCRIBED_DIAMETER_M": "mask", "Mask": "mask",
    "baseline_pairs": "mask", "closure_quads": "mask", "closure_triangles": "mask",
    "detector_hole_centres": "mask", "independent_quads": "mask",
    "independent_triangles": "mask", "NIRISS_V3I_YANG_DEG": "orientation",
    "NIRISS_VPARITY": "orientation", "aperture_pa": "orientation", "cd_matrix": "orientation",
    "detector_to_sky": "orientation", "exposure_cd": "orientation",
    "pa_from_cd": "orientation", "sky_to_detector": "orientation",
    "HOLE_FLAT_TO_FLAT_M": "mask", "MAS_PER_DEG": "units", "RAD_PER_MAS": "units",
    "wrap_phase": "units",
}
__getattr__, __dir__ = lazy_exports(__name__, globals(), _HOMES)

__all__ = [
    "DQ", "GAIN", "PIXEL_SCALE_MAS", "READ_NOISE_E", "SUB80_SHAPE", "SUB80_REFERENCE_ROWS",
    "TFRAME_SUB80", "FILTERS", "Filter", "get_filter", "HOLE_CENTRES_M", "HOLE_FLAT_TO_FLAT_M",
    "HOLE_SEGMENTS", "RAD_PER_MAS", "MAS_PER_DEG", "wrap_phase",
    "JWST_DIAMETER_M", "NRM_CIRCUMSCRIBED_DIAMETER_M", "Mask", "baseline_pairs",
    "closure_quads", "closure_triangles", "detector_hole_centres", "independent_quads",
    "independent_triangles", "NIRISS_V3I_YANG_DEG", "NIRISS_VPARITY", "aperture_pa",
    "cd_matrix", "detector_to_sky", "exposure_cd", "pa_from_cd", "sky_to_detector",
]
