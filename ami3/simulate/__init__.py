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

from ami3.simulate.calints_writer import read_truth, truth_table, write_calints
from ami3.simulate.config import ExposureSpec, load_config, run_config
from ami3.simulate.detector import Defects
from ami3.simulate.exposure import scene_light, simulate_exposure, simulate_point_and_binary
from ami3.simulate.optics import default_centre, field, oversampled_psf, psf
from ami3.simulate.params import SimParams
from ami3.simulate.planning import PlanResult, integrations_needed, photons_for_contrast, plan
from ami3.simulate.pupil import Pupil, hexagon_vertices, make_pupil
from ami3.simulate.result import SimResult, SimTruth
from ami3.simulate.scene import SCENE_KINDS, SourceTruth, extended_visibility

__all__ = [
    "Defects", "ExposureSpec", "PlanResult", "Pupil", "SCENE_KINDS", "SimParams", "SimResult",
    "SimTruth", "SourceTruth", "default_centre", "extended_visibility", "field",
    "hexagon_vertices", "integrations_needed", "load_config", "make_pupil", "oversampled_psf",
    "photons_for_contrast", "plan", "psf", "read_truth", "run_config", "scene_light",
    "simulate_exposure", "simulate_point_and_binary", "truth_table", "write_calints",
]
