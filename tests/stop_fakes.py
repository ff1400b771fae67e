"""The batch fakes (tests/batch_fakes.py) with an extract step that holds scratch while it
works, as the real steps do: a spill cube named like badpix's and an atomic-write
temporary, both in the output folder. A run stopped mid-task leaves them behind unless
it cleans up. Used by tests/test_safety_stops.py (an adapter module for ami3.batch)."""

from __future__ import annotations

import os
import tempfile

import batch_fakes as bf
import numpy as np
from batch_fakes import (  # noqa: F401 - the adapter interface
    EXPOSURE_STEPS,
    GROUP_STEPS,
    calibrate,
    load_exposure_product,
    run_exposure,
)

from ami3.datamodels.streaming import SpillCube


class ScratchExtractStep(bf.ExtractStep):
    """fake extract holding a spill cube and a temporary for as long as it works"""

    def process(self, exposure):
        folder = self.resolved_output_dir
        folder.mkdir(parents=True, exist_ok=True)
        spill = SpillCube((1, 2, 2), np.float32, folder, prefix=".ami3_badpix_sci_")
        fd, tmp = tempfile.mkstemp(prefix=f".{exposure.meta.filename}.", suffix=".tmp",
                                   dir=folder)
        os.close(fd)
        try:
            return super().process(exposure)
        finally:
            spill.close()
            os.unlink(tmp)


class ScratchPipeline(bf.FakePipeline):
    step_defs = {**bf.FakePipeline.step_defs, "extract": ScratchExtractStep}


def build_pipeline(config):
    config = dict(config)
    steps = dict(config.get("steps", {}))
    steps["fit"] = {"skip": True, **steps.get("fit", {})}
    return ScratchPipeline({**config, "steps": steps})
