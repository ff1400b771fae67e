"""The plan of a batch run: which exposures and science groups to run, skip or report.

``make_plan`` reads the inputs' headers, groups science with calibrators, predicts every
product's path and compares the provenance it would get with what is on disk:
up-to-date products are skipped (unless ``force``). An exposure is up to date when every
product its steps save is; a group when its calibrated product is (products a step adds
with ``save_extra``, and the fit's, are rewritten whenever their task runs). ``format_plan`` is what
``ami3 run --dry-run`` prints. A science exposure without a calibrator gets a group task
all the same: it writes the uncalibrated product (``_uncaloi``, CALSTAT = UNCALIBRATED)
with the reason (``GroupTask.reason``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ami3 import __version__
from ami3.batch.grouping import ScienceGroup, make_groups, parse_overrides
from ami3.batch.inventory import InputRecord, distinct_inputs, scan_inputs
from ami3.batch.provenance import Provenance, config_hash, product_status
from ami3.batch.tasks import ExposureTask, GroupTask
from ami3.errors import ConfigError
from ami3.stpipe.step import NamedInput


@dataclass
class PlannedExposure:
    """One input's exposure task, and whether it runs or is skipped (``action``) and why."""

    record: InputRecord
    task: ExposureTask
    action: str  # "run" or "skip"
    reason: str


@dataclass
class PlannedGroup:
    """One science group's task (None when it cannot run), its ``action`` ("run", "skip",
    "fail") and why."""

    group: ScienceGroup
    task: GroupTask | None
    action: str  # "run", "skip" or "fail"
    reason: str


@dataclass
class BatchPlan:
    """Everything a run will do; ``unusable`` are inputs that fail before processing."""

    output_dir: Path
    exposures: list[PlannedExposure] = field(default_factory=list)
    groups: list[PlannedGroup] = field(default_factory=list)
    unusable: list[InputRecord] = field(default_factory=list)
    exposure_config: str = ""
    group_config: str = ""
    #: every input with its final role and why (``InputRecord.role_why``)
    records: list[InputRecord] = field(default_factory=list)

    def exposure_for(self, name: str) -> PlannedExposure:
        """The planned exposure of the input file named ``name`` (StopIteration when none)."""
        return next(e for e in self.exposures if e.record.name == name)


