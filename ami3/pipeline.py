"""The ami3 stage-3 pipeline: badpix -> crop -> extract -> clip per exposure, then calibrate.

Every science exposure is calibrated against the calibrators of its own filter and pupil;
``fit`` (off by default) models the calibrated product. One bad exposure does not stop the
run: it is reported and the rest go on; the run's status says whether anything failed.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ami3.errors import Ami3Error, ConfigError, InputDataError
from ami3.runconfig import (
    EXECUTION_SPEC,
    GROUP_SPEC,
    INPUTS_SPEC,
    RunConfig,
    as_lists,
    load_run_config,
    merged_config,
)
from ami3.steps.badpix import BadPixStep
from ami3.steps.calibrate import CalibrateStep
from ami3.steps.clip import ClipStep
from ami3.steps.crop import CropStep
from ami3.steps.extract import ExtractStep
from ami3.steps.fit import FitStep
from ami3.steps.kpcalibrate import KernelCalibrateStep
from ami3.steps.kpextract import KernelPhaseStep
from ami3.stpipe import Pipeline, merge
from ami3.stpipe.config import problems_of, raise_problems, render_section, validate_params

if TYPE_CHECKING:
    from ami3.datamodels.calints import Exposure

log = logging.getLogger(__name__)

#: The road of an aperture-masking exposure: per-exposure steps, then per science group.
EXPOSURE_STEPS = ("badpix", "crop", "extract", "clip")
GROUP_STEPS = ("calibrate", "fit")
#: The kernel-phase road of full-pupil (CLEARP) exposures.
KP_EXPOSURE_STEPS = ("badpix", "crop", "kpextract")
KP_GROUP_STEPS = ("kpcalibrate", "fit")


def steps_for(pupil: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(exposure steps, group steps) of an exposure whose PUPIL is ``pupil``."""
    if str(pupil).strip().upper() == "CLEARP":
        return KP_EXPOSURE_STEPS, KP_GROUP_STEPS
    return EXPOSURE_STEPS, GROUP_STEPS


#: The steps whose products the shipped configuration saves: the per-exposure ``_oi``
#: (what calibration and a rerun's up-to-date check read), ``_caloi`` and the fit. The
#: intermediates (``_badpix``, ``_crop``, ``_rawoi``) are one ``save_results = true`` away.
#: Kernel phase likewise saves ``_kp`` and ``_calkp``.
SAVED_BY_DEFAULT = ("clip", "calibrate", "fit", "kpextract", "kpcalibrate")


@dataclass
class ExposureOutcome:
    """What happened to one input exposure."""

    path: Path
    role: str  # "science" or "calibrator"
    product: Any = None  # MeanObservables (or RawObservables when clip is skipped)
    error: str | None = None
    seconds: float = 0.0


@dataclass
class ScienceOutcome:
    """One calibrated science product."""

    path: Path
    filter: str
    frames: str
    cp_rms_deg: float
    calibrators: list[str]
    product_path: Path | None
    error: str | None = None
    fit: Any = None
    #: calibrators the product's header says were used (NCALUSED) and CALPOINT
    used: int = 0
    pointing: str = ""


@dataclass
class RunResult:
    """What :meth:`Ami3Pipeline.run_inputs` did: one outcome per exposure, one per science
    product."""

    exposures: list[ExposureOutcome] = field(default_factory=list)
    science: list[ScienceOutcome] = field(default_factory=list)

    @property
    def failed(self) -> list[str]:
        """``name: error`` of every exposure or science product that failed."""
        return [f"{o.path.name}: {o.error}" for o in self.exposures + self.science if o.error]


