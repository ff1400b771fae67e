"""``run_batch``: plan, lock the output folder, run exposures then groups, write the report.

Before anything is written the run's outputs are checked (:func:`check_outputs`): every
step writes into the output folder or a folder below it (the lock covers those), no
product lands on an input, and no two products on one file; else ConfigError.

Phase 1 runs one task per exposure that is not up to date; phase 2 one task per science
group, once the exposures it needs are there. A failing input is reported and the rest
go on; ``BatchResult.failed`` is non-empty when anything failed (``ami3 run`` exits 1).
A science exposure left without a calibrator (none chosen, or every one failed) gets its
uncalibrated product; ``BatchResult.uncalibrated`` lists them (``ami3 run`` exits 4
unless ``allow_uncalibrated``). The inputs' roles are read before anything is written.

A KeyboardInterrupt (SIGINT, or any signal the CLI turns into one) stops the workers,
removes the scratch they left and releases the lock; it leaves as :class:`Interrupted`
saying how far the run got.
"""

from __future__ import annotations

import dataclasses
import logging
import signal
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ami3.batch.engines import EngineSpec, open_engine, prestart
from ami3.batch.inventory import distinct_inputs
from ami3.batch.lock import LOCK_NAME, RunLock, remove_stale_temporaries
from ami3.batch.plan import (
    BatchPlan,
    PlannedGroup,
    all_steps,
    group_task,
    key_steps,
    make_plan,
    plan_inputs,
    planned_outputs,
    step_folders,
)
from ami3.batch.report import ReportItem, write_run_report
from ami3.batch.tasks import (
    DEFAULT_ADAPTER,
    TaskProgress,
    TaskResult,
    WorkerContext,
    load_adapter,
)
from ami3.errors import ConfigError, Interrupted
from ami3.runconfig import EXECUTION_SPEC
from ami3.stpipe.config import merge, raise_problems, validate_params
from ami3.stpipe.outputs import output_clashes, refuse_clashes
from ami3.stpipe.step import make_folder

log = logging.getLogger(__name__)

#: The latest run's report; every run's own is ``run-report-<UTC time>-<pid>.json``.
REPORT_NAME = "run-report.json"


@dataclass
class BatchOptions:
    """Command-line choices; None means "as the configuration's [execution] says"."""

    jobs: int | None = None
    backend: str | None = None
    scheduler: str | None = None
    force: bool = False
    dry_run: bool = False
    adapter: str = DEFAULT_ADAPTER
    progress: Callable[[TaskResult], None] | None = None
    allow_uncalibrated: bool | None = None
    #: progress within the tasks (steps, integrations), from wherever they run
    on_progress: Callable[[TaskProgress], None] | None = None
    #: a phase begins: its kind ("exposure", "group") and the names of its tasks
    on_phase: Callable[[str, list[str]], None] | None = None


@dataclass
class BatchResult:
    """What a batch run did: its plan, one ReportItem per task or unusable input, the engine
    label, the wall time in seconds and where the report was written."""

    plan: BatchPlan
    items: list[ReportItem] = field(default_factory=list)
    engine: str = ""
    seconds: float = 0.0
    report_path: Path | None = None
    #: uncalibrated products are accepted (``[execution] allow_uncalibrated``)
    allow_uncalibrated: bool = False

    def _of(self, status: str) -> list[ReportItem]:
        return [i for i in self.items if i.status == status]

    @property
    def processed(self) -> list[ReportItem]:
        """The items that ran and succeeded."""
        return self._of("processed")

    @property
    def skipped(self) -> list[ReportItem]:
        """The items skipped as up to date."""
        return self._of("skipped")

    @property
    def failed(self) -> list[ReportItem]:
        """The items that failed (unusable inputs included)."""
        return self._of("failed")

    @property
    def uncalibrated(self) -> list[ReportItem]:
        """Science groups whose product (made now or up to date) is UNCALIBRATED."""
        return [i for i in self.items if i.uncalibrated and i.status != "failed"]


def execution_values(execution: Mapping[str, Any]) -> dict[str, Any]:
    """``[execution]`` checked against EXECUTION_SPEC, defaults filled; ConfigError."""
    values, problems = validate_params(dict(execution), EXECUTION_SPEC, "execution")
    raise_problems(problems)
    return values


