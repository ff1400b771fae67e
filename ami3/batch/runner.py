"""``run_batch``: plan, lock the output folder, run exposures then groups, write the report.

Before anything is written the run's outputs are checked (:func:`check_outputs`): every
step writes into the output folder or a folder below it (the lock covers those), no
product lands on an input, and no two products on one file; else ConfigError.

Phase 1 runs one task per exposure that is not up to date; phase 2 one task per science
group, once the exposures it needs are there. A failing input is reported and the rest
go on; ``BatchResult.failed`` is non-empty when anything failed (``ami3 run`` exits 1).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ami3.batch.engines import BACKENDS, EngineSpec, open_engine, prestart
from ami3.batch.inventory import distinct_inputs
from ami3.batch.lock import LOCK_NAME, RunLock, remove_stale_temporaries
from ami3.batch.plan import (
    BatchPlan,
    PlannedGroup,
    group_task,
    key_steps,
    make_plan,
    planned_outputs,
    step_folders,
)
from ami3.batch.report import ReportItem, write_report
from ami3.batch.tasks import DEFAULT_ADAPTER, TaskResult, WorkerContext, load_adapter
from ami3.errors import ConfigError
from ami3.stpipe.config import merge, raise_problems, validate_params
from ami3.stpipe.outputs import output_clashes, refuse_clashes
from ami3.stpipe.params import Param
from ami3.stpipe.step import make_folder

log = logging.getLogger(__name__)

REPORT_NAME = "run-report.json"

#: The ``[execution]`` section of a run configuration.
EXECUTION_SPEC = (
    Param("backend", str, "local", "engine: local worker processes or a Dask cluster",
          choices=BACKENDS),
    Param("jobs", int, 1, "local worker processes (or LocalCluster workers for dask)",
          bounds=(1, 512)),
    Param("scheduler", str, "", "Dask scheduler address, e.g. tcp://host:8786 (implies dask)"),
    Param("threads_per_worker", int, 1, "torch threads per task (same on every engine)",
          bounds=(1, 256)),
)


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


@dataclass
class BatchResult:
    plan: BatchPlan
    items: list[ReportItem] = field(default_factory=list)
    engine: str = ""
    seconds: float = 0.0
    report_path: Path | None = None

    def _of(self, status: str) -> list[ReportItem]:
        return [i for i in self.items if i.status == status]

    @property
    def processed(self) -> list[ReportItem]:
        return self._of("processed")

    @property
    def skipped(self) -> list[ReportItem]:
        return self._of("skipped")

    @property
    def failed(self) -> list[ReportItem]:
        return self._of("failed")


def engine_spec(execution: Mapping[str, Any], options: BatchOptions) -> EngineSpec:
    """``[execution]`` merged with the command line; ConfigError for bad values."""
    values, problems = validate_params(dict(execution), EXECUTION_SPEC, "execution")
    raise_problems(problems)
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
    config = merge(config, {"steps": {exp_alias: {"save_results": True},
                                      grp_alias: {"save_results": True}}})
    return config, adapter.build_pipeline(merge(config))


def check_outputs(cfg, pipeline, adapter, out: Path) -> None:
    """ConfigError, before anything is written, when a step would write outside the
    output folder ``out`` (the folder the run locks), or a product of the run would land
    on an input (the configuration file included) or on another product."""
    folders = step_folders(pipeline, adapter.EXPOSURE_STEPS + adapter.GROUP_STEPS)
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
    out = Path(config["output_dir"])
    check_outputs(cfg, pipeline, adapter, out)
    if options.dry_run:
        plan = make_plan(cfg, pipeline, adapter, force=options.force)
        return BatchResult(plan, engine=spec.label)
    make_folder(out)
    with RunLock(out):
        folders = step_folders(pipeline, adapter.EXPOSURE_STEPS + adapter.GROUP_STEPS)
        for folder in sorted({out, *folders.values()}):
            remove_stale_temporaries(folder)
        ctx = WorkerContext(options.adapter, config, spec.threads)
        with open_engine(spec, ctx) as engine:
            if options.force:
                engine.start()  # everything will run: workers start while the plan is made
            plan = make_plan(cfg, pipeline, adapter, force=options.force)
            result = BatchResult(plan=plan, engine=spec.label)
            result.items = _run_phases(plan, pipeline, engine, options.progress)
        result.seconds = time.perf_counter() - t0
        result.report_path = write_report(plan.output_dir / REPORT_NAME, result, cfg)
    return result


def _run_phases(plan: BatchPlan, pipeline, engine, progress) -> list[ReportItem]:
    items = [ReportItem.unusable(r) for r in plan.unusable]
    todo = [e for e in plan.exposures if e.action == "run"]
    items += [ReportItem.skipped(e.task, e.reason) for e in plan.exposures if e.action == "skip"]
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
    for task, r in zip(tasks, engine.run(tasks, progress), strict=True):
        items.append(ReportItem.from_result(
            r, calibrators=[Path(raw).name for raw, _ in task.inputs[1:]]))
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
    if drop and len(drop) == len(g.group.calibrators):
        return ReportItem.group_failed(
            name, f"{name}: not calibrated: every calibrator failed ({', '.join(drop)})"), None
    task = g.task if not drop else group_task(plan, g.group, pipeline, "calibrate", drop)
    return None, task
