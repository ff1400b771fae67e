"""The ami3 Step/Pipeline framework (mimics jwst stpipe; imports nothing else of ami3)."""

from ami3.stpipe.config import load_toml, merge, parse_assignment
from ami3.stpipe.params import COMMON_PARAMS, Param, torch_device, unknown_value
from ami3.stpipe.pipeline import Pipeline
from ami3.stpipe.step import Step, product_stem

__all__ = ["COMMON_PARAMS", "Param", "Pipeline", "Step", "load_toml", "merge",
           "parse_assignment", "product_stem", "torch_device", "unknown_value"]
