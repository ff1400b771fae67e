"""ami3: a stage-3 pipeline for JWST NIRISS Aperture Masking Interferometry."""

__version__ = "0.1.0"

from ami3.errors import Ami3Error, ConfigError, InputDataError, ProcessingError

__all__ = ["__version__", "Ami3Error", "ConfigError", "InputDataError", "ProcessingError"]
