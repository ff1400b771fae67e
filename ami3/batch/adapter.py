"""How the batch layer drives ``ami3.pipeline`` (the default adapter).

An adapter is a module with these names (tests use a module of fakes with the same):

- ``EXPOSURE_STEPS``: aliases of the per-exposure steps, in order; ``GROUP_STEPS``: the
  steps run per science group;
- ``build_pipeline(pipeline_config) -> pipeline`` (a :class:`ami3.stpipe.Pipeline` whose
  ``steps`` map aliases to steps);
- ``run_exposure(pipeline, path) -> product``: one calints file to its exposure product;
- ``load_exposure_product(path) -> product``: read such a product back from disk;
- ``calibrate(pipeline, science, calibrators) -> GroupSummary``: ``science`` and
  ``calibrators`` are (input path, exposure product) pairs;
- optionally ``PRELOAD``: modules worth importing once before worker processes fork;
- optionally ``steps_for(pupil) -> (exposure steps, group steps)`` when exposures take
  different roads by their PUPIL (here CLEARP: kernel phase), and ``OTHER_STEPS``: the
  aliases of the other roads' steps.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

# the adapter protocol's names for the pipeline's roads (defined once, in ami3.pipeline)
from ami3.pipeline import EXPOSURE_STEPS, GROUP_STEPS, steps_for  # noqa: F401

#: The other road's steps (kernel phase), beside the aperture-masking ones.
OTHER_STEPS = ("kpextract", "kpcalibrate")

#: Imported once by the local engine's fork server, so workers start without re-importing
#: (scipy.special: imported by the clip step's first call).
PRELOAD = ("ami3.pipeline", "scipy.special")


@dataclass(frozen=True)
class GroupSummary:
    """What a group task reports: filter, frames used ("n/total"), closure-phase rms, and
    from the product header the calibrators used (NCALUSED, None: unknown) and CALPOINT."""

    filter: str
    frames: str
    cp_rms_deg: float
    used: int | None = None
    pointing: str = ""


def build_pipeline(pipeline_config: dict[str, Any]):
    """The default pipeline (:class:`ami3.pipeline.Ami3Pipeline`) for ``pipeline_config``, the
    ``[pipeline]`` table of a run configuration."""
    from ami3.pipeline import build_pipeline as build

    return build(pipeline_config)


def run_exposure(pipeline, path: Path) -> Any:
    """Run the exposure steps on the calints file ``path``; returns its exposure product."""
    return pipeline.process_exposure(Path(path))


def load_exposure_product(path: Path) -> Any:
    """Read an exposure product back: ``MeanObservables`` (OIFITS) or a KPFITS product."""
    from ami3.datamodels.kpfits import is_kpfits, read_kpfits
    from ami3.datamodels.observables import MeanObservables
    from ami3.datamodels.oifits import read_oifits

    if is_kpfits(path):
        return read_kpfits(path)
    return MeanObservables.from_oifits(read_oifits(path))


def calibrate(pipeline, science: tuple[Path, Any],
              calibrators: list[tuple[Path, Any]]) -> GroupSummary:
    """Calibrate through ``Ami3Pipeline.calibrate_all`` with exactly these calibrators."""
    from ami3.errors import ProcessingError
    from ami3.pipeline import ExposureOutcome

    outcomes = [ExposureOutcome(path=Path(science[0]), role="science", product=science[1])]
    outcomes += [ExposureOutcome(path=Path(p), role="calibrator", product=prod)
                 for p, prod in calibrators]
    results = pipeline.calibrate_all(outcomes)
    if not results:
        raise ProcessingError(f"{science[0]}: calibration gave no product")
    result = results[0]
    if result.error:
        raise ProcessingError(result.error)
    return GroupSummary(result.filter, result.frames, float(result.cp_rms_deg), result.used,
                        result.pointing)
