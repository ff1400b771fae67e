"""ami3.forward: a differentiable (torch) model of the instrument as built.

Optics (:mod:`ami3.forward.optics`: the NRM point-source image by a matrix Fourier
transform with exact pixel integration), detector (:mod:`ami3.forward.detector`: jitter,
intra-pixel response, flat field, charge migration, IPC), the learnable model
(:mod:`ami3.forward.model`), its fit to calibrator images (:mod:`ami3.forward.fit`) and
its file (:mod:`ami3.forward.model_file`, ``*_instmodel.fits``).

Independent of :mod:`ami3.simulate`, which keeps its own implementation of the same
physics so that tests have a truth. Imports only ami3.instrument, ami3.errors and
ami3.datamodels from ami3.
"""

from ami3.forward.model import PARAMETERS, InstrumentModel
from ami3.forward.optics import Grid, hexagon_ft, optical_intensity

__all__ = ["PARAMETERS", "Grid", "InstrumentModel", "hexagon_ft", "optical_intensity"]
