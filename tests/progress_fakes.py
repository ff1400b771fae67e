"""The batch fakes (``batch_fakes``) with an extract step that reports its progress one
integration at a time, as the real streaming steps do per chunk (an adapter module)."""

from __future__ import annotations

import batch_fakes as bf
from batch_fakes import (  # noqa: F401 - the adapter's names
    EXPOSURE_STEPS,
    GROUP_STEPS,
    calibrate,
    load_exposure_product,
    run_exposure,
)


class ExtractStep(bf.ExtractStep):
    """fake extract, reporting each integration done"""

    def process(self, exposure):
        report = getattr(self, "progress", None)  # the framework's progress report
        for k in range(exposure.nints if report else 0):
            report(k + 1, exposure.nints)
        return super().process(exposure)


class ProgressPipeline(bf.FakePipeline):
    step_defs = {**bf.FakePipeline.step_defs, "extract": ExtractStep}


def build_pipeline(config):
    config = dict(config)
    steps = dict(config.get("steps", {}))
    steps["fit"] = {"skip": True, **steps.get("fit", {})}
    config["steps"] = steps
    return ProgressPipeline(config)
