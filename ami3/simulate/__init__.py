"""ami3.simulate: a physically faithful NIRISS AMI (SUB80, NRM) data simulator.

Independent of the extraction code: it uses only :mod:`ami3.instrument`,
:mod:`ami3.errors`, numpy, scipy and astropy.

Public API
----------
- :class:`SimParams` (every parameter), :func:`simulate_exposure` -> :class:`SimResult`
  (``sci``, ``err``, ``dq``, ``noiseless``, ``truth``, headers, ``write(path)``);
- :func:`simulate_point_and_binary`: a calibrator and a binary sharing one visit;
- :func:`psf`: the noiseless pixel-integrated optical core; :func:`make_pupil`,
  :func:`oversampled_psf`, :func:`field` for lower-level checks;
- :func:`read_truth`: the :class:`SimTruth` of a written file;
- :func:`load_config` / :func:`run_config`: TOML files with several exposures;
- :func:`photons_for_contrast`, :func:`integrations_needed`: observation planning.

Units: SCI and ERR are DN/s = electrons / GAIN / (NGROUPS * TFRAME); GAIN, EFFINTTM and
XPOSURE are written in the SCI header. Pixel positions are 0-based, x = column,
y = row; the nominal star position is pixel (40, 40).
"""

from ami3._lazy import lazy_exports

#: Public name -> the module defining it, imported on first use (``ami3 simulate --help``
#: and the parameter checks need :mod:`ami3.simulate.params` only, not scipy or astropy).
_HOMES = {
    "read_truth": "calints_writer", "truth_table": "calints_writer",
    "write_calints": "calints_writer", "ExposureSpec": "config", "load_config": "config",
    "run_config": "config", "Defects": "detector", "scene_light": "exposure",
    "simulate_exposure": "exposure", "simulate_point_and_binary": "exposure",
    "default_centre": "optics", "field": "optics", "oversampled_psf": "optics",
    "psf": "optics", "SimParams": "params", "PlanResult": "planning",
    "integrations_needed": "planning", "photons_for_contrast": "planning", "plan": "planning",
    "Pupil": "pupil", "hexagon_vertices": "pupil", "make_pupil": "pupil",
    "SimResult": "result", "SimTruth": "result", "SCENE_KINDS": "scene",
    "SourceTruth": "scene", "extended_visibility": "scene",
}
__getattr__, __dir__ = lazy_exports(__name__, globals(), _HOMES)

__all__ = [
    "Defects", "ExposureSpec", "PlanResult", "Pupil", "SCENE_KINDS", "SimParams", "SimResult",
    "SimTruth", "SourceTruth", "default_centre", "extended_visibility", "field",
    "hexagon_vertices", "integrations_needed", "load_config", "make_pupil", "oversampled_psf",
    "photons_for_contrast", "plan", "psf", "read_truth", "run_config", "scene_light",
    "simulate_exposure", "simulate_point_and_binary", "truth_table", "write_calints",
]