class Ami3Pipeline(Pipeline):
    """NIRISS AMI stage 3: calints to calibrated OIFITS v2 (and an optional binary fit)."""

    class_alias = "pipeline"
    step_defs = {"badpix": BadPixStep, "crop": CropStep, "extract": ExtractStep,
                 "clip": ClipStep, "kpextract": KernelPhaseStep, "calibrate": CalibrateStep,
                 "kpcalibrate": KernelCalibrateStep, "fit": FitStep}

    def process_exposure(self, path: Path) -> Any:
        """calints -> per-exposure observables through the four exposure steps, streamed.

        The cube stays on disk (``open_calints``) and each step reads it a chunk of
        integrations at a time (its ``chunk`` parameter): badpix writes its corrected
        chunks to a temporary file beside its product, crop cuts them as they are read,
        extract measures them chunk by chunk; the whole-exposure numbers (median and mean
        frames, the cut, the outlier threshold) come from extra passes over the chunks or
        bands of pixels. Memory therefore does not grow with NINTS, and every product is
        bit-identical to running the steps one by one on the cube in memory. No step
        writes over ``path`` (ConfigError before anything is written).
        """
        path = Path(path)
        self.input_paths = (path,)
        try:
            self.check_outputs(path.name)
            return self._exposure_steps(path)
        finally:
            self.input_paths = ()

    def _exposure_steps(self, path: Path) -> Any:
        from ami3.datamodels.calints import Exposure, open_calints

        product: Any = open_calints(path)
        exposures = [product]
        try:
            steps = steps_for(product.meta.pupil)[0]
            # ERR is kept only where a saved image product or a later step reads it
            self.steps["badpix"].keep_err = any(
                self.steps[a].save_results for a in ("badpix", "crop")) or any(
                getattr(self.steps[a], "reads_err", False) for a in steps)
            if steps is KP_EXPOSURE_STEPS:
                check_kernel_input(path, product)
            for alias in steps:
                product = self.steps[alias].run(product)
                if isinstance(product, Exposure):
                    exposures.append(product)
        finally:
            for exposure in exposures:
                exposure.close()  # removes the temporary files of the streamed cubes
            del exposures
            release_free_memory()
        return product

    def run_exposures(self, science: list[Path], calibrators: list[Path],
                      progress: bool = True) -> list[ExposureOutcome]:
        """Process every exposure once (a file listed twice is processed once)."""
        from tqdm import tqdm

        roles = {p: "calibrator" for p in calibrators}
        roles.update({p: "science" for p in science})
        outcomes = []
        for path in tqdm(list(roles), desc="exposures", unit="file", disable=not progress):
            t0 = time.perf_counter()
            outcome = ExposureOutcome(path=path, role=roles[path])
            try:
                outcome.product = self.process_exposure(path)
            except Ami3Error as exc:
                outcome.error = str(exc)
                log.error("%s", exc)
            outcome.seconds = time.perf_counter() - t0
            outcomes.append(outcome)
        return outcomes

    def calibrate_all(self, outcomes: list[ExposureOutcome]) -> list[ScienceOutcome]:
        """Calibrate each science exposure by the calibrators of its filter and pupil."""
        from ami3.datamodels.kpfits import KernelPhaseProduct

        cals = [o for o in outcomes if o.role == "calibrator" and o.product is not None]
        results = []
        for sci in (o for o in outcomes if o.role == "science"):
            if sci.product is None:
                continue
            if isinstance(sci.product, KernelPhaseProduct):
                results.append(self._calibrate_kernel(sci, cals))
                continue
            f = sci.product.info.filter
            matching = [c for c in cals if not isinstance(c.product, KernelPhaseProduct)
                        and c.product.info.filter == f]
            try:
                caloi = self.steps["calibrate"].run((sci.product, [c.product for c in matching]))
                fit = None if self.steps["fit"].skip else self.steps["fit"].run(caloi)
                results.append(ScienceOutcome(
                    path=sci.path, filter=f, frames=_frames(sci.product),
                    cp_rms_deg=float(np.sqrt(np.nanmean(np.asarray(caloi.cp) ** 2))),
                    calibrators=[c.path.name for c in matching],
                    product_path=self.steps["calibrate"].output_path(caloi)
                    if self.steps["calibrate"].save_results else None, fit=fit,
                    used=int(caloi.header.get("NCALUSED", 0)),
                    pointing=str(caloi.header.get("CALPOINT", ""))))
            except Ami3Error as exc:
                log.error("%s", exc)
                results.append(ScienceOutcome(sci.path, f, _frames(sci.product), float("nan"),
                                              [], None, error=str(exc)))
        return results

    def _calibrate_kernel(self, sci: ExposureOutcome,
                          cals: list[ExposureOutcome]) -> ScienceOutcome:
        """Calibrate one kernel-phase product by the kernel-phase calibrators of its filter."""
        from ami3.datamodels.kpfits import KernelPhaseProduct

        f = sci.product.filter
        matching = [c for c in cals if isinstance(c.product, KernelPhaseProduct)
                    and c.product.filter == f]
        frames = str(sci.product.header.get("KPNFRAME", "?"))
        try:
            step = self.steps["kpcalibrate"]
            calkp = step.run((sci.product, [c.product for c in matching]))
            fit = None if self.steps["fit"].skip else self.steps["fit"].run(calkp)
            return ScienceOutcome(
                path=sci.path, filter=f, frames=frames, cp_rms_deg=float(
                    np.degrees(np.sqrt(np.mean(calkp.kp ** 2)))),
                calibrators=[c.path.name for c in matching],
                product_path=step.output_path(calkp) if step.save_results else None, fit=fit,
                used=int(calkp.header.get("NCALUSED", 0)))
        except Ami3Error as exc:
            log.error("%s", exc)
            return ScienceOutcome(sci.path, f, frames, float("nan"), [], None, error=str(exc))

    def run_inputs(self, science: list[Path], calibrators: list[Path],
                   progress: bool = True) -> RunResult:
        """Process every science and calibrator calints file, then calibrate each science
        exposure with the calibrators (``progress``: show a progress bar)."""
        outcomes = self.run_exposures(science, calibrators, progress)
        return RunResult(exposures=outcomes, science=self.calibrate_all(outcomes))