def engine_spec(execution: Mapping[str, Any], options: BatchOptions) -> EngineSpec:
    """``[execution]`` merged with the command line; ConfigError for bad values."""
    values = execution_values(execution)
    scheduler = options.scheduler or values["scheduler"] or None
    backend = "dask" if options.scheduler else (options.backend or values["backend"])
    if scheduler and backend != "dask":
        backend = "dask"
    return EngineSpec(backend=backend, jobs=options.jobs or values["jobs"],
                      scheduler=scheduler, threads=values["threads_per_worker"])


def batch_pipeline_config(cfg, adapter) -> tuple[dict[str, Any], Any]:
    """The pipeline configuration workers use: absolute output folder, key products saved."""
    config = merge(cfg.pipeline)
    out = Path(config.get("output_dir") or ".").resolve()
    config["output_dir"] = str(out)
    pipeline = adapter.build_pipeline(merge(config))
    exp_alias, grp_alias = key_steps(pipeline, adapter.EXPOSURE_STEPS)
    keys = {exp_alias: {"save_results": True}, grp_alias: {"save_results": True}}
    if hasattr(adapter, "steps_for"):  # the other roads' key products too
        keys.update({a: {"save_results": True} for a in getattr(adapter, "OTHER_STEPS", ())})
    config = merge(config, {"steps": keys})
    return config, adapter.build_pipeline(merge(config))


@dataclass
class _Tally:
    """How far a run got: exposures and science groups finished (or up to date) of all."""

    exposures: int = 0
    exposures_done: int = 0
    groups: int = 0
    groups_done: int = -1  # -1: the groups' phase has not started

    def start(self, plan: BatchPlan) -> None:
        self.exposures = len(plan.exposures)
        self.exposures_done = sum(e.action == "skip" for e in plan.exposures)
        self.groups = len(plan.groups)

    def count(self, result: TaskResult) -> None:
        if result.kind == "exposure":
            self.exposures_done += 1
        else:
            self.groups_done += 1

    def counting(self, progress):
        """``progress`` that also counts each result."""
        def show(result: TaskResult) -> None:
            self.count(result)
            if progress:
                progress(result)
        return show

    def interrupted(self, exc: BaseException) -> Interrupted:
        signum = getattr(exc, "signum", signal.SIGINT)
        if not self.exposures:
            return Interrupted(signum, "interrupted before any exposure was run; rerun to "
                               "resume")
        done = f"{self.exposures_done} of {self.exposures} exposures"
        if self.groups_done >= 0:
            done += f" and {self.groups_done} of {self.groups} science groups"
        return Interrupted(signum, f"interrupted after {done}; rerun to resume")
def check_outputs(cfg, pipeline, adapter, out: Path) -> None:
    """ConfigError, before anything is written, when a step would write outside the
    output folder ``out`` (the folder the run locks), or a product of the run would land
    on an input (the configuration file included) or on another product."""
    folders = step_folders(pipeline, all_steps(adapter))
    outside = [f"steps.{a}.output_dir: {f} is outside the run's output folder {out}; in a "
               "batch run every step writes there or in a folder below it (which the run "
               "locks)" for a, f in folders.items() if not f.is_relative_to(out)]
    if outside:
        raise ConfigError(outside[0])
    planned = planned_outputs(cfg, pipeline, adapter)
    planned += [(out / REPORT_NAME, "the run report"), (out / LOCK_NAME, "the run lock")]
    inputs = list(distinct_inputs(cfg.science, cfg.calibrators)[0])
    refuse_clashes(output_clashes(planned, inputs + ([cfg.source] if cfg.source else [])))


