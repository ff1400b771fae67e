"""Detector-physics defaults of the simulator, near measured NIRISS values (sources in the
:class:`ami3.simulate.SimParams` docs). Plain numbers: ``ami3 simulate --help`` shows
them without importing numpy."""

NIRISS_MIGRATION_STRENGTH = 0.02
NIRISS_IPC_EDGE = 0.006
NIRISS_IPC_DIAGONAL = 0.0006
NIRISS_INTRAPIXEL_EDGE = 0.03