def check_kernel_input(path: Path, exposure: "Exposure") -> None:
    """InputDataError naming ``path`` when the PSF core is saturated (DQ SATURATED within
    2 pixels of the brightest pixel of the first integration), before anything is written:
    the kernel phases of a clipped core are meaningless."""
    from ami3.core.kpextract import saturated_core
    from ami3.instrument import DQ

    if exposure.dq is None:
        return
    frame = np.asarray(exposure.sci[0], float)
    if not np.isfinite(frame).any():
        return
    y, x = np.unravel_index(np.nanargmax(frame), frame.shape)
    sat = saturated_core(exposure.dq, (float(x), float(y)), bit=int(DQ.SATURATED))
    if sat.any():
        raise InputDataError(f"{path}: saturated PSF core in {int(sat.sum())} of {len(sat)} "
                             f"integrations (DQ SATURATED within 2 px of ({x}, {y})); kernel "
                             "phase needs an unsaturated core")


def release_free_memory() -> None:
    """Hand freed heap memory back to the system (glibc ``malloc_trim``; elsewhere a no-op).

    The chunks of an exposure are freed when it is done, but glibc keeps most freed
    blocks in its heap, so the resident size would stay at the high-water mark.
    """
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


@lru_cache(maxsize=1)
def _malloc_trim():
    """glibc's ``malloc_trim``, looked up once (``find_library`` runs a subprocess), or None."""
    import ctypes
    import ctypes.util

    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return None


def _frames(product: Any) -> str:
    keep = getattr(product, "keep", None)
    n = getattr(product, "n_frames", None)
    total = len(keep) if keep is not None else getattr(product, "nints", n)
    return f"{n}/{total}"


def default_config_text(name: str = "ami3") -> str:
    """The shipped default configuration ``ami3/configs/<name>.toml``."""
    try:
        return resources.files("ami3.configs").joinpath(f"{name}.toml").read_text()
    except FileNotFoundError:
        known = sorted(p.name[:-5] for p in resources.files("ami3.configs").iterdir()
                       if p.name.endswith(".toml"))
        raise ConfigError(f"no default configuration {name!r}; known: {', '.join(known)}") \
            from None


_HEADER = ("# Run with: ami3 run THIS.toml   (relative paths resolve against this file)\n"
           "# Every key is shown with its help and rule; delete what you keep as default.\n\n")


def _render_inputs(inputs: Mapping[str, Any], groups: list[Mapping[str, Any]],
                   execution: Mapping[str, Any]) -> str:
    """``[inputs]``, its ``[[inputs.groups]]`` (a commented example when none) and
    ``[execution]``, as TOML with help comments."""
    parts = [render_section("inputs", INPUTS_SPEC, inputs, doc="the exposures of the run")]
    doc = ("explicit pairings that override the automatic grouping (same filter, pupil and "
           "program, nearest calibrator visit), one table each")
    if groups:
        parts += [render_section("inputs.groups", GROUP_SPEC, g, doc=doc, array=True)
                  for g in groups]
    else:
        example = render_section("inputs.groups", GROUP_SPEC, {
            "science": ["jw01093012001_*_calints.fits"],
            "calibrators": ["jw01093015001_*_calints.fits"]}, array=True)
        parts.append(f"# {doc}, e.g.\n" + "".join(
            f"# {line}\n" for line in example.splitlines()))
    parts.append(render_section("execution", EXECUTION_SPEC, execution,
                                doc="how ami3 run runs its tasks (its --jobs and --scheduler "
                                "override these)"))
    return "\n".join(parts)