def run_batch(cfg, options: BatchOptions | None = None) -> BatchResult:
    """Run (or with ``dry_run`` only plan) the batch a RunConfig describes."""
    options = options or BatchOptions()
    t0 = time.perf_counter()
    adapter = load_adapter(options.adapter)
    spec = engine_spec(cfg.execution, options)
    if not options.dry_run:
        prestart(spec, options.adapter)  # the workers' server imports while this process does
    config, pipeline = batch_pipeline_config(cfg, adapter)
    allow = options.allow_uncalibrated
    if allow is None:
        allow = execution_values(cfg.execution)["allow_uncalibrated"]
    out = Path(config["output_dir"])
    check_outputs(cfg, pipeline, adapter, out)
    inputs = plan_inputs(cfg)  # roles decided (or refused) before anything is written
    if options.dry_run:
        plan = make_plan(cfg, pipeline, adapter, force=options.force, inputs=inputs)
        return BatchResult(plan, engine=spec.label, allow_uncalibrated=allow)
    make_folder(out)
    with RunLock(out):
        folders = step_folders(pipeline, all_steps(adapter))
        for folder in sorted({out, *folders.values()}):
            remove_stale_temporaries(folder)
        ctx = WorkerContext(options.adapter, config, spec.threads)
        tally = _Tally()
        try:
            with open_engine(spec, ctx, options.on_progress) as engine:
                if options.force:
                    engine.start()  # everything will run: workers start while planning
                plan = make_plan(cfg, pipeline, adapter, force=options.force, inputs=inputs)
                tally.start(plan)
                result = BatchResult(plan=plan, engine=spec.label, allow_uncalibrated=allow)
                result.items = _run_phases(plan, pipeline, engine, options, tally)
        except KeyboardInterrupt as exc:  # the engine has stopped its workers
            for folder in sorted({out, *folders.values()}):
                remove_stale_temporaries(folder, quiet=True)
            raise tally.interrupted(exc) from None
        result.seconds = time.perf_counter() - t0
        result.report_path = write_run_report(plan.output_dir, REPORT_NAME, result, cfg)
    return result


def _announce(options: BatchOptions, kind: str, tasks) -> None:
    if options.on_phase is not None and tasks:
        options.on_phase(kind, [t.name for t in tasks])


def _run_phases(plan: BatchPlan, pipeline, engine, options: BatchOptions,
                tally: _Tally | None = None) -> list[ReportItem]:
    progress = options.progress if tally is None else tally.counting(options.progress)
    items = [ReportItem.unusable(r) for r in plan.unusable]
    todo = [e for e in plan.exposures if e.action == "run"]
    items += [ReportItem.skipped(e.task, e.reason) for e in plan.exposures if e.action == "skip"]
    _announce(options, "exposure", [e.task for e in todo])
    results = engine.run([e.task for e in todo], progress)
    done = dict(zip((e.task.name for e in todo), results, strict=True))
    items += [ReportItem.from_result(r, role=plan.exposure_for(n).record.role)
              for n, r in done.items()]
    failed = {n for n, r in done.items() if r.error}
    for item in items:
        if item.kind == "exposure" and item.name in failed and item.role == "science":
            item.notes.append("its science group was not calibrated")
    made = {e.task.product: r.product for e, r in zip(todo, results, strict=True)}
    tasks = []
    for g in plan.groups:
        item, task = _group_step(plan, g, pipeline, failed)
        if item is not None:
            items.append(item)
        if task is not None:
            loaded = tuple(made.get(prod) for _, prod in task.inputs)
            tasks.append(dataclasses.replace(task, loaded=loaded) if any(
                p is not None for p in loaded) else task)
    if tally is not None:
        tally.groups_done = len(plan.groups) - len(tasks)  # skipped or failed already
    _announce(options, "group", tasks)
    for task, r in zip(tasks, engine.run(tasks, progress), strict=True):
        items.append(ReportItem.from_result(
            r, calibrators=[Path(raw).name for raw, _ in task.inputs[1:]],
            uncalibrated=task.reason))
    chosen = {g.group.science.name: g.group for g in plan.groups}
    for item in (i for i in items if i.kind == "group" and i.name in chosen):
        item.describe_choice(chosen[item.name])
    return items


def _group_step(plan: BatchPlan, g: PlannedGroup, pipeline, failed: set[str]):
    """(report item now, or None; task to run, or None) for one planned group."""
    name = g.group.science.name
    if g.action == "fail":
        return ReportItem.group_failed(name, g.reason), None
    if g.action == "skip":
        return ReportItem.skipped(g.task, g.reason), None
    if name in failed:
        return None, None  # reported once, as the exposure's failure
    drop = tuple(c.name for c in g.group.calibrators if c.name in failed)
    if not drop:
        return None, g.task
    reason = f"every calibrator failed ({', '.join(drop)})"  # used when none is left
    return None, group_task(plan, g.group, pipeline, "calibrate", drop, reason)