def road(adapter, pupil: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(exposure steps, group steps) the adapter runs for an exposure with PUPIL ``pupil``."""
    steps_for = getattr(adapter, "steps_for", None)
    return steps_for(pupil) if steps_for else (adapter.EXPOSURE_STEPS, adapter.GROUP_STEPS)


def all_steps(adapter) -> tuple[str, ...]:
    """Every step alias of every road of the adapter, once each."""
    return tuple(dict.fromkeys(adapter.EXPOSURE_STEPS + adapter.GROUP_STEPS
                               + tuple(getattr(adapter, "OTHER_STEPS", ()))))


def _final_exposure_step(pipeline, exposure_steps: tuple[str, ...]) -> str:
    active = [a for a in exposure_steps if not pipeline.steps[a].skip]
    if not active:
        raise ConfigError("every exposure step is skipped; nothing would be produced")
    return active[-1]


def key_steps(pipeline, exposure_steps: tuple[str, ...]) -> tuple[str, str]:
    """(alias whose product is an exposure's result, alias of the group product)."""
    last = _final_exposure_step(pipeline, exposure_steps)
    for alias in (last, "calibrate"):
        if pipeline.steps[alias].output_file:
            raise ConfigError(f"steps.{alias}.output_file: a batch run names products after "
                              "their inputs; leave output_file empty")
    return last, "calibrate"


def product_path(pipeline, alias: str, input_name: str, uncalibrated: bool = False) -> Path:
    """Where step ``alias`` saves the product of ``input_name`` (``uncalibrated``: a
    product that says CALSTAT = UNCALIBRATED, which calibrate names apart)."""
    header = None
    if uncalibrated:
        from astropy.io import fits

        header = fits.Header({"CALSTAT": "UNCALIBRATED"})
    return Path(pipeline.steps[alias].output_path(NamedInput(input_name, header))).resolve()


def planned_outputs(cfg, pipeline, adapter) -> list[tuple[Path, str]]:
    """(path, who writes it) of every product the run could write, for every input: the
    saved products, extras and plots of each exposure and group step (a group step's
    for every input, whatever its role turns out to be: the headers are not read yet).

    Of inputs sharing a file name only the first counts (the others are unusable,
    :func:`_unique_names`).
    """
    roles, _ = distinct_inputs(cfg.science, cfg.calibrators)
    out = []
    for name in sorted({p.name for p in roles}):
        for alias in all_steps(adapter):
            out += [(p, f"{who} of {name}")
                    for p, who in pipeline.steps[alias].planned_outputs(name)]
    return out


def step_folders(pipeline, aliases) -> dict[str, Path]:
    """{alias: absolute folder its products go to} of the steps that write anything."""
    return {a: pipeline.steps[a].resolved_output_dir.resolve() for a in aliases
            if not pipeline.steps[a].skip}


def _step_params(pipeline, aliases) -> dict[str, dict]:
    params = {"pipeline": dict(pipeline.params)}
    params.update({a: dict(pipeline.steps[a].params) for a in aliases})
    return params


def _unique_names(records: list[InputRecord]) -> list[InputRecord]:
    from dataclasses import replace

    seen: dict[str, Path] = {}
    out = []
    for r in records:
        if r.name in seen and r.error is None:
            r = replace(r, error=f"{r.path}: same file name as {seen[r.name]}; their products "
                        "would collide")
        seen.setdefault(r.name, r.path)
        out.append(r)
    return out


def plan_inputs(cfg) -> tuple[list[InputRecord], list[ScienceGroup]]:
    """(inputs with their final roles, science groups) of a RunConfig, read before
    anything is written; ConfigError when no listed science file is left science."""
    roles = getattr(cfg, "roles", "header")
    records = _unique_names(scan_inputs(cfg.science, cfg.calibrators, cfg.calibrator_targets,
                                        roles))
    records, groups = make_groups(records, parse_overrides(getattr(cfg, "groups", [])))
    if records and not any(r.role == "science" for r in records):
        turned = [r.name for r in records if r.listed_role == "science"]
        hint = (f"; every listed science file is a calibrator by its header "
                f"({', '.join(turned)}): set [inputs] roles = \"listed\" to take the lists "
                "as they are" if turned and roles == "header" else "")
        raise ConfigError("no science exposures among the inputs (all are calibrators: "
                          f"IS_PSF, a calibrator list or calibrator_targets){hint}")
    return records, groups


def make_plan(cfg, pipeline, adapter, *, force: bool = False,
              inputs: tuple[list[InputRecord], list[ScienceGroup]] | None = None) -> BatchPlan:
    """The plan for a :class:`ami3.runconfig.RunConfig` with a pipeline built from it
    (``inputs``: what :func:`plan_inputs` gave, when already read)."""
    exp_alias, grp_alias = key_steps(pipeline, adapter.EXPOSURE_STEPS)
    records, groups = inputs if inputs is not None else plan_inputs(cfg)
    plan = BatchPlan(output_dir=Path(pipeline.resolved_output_dir).resolve(),
                     unusable=[r for r in records if r.error], records=list(records))
    plan.exposure_config = config_hash(_step_params(pipeline, adapter.EXPOSURE_STEPS),
                                       __version__)
    plan.group_config = config_hash(
        _step_params(pipeline, adapter.EXPOSURE_STEPS + adapter.GROUP_STEPS), __version__)
    for r in (r for r in records if r.error is None):
        steps = road(adapter, r.pupil)[0]
        last = exp_alias if steps == adapter.EXPOSURE_STEPS else key_steps(pipeline, steps)[0]
        saved = [a for a in steps
                 if pipeline.steps[a].save_results and not pipeline.steps[a].skip]
        prov = Provenance(((r.name, r.checksum),), plan.exposure_config, __version__)
        products = tuple(str(product_path(pipeline, a, r.name)) for a in saved)
        task = ExposureTask(str(r.path), r.role, str(product_path(pipeline, last, r.name)),
                            prov, products)
        plan.exposures.append(PlannedExposure(r, task, *_decide(products, prov, force)))
    if pipeline.steps[grp_alias].skip:
        groups = []  # calibration switched off: exposures only
    for g in groups:
        if g.error:
            plan.groups.append(PlannedGroup(g, None, "fail", g.error))
            continue
        task = group_task(plan, g, pipeline, _group_alias(adapter, g, grp_alias))
        plan.groups.append(PlannedGroup(g, task, *_decide((task.product,), task.provenance,
                                                          force)))
    return plan


def _group_alias(adapter, group: ScienceGroup, default: str) -> str:
    """The calibration step of ``group``'s road (its science exposure's PUPIL)."""
    steps = road(adapter, group.science.pupil)[1]
    return default if steps == adapter.GROUP_STEPS else steps[0]


def group_task(plan: BatchPlan, group: ScienceGroup, pipeline, alias: str,
               drop: tuple[str, ...] = (), reason: str = "") -> GroupTask:
    """The task calibrating ``group`` (without the calibrators named in ``drop``); with
    no calibrator left it writes the uncalibrated product, with ``reason`` (else the
    group's) as CALREASN."""
    members = [group.science] + [c for c in group.calibrators if c.name not in drop]
    reason = "" if len(members) > 1 else (reason or group.reason or "no calibrator")
    prov = Provenance(tuple((m.name, m.checksum) for m in members), plan.group_config,
                      __version__)
    inputs = tuple((str(m.path), plan.exposure_for(m.name).task.product) for m in members)
    product = product_path(pipeline, alias, group.science.name, uncalibrated=bool(reason))
    return GroupTask(inputs, str(product), prov, dropped=tuple(drop), reason=reason)


def _decide(products: tuple[str, ...], provenance: Provenance, force: bool
            ) -> tuple[str, str]:
    """("skip", "up to date") when every product is there with this provenance."""
    if force:
        return "run", "--force"
    for product in products:
        why = product_status(product, provenance)
        if why is not None:
            return "run", why if len(products) == 1 else f"{Path(product).name}: {why}"
    return "skip", "up to date"


def format_plan(plan: BatchPlan) -> str:
    """A readable plan: exposures, groups, unusable inputs, and the totals."""
    n_run = sum(e.action == "run" for e in plan.exposures)
    g_run = sum(g.action == "run" for g in plan.groups)
    lines = [f"output folder: {plan.output_dir}", f"roles: {len(plan.records)} inputs"]
    lines += [f"  {r.role or '-':<10} {r.name}  ({r.role_why or r.listed_role})"
              for r in plan.records]
    lines.append(f"exposures: {len(plan.exposures)} ({n_run} to run, "
                 f"{len(plan.exposures) - n_run} up to date)")
    for e in plan.exposures:
        r = e.record
        lines.append(f"  {e.action:<4}  {r.name}  {r.role:<10} {r.filter} {r.pupil} "
                     f"{r.target or '-'} prog={r.program or '-'}  -> {Path(e.task.product).name}"
                     f"  ({e.reason})")
    lines.append(f"science groups: {len(plan.groups)} ({g_run} to run)")
    for g in plan.groups:
        cals = ", ".join(c.name for c in g.group.calibrators) or "none"
        target = Path(g.task.product).name if g.task else "-"
        lines.append(f"  {g.action:<4}  {g.group.science.name}  {g.group.science.filter}  "
                     f"calibrators ({g.group.how}): {cals}  -> {target}  ({g.reason})")
        if g.group.choice:
            lines.append(f"        why: {g.group.choice}")
        lines += [f"        not used: {name}: {why}" for name, why in g.group.excluded]
        if g.task is not None and g.task.reason:
            lines.append(f"        UNCALIBRATED: {g.task.reason}")
    if plan.unusable:
        lines.append(f"unusable inputs: {len(plan.unusable)}")
        lines += [f"  fail  {r.error}" for r in plan.unusable]
    return "\n".join(lines)