def render_default_config() -> str:
    """The default configuration generated from the specs (what configs/ami3.toml holds)."""
    header = ("# ami3 default configuration: badpix -> crop -> extract -> clip -> calibrate "
              "(-> fit)\n" + _HEADER + _render_inputs({}, [], {}))
    saved = {alias: {"save_results": alias in SAVED_BY_DEFAULT}
             for alias in Ami3Pipeline.step_defs}
    saved["extract"]["save_oi"] = False  # the clip step writes the final _oi.fits
    return Ami3Pipeline.render_defaults(header, saved)


def render_kernel_config() -> str:
    """The kernel-phase default configuration (``configs/kernel.toml``): the same keys as
    the default, so one file drives both roads, with the full-pupil steps' choices."""
    header = ("# ami3 kernel-phase default configuration: CLEARP exposures take badpix -> crop "
              "-> kpextract -> kpcalibrate (-> fit); NRM ones the AMI steps, as in ami3.toml\n"
              + _HEADER + _render_inputs({}, [], {}))
    saved: dict[str, dict[str, Any]] = {alias: {"save_results": True}
                                        for alias in Ami3Pipeline.step_defs}
    saved["extract"]["save_oi"] = False
    saved["crop"]["size"] = 71  # the largest centred cut clear of SUB80's reference rows
    return Ami3Pipeline.render_defaults(header, saved)


def render_effective_config(path: str | Path | None, sets: list[str] = ()) -> str:
    """The configuration a run of ``path`` (with ``--set`` assignments) uses, every key in
    effect: the file's values and the defaults of the rest (ConfigError if it is invalid).

    Paths are shown as written (relative ones resolve against the configuration file).
    """
    validate_config(path, sets, check_files=False)
    data = merged_config(path, sets)
    inputs = validate_params(as_lists(data.get("inputs", {}), INPUTS_SPEC), INPUTS_SPEC,
                             "inputs")[0]
    groups = [validate_params(as_lists(g, GROUP_SPEC), GROUP_SPEC, "inputs.groups")[0]
              for g in data.get("inputs", {}).get("groups", [])]
    execution = validate_params(data.get("execution", {}), EXECUTION_SPEC, "execution")[0]
    pipeline = build_pipeline({**data.get("pipeline", {}), "steps": data.get("steps", {})})
    sets_text = "".join(f" --set {s}" for s in sets)
    header = (f"# ami3 configuration in effect for {path or '(no file)'}{sets_text}\n"
              + _HEADER + _render_inputs(inputs, groups, execution))
    return pipeline.render(header)


def shipped_defaults() -> dict[str, Any]:
    """``[pipeline]`` + ``steps`` of the shipped ``configs/ami3.toml``."""
    from ami3._toml import loads

    data = loads(default_config_text("ami3"))
    return {**data.get("pipeline", {}), "steps": data.get("steps", {})}


def build_pipeline(pipeline_config: dict[str, Any]) -> Ami3Pipeline:
    """The pipeline from ``[pipeline]`` + ``steps`` laid over the shipped defaults.

    Raises ConfigError listing every bad, unknown or mistyped key.
    """
    return Ami3Pipeline(merge(shipped_defaults(), pipeline_config))


def validate_config(path: str | Path | None, sets: list[str] = (),
                    output_dir: str | None = None, *, build: Callable[[dict], Any] | None = None,
                    check_files: bool = True) -> RunConfig:
    """The one validation of a run configuration, used by ``config validate`` and ``run``.

    Checks every section against its schema (types, ranges, choices, devices, DQ flags,
    unknown keys) and that the inputs exist; ``build`` (default: this pipeline's
    ``build_pipeline``) checks ``[pipeline]`` and ``[steps.*]``. Returns the RunConfig, or
    raises one ConfigError listing every problem, before anything is written.
    """
    problems: list[str] = []
    cfg = load_run_config(path, sets, output_dir, check_files=check_files,
                          problems_out=problems)
    try:
        (build or build_pipeline)(merge(cfg.pipeline))
    except ConfigError as exc:
        problems += problems_of(exc)
    raise_problems(problems, str(path) if path else None)
    return cfg
